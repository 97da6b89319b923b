"""Station configuration: typed, documented, defaults that run out of the box.

Loaded from TOML with unknown keys rejected (the error names the key)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import msgspec

from ground_station.phase1.assign import DISTRIBUTORS
from ground_station.phase1.decompose import EDGE_MODES, DecomposeConfig, decompose_config_from
from ground_station.phase1.planner import HOTSPOT_MODES
from shared.errors import ConfigError, ContractError
from shared.ids import check_id


MERGE_STRATEGIES = ("best", "hybrid", "weighted")


class RecordingConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """`[recording]`: an MCAP recording of what flows through the station (docs/recordings.md)."""

    path: str = ""
    """The first file, e.g. "runs/station.mcap"; empty (the default): no recording. An existing
    file is never overwritten (unless `overwrite`): the recording goes on in the next free
    segment, STEM.1.mcap, STEM.2.mcap, ..."""
    max_file_mb: float = 256.0
    """A file is closed and the next segment begun once it holds this much (on disk; it may
    pass it by at most one chunk, `chunk_kb`)."""
    max_files: int = 8
    """Segments kept: beyond it the oldest is deleted, so the disk used is bounded by about
    max_files x max_file_mb."""
    chunk_kb: int = 1024
    """MCAP chunk size (compressed with zstd); what a file may pass `max_file_mb` by."""
    queue_max_messages: int = 20_000
    """The writer thread's queue; when full, new items are dropped and counted (the station's
    loop and Zenoh's threads never wait for the disk)."""
    queue_max_mb: float = 64.0
    """The queue's bound in payload bytes (trajectory uploads are large)."""
    overwrite: bool = False
    """Delete the earlier segments of `path` at start (the demo does; a station keeps them)."""
    origin_lat_deg: float | None = None
    origin_lon_deg: float | None = None
    origin_amsl_m: float = 0.0
    """The geodetic point the incident's ENU origin (0, 0) stands for: where LocationFix
    channels put the drones on the map. Unset: ArduPilot SITL's home (`shared.geo.SITL_HOME`),
    with a warning: right for simulated runs only."""
    fire_threshold: float = 0.05
    """Fused intensity from which a cell is drawn as burning on the map layer (GeoJSON)."""
    max_fire_polygons: int = 5000
    """At most this many burning cells in one map-layer message (the strongest are kept)."""
    track_points: int = 60
    """Positions of each drone kept in its 3D track (`/drones/scene`)."""

    @property
    def enabled(self) -> bool:
        return bool(self.path)


def check_recording(rc: RecordingConfig, src: str) -> None:
    """Range checks of `[recording]`; ConfigError names the key."""
    for name in ("max_file_mb", "queue_max_mb"):
        v = getattr(rc, name)
        if not (math.isfinite(v) and 0 < v <= 1_000_000):
            raise ConfigError(f"{src}: `recording.{name}` must be in (0, 1e6], got {v}")
    for name, lo, hi in (("max_files", 1, 100_000), ("chunk_kb", 1, 1_048_576), ("queue_max_messages", 1, 10_000_000),
                         ("max_fire_polygons", 0, 1_000_000), ("track_points", 1, 100_000)):
        v = getattr(rc, name)
        if not lo <= v <= hi:
            raise ConfigError(f"{src}: `recording.{name}` must be in [{lo}, {hi}], got {v}")
    if (rc.origin_lat_deg is None) != (rc.origin_lon_deg is None):
        raise ConfigError(f"{src}: set both `recording.origin_lat_deg` and `recording.origin_lon_deg`, or neither")
    if rc.origin_lat_deg is not None and not (math.isfinite(rc.origin_lat_deg) and -85 < rc.origin_lat_deg < 85):
        raise ConfigError(f"{src}: `recording.origin_lat_deg` must be in (-85, 85), got {rc.origin_lat_deg}")
    if rc.origin_lon_deg is not None and not (math.isfinite(rc.origin_lon_deg) and -180 <= rc.origin_lon_deg <= 180):
        raise ConfigError(f"{src}: `recording.origin_lon_deg` must be in [-180, 180], got {rc.origin_lon_deg}")
    if not (math.isfinite(rc.origin_amsl_m) and math.isfinite(rc.fire_threshold) and 0 < rc.fire_threshold <= 1):
        raise ConfigError(f"{src}: need a finite `recording.origin_amsl_m` and 0 < `recording.fire_threshold` <= 1")


class LiveConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """`[live]`: a Foxglove WebSocket server with the recording's channels, for watching a
    station in the Foxglove app as it runs (docs/recordings.md). The protocol has no
    authentication: anyone who reaches the port sees everything the station sees."""

    enabled: bool = False
    host: str = "127.0.0.1"
    """Loopback by default. Another address puts every drone's position, the plan and the raw
    payloads on that network, unauthenticated: the operator's decision (a tunnel, a firewall)."""
    port: int = 8765
    """Foxglove's default port; 0: any free port (tests)."""
    message_backlog: int = 1024
    """Messages queued per client; a client that reads slower loses the oldest (foxglove-sdk's
    server), so a slow or stalled viewer never holds up the station."""


def check_live(lc: LiveConfig, src: str) -> None:
    if not lc.host.strip():
        raise ConfigError(f"{src}: `live.host` must not be empty (127.0.0.1 for this machine only)")
    if not 0 <= lc.port <= 65535:
        raise ConfigError(f"{src}: `live.port` must be in [0, 65535], got {lc.port}")
    if not 1 <= lc.message_backlog <= 1_000_000:
        raise ConfigError(f"{src}: `live.message_backlog` must be in [1, 1000000], got {lc.message_backlog}")


class StationConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    station_id: str = "gs1"
    """Key chunk naming this station (firefleet/v1/station/{id})."""
    bank_dir: str = "runs/bank"
    """Policy bank directory; survives restarts."""
    map_origin_east_m: float = 0.0
    map_origin_north_m: float = 0.0
    map_size_m: float = 4800.0
    """Side of the square incident map the station fuses reports into."""
    map_cell_m: float = 30.0
    kappa: int = 1
    """kappa(a): most activities one agent works on at a time."""
    edges: str = "contour"
    """How phase 1 cuts the fire's edge (phase1.decompose.EDGE_MODES): "contour" (by angle,
    afresh each round: the ablation, and the default every published result used) or
    "progression" (tracked segments with measured advance and a danger quotient, phase1.edges)."""
    hotspots: str = "threshold"
    """How phase 1 finds hotspots (phase1.planner.HOTSPOT_MODES): "threshold" (blobs of the current
    map; the default every published result used) or "forecast" (also the regions the forecaster in
    `forecaster_dir` predicts will be hotspots within its horizon: activities before they flare)."""
    decompose: dict[str, float | int | str | None] = msgspec.field(default_factory=dict)
    """`[decompose]`: phase 1's decomposition knobs, any field of `phase1.decompose.DecomposeConfig`
    but `edges` (set above): what needs a MEDIUM drone (`heavy_hotspot_complexity`,
    `medium_danger_mps`, `medium_danger_factor`), r(w) of a hotspot (`cells_per_agent`,
    `max_agents_per_hotspot`), thresholds, `hotspot_ids`. Documented in docs/phase1.md; empty:
    the defaults every published result used."""
    forecaster_dir: str = ""
    """Forecaster release directory (`firefleet ground train-forecaster --out`), needed by
    hotspots = "forecast"; its newest valid version is loaded at start (ONNX Runtime, no torch)."""
    distributor: str = "lsap"
    """Phase-1 task distributor, a name in phase1.assign.DISTRIBUTORS: "lsap" (fast), "exact"
    (the proven optimum of the same objective), "astar" (the danger-quotient A*) or "rules"
    (the rule-based ablation)."""
    merge: str = "weighted"
    """Trajectory merge strategy: best | hybrid | weighted (Best-N, Hybrid-N, Weighted-N)."""
    merge_n: int | None = None
    """N of the merge strategy; default a quarter of the reporting agents."""
    plan_period_s: float = 1.0
    """The planning period, seconds of the station's planning clock (monotonic wall time for
    `firefleet ground`): at most one plan per period, made as soon as the period has news (a
    report not planned yet), from the latest report of every agent; a period without news
    plans nothing (`ground_station.phase1.periodic`). A plan of 3000 agents costs about 0.5 s
    of CPU on a 2-core station: raise it for a large fleet of real drones (their reports come
    every 15 s anyway); a simulated swarm faster than real time wants it short (the demo: 0.1)."""
    report_fresh_s: float = 30.0
    """An agent whose latest report arrived longer ago than this (planning clock) is left out
    of the plans as stale (2 report periods); presence removes it after `agent_expiry_s`."""
    round_timeout_s: float = 3.0
    """A host speaking for several agents (a swarm host) reports them with one time; while only
    part of such a round has arrived, its new reports are held out of the plans, at most this
    many seconds of the planning clock, so the round is planned whole. The same bound holds a
    whole round at T while a live lockstep peer host (in step at the round before T, same
    cadence: hosts of one `firefleet sim world`) has not sent T, so a world round is one plan.
    A drone is never held, and a host without a token holds no one."""
    episode_timeout_s: float = 30.0
    """Wall seconds to wait for missing trajectory uploads before training with what came."""
    status_period_s: float = 0.5
    agent_expiry_s: float = 60.0
    """The staleness timeout (4 report periods, `shared.units.REPORT_PERIOD_S`): an agent whose
    reports stop while its host's liveliness token lives leaves the fleet (no longer assigned,
    planned with or waited for) once its host has reported this long without it, in the host's
    clock (a swarm host's simulated time, which stands still while it waits for training), or
    after this many wall seconds without a report for a drone (its own host) or an agent heard
    only over the radio. All of a host's agents leave at once when its token goes
    (`ground_station.presence`). Independently of it, a round that had to be planned without
    some agents does not make the next rounds wait for them."""
    min_transitions: int = 32
    """Fewer merged transitions than this for a (group, activity) and no new version is made."""
    seed: int = 0
    promotion: str = "newest"
    """Which trained version the station serves: "newest" (every update is promoted and
    announced) or "manual" (updates are stored as candidates; an operator promotes one with
    `firefleet ground bank promote`, typically after `firefleet eval` scored it, and can roll
    back with `firefleet ground bank rollback`), or "staged" (a new version flies on
    `rollout_share` of the line's agents beside the served one and is promoted only if its
    live mean reward per step is not worse; `ground_station.phase2.rollout`)."""
    rollout_share: float = 0.2
    """With promotion = "staged": the share of a line's agents that fly the candidate."""
    rollout_min_steps: int = 200
    """With promotion = "staged": transitions of each cohort in one episode before judging."""
    rollout_max_episodes: int = 3
    """With promotion = "staged": episodes without enough data before a candidate is rejected."""
    adopt_similar: bool = True
    """A (group, activity) line that has only its default (the BC seed) starts, when first
    assigned, from the policy of the most similar line that has learned
    (`ground_station.phase2.similarity`); false keeps the default. Only with promotion =
    "newest" (adopting promotes)."""
    signing_key: str = ""
    """The station's Ed25519 private key (PEM, `firefleet ground keygen --out DIR` writes
    DIR/station.key); it signs policies, detectors, assignments, commands, announcements
    and the status. Empty: `{bank_dir}/keys/station.key`, created on first start with its
    public half `station.pub` beside it (what the agents' `security.station_public_key` takes)."""
    update_max_transitions: int = 50_000
    """Most transitions one policy update learns from; above it the oldest are left out
    (counted as `trajectory/over_budget`). 300 drones over a 300 s episode record ~18 000."""
    update_max_seconds: float = 20.0
    """Most wall seconds of gradient steps in one policy update: PPO/A2C/DQN stop their
    epochs there and the steps done are stored as the new version (`data/deadline_stop`)."""
    update_max_minibatches: int = 32
    """Most PPO gradient steps per epoch of one update (`PPOConfig.max_minibatches`): above
    32 x 256 transitions a line's minibatches grow instead of multiplying, so a 3000-drone
    episode trains in seconds, not tens (docs/benchmarks.md, "Swarm"). 300 drones over a 300 s
    episode stay at or near 256 per step."""
    train_queue_max: int = 4
    """Finished episodes waiting for the training worker; a full queue keeps the next one
    open (its trajectories are not lost) until the worker takes it."""
    train_threads: int = 1
    """torch intra-op threads of the training worker. 1 leaves the other core of a 2-core
    station to the loop that ingests reports and plans rounds."""
    train_process: bool = False
    """Run the training worker in a process of its own (`phase2.worker_process`) instead of a
    thread: the loop then never waits for the GIL behind gradient steps (a 3000-drone fleet
    keeps the trainer busy most of the time), for ~3 s of start-up and each episode pickled
    across. Off: the thread (phase2.worker)."""
    seed_steps: int = 1500
    """Gradient steps of behaviour cloning for a fresh bank's seed policies
    (`phase2.seed.SeedConfig.steps`)."""
    seed_cache: bool = True
    """Keep the trained seed actor in `seed_cache_dir` and seed later fresh banks from it
    (verified before use: sha256 and the ONNX check of every export; a bad entry is
    rejected, logged and trained afresh). `phase2.seed_cache`."""
    seed_cache_dir: str = ""
    """Where the seed cache lives. Empty: $XDG_CACHE_HOME/firefleet/seeds, else
    ~/.cache/firefleet/seeds."""
    detector_dir: str = ""
    """Detector release directory (`firefleet ground train-detector --out`); when set, the
    station serves its newest valid release to the agents and announces every newer one
    (the directory is checked every status period). Empty: no detector is served."""
    recording: RecordingConfig = msgspec.field(default_factory=RecordingConfig)
    """`[recording]`: MCAP of what flows (Foxglove schemas + the raw Zenoh payloads); off by default."""
    live: LiveConfig = msgspec.field(default_factory=LiveConfig)
    """`[live]`: the same channels on a Foxglove WebSocket server (`firefleet ground --live`); off by default."""


def decompose_config(cfg: StationConfig, src: str = "station config") -> DecomposeConfig:
    """The station's phase-1 decomposition config: `edges` and the `[decompose]` table."""
    return decompose_config_from(cfg.decompose, f"{src}: [decompose]", edges=cfg.edges)


def load_station_config(path: Path | None, overrides: dict | None = None) -> StationConfig:
    raw: dict = {}
    if path is not None:
        try:
            raw = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise ConfigError(f"cannot read station config {path}: {e}") from None
    for k, v in (overrides or {}).items():
        if isinstance(v, dict):  # a table's keys (e.g. {"live": {"port": 9000}}) override the file's one by one
            table = raw.get(k) if isinstance(raw.get(k), dict) else {}
            raw[k] = {**table, **{kk: vv for kk, vv in v.items() if vv is not None}}
        elif v is not None:
            raw[k] = v
    try:
        cfg = msgspec.convert(raw, StationConfig)
    except msgspec.ValidationError as e:
        raise ConfigError(f"station config {path or '(defaults)'}: {e}") from None
    if cfg.merge not in MERGE_STRATEGIES:
        raise ConfigError(f"station config {path or '(defaults)'}: `merge` must be one of {MERGE_STRATEGIES}, got {cfg.merge!r}")
    if cfg.promotion not in ("newest", "manual", "staged"):
        raise ConfigError(f"station config {path or '(defaults)'}: `promotion` must be 'newest', 'manual' or 'staged', got {cfg.promotion!r}")
    if not (0.0 < cfg.rollout_share < 1.0) or cfg.rollout_min_steps < 1 or cfg.rollout_max_episodes < 1:
        raise ConfigError(f"station config {path or '(defaults)'}: need 0 < rollout_share < 1, rollout_min_steps >= 1 "
                          f"and rollout_max_episodes >= 1")
    if cfg.edges not in EDGE_MODES:
        raise ConfigError(f"station config {path or '(defaults)'}: `edges` must be one of {list(EDGE_MODES)}, got {cfg.edges!r}")
    if cfg.hotspots not in HOTSPOT_MODES:
        raise ConfigError(f"station config {path or '(defaults)'}: `hotspots` must be one of {list(HOTSPOT_MODES)}, "
                          f"got {cfg.hotspots!r}")
    decompose_config(cfg, f"station config {path or '(defaults)'}")  # checked now, built again by the station
    if cfg.hotspots == "forecast" and not cfg.forecaster_dir:
        raise ConfigError(f"station config {path or '(defaults)'}: hotspots = \"forecast\" needs `forecaster_dir`")
    if cfg.distributor not in DISTRIBUTORS:
        raise ConfigError(f"station config {path or '(defaults)'}: `distributor` must be one of {sorted(DISTRIBUTORS)}, "
                          f"got {cfg.distributor!r}")
    if cfg.kappa < 1 or cfg.map_cell_m <= 0 or cfg.map_size_m < cfg.map_cell_m:
        raise ConfigError(f"station config {path or '(defaults)'}: need kappa >= 1 and 0 < map_cell_m <= map_size_m")
    src = f"station config {path or '(defaults)'}"
    for name in ("plan_period_s", "report_fresh_s", "round_timeout_s", "episode_timeout_s", "status_period_s",
                 "agent_expiry_s", "map_size_m", "map_cell_m"):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{src}: `{name}` must be a finite number > 0, got {v}")
    for name in ("map_origin_east_m", "map_origin_north_m"):
        if not math.isfinite(getattr(cfg, name)):
            raise ConfigError(f"{src}: `{name}` must be finite")
    if cfg.min_transitions < 0:
        raise ConfigError(f"{src}: `min_transitions` must be >= 0, got {cfg.min_transitions}")
    for name, lo, hi in (("update_max_transitions", 1, 10_000_000), ("train_queue_max", 1, 1000), ("train_threads", 1, 256),
                         ("update_max_minibatches", 1, 1_000_000),
                         ("seed_steps", 1, 10_000_000)):
        v = getattr(cfg, name)
        if not lo <= v <= hi:
            raise ConfigError(f"{src}: `{name}` must be in [{lo}, {hi}], got {v}")
    if not (math.isfinite(cfg.update_max_seconds) and 0 < cfg.update_max_seconds <= 3600):
        raise ConfigError(f"{src}: `update_max_seconds` must be in (0, 3600], got {cfg.update_max_seconds}")
    if cfg.merge_n is not None and cfg.merge_n < 1:
        raise ConfigError(f"{src}: `merge_n` must be >= 1, got {cfg.merge_n}")
    check_recording(cfg.recording, src)
    check_live(cfg.live, src)
    try:
        check_id(cfg.station_id, "station id")
    except ContractError as e:
        raise ConfigError(f"{src}: `station_id`: {e}") from None
    return cfg
