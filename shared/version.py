"""Versions of every contract. A breaking change bumps a major and opens a new key space."""

from __future__ import annotations

SCHEMA_VERSION: tuple[int, int] = (1, 10)
"""1.1 added AgentCommand (operator HOLD/RTL/LAND/RESUME); 1.2 added DetectorAnnouncement and
DetectorBlob (the onboard fire detector shipped like policies); 1.3 appended `signature` (the
station's Ed25519 signature) to Assignment, AgentCommand, PolicyAnnouncement,
DetectorAnnouncement and StationStatus, and made AgentCommand's `seq` a replay guard; 1.4
appended `boot_id`, `episodes_lost` and `next_episode` to StationStatus (crash and restart,
docs/reliability.md) and `policy_version` to Assignment (staged rollout: the version of the
line an agent in a candidate's cohort flies); 1.5 appended the optional `state` to
TrajectoryBatch (the centralised critic's input, from simulator hosts only); 1.6 appended
`host_id` to SensorReport, TrajectoryBatch and AgentStatus (presence per host process, not per
agent: one liveliness token per swarm host or drone, `keys.host_alive`; issue 10); 1.7 appended
`planning_passes`, `rounds_planned`, `late_reports`, `training_in_flight` and `cycle_max_ms` to
StationStatus (planning on the station's clock, issue 10 item 3); 1.8 added ReportBatch,
StatusBatch and AssignmentBatch (a host that speaks for many agents sends one message per
report round and gets one signed batch of assignments back, on `host/{id}/...` keys; a drone
keeps the single kinds; issue 10 item 2); 1.9 added WorldAnnouncement, HostJoin, WaterDrops and
MergedDrops on `sim/...` keys (one fire, many hosts: the simulation world's lockstep replicas,
issue 10 item 4; simulator traffic only, never a station's or a drone's); 1.10 appended the
geodetic origin of the scenario's frame to WorldAnnouncement and added SensedPatch on
`sim/host/{id}/sensed` (a real drone in a simulated world: its bridge's replica senses for it,
issue 10 item 5)."""
"""(major, minor) of the wire messages; the major is also the `v1` in every key."""

OBS_LAYOUT_VERSION = 1
ACTION_LAYOUT_VERSION = 1


def is_compatible(remote: tuple[int, int], local: tuple[int, int] = SCHEMA_VERSION) -> bool:
    """Same major is readable: a minor only appends fields with defaults."""
    return remote[0] == local[0]
