"""Every Zenoh key expression Firefleet uses, with its QoS. No key literal lives elsewhere.

The key space is rooted at `firefleet/v{major}`: a breaking schema change opens a new root,
so two fleets can share a router during a migration.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.activities import ActivityType
from shared.groups import Group
from shared.ids import check_id
from shared.version import SCHEMA_VERSION

ROOT = f"firefleet/v{SCHEMA_VERSION[0]}"


@dataclass(frozen=True)
class QoS:
    """What a publisher on the key should use. `reliable_block` maps to CongestionControl.BLOCK."""

    reliable_block: bool
    priority: str  # a zenoh.Priority member name
    express: bool = False


QOS_REPORT = QoS(reliable_block=True, priority="DATA")
QOS_ASSIGNMENT = QoS(reliable_block=True, priority="INTERACTIVE_HIGH")
QOS_TRAJECTORY = QoS(reliable_block=True, priority="DATA_LOW")
QOS_POLICY = QoS(reliable_block=True, priority="DATA_HIGH")
QOS_STATUS = QoS(reliable_block=True, priority="DATA")
QOS_COMMAND = QoS(reliable_block=True, priority="REAL_TIME", express=True)
QOS_DETECTOR = QoS(reliable_block=True, priority="DATA_HIGH")
"""Like policies: a detector release is a model the agents must not miss, never urgent."""


def _under(tree: str, ident: str, what: str, leaf: str) -> str:
    """`{ROOT}/{tree}/{ident}/{leaf}` with `ident` checked as one key chunk (no `/`, `*`, `$`:
    a hostile id cannot widen a key into a wildcard or another agent's subtree)."""
    return f"{ROOT}/{tree}/{check_id(ident, what)}/{leaf}"



# --- host presence (issue 10) -------------------------------------------------------------
def host_alive(host_id: str) -> str:
    """The one liveliness token of an agent host process: a swarm host (host id = its agent id
    prefix) or a real drone (a host of one: host id = its agent id). One token per process, not
    per agent: every token in a session's routing tables slows each of its puts (a put costs
    17 us with none, 1.38 ms with 3000; docs/benchmarks.md, "Presence")."""
    return _under("host", host_id, "host id", "alive")


ALL_HOSTS_ALIVE = f"{ROOT}/host/*/alive"
HOST_ID_CHUNK = 3
"""Index of the host id in `host/{id}/alive`: firefleet/v1/host/{id}."""


# --- batched traffic of a host that speaks for many agents (schema 1.8, issue 10 item 2) --------
def host_reports(host_id: str) -> str:
    """A host's report rounds, one `ReportBatch` per round (a drone reports on `agent_report`)."""
    return _under("host", host_id, "host id", "reports")


def host_statuses(host_id: str) -> str:
    """A host's coalesced status events, one `StatusBatch` per flush."""
    return _under("host", host_id, "host id", "statuses")


def host_assignments(host_id: str) -> str:
    """The station's `AssignmentBatch` for a host's agents (the answer to its `ReportBatch`)."""
    return _under("host", host_id, "host id", "assignments")


ALL_HOST_REPORTS = f"{ROOT}/host/*/reports"
ALL_HOST_STATUSES = f"{ROOT}/host/*/statuses"
ALL_HOST_ASSIGNMENTS = f"{ROOT}/host/*/assignments"


# --- agent keys ------------------------------------------------------------------------
def agent_report(agent_id: str) -> str:
    return _under("agent", agent_id, "agent id", "report")


def agent_status(agent_id: str) -> str:
    return _under("agent", agent_id, "agent id", "status")


def agent_assignment(agent_id: str) -> str:
    return _under("agent", agent_id, "agent id", "assignment")


def agent_command(agent_id: str) -> str:
    return _under("agent", agent_id, "agent id", "command")


def agent_trajectory(agent_id: str, episode: int, part: int) -> str:
    return _under("agent", agent_id, "agent id", f"trajectory/{int(episode)}/{int(part)}")


ALL_REPORTS = f"{ROOT}/agent/*/report"
ALL_STATUS = f"{ROOT}/agent/*/status"
ALL_TRAJECTORIES = f"{ROOT}/agent/*/trajectory/**"
ALL_ASSIGNMENTS = f"{ROOT}/agent/*/assignment"
ALL_COMMANDS = f"{ROOT}/agent/*/command"


# --- policy keys -----------------------------------------------------------------------
def policy_latest(group: Group, activity: ActivityType) -> str:
    return f"{ROOT}/policy/{group.key}/{activity.key}/latest"


def policy_blob(group: Group, activity: ActivityType, version: int) -> str:
    return f"{ROOT}/policy/{group.key}/{activity.key}/{int(version)}"


ALL_POLICY_LATEST = f"{ROOT}/policy/*/*/latest"
ALL_POLICY_BLOBS = f"{ROOT}/policy/*/*/*"


# --- detector keys (schema 1.2) -----------------------------------------------------------
def detector_latest() -> str:
    """Announcements of a new detector release; a query here gets the latest blob."""
    return f"{ROOT}/detector/latest"


def detector_blob(version: int) -> str:
    return f"{ROOT}/detector/{int(version)}"


ALL_DETECTOR = f"{ROOT}/detector/*"
"""The station's detector queryable: `latest` and every served version."""


# --- station keys ----------------------------------------------------------------------
def station_alive(station_id: str) -> str:
    return _under("station", station_id, "station id", "alive")


def station_status(station_id: str) -> str:
    return _under("station", station_id, "station id", "status")


ALL_STATION_STATUS = f"{ROOT}/station/*/status"


# --- simulation ground truth (never readable with station credentials) --------------------
def sim_truth(name: str) -> str:
    """A ground-truth topic of the simulation world (only the world writes it, swarm hosts read it)."""
    return f"{ROOT}/sim/world/truth/{check_id(name, 'sim topic')}"


SIM_TREE = f"{ROOT}/sim/**"
"""Everything the simulator publishes (only simulator credentials may write or read it)."""

QOS_SIM_STEP = QoS(reliable_block=True, priority="DATA_HIGH", express=True)
"""A lockstep fire step's drops: every replica waits on them, so they go out at once (express)."""

# One fire, many hosts (schema 1.9, issue 10 item 4): the world authority's and the hosts' keys.
SIM_WORLD_TREE = f"{ROOT}/sim/world/**"
SIM_WORLD_ANNOUNCE = f"{ROOT}/sim/world/announce"
"""The world's `WorldAnnouncement` (scenario, run length, hosts joined, started)."""
SIM_WORLD_DROPS = f"{ROOT}/sim/world/drops"
"""The world's `MergedDrops`, one per fire step."""
SIM_WORLD_ALIVE = f"{ROOT}/sim/world/alive"
"""The world's liveliness token: a host whose world is gone stops at once instead of waiting."""


def sim_host_tree(host_id: str) -> str:
    return _under("sim/host", host_id, "host id", "**")


def sim_host_join(host_id: str) -> str:
    """A host's `HostJoin`."""
    return _under("sim/host", host_id, "host id", "join")


def sim_host_drops(host_id: str) -> str:
    """A host's `WaterDrops`, one per fire step."""
    return _under("sim/host", host_id, "host id", "drops")


def sim_host_alive(host_id: str) -> str:
    """A host's liveliness token towards the world (the world gives up on it when it goes)."""
    return _under("sim/host", host_id, "host id", "alive")


def sim_sensed(agent_id: str) -> str:
    """(schema 1.10) The `SensedPatch` a vehicle bridge publishes for its drone every fire step
    (the bridge's host id is the drone's agent id)."""
    return _under("sim/host", agent_id, "agent id", "sensed")


ALL_SIM_HOST_JOIN = f"{ROOT}/sim/host/*/join"
ALL_SIM_HOST_DROPS = f"{ROOT}/sim/host/*/drops"
ALL_SIM_HOST_ALIVE = f"{ROOT}/sim/host/*/alive"
SIM_HOST_ID_CHUNK = 4
"""Index of the host id in `sim/host/{id}/...`: firefleet/v1/sim/host/{id}."""


# --- subtrees, for access control (deploy/zenoh, shared.zenoh_acl) ------------------------
AGENT_TREE = f"{ROOT}/agent/**"
HOST_TREE = f"{ROOT}/host/**"
POLICY_TREE = f"{ROOT}/policy/**"
DETECTOR_TREE = f"{ROOT}/detector/**"
STATION_TREE = f"{ROOT}/station/**"


def station_tree(station_id: str) -> str:
    return _under("station", station_id, "station id", "**")


def chunk(key: str, index: int) -> str:
    """The `index`-th '/'-separated chunk of a key (used to check a sender against its key)."""
    return key.split("/")[index]


AGENT_ID_CHUNK = 3
"""Index of the agent id in every `agent/{id}/...` key: firefleet/v1/agent/{id}."""


def assignments_with_prefix(id_prefix: str) -> str:
    """Assignments of every agent whose id starts with `id_prefix` (one swarm host's agents)."""
    return f"{ROOT}/agent/{check_id(id_prefix, 'agent id prefix')}$*/assignment"


def commands_with_prefix(id_prefix: str) -> str:
    return f"{ROOT}/agent/{check_id(id_prefix, 'agent id prefix')}$*/command"


def agent_keys(agent_id: str | None = None, id_prefix: str | None = None) -> dict[str, str]:
    """The keys of one agent (`agent_id`) or of every agent whose id starts with `id_prefix`
    (one swarm host), by name: report, status, trajectory (all parts), assignment, command.
    Access control (`shared.zenoh_acl`) is built on these; presence is per host (`host_alive`)."""
    if (agent_id is None) == (id_prefix is None):
        raise ValueError("give exactly one of agent_id, id_prefix")
    c = check_id(agent_id, "agent id") if agent_id is not None else f"{check_id(id_prefix, 'agent id prefix')}$*"
    base = f"{ROOT}/agent/{c}"
    return {"report": f"{base}/report", "status": f"{base}/status",
            "trajectory": f"{base}/trajectory/**", "assignment": f"{base}/assignment", "command": f"{base}/command"}


def policy_latest_selector() -> str:
    """Query every (group, activity)'s latest policy blob (late joiners, restarts)."""
    return ALL_POLICY_LATEST


ALL_STATION_ALIVE = f"{ROOT}/station/*/alive"
"""Liveliness tokens of every station: an agent's link-loss failsafe watches these."""


# --- recordings (ground_station.recording) -----------------------------------------------
RECORDED = (AGENT_TREE, POLICY_TREE, DETECTOR_TREE, STATION_TREE, ALL_HOST_REPORTS, ALL_HOST_STATUSES,
            ALL_HOST_ASSIGNMENTS)
"""What a station's recording taps: every put on the agent, policy, detector and station
trees and the hosts' batches (never `sim/**`, the simulator's ground truth; liveliness tokens
are not puts). Query replies (policy and detector
blobs) are not puts and are not recorded."""


def key_kind(key: str) -> str:
    """What a concrete key carries, from its shape: report, agent_status, assignment, command,
    trajectory, alive, policy, detector, station_status, station_alive, report_batch,
    status_batch, assignment_batch, sim, or "" (not ours)."""
    parts = key.split("/")
    if "/".join(parts[:2]) != ROOT or len(parts) < 3:
        return ""
    tree = parts[2]
    if tree == "agent" and len(parts) >= 5:
        leaf = parts[4]
        if leaf == "trajectory":
            return "trajectory"
        return {"report": "report", "status": "agent_status", "assignment": "assignment", "command": "command",
                "alive": "alive"}.get(leaf, "") if len(parts) == 5 else ""
    if tree == "host" and len(parts) == 5:
        return {"reports": "report_batch", "statuses": "status_batch", "assignments": "assignment_batch"}.get(parts[4], "")
    if tree == "policy":
        return "policy"
    if tree == "detector":
        return "detector"
    if tree == "station" and len(parts) == 5:
        return {"status": "station_status", "alive": "station_alive"}.get(parts[4], "")
    if tree == "sim":
        return "sim"
    return ""


_QOS_BY_KIND = {"report": QOS_REPORT, "agent_status": QOS_STATUS, "assignment": QOS_ASSIGNMENT,
                "command": QOS_COMMAND, "trajectory": QOS_TRAJECTORY, "policy": QOS_POLICY,
                "detector": QOS_DETECTOR, "station_status": QOS_STATUS, "report_batch": QOS_REPORT,
                "status_batch": QOS_STATUS, "assignment_batch": QOS_ASSIGNMENT}


def qos_for_key(key: str) -> QoS | None:
    """The QoS a publisher on `key` uses (what a replay puts with); None for a key that no
    publisher puts on (liveliness, sim, foreign keys)."""
    return _QOS_BY_KIND.get(key_kind(key))
