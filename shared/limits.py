"""Size caps on everything that enters over the network: the one source of truth.

`shared.codec.decode_ingress` applies the payload caps before decoding and the content
caps after; the station and the agents import the same numbers, so a sender built from
this checkout never produces what a receiver refuses. Each cap is far above what the
software sends (an 11x11 fire patch, ~60 transitions per agent per 300 s episode, ONNX
policies of ~40 kB and detectors of a few MB) and far below what would hurt a station.
"""

from __future__ import annotations

MAX_FIRE_PATCH_CELLS = 64 * 64
"""Cells of one report's fire patch (the swarm and the detector send 11 x 11)."""

MAX_DETECTIONS = 256
"""Hotspot detections in one report."""

MAX_TRAJECTORY_TRANSITIONS = 4096
"""Transitions (actions) in one TrajectoryBatch."""

MAX_TRANSITIONS_PER_AGENT_EPISODE = 8192
"""Transitions one agent may contribute to one episode, all its parts together (the station
drops the parts beyond it)."""

MAX_TRAJECTORY_PARTS = 256
"""Parts one agent may upload for one episode."""

MAX_BLOB_BYTES = 64 * 1024 * 1024
"""ONNX bytes of one policy or detector blob."""

MAX_ACTIVITIES = 16
"""Activities in one assignment (kappa(a) is 1 in this build)."""

MAX_POLICY_VERSIONS_ENTRIES = 64
"""Entries of the `policy_versions`/`drops` maps of a status message."""

MAX_STATUS_EPISODES = 1024
"""Entries of a station status's `episodes_trained` and `episodes_lost` lists (the station
publishes the newest of each; at one 300 s episode at a time that is 3.5 days)."""

MAX_TEXT = 256
"""Characters of free text (states, events, reasons, activity ids)."""

MAX_BATCH_ITEMS = 4096
"""Reports, statuses or assignments in one batch of a host (schema 1.8); a host with more
agents splits its round into several batches (`shared.batch.chunks`). One batch is one
Zenoh put: 3000 reports in one took ~0.6 ms against ~0.6 s as singles (issue 10)."""

MAX_WATER_DROPS = 65_536
"""Drops in one host's `WaterDrops` or the world's `MergedDrops` for one fire step (schema 1.9):
at most one per spraying vehicle, so 16 hosts of 4096 drones."""

MAX_WORLD_HOSTS = 64
"""Swarm hosts one simulation world takes (`sim.world_server`)."""

MAX_SENSED_CELLS = 64
"""Side of a `SensedPatch` (schema 1.10; the observation's patch is `SENSOR_CELLS` = 11)."""

MAX_PAYLOAD_BYTES: dict[str, int] = {
    "report": 256 * 1024,
    "trajectory": 4 * 1024 * 1024,
    "agent_status": 16 * 1024,
    "assignment": 64 * 1024,
    "agent_command": 4 * 1024,
    "station_status": 1024 * 1024,
    "policy_announcement": 16 * 1024,
    "detector_announcement": 16 * 1024,
    "policy_blob": MAX_BLOB_BYTES + 64 * 1024,
    "detector_blob": MAX_BLOB_BYTES + 64 * 1024,
    "report_batch": 32 * 1024 * 1024,
    "status_batch": 8 * 1024 * 1024,
    "assignment_batch": 32 * 1024 * 1024,
    "world_announcement": 64 * 1024,
    "host_join": 4 * 1024,
    "water_drops": 4 * 1024 * 1024,
    "merged_drops": 4 * 1024 * 1024,
    "sensed_patch": 16 * 1024,
}
"""Encoded bytes per message kind (the `kind` tag), checked before any decoding."""

MAX_ANY_PAYLOAD_BYTES = max(MAX_PAYLOAD_BYTES.values())

# Station inboxes (Zenoh threads queue, the service loop drains): bounded by count and bytes.
REPORT_INBOX_MAX_MESSAGES = 50_000
REPORT_INBOX_MAX_BYTES = 128 * 1024 * 1024
STATUS_INBOX_MAX_MESSAGES = 50_000
"""Agent statuses (the station learns a host's agents from them before their first report)."""
STATUS_INBOX_MAX_BYTES = 64 * 1024 * 1024
BATCH_INBOX_MAX_MESSAGES = 256
"""Host batches (reports, statuses) queued on the station; a round of a 3000-agent host is ~2 MB."""
BATCH_INBOX_MAX_BYTES = 256 * 1024 * 1024
TRAJECTORY_INBOX_MAX_MESSAGES = 50_000
TRAJECTORY_INBOX_MAX_BYTES = 512 * 1024 * 1024

# An agent's (a drone's or a swarm host's) inboxes: drained every tick, bounded all the same, so a
# flood on a key the agent listens to costs it counted drops ("<kind>/inbox_full"), not memory.
AGENT_INBOX_MAX_MESSAGES = 16_384
"""Per inbox: a few report rounds of per-agent singles for a 3000-agent host (a batching station
sends it one assignment batch per round; the 3000-agent soak's high-water mark was 15)."""
AGENT_INBOX_MAX_BYTES = 4 * MAX_PAYLOAD_BYTES["assignment_batch"]
"""Per inbox: four assignment batches at their payload cap."""

MAX_PENDING_ROUNDS = 8
"""Episodes the station keeps open at once (collecting uploads, or waiting for the training
queue); beyond it a new episode's uploads are dropped as "trajectory/too_large". (Report rounds
are no longer kept open: the station plans on its period, `ground_station.phase1.periodic`.)"""
