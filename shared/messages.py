"""Every wire message, as a frozen msgspec Struct in the tagged union `Message`.

Every message starts with the same header fields: `schema` (major, minor), `sender`,
`seq` (per-sender, for loss/duplicate detection) and `sent_s` (the sender's clock).
Evolution rule: a minor version only appends fields with defaults; never rename or retype.

Every wire struct is `gc=False`: messages are trees of plain values (no reference cycles), and
leaving them out of the garbage collector's tracking halves the decode of a 3000-report batch
(the collector otherwise runs several passes over the new objects; docs/benchmarks.md,
"Batched traffic").
"""

from __future__ import annotations

import enum

import msgspec

from shared.activities import Activity, ActivityType
from shared.groups import Group
from shared.version import SCHEMA_VERSION


class Array(msgspec.Struct, frozen=True, gc=False):
    """A numpy array on the wire; `shared.codec.pack_array`/`unpack_array` check the dtype."""

    dtype: str
    shape: list[int]
    data: bytes


class _Msg(msgspec.Struct, frozen=True, tag_field="kind", forbid_unknown_fields=False, gc=False):
    schema: tuple[int, int]
    sender: str
    seq: int
    sent_s: float


class FirePatch(msgspec.Struct, frozen=True, gc=False):
    """What a drone sees of the fire: a georeferenced intensity raster.

    Cell (row 0, col 0) has its south-west corner at (`origin_east_m`, `origin_north_m`);
    rows go north, columns east. `intensity` is uint8, 0 = no fire, 255 = the strongest the
    detector reports. Produced by the onboard detector (real) or the simulated fire sensor.
    """

    origin_east_m: float
    origin_north_m: float
    cell_m: float
    intensity: Array


class Detection(msgspec.Struct, frozen=True, gc=False):
    """A hotspot the drone's detector found, placed on the ground."""

    east_m: float
    north_m: float
    area_m2: float
    intensity: float


class SensorReport(_Msg, frozen=True, tag="report"):
    agent_id: str
    group: Group
    east_m: float
    north_m: float
    up_m: float
    vel_east_mps: float
    vel_north_mps: float
    battery_pct: float
    water_l: float
    state: str
    activity_id: str | None
    activity_type: ActivityType | None
    policy_version: int
    wind_speed_mps: float
    wind_from_deg: float
    temperature_c: float
    humidity_pct: float
    fire: FirePatch | None = None
    detections: list[Detection] = []
    radio: bool = False
    """True when the report reached the station over the telemetry radio, not Zenoh."""
    host_id: str = ""
    """The agent host process that sends it (schema 1.6): a swarm host's id prefix, or the
    agent's own id for a drone; its liveliness token is `keys.host_alive(host_id)` and the id
    must be a prefix of `agent_id` (`shared.ids.hosted_by`). "": the agent is its own host
    (a 1.5 sender, or a report the radio bridge rebuilt)."""


class Assignment(_Msg, frozen=True, tag="assignment"):
    """The activities (at most kappa(a)) an agent should work on; an empty list means idle."""

    agent_id: str
    round_s: float
    """The report round (station clock of the fused reports) this assignment answers."""
    activities: list[Activity]
    policy_version: int = 0
    """0: fly the installed policy of the first activity's line. v > 0: a staged rollout puts
    this agent in the cohort of version v of that line (`ground_station.phase2.rollout`):
    fetch it and fly it beside the installed one until an assignment says otherwise."""
    signature: str = ""
    """Ed25519 by the station's key over `shared.signing.signing_bytes` (schema 1.3), hex."""


class TrajectoryBatch(_Msg, frozen=True, tag="trajectory"):
    """One contiguous segment of one agent's experience under one policy version.

    `obs` has one more row than `actions`: the last row is the observation after the last
    action, so the learner can bootstrap a truncated segment.
    """

    agent_id: str
    group: Group
    activity_type: ActivityType
    policy_version: int
    episode: int
    part: int
    final: bool
    """True on the agent's last part for this episode (the station waits for these)."""
    obs: Array
    actions: Array
    logp: Array
    rewards: Array
    terminated: bool
    state: Array | None = None
    """float32[T+1, shared.critic_state.STATE_DIM] beside `obs`, from a simulator host only: the
    centralised critic's input in training (schema 1.5); a real drone sends None."""
    host_id: str = ""
    """The agent host process that sends it (schema 1.6): a swarm host's id prefix, or the
    agent's own id for a drone; its liveliness token is `keys.host_alive(host_id)` and the id
    must be a prefix of `agent_id` (`shared.ids.hosted_by`). "": the agent is its own host
    (a 1.5 sender, or a report the radio bridge rebuilt)."""


class PolicyManifest(msgspec.Struct, frozen=True, gc=False):
    group: Group
    activity_type: ActivityType
    version: int
    parent_version: int
    algorithm: str
    sha256: str
    size_bytes: int
    obs_layout_version: int
    action_layout_version: int
    obs_dim: int
    n_actions: int
    input_name: str
    output_name: str
    created_s: float
    trained_on_episode: int = -1
    signature: str = ""
    """Ed25519 by the station's key over `shared.signing.signing_bytes` (the manifest with this
    field empty, which holds the blob's sha256 and size), hex; empty = unsigned (refused)."""


class PolicyAnnouncement(_Msg, frozen=True, tag="policy_announcement"):
    manifest: PolicyManifest
    signature: str = ""
    """Ed25519 by the station's key over `shared.signing.signing_bytes` (schema 1.3), hex."""


class PolicyBlob(_Msg, frozen=True, tag="policy_blob"):
    """The reply to a query on `policy/{group}/{activity}/{version}`."""

    manifest: PolicyManifest
    onnx: bytes


class DetectorManifest(msgspec.Struct, frozen=True, gc=False):
    """The onboard fire detector's release manifest on the wire (schema 1.2).

    It mirrors the JSON `firefleet ground train-detector` writes next to the graph
    (`shared.detector` converts between the two); the agent checks every field below
    against its own input contract (`edge_agent.perception.preprocess`) before loading.
    """

    version: int
    sha256: str
    size_bytes: int
    input_name: str
    output_names: list[str]
    input_size_px: tuple[int, int]
    """(height, width) of the model input."""
    input_layout: str
    input_dtype: str
    color_order: str
    output_stride: int
    threshold: float
    pixel_scale: float
    mean_rgb: list[float]
    std_rgb: list[float]
    created_s: float
    kind: str = "detector"
    """Always "detector": a policy manifest's fields must never load as a detector."""
    precision: str = "fp32"
    architecture: str = ""
    signature: str = ""
    """Ed25519 by the station's key over `shared.signing.signing_bytes` (the manifest with this
    field empty, which holds the blob's sha256 and size), hex; empty = unsigned (refused)."""


class DetectorAnnouncement(_Msg, frozen=True, tag="detector_announcement"):
    """A new detector release is served (schema 1.2); sent on `detector/latest`."""

    manifest: DetectorManifest
    signature: str = ""
    """Ed25519 by the station's key over `shared.signing.signing_bytes` (schema 1.3), hex."""


class DetectorBlob(_Msg, frozen=True, tag="detector_blob"):
    """The reply to a query on `detector/{version|latest}` (schema 1.2)."""

    manifest: DetectorManifest
    onnx: bytes


class AgentState(str, enum.Enum):
    IDLE = "idle"
    TRANSIT = "transit"
    EXECUTING = "executing"
    REFILLING = "refilling"
    FAILSAFE = "failsafe"


class AgentStatus(_Msg, frozen=True, tag="agent_status"):
    """Sent on events: start, policy swap, state change."""

    agent_id: str
    group: Group
    state: str
    policy_versions: dict[str, int]
    """"group/activity" -> version installed; "detector" -> the fire detector version in use
    (an agent with a camera, schema 1.2)."""
    event: str
    host_id: str = ""
    """The agent host process that sends it (schema 1.6): a swarm host's id prefix, or the
    agent's own id for a drone; its liveliness token is `keys.host_alive(host_id)` and the id
    must be a prefix of `agent_id` (`shared.ids.hosted_by`). "": the agent is its own host
    (a 1.5 sender, or a report the radio bridge rebuilt)."""


class CommandKind(str, enum.Enum):
    HOLD = "hold"
    RTL = "rtl"
    LAND = "land"
    RESUME = "resume"


class AgentCommand(_Msg, frozen=True, tag="agent_command"):
    """An operator's command to one agent (schema 1.1). HOLD/RTL/LAND stay in force until RESUME."""

    agent_id: str
    command: CommandKind
    reason: str = ""
    signature: str = ""
    """Ed25519 by the station's key over `shared.signing.signing_bytes` (schema 1.3), hex."""
    """The header `seq` is the station's command sequence number (schema 1.3): it never goes
    back, across station restarts too, and an agent refuses a command whose seq is not
    above the last one it obeyed (a replay)."""


class StationStatus(_Msg, frozen=True, tag="station_status"):
    """The station's state, published every `status_period_s` and after each round and episode.

    `episodes_trained` and `episodes_lost` are the newest `limits.MAX_STATUS_EPISODES` of each;
    an agent keeps an episode's trajectories until one of them lists it."""

    station_id: str
    round_s: float
    known_agents: int
    episodes_trained: list[int]
    policy_versions: dict[str, int]
    drops: dict[str, int]
    """"key-kind/reason" -> count of dropped inbound messages."""
    assignments_sent: int
    assignment_violations: int
    agents_on_latest_policy: int
    signature: str = ""
    """Ed25519 by the station's key over `shared.signing.signing_bytes` (schema 1.3), hex."""
    boot_id: str = ""
    """This station process's incarnation (schema 1.4): random at every start, so agents and
    the swarm tell a restarted station from the same one (they then re-send what it has not
    acknowledged)."""
    episodes_lost: list[int] = []
    """Episodes given up (schema 1.4): open when the station stopped and not re-sent within
    `episode_timeout_s`. Like `episodes_trained`, an acknowledgement: nobody waits for them."""
    next_episode: int = 0
    """One above every episode number this station (and its bank) has ever seen (schema 1.4):
    a (re)started swarm numbers its episodes from here, so it never reuses one."""
    planning_passes: int = 0
    """Plans made since start (schema 1.7): at most one per `plan_period_s` of the station's clock."""
    rounds_planned: int = 0
    """Host report rounds (one host, one report time) that reached a plan (schema 1.7); with
    `planning_passes`, passes per round (1 for a lockstep swarm host)."""
    late_reports: int = 0
    """Reports of a host round an earlier plan already held part of (schema 1.7): planned in the next."""
    training_in_flight: int = 0
    """Episodes handed to the training worker and not yet done with (schema 1.7)."""
    cycle_max_ms: float = 0.0
    """The station loop's longest step since the previous status, milliseconds (schema 1.7)."""


class ReportBatch(_Msg, frozen=True, tag="report_batch"):
    """One report round of a host that speaks for many agents (a swarm host), in one message on
    `keys.host_reports(host_id)` (schema 1.8, issue 10 item 2). The header's `sender` is the host
    id; each report is the `SensorReport` a lone drone would send (its own header, `agent_id`,
    `host_id`), so the station checks each one as it checks a single and drops offenders one by
    one (`shared.batch`). A host with more agents than `limits.MAX_BATCH_ITEMS` (or bytes than
    the kind's payload cap) sends its round in several batches with the same `sent_s`."""

    host_id: str
    reports: list[SensorReport]


class StatusBatch(_Msg, frozen=True, tag="status_batch"):
    """A host's coalesced status events (schema 1.8) on `keys.host_statuses(host_id)`: the latest
    `AgentStatus` of every agent whose state changed since the host's last flush."""

    host_id: str
    statuses: list[AgentStatus]


class AssignmentBatch(_Msg, frozen=True, tag="assignment_batch"):
    """The assignments of one host's agents from one plan (schema 1.8), on
    `keys.host_assignments(host_id)`: the station's answer to a `ReportBatch`.

    Signed once: `signature` is the station's Ed25519 signature over the whole batch (its own
    context, `shared.signing.CONTEXTS`), so it covers every byte of every assignment in it and
    the host it is for; the assignments inside carry no signature of their own and are accepted
    only inside a batch that verifies (a tampered or forged batch moves nobody). Replays stay
    refused per agent: each assignment keeps its `agent_id` and `round_s`, and an agent takes
    none whose round is older than its last (docs/security.md, "Batched traffic")."""

    host_id: str
    assignments: list[Assignment]
    signature: str = ""


# --- one fire, many hosts (schema 1.9, issue 10 item 4): the simulation world's lockstep ---------
class WorldScenario(msgspec.Struct, frozen=True, gc=False):
    """The scenario every replica builds (`sim.scenario.ScenarioConfig`'s fields): the same
    config and seed give the same fire, bit for bit, on every host of one build."""

    seed: int
    grid_cells: int
    cell_m: float
    fire_units: float
    hotspots: int
    wind_speed_mps: float
    wind_to_deg: float
    base_moisture: float
    staging_ring_m: float
    fire_model: str


class WorldAnnouncement(_Msg, frozen=True, tag="world_announcement"):
    """The simulation world (`firefleet sim world`, `sim.world_server`) on `keys.SIM_WORLD_ANNOUNCE`:
    the scenario, the fire step and the run's length, the hosts joined so far; `started` once
    the lockstep has begun with exactly `hosts` (a host not listed then cannot join)."""

    world_id: str
    """This world process's run (random at start): drops of another run are refused."""
    scenario: WorldScenario
    fire_dt_s: float
    steps: int
    """Fire steps of the whole run (iterations x episode_s / fire_dt_s)."""
    iterations: int
    episode_s: float
    digest_every: int
    """Steps between replica digests (a report round): at steps k with k % digest_every == 0."""
    hosts: list[str]
    started: bool = False
    realtime: bool = False
    """The world paces its steps to wall time (a real drone flies in the run)."""
    origin_lat_deg: float = -35.363261
    origin_lon_deg: float = 149.165230
    origin_amsl_m: float = 584.0
    """(schema 1.10) The geodetic point the scenario's ENU (0, 0, 0) stands for (default
    `shared.geo.SITL_HOME`): a real vehicle's bridge converts its GPS position with it, and a
    real drone's `[home]` must be this point for its ENU frame to be the fire's."""


class HostJoin(_Msg, frozen=True, tag="host_join"):
    """A swarm host (or a real drone's host) asks to join, on `keys.sim_host_join(host_id)`."""

    host_id: str
    agents: int


class WaterDrops(_Msg, frozen=True, tag="water_drops"):
    """One host's water for fire step `step`, on `keys.sim_host_drops(host_id)`: where each of
    its spraying vehicles was at the end of the tick and the litres it let go (what
    `sim.threat_reward.fly_and_spray` drops on the fire in a single-host run). Sent every step,
    empty when nobody sprayed: it is also the host's "I am at step k"."""

    host_id: str
    world_id: str
    step: int
    agent_index: Array
    """int32[n]: the host's vehicle index of each drop, ascending (the canonical order)."""
    pos_en_m: Array
    """float64[n, 2]: east, north."""
    litres: Array
    """float64[n], > 0."""
    digest: str = ""
    """At a digest step: `sim.lockstep.fire_digest` of this host's replica before the step."""


class SensedPatch(_Msg, frozen=True, tag="sensed_patch"):
    """(schema 1.10) The fire under one simulated-sensor drone, from a vehicle bridge's replica
    (`sim.vehicle_bridge`), on `keys.sim_sensed(agent_id)`: what `sim.sensors.SimulatedFireSensor`
    returns at the vehicle's position after fire step `step`. The drone's `[sensors] fire =
    "world"` sensor reads it (the edge agent may not import the simulator)."""

    agent_id: str
    world_id: str
    step: int
    time_s: float
    """The replica's fire time after the step (simulated s)."""
    pos_en_m: list[float]
    """The vehicle's position (scenario ENU, east, north) the patch was sampled at."""
    origin_en_m: list[float]
    """South-west corner of the patch (east, north)."""
    cell_m: float
    patch: Array
    """float32[k, k], rows north, cols east, intensity 0..1."""


class MergedDrops(_Msg, frozen=True, tag="merged_drops"):
    """The world's merge of every host's drops for fire step `step` on `keys.SIM_WORLD_DROPS`:
    hosts in sorted order, each host's drops in its own order; every replica (the world's own
    included) applies exactly these, then steps its fire."""

    world_id: str
    step: int
    hosts: list[str]
    """The hosts whose drops are in, sorted; `counts[i]` drops of `hosts[i]` follow in order."""
    counts: list[int]
    pos_en_m: Array
    litres: Array
    digest: str = ""
    """At a digest step: the world's own replica digest before the step."""
    gone: list[str] = []
    """Hosts the world has given up on (vanished or silent past its host timeout), cumulative."""
    final: bool = False
    """The run's last step."""


Message = (
    SensorReport | Assignment | TrajectoryBatch | PolicyAnnouncement | PolicyBlob | AgentStatus | AgentCommand | StationStatus
    | DetectorAnnouncement | DetectorBlob | ReportBatch | StatusBatch | AssignmentBatch | WorldAnnouncement | HostJoin
    | WaterDrops | MergedDrops | SensedPatch
)

MESSAGE_TYPES: tuple[type, ...] = (
    SensorReport,
    Assignment,
    TrajectoryBatch,
    PolicyAnnouncement,
    PolicyBlob,
    AgentStatus,
    AgentCommand,
    StationStatus,
    DetectorAnnouncement,
    DetectorBlob,
    ReportBatch,
    StatusBatch,
    AssignmentBatch,
    WorldAnnouncement,
    HostJoin,
    WaterDrops,
    MergedDrops,
    SensedPatch,
)

BATCH_SINCE: tuple[int, int] = (1, 8)
"""The schema from which a station takes batches: a host batches only for a station whose
status says it speaks at least this (an older station hears singles, as before)."""


def header(sender: str, seq: int, sent_s: float) -> dict:
    """Keyword arguments for the common header; `schema` is always this side's version."""
    return {"schema": SCHEMA_VERSION, "sender": sender, "seq": seq, "sent_s": sent_s}
