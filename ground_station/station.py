"""The ground station service: phase 1 (refocus) and phase 2 (refine) over Zenoh.

One loop, one thread owns all state; Zenoh threads only queue payloads into inboxes.
- Every report is fused into the fire map as it arrives. Planning (phase 1: decompose into
  activities, assign) keeps the station's own period: every `plan_period_s` of its planning
  clock (injected; monotonic wall time by default) that brought news, one plan from the
  latest report of every agent (stale ones, older than `report_fresh_s`, left out), sent to
  every agent planned (`phase1.periodic`: nothing waits for a "round" to be complete; a swarm
  host's round stays whole, held at most `round_timeout_s`, and so does a world round of
  several lockstep swarm hosts; a late report goes into the next plan). Each assignment answers its agent's report (`Assignment.round_s` = that report's
  `sent_s`, the agent's own clock).
- Every episode's trajectory uploads are merged per (group, activity) and the policy is
  updated with PPO, exported to ONNX, stored in the bank and announced (phase 2). The
  updates run on the training worker's thread (`phase2.worker`), never on this loop, so
  ingest and planning keep their period while a policy trains; the loop hands the worker
  a finished episode and, when the outcome comes back, announces the new versions and
  adds the episode to `episodes_trained`. Each update is bounded by
  `update_max_transitions` and `update_max_seconds` (`phase2.budget`).
- Policy blobs are served by a queryable; status is published periodically.
- With promotion = "staged" a new version is not announced: it flies on `rollout_share` of
  its line's agents (their signed assignment names it in `policy_version`) beside the served
  one, and the next episode's live returns promote it (announced) or reject it
  (`ground_station.phase2.rollout`). A line that only has its default (the BC seed) starts,
  when first assigned, from the most similar learned line (`phase2.similarity`).
- With `detector_dir`, the onboard fire detector's releases are served the same way
  (`detector/{version|latest}`) and each newer valid release is announced; the directory
  is re-checked every status period, and bad releases are skipped with a warning.
A fresh bank's seed policies (`phase2.seed`) come from the seed cache (`phase2.seed_cache`)
or behaviour cloning; `firefleet ground` runs that on a thread (`phase2.seeder`) and serves
meanwhile (presence, status, rounds; agents assigned to a line without a policy hover), then
announces the seeds; no episode is trained before; stopping ends the cloning at its next step.
Bad inbound payloads are dropped and counted per key kind and reason; nothing stops.
Ingress is bounded: `shared.codec.decode_ingress` checks every payload against its key
(the agent id in the key, in the header and in the payload agree and are valid ids) and
against the caps of `shared.limits`; the inboxes are bounded (reports drop the oldest,
trajectories the newest, counted as "<kind>/inbox_full"); an agent contributes at most
`limits.MAX_TRANSITIONS_PER_AGENT_EPISODE` transitions to an episode. A round or an
update that raises is logged, counted ("round/failed", "episode/failed") and skipped.
A host round released without some of its members does not wait for them again until they
report (a ghost id delays its host's round at most once). Presence is per host process (`ground_station.presence`): one liveliness
token per swarm host or drone; its agents are known from their statuses and reports (each
names its `host_id`), all leave the fleet when the token goes, and one that stops reporting
while its host lives leaves after `agent_expiry_s` of its host's clock (wall clock for a drone).
A report or status from a host whose token has just gone is dropped ("<kind>/host_absent").
What steers the fleet is signed with the station's Ed25519 key (`shared.signing`): the
policy and detector manifests it serves (signed when served, so a key rotation needs no
bank rewrite), assignments, operator commands (`send_command`, whose `seq` never goes
back), announcements and the status. The key is `StationConfig.signing_key`, or
`{bank_dir}/keys/station.key`, created with its `station.pub` on first start.
Crash and restart (docs/reliability.md): every status carries a random `boot_id` per start;
which episodes were opened, trained and lost is kept in `{bank_dir}/episodes.json`
(`episode_ledger`), saved before any status acknowledging them leaves; a re-sent part the
station already holds (same agent, episode, part) is dropped as "trajectory/duplicate";
episodes open when the previous process died wait `episode_timeout_s` for their re-send,
then are marked lost (`StationStatus.episodes_lost`).
With `[recording] path`, what flows is recorded to MCAP (`recording.recorder`): a tap on this
session's puts (Zenoh threads), the fused map and plan after each round (this loop), the
station's log lines; all through a bounded queue to one writer thread, closed by `close()`.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path


from ground_station.config import StationConfig, decompose_config
from ground_station.detector.releases import DetectorRelease, DetectorReleases
from ground_station.episode_ledger import EpisodeLedger
from ground_station.phase1.assign import make_distributor
from ground_station.ingest import ReportIngest
from ground_station.presence import HostPresence
from ground_station.phase1.edges import EdgeTracker
from ground_station.phase1.terrain import Terrain
from ground_station.phase1.fusion import FireMap
from ground_station.phase1.periodic import PeriodicConfig, PeriodicPlanner, PlanInput
from ground_station.phase1.planner import plan_round
from ground_station.phase2.bank import PolicyBank, bank_key
from ground_station.phase2.learner import SharedLearner
from ground_station.phase2.export import VerifiedExport
from ground_station.phase2.nets import Actor
from ground_station.phase2.seed import seed_actor
from ground_station.phase2.seed_cache import SeedCache, SeedSpec, default_cache_dir
from ground_station.phase2.seeder import BankSeeder, SeedingResult
from ground_station.phase2.rollout import PROMOTE, REJECT, StagedCandidate, cohort, judge
from ground_station.phase2.similarity import PolicyMatcher
from ground_station.phase2.worker import EpisodeOutcome, TrainingJob, TrainingWorker
from ground_station.phase2.worker_process import ProcessTrainingWorker, station_learner
from ground_station.loop_stats import CycleStats
from shared import batch, codec, keys, limits
from shared.activities import ActivityType
from shared.clock import Clock, WallClock
from shared.signing import StationSigner, load_or_create_signer
from shared.errors import BadMessage, ConfigError
from shared.groups import Group
from shared.heap import release_free_heap
from shared.lru import BoundedLru
from shared.messages import (
    AgentCommand,
    AgentStatus,
    Assignment,
    AssignmentBatch,
    CommandKind,
    DetectorAnnouncement,
    DetectorBlob,
    PolicyAnnouncement,
    PolicyBlob,
    SensorReport,
    StationStatus,
    TrajectoryBatch,
    header,
)
from shared.transport import Inbox, ZenohTransport

log = logging.getLogger(__name__)

_SERVED_CACHE_ENTRIES = 16
"""Signed policy blobs (and signed manifests) kept built: the six lines' served versions and
their staged candidates, with room for stragglers; an older version is rebuilt if asked (a
blob is ~140 kB: a soak's 72 versions held 10 MiB of the station before this bound)."""
_DETECTOR_CACHE_ENTRIES = 4
"""Signed detector blobs kept built (a few MB each; agents ask for the latest)."""


@dataclass
class _Episode:
    first_wall_s: float
    batches: list[TrajectoryBatch] = field(default_factory=list)
    finished: set[str] = field(default_factory=set)
    transitions: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    """Transitions accepted per agent (capped by limits.MAX_TRANSITIONS_PER_AGENT_EPISODE)."""
    parts: set[tuple[str, int]] = field(default_factory=set)
    """(agent, part) accepted: a re-sent part is a duplicate, never trained twice."""


@dataclass
class StationStats:
    planning_passes: int = 0
    """Plans made and sent (the planner's own counters: `Station.planner.counters`)."""
    assignments_sent: int = 0
    assignment_batches_sent: int = 0
    """`AssignmentBatch` messages put (one per batching host per plan, more past the caps)."""
    assignment_violations: int = 0
    violations_by_kind: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    episodes_trained: list[int] = field(default_factory=list)
    episodes_lost: list[int] = field(default_factory=list)
    updates: list[dict] = field(default_factory=list)
    rounds_failed: int = 0
    updates_failed: int = 0
    agents_expired: int = 0
    """Agents dropped as stale: no report for `agent_expiry_s` (docs/reliability.md, "Presence")."""
    agents_departed: int = 0
    """Agents dropped because their host's liveliness token went."""
    rollouts: list[dict] = field(default_factory=list)
    """Staged-rollout judgements: episode, policy, candidate, incumbent, verdict, why, steps."""


def station_signer(cfg: StationConfig) -> StationSigner:
    """The signing key of `cfg`: `signing_key`, else `{bank_dir}/keys/station.key` (created if missing)."""
    if cfg.signing_key:
        return StationSigner.from_file(cfg.signing_key)
    return load_or_create_signer(Path(cfg.bank_dir) / "keys")


class Station:
    def __init__(self, cfg: StationConfig, transport: ZenohTransport, clock: Clock,
                 signer: StationSigner | None = None, background_seeding: bool = False,
                 plan_clock: Clock | None = None) -> None:
        """`clock` stamps what the station sends. `plan_clock` paces planning (`plan_period_s`,
        `report_fresh_s`, `round_timeout_s` are seconds of it); None: the monotonic wall clock.
        `background_seeding`: a bank that lacks seed policies is seeded on a thread while the
        station already serves (`phase2.seeder`; what `firefleet ground` does); else here,
        before the constructor returns (in-process hosts that need the policies from the start)."""
        self.cfg = cfg
        self.plan_clock: Clock = plan_clock if plan_clock is not None else WallClock()
        self.signer = signer if signer is not None else station_signer(cfg)
        self._signed_manifests: BoundedLru[tuple[str, int], object] = BoundedLru(_SERVED_CACHE_ENTRIES)
        self._command_seq = time.time_ns() // 1000
        """Commands' header seq: microseconds since the epoch at start, then +1 per command, so
        a restarted station continues above what agents have seen."""
        self.t = transport
        self.clock = clock
        self.drops = codec.DropCounter()
        self.stats = StationStats()
        self.boot_id = uuid.uuid4().hex[:16]
        """This process's incarnation, in every status: agents re-send what a new one lacks."""
        self.bank = PolicyBank(Path(cfg.bank_dir))
        self.bank.recover()
        self._served: tuple[float, dict[str, int]] | None = None
        """(monotonic time read, `bank.served_versions()`): see `served_versions`."""
        # train_threads (1 by default) for the cloning too: on a loaded 2-core VM two torch
        # threads took 29-141 s for what one thread does in 10-11 s (docs/benchmarks.md).
        self.seeder = BankSeeder(self.bank, self._seed_policy, created_s=clock.now(), torch_threads=cfg.train_threads)
        if self.bank.missing_seed():
            if background_seeding:
                log.info("policy bank %s: %d line(s) without a policy; seeding them in the background while serving",
                         cfg.bank_dir, len(self.bank.missing_seed()))
                self.seeder.start()
            else:
                done = self.seeder.run_now()
                self.seeder.collect()
                if done.error is not None:
                    raise done.error
        # Adopting promotes; with promotion = "manual" only the operator promotes, so no adoption.
        self.matcher = PolicyMatcher(self.bank) if cfg.adopt_similar and cfg.promotion == "newest" else None
        self._pin_incumbents()
        self._staged: dict[tuple[Group, ActivityType], StagedCandidate] = {}
        """Lines with a candidate on a share of their agents (promotion = "staged"); not kept
        across a restart: the candidate stays stored, unserved, and the next update stages anew."""
        # The worker owns the learner from its first episode on; started at once so that it
        # pre-imports what the first update needs; see phase2.worker for who owns what. With
        # train_process the learner lives in the worker's process (phase2.worker_process).
        self.learner: SharedLearner | None = None
        if cfg.train_process:
            self.trainer: TrainingWorker | ProcessTrainingWorker = ProcessTrainingWorker(cfg)
        else:
            self.learner = station_learner(cfg, self.bank)
            self.trainer = TrainingWorker(self.learner, self.bank, cfg.promotion, cfg.train_queue_max, cfg.train_threads)
        self.trainer.start()  # now, not at the first episode: its thread pre-imports what updates need (warm_imports)
        self.ledger = EpisodeLedger.load(Path(cfg.bank_dir), floor=self.bank.highest_trained_episode() + 1)
        self.stats.episodes_trained = list(self.ledger.trained)
        self.stats.episodes_lost = list(self.ledger.lost)
        self._recovered: dict[int, float] = {
            e: time.monotonic() + cfg.episode_timeout_s for e in sorted(self.ledger.opened_not_closed())}
        """Episodes open when the previous process stopped -> wall deadline for their re-send."""
        if self._recovered:
            log.warning("episode(s) %s were open when the station last stopped: waiting %.0f s for the agents to "
                        "re-send them, then they are marked lost", sorted(self._recovered), cfg.episode_timeout_s)
        self.recorder = self._start_recorder(cfg, transport)
        n_cells = int(round(cfg.map_size_m / cfg.map_cell_m))
        self.firemap = FireMap(cfg.map_origin_east_m, cfg.map_origin_north_m, cfg.map_cell_m, (n_cells, n_cells))
        self.distributor = make_distributor(cfg.distributor)
        self.decompose_cfg = decompose_config(cfg)
        self.edge_tracker = EdgeTracker()
        """The last round's edge segments (edges = "progression": ids and advance carry over)."""
        self.terrain: Terrain | None = None
        """What lies under the map (fuel, values at risk); the station has no such layer yet."""
        self.forecaster = None
        """hotspots = "forecast": the hotspot forecaster (ONNX Runtime) over this map's history."""
        if cfg.hotspots == "forecast":
            from ground_station.phase1.forecast import Forecaster

            self.forecaster = Forecaster.load(cfg.forecaster_dir, cell_m=cfg.map_cell_m)
        self.presence = HostPresence(cfg.agent_expiry_s)
        self.planner = PeriodicPlanner(PeriodicConfig(cfg.plan_period_s, cfg.report_fresh_s, cfg.round_timeout_s),
                                       members=self._host_members)
        self.fleet: dict[str, SensorReport] = self.planner.latest
        """Agent -> its latest report (the patch fused and stripped); the planner's."""
        self.previous: dict[str, str] = {}
        self._flown: dict[str, list] = {}
        """Agent -> the activities of its last assignment (what it flies now): the lines that
        `_finish_episode` adopts if they are new (`PolicyMatcher.adopt_flown`)."""
        self.cycles = CycleStats()
        """Durations of the loop's steps, apart while an update trains (`loop_stats`)."""
        self._queue_full_logged: set[int] = set()
        self._episodes: dict[int, _Episode] = {}
        self._round_s = -1.0
        self._seq = 0
        self._blob_cache: BoundedLru[tuple[str, int], bytes] = BoundedLru(_SERVED_CACHE_ENTRIES)
        self._failures_logged: set[str] = set()
        self.reports_in = transport.inbox(keys.ALL_REPORTS, Inbox(
            limits.REPORT_INBOX_MAX_MESSAGES, limits.REPORT_INBOX_MAX_BYTES, "drop_oldest",
            on_drop=lambda key: self.drops.drop("report", codec.INBOX_FULL, key)))
        self.traj_in = transport.inbox(keys.ALL_TRAJECTORIES, Inbox(
            limits.TRAJECTORY_INBOX_MAX_MESSAGES, limits.TRAJECTORY_INBOX_MAX_BYTES, "drop_newest",
            on_drop=lambda key: self.drops.drop("trajectory", codec.INBOX_FULL, key)))
        self.status_in = transport.inbox(keys.ALL_STATUS, Inbox(
            limits.STATUS_INBOX_MAX_MESSAGES, limits.STATUS_INBOX_MAX_BYTES, "drop_oldest",
            on_drop=lambda key: self.drops.drop("agent_status", codec.INBOX_FULL, key)))
        # A host speaking for many agents batches (schema 1.8, `ground_station.ingest`).
        self.report_batches_in = transport.inbox(keys.ALL_HOST_REPORTS, Inbox(
            limits.BATCH_INBOX_MAX_MESSAGES, limits.BATCH_INBOX_MAX_BYTES, "drop_oldest",
            on_drop=lambda key: self.drops.drop("report_batch", codec.INBOX_FULL, key)))
        self.status_batches_in = transport.inbox(keys.ALL_HOST_STATUSES, Inbox(
            limits.BATCH_INBOX_MAX_MESSAGES, limits.BATCH_INBOX_MAX_BYTES, "drop_oldest",
            on_drop=lambda key: self.drops.drop("status_batch", codec.INBOX_FULL, key)))
        self.ingest = ReportIngest(self.firemap, self.presence, self.planner, self.drops, self.plan_clock)
        """Reports and statuses in, single or batched; knows who is answered in a batch."""
        transport.watch_alive(keys.ALL_HOSTS_ALIVE, self._on_alive)
        for key in transport.alive_now(keys.ALL_HOSTS_ALIVE):
            # Hosts known before the first status goes out: agents answer it (a restarted
            # station's too) with their statuses, then re-send their uploads (edge_agent.link).
            self._on_alive(key, True)
        transport.queryable(keys.ALL_POLICY_BLOBS, self._serve_policy)
        self.detectors: DetectorReleases | None = None
        self._detector_blobs: BoundedLru[int, bytes] = BoundedLru(_DETECTOR_CACHE_ENTRIES)
        if cfg.detector_dir:
            self.detectors = DetectorReleases(Path(cfg.detector_dir))
            self.detectors.scan()  # before the queryable and the liveliness token: no empty answers at start
            transport.queryable(keys.ALL_DETECTOR, self._serve_detector)
        transport.queryable(keys.station_status(cfg.station_id),
                            lambda k, p: [(keys.station_status(cfg.station_id), self._last_status)])
        transport.declare_alive(keys.station_alive(cfg.station_id))
        self._last_status_wall = 0.0
        self._last_status = codec.encode(self.status())
        """The latest published status; the status queryable (a Zenoh thread) serves these bytes."""
        if self.detectors is not None and self.detectors.latest is not None:
            self._announce_detector(self.detectors.latest)  # agents already up learn of it now

    @staticmethod
    def _start_recorder(cfg: StationConfig, transport: ZenohTransport):
        """The recorder tapping `transport` (to MCAP and/or the live view), or None when
        `recording.path` is empty and `live` off. Before the station's first put, so the
        recording holds every one of them."""
        if not (cfg.recording.enabled or cfg.live.enabled):
            return None
        try:
            from ground_station.recording.recorder import StationRecorder  # foxglove-sdk only when recording
        except ImportError as e:
            raise ConfigError(f"recording.path or live is set but {e.name} is not installed (pip install 'firefleet[ground]')") from None
        try:
            rec = StationRecorder.for_station(cfg).start()  # ConfigError if the live port is taken
        except OSError as e:
            raise ConfigError(f"recording.path {cfg.recording.path}: cannot write: {e.strerror or e}") from None
        rec.tap(transport)
        return rec

    # -- seeding -----------------------------------------------------------------------------
    def _seed_policy(self, should_stop: Callable[[], bool]) -> Actor | VerifiedExport:
        """The seed actor: from the seed cache when it holds a verified one, else trained (and cached)."""
        spec = SeedSpec(seed=self.cfg.seed, steps=self.cfg.seed_steps)

        def train() -> Actor:
            return seed_actor(seed=spec.seed, steps=spec.steps, should_stop=should_stop)

        if not self.cfg.seed_cache:
            return train()
        cache = SeedCache(Path(self.cfg.seed_cache_dir) if self.cfg.seed_cache_dir else default_cache_dir())
        return cache.get_or_train(spec, train).export

    def _pin_incumbents(self) -> None:
        if self.cfg.promotion == "newest":
            return
        # Unpinned, the bank serves its newest version: pin what is served now, so a stored
        # candidate is served only once promoted.
        for g in Group:
            for a in ActivityType:
                cur = self.bank.served(g, a)
                if cur is not None and not self.bank.is_pinned(g, a):
                    self.bank.promote(g, a, cur.manifest.version, f"incumbent at start (promotion = {self.cfg.promotion})")

    def _collect_seeding(self) -> None:
        """Announce the seed policies once the background seeding has stored them (loop thread)."""
        res = self.seeder.collect()
        if res is None:
            return
        self._log_seeding(res)
        for manifest in res.manifests.values():
            self._announce(manifest)
        self._pin_incumbents()
        self.publish_status()

    def _log_seeding(self, res: SeedingResult) -> None:
        if res.error is not None:
            self._failed("seeding", res.error)
        elif res.stopped:
            log.warning("seeding stopped after %.1f s with %d line(s) stored whole; the rest are seeded on the next start",
                        res.seconds, len(res.manifests))
        else:
            log.info("policy bank seeded in %.1f s: %s", res.seconds, sorted(res.manifests))

    # -- presence ----------------------------------------------------------------------------
    def _on_alive(self, key: str, alive: bool) -> None:
        """A host's liveliness token came or went (a Zenoh thread)."""
        self.presence.on_token(key, alive)

    def _forget_departed(self) -> None:
        """The agents of a host whose token went leave the fleet at once (and stop holding up rounds)."""
        for aid in self.presence.departed():
            self._forget(aid)
            self.stats.agents_departed += 1

    def _forget(self, aid: str) -> None:
        self.planner.forget(aid)
        self.ingest.forget(aid)
        self.previous.pop(aid, None)
        self._flown.pop(aid, None)
        self.presence.forget(aid)

    def _host_members(self, host: str) -> set[str]:
        """The agents a live host carries (what its round waits for); empty for a host without a token."""
        return set(self.presence.members.get(host, ())) if self.presence.is_alive(host) else set()

    def _expire_silent(self) -> None:
        """Agents that stopped reporting while their host lives leave the fleet (`HostPresence.stale`)."""
        for aid in self.presence.stale():
            self._forget(aid)
            self.stats.agents_expired += 1
            log.info("agent %s expired: no report for %.0f s", aid, self.cfg.agent_expiry_s)

    def known_agents(self) -> set[str]:
        """Agents carried by a live host, and those heard over the radio (in the fleet only)."""
        return self.presence.agents() | set(self.fleet)

    def _ingest_statuses(self) -> None:
        self.ingest.statuses(self.status_in.drain(), self.status_batches_in.drain())

    # -- policy distribution -----------------------------------------------------------------
    def _serve_policy(self, selector: str, params: str) -> list[tuple[str, bytes]]:
        """Answer `policy/{group}/{activity}/{version|latest}`, wildcards allowed in the selector.

        Runs on a Zenoh thread: it reads only bank files, which are immutable once written."""
        parts = selector.split("/")
        if len(parts) < 3:
            return []
        g_sel, a_sel, which = parts[-3], parts[-2], parts[-1]
        replies = []
        for group in Group:
            if g_sel not in ("*", "**", group.key):
                continue
            for activity in ActivityType:
                if a_sel not in ("*", "**", activity.key):
                    continue
                if which == "latest":
                    entry = self.bank.served(group, activity)
                elif which.isascii() and which.isdigit():  # int() also takes non-ASCII digits such as "²"
                    entry = self.bank.get(group, activity, int(which))
                else:
                    entry = None  # wildcard versions would ship the whole bank: not served
                if entry is None:
                    continue
                # a reply key must intersect the query: "latest" queries are answered on .../latest
                reply_key = keys.policy_latest(group, activity) if which == "latest" else keys.policy_blob(group, activity, entry.manifest.version)
                replies.append((reply_key, self._blob(entry)))
        return replies

    def _blob(self, entry) -> bytes:
        cache_key = (f"{entry.manifest.group.key}/{entry.manifest.activity_type.key}", entry.manifest.version)
        return self._blob_cache.get_or_make(cache_key, lambda: codec.encode(PolicyBlob(
            **header(self.cfg.station_id, 0, self.clock.now()), manifest=self._signed(entry.manifest), onnx=entry.onnx)))

    def _signed(self, manifest):
        """The manifest with the station's signature (cached per artifact and version)."""
        k = (f"{type(manifest).__name__}/{getattr(manifest, 'group', '')}/{getattr(manifest, 'activity_type', '')}",
             manifest.version)
        return self._signed_manifests.get_or_make(k, lambda: self.signer.sign(manifest),
                                                  still_valid=lambda signed: signed.sha256 == manifest.sha256)

    def _announce(self, manifest) -> None:
        self._served = None  # what is served may have changed: read the bank anew
        self._seq += 1
        msg = self.signer.sign(PolicyAnnouncement(**header(self.cfg.station_id, self._seq, self.clock.now()),
                                                  manifest=self._signed(manifest)))
        self.t.put(keys.policy_latest(manifest.group, manifest.activity_type), codec.encode(msg), keys.QOS_POLICY)

    # -- detector distribution ---------------------------------------------------------------
    def check_detectors(self) -> DetectorRelease | None:
        """Announce the newest valid detector release if it is newer than the one served."""
        if self.detectors is None:
            return None
        rel = self.detectors.scan()
        if rel is not None:
            self._announce_detector(rel)
        return rel

    def _announce_detector(self, rel: DetectorRelease) -> None:
        self._seq += 1
        msg = self.signer.sign(DetectorAnnouncement(**header(self.cfg.station_id, self._seq, self.clock.now()),
                                                    manifest=self._signed(rel.manifest)))
        self.t.put(keys.detector_latest(), codec.encode(msg), keys.QOS_DETECTOR)
        log.info("announced detector v%d", rel.manifest.version)

    def _serve_detector(self, selector: str, params: str) -> list[tuple[str, bytes]]:
        """Answer `detector/{version|latest}`; a wildcard gets the latest, on the `latest` key.

        Runs on a Zenoh thread: `DetectorReleases` locks its state, and releases are immutable."""
        assert self.detectors is not None
        which = selector.split("/")[-1]
        if which in ("latest", "*", "**"):
            rel = self.detectors.latest
            # a reply key must intersect the query: "latest" (and wildcard) queries are answered on .../latest
            reply_key = keys.detector_latest()
        elif which.isascii() and which.isdigit():  # int() also takes non-ASCII digits such as "²"
            rel = self.detectors.get(int(which))
            reply_key = keys.detector_blob(int(which))
        else:
            return []
        if rel is None:
            return []
        return [(reply_key, self._detector_blob(rel))]

    def _detector_blob(self, rel: DetectorRelease) -> bytes:
        return self._detector_blobs.get_or_make(rel.manifest.version, lambda: codec.encode(DetectorBlob(
            **header(self.cfg.station_id, 0, self.clock.now()), manifest=self.signer.sign(rel.manifest), onnx=rel.onnx)))

    # -- ingress -----------------------------------------------------------------------------
    def _ingest_reports(self) -> None:
        self.ingest.reports(self.reports_in.drain(), self.report_batches_in.drain())

    def _ingest_trajectories(self) -> None:
        for key, payload in self.traj_in.drain():
            sender = keys.chunk(key, keys.AGENT_ID_CHUNK)
            try:
                batch = codec.decode_ingress(payload, TrajectoryBatch, sender_in_key=sender)
                if key.split("/")[-2:] != [str(batch.episode), str(batch.part)]:
                    raise BadMessage(codec.SENDER_MISMATCH, f"episode/part {batch.episode}/{batch.part} on {key}")
            except BadMessage as e:
                self.drops.drop("trajectory", e.reason, e.detail)
                continue
            host = batch.host_id or batch.agent_id
            if batch.agent_id not in self.fleet and not self.presence.knows(batch.agent_id):
                if not self.presence.is_alive(host):
                    self.drops.drop("trajectory", codec.UNKNOWN_AGENT, batch.agent_id)
                    continue
                self.presence.heard(batch.agent_id, host)  # its status was lost: its live host vouches
            if (batch.episode in self.stats.episodes_trained or batch.episode in self.stats.episodes_lost
                    or batch.episode in self.trainer.in_flight):
                # a late part of an episode handed to the worker would open it again and train it twice
                self.drops.drop("trajectory", codec.STALE, f"episode {batch.episode} already trained or lost")
                continue
            ep = self._episodes.get(batch.episode)
            if ep is None:
                if len(self._episodes) >= limits.MAX_PENDING_ROUNDS:
                    self.drops.drop("trajectory", codec.TOO_LARGE, f"episode {batch.episode}: too many open episodes")
                    continue
                ep = self._episodes[batch.episode] = _Episode(time.monotonic())
                self._recovered.pop(batch.episode, None)  # re-sent: it is trained the usual way
                self._keep_ledger(lambda: self.ledger.opened(batch.episode))
            if (batch.agent_id, batch.part) in ep.parts:
                self.drops.drop("trajectory", codec.DUPLICATE, f"{batch.agent_id} episode {batch.episode} part {batch.part}")
                continue
            ep.parts.add((batch.agent_id, batch.part))
            n = batch.actions.shape[0] if batch.actions.shape else 0
            if ep.transitions[batch.agent_id] + n > limits.MAX_TRANSITIONS_PER_AGENT_EPISODE:
                self.drops.drop("trajectory", codec.TOO_LARGE, f"{batch.agent_id}: over its transitions for episode {batch.episode}")
                continue
            ep.transitions[batch.agent_id] += n
            if n > 0:
                ep.batches.append(batch)
            if batch.final:
                ep.finished.add(batch.agent_id)

    # -- phase 1 -----------------------------------------------------------------------------
    def waited_for(self) -> set[str]:
        """The agents an episode waits for: known, and not left behind by their host's last round."""
        return self.known_agents() - self.planner.lagging

    def _plan_if_due(self) -> None:
        """The period's plan, if due on the planning clock; one that raises is logged (once
        per exception type), counted and skipped (its news is not planned again)."""
        now = self.plan_clock.now()
        if not self.planner.due(now):
            return
        inp = self.planner.take(now)
        if inp is None:
            return  # news only from a host whose round is still coming in: held, planned later this period
        try:
            self.plan(inp)
        except Exception as e:
            self._round_s = max(self._round_s, inp.round_s)
            self.stats.rounds_failed += 1
            self._failed("round", e)

    def _failed(self, what: str, e: Exception) -> None:
        self.drops.drop(what, "failed", repr(e))
        name = f"{what}/{type(e).__name__}"
        if name not in self._failures_logged:
            self._failures_logged.add(name)
            log.exception("%s failed and was skipped (further %s failures of this type are only counted)", what, what)

    def plan(self, inp: PlanInput) -> None:
        """Decompose, assign, check and send one plan; every planned agent gets an assignment
        that answers the report it was planned with (its `sent_s`, on its own clock)."""
        if inp.stale:
            log.debug("plan at %.2f: %d agent(s) left out as stale", inp.now_s, len(inp.stale))
        plan = plan_round(self.firemap, inp.reports, self.previous, self.distributor, inp.round_s,
                          self.cfg.kappa, self.decompose_cfg, self.edge_tracker, self.terrain, self.forecaster)
        self.stats.assignment_violations += plan.violations.total
        for kind in ("capability", "coverage", "kappa", "unknown"):
            self.stats.violations_by_kind[kind] += int(getattr(plan.violations, kind))
        self.previous = plan.previous()
        staged = self._staged_cohorts(plan)
        by_host: dict[str, list[Assignment]] = defaultdict(list)
        now = self.clock.now()
        for a in plan.agents:
            acts = plan.assignment.get(a.agent_id, [])
            self._flown[a.agent_id] = acts
            self._seq += 1
            msg = Assignment(**header(self.cfg.station_id, self._seq, now), agent_id=a.agent_id,
                             round_s=inp.reports[a.agent_id].sent_s, activities=acts,
                             policy_version=staged.get(a.agent_id, 0))
            self.stats.assignments_sent += len(acts)
            host = self.ingest.batched.get(a.agent_id)
            if host is not None:
                by_host[host].append(msg)  # signed with its host's batch, below
            else:  # an agent that speaks for itself (a drone) gets its own signed single
                self.t.put(keys.agent_assignment(a.agent_id), codec.encode(self.signer.sign(msg)), keys.QOS_ASSIGNMENT)
        for host, assignments in by_host.items():
            self._send_assignment_batches(host, assignments, now)
        self.stats.planning_passes += 1
        self._round_s = inp.round_s
        if self.recorder is not None:
            try:
                self.recorder.offer_round(inp.round_s, self.firemap, plan)  # a copy into a bounded queue: never waits
            except Exception as e:  # the plan is made and sent: a recording fault must not undo that
                self._failed("recording", e)
        if self.matcher is not None and not self.seeder.running:
            for manifest in self.matcher.after_round(plan.assignment, {a.agent_id: a.group for a in plan.agents}):
                self._announce(manifest)
        self.publish_status()

    def _send_assignment_batches(self, host: str, assignments: list[Assignment], now: float) -> None:
        """One host's assignments of this plan as one `AssignmentBatch` (more past the caps),
        each batch signed once by the station: the signature covers every assignment in it
        (docs/security.md, "Batched traffic")."""
        def make(part: list[Assignment]) -> AssignmentBatch:
            self._seq += 1
            return self.signer.sign(AssignmentBatch(**header(self.cfg.station_id, self._seq, now), host_id=host,
                                                    assignments=part))

        for payload in batch.encode_chunks(assignments, make, "assignment_batch"):
            self.t.put(keys.host_assignments(host), payload, keys.QOS_ASSIGNMENT)
            self.stats.assignment_batches_sent += 1

    def _staged_cohorts(self, plan) -> dict[str, int]:
        """agent id -> the staged version it flies this round, for the cohorts of staged lines."""
        if not self._staged:
            return {}
        on_line: dict[tuple[Group, ActivityType], list[str]] = defaultdict(list)
        for a in plan.agents:
            acts = plan.assignment.get(a.agent_id, [])
            if acts:
                on_line[(a.group, acts[0].type)].append(a.agent_id)
        out: dict[str, int] = {}
        for line, st in self._staged.items():
            for aid in cohort(on_line.get(line, []), st.key, st.candidate, self.cfg.rollout_share):
                out[aid] = st.candidate
        return out

    # -- phase 2 -----------------------------------------------------------------------------
    def _judge_staged(self, g: Group, a: ActivityType, batches: list[TrajectoryBatch], episode: int) -> None:
        """Promote or reject the line's staged candidate from this episode's live returns."""
        st = self._staged.get((g, a))
        if st is None:
            return
        d = judge(st, batches, self.cfg.rollout_min_steps, self.cfg.rollout_max_episodes)
        self.stats.rollouts.append({"episode": episode, "policy": st.key, "candidate": st.candidate,
                                    "incumbent": st.incumbent, "verdict": d.verdict, "why": d.why,
                                    "candidate_steps": d.candidate_steps, "incumbent_steps": d.incumbent_steps})
        if d.verdict == PROMOTE:
            self.bank.promote(g, a, st.candidate, f"staged rollout, episode {episode}: {d.why}")
            entry = self.bank.get(g, a, st.candidate)
            if entry is not None:
                self._announce(entry.manifest)
        if d.verdict in (PROMOTE, REJECT):
            log.info("staged rollout %s v%d: %s (%s)", st.key, st.candidate, d.verdict, d.why)
            del self._staged[(g, a)]
        else:
            st.episodes += 1

    def _due_episode(self) -> int | None:
        if self.seeder.running:
            return None  # trained once every line has its seed; the episode's trajectories wait
        for e in sorted(self._episodes):
            ep = self._episodes[e]
            if self.waited_for() <= ep.finished or time.monotonic() - ep.first_wall_s > self.cfg.episode_timeout_s:
                return e
        return None

    def _job(self, episode: int) -> TrainingJob:
        """The episode's batches per (group, activity) with enough transitions to update."""
        ep = self._episodes[episode]
        by_key: dict[tuple[Group, ActivityType], list[TrajectoryBatch]] = defaultdict(list)
        for b in ep.batches:
            by_key[(b.group, b.activity_type)].append(b)
        groups = []
        for (g, a), batches in sorted(by_key.items()):
            steps = sum(b.actions.shape[0] for b in batches)
            if steps < self.cfg.min_transitions:
                log.info("episode %d %s/%s: %d transitions, too few to update", episode, g.key, a.key, steps)
                continue
            self._judge_staged(g, a, batches, episode)  # before the update: it starts from what is served
            groups.append((g, a, batches))
        return TrainingJob(episode, groups, self.clock.now())

    def _submit_episode(self, episode: int) -> bool:
        """Hand a due episode to the training worker; False while its queue is full. A full
        queue is counted and logged once per episode ("episode/queue_full"); the episode stays
        open, its trajectories kept (the open episodes are capped by `limits.MAX_PENDING_ROUNDS`:
        beyond it new episodes' uploads are dropped as "trajectory/too_large")."""
        if not self.trainer.has_room() or not self.trainer.submit(self._job(episode)):
            if episode not in self._queue_full_logged:
                self._queue_full_logged.add(episode)
                self.drops.drop("episode", "queue_full", f"episode {episode}")
                log.warning("episode %d waits: the training queue is full (%d queued, train_queue_max = %d)",
                            episode, len(self.trainer.in_flight), self.cfg.train_queue_max)
            return False
        self._queue_full_logged.discard(episode)
        del self._episodes[episode]
        if self.cfg.train_process:  # the episode's uploads went to the training process (shared.heap)
            release_free_heap(f"station {self.cfg.station_id}")
        return True

    def _collect_training(self) -> None:
        """Announce what the worker finished and mark those episodes trained (loop thread)."""
        for outcome in self.trainer.collect():
            self._finish_episode(outcome)

    def _finish_episode(self, outcome: EpisodeOutcome) -> None:
        episode = outcome.episode
        self._served = None  # the worker wrote the bank
        for u in outcome.updates:
            g, a, result = u.group, u.activity, u.result
            if result.skipped_total:
                for reason, n in result.skipped.items():
                    for _ in range(n):
                        self.drops.drop("trajectory", reason, f"{g.key}/{a.key}")
            if result.dropped_transitions:
                self.drops.drop("trajectory", "over_budget", f"{g.key}/{a.key}: {result.dropped_transitions} transitions")
            if result.manifest is None:
                log.warning("episode %d %s/%s: no new version (%s)", episode, g.key, a.key, result.reason)
                continue
            self.stats.updates.append({"episode": episode, "policy": f"{g.key}/{a.key}",
                                       "version": result.manifest.version, **result.stats})
            if u.promoted:  # promoted by the worker (promotion = newest): tell the fleet
                self._announce(result.manifest)
            elif self.cfg.promotion == "staged":
                served = self.bank.served(g, a)
                if (g, a) not in self._staged and served is not None and served.manifest.version != result.manifest.version:
                    self._staged[(g, a)] = StagedCandidate(bank_key(g, a), served.manifest.version, result.manifest.version)
                    log.info("episode %d %s/%s: v%d staged on %.0f %% of the line's agents", episode, g.key, a.key,
                             result.manifest.version, 100 * self.cfg.rollout_share)
            else:  # "manual": stored as a candidate; `firefleet ground bank promote` serves it
                log.info("episode %d %s/%s: v%d stored as a candidate (promotion = manual)", episode, g.key, a.key, result.manifest.version)
            log.info("episode %d %s/%s -> v%d (%d transitions, %.2f s)", episode, g.key, a.key,
                     result.manifest.version, u.transitions, u.seconds)
        if outcome.error is not None:
            self.stats.updates_failed += 1
            self._failed("episode", outcome.error)
        if self.matcher is not None and not self.seeder.running:
            # A line the fleet flies that was assigned while nothing had learned is still the
            # seed; now something has: adopt it before the status that acknowledges the episode
            # (what a swarm host waits for), not at the next plan, after the fleet's next reports
            # were built on the seed (docs/benchmarks.md, "Swarm", latest-policy share).
            try:
                for manifest in self.matcher.adopt_flown(self._flown, {aid: r.group for aid, r in self.fleet.items()}):
                    self._announce(manifest)
            except Exception as e:  # the episode is trained all the same; the next plan tries again
                self._failed("adoption", e)
        # done with, new versions or not (a failed one too): nobody waits for it any longer
        self.stats.episodes_trained.append(episode)
        self.publish_status()

    # -- status ------------------------------------------------------------------------------
    SERVED_REREAD_S = 1.0
    """Longest a status reuses the served versions it read from the bank (wall seconds)."""

    def served_versions(self) -> dict[str, int]:
        """The bank's served version per line, as every status carries it. Reading it means a
        pointer, a manifest and a hashed ONNX file per line (12 reads and 6 hashes): at 3000 agents
        and 25x real time the statuses (after each plan, every `status_period_s`) spent ~0.1 s
        each on it (docs/benchmarks.md, "Swarm"). So it is read anew after anything this process
        changes in the bank (an announcement, a finished episode) and otherwise at most every
        `SERVED_REREAD_S`, which still sees a promotion made by another process
        (`firefleet ground bank promote`) within a second."""
        now = time.monotonic()
        if self._served is None or now - self._served[0] > self.SERVED_REREAD_S:
            self._served = (now, self.bank.served_versions())
        return self._served[1]

    def agents_on_latest(self) -> int:
        latest = self.served_versions()
        # one lookup per line, not a key string per agent (3000 agents, after every plan)
        by_line = {(g, a): latest.get(bank_key(g, a), -1) for g in Group for a in ActivityType}
        return sum(1 for r in self.fleet.values()
                   if r.activity_type is not None and r.policy_version == by_line.get((r.group, r.activity_type), -1))

    def status(self) -> StationStatus:
        self._seq += 1
        return self.signer.sign(StationStatus(
            **header(self.cfg.station_id, self._seq, self.clock.now()),
            station_id=self.cfg.station_id,
            round_s=self._round_s,
            known_agents=len(self.known_agents()),
            episodes_trained=self.stats.episodes_trained[-limits.MAX_STATUS_EPISODES:],
            policy_versions=self.served_versions(),
            drops=self.drops.snapshot(),
            assignments_sent=self.stats.assignments_sent,
            assignment_violations=self.stats.assignment_violations,
            agents_on_latest_policy=self.agents_on_latest(),
            boot_id=self.boot_id,
            episodes_lost=self.stats.episodes_lost[-limits.MAX_STATUS_EPISODES:],
            next_episode=self.ledger.next_episode,
            planning_passes=self.planner.counters.planning_passes,
            rounds_planned=self.planner.counters.rounds_planned,
            late_reports=self.planner.counters.late_reports,
            training_in_flight=len(self.trainer.in_flight),
            cycle_max_ms=1000.0 * self.cycles.take_max(),
        ))

    # -- operator commands ---------------------------------------------------------------------
    def send_command(self, agent_id: str, command: CommandKind | str, reason: str = "") -> AgentCommand:
        """Send a signed operator command (HOLD/RTL/LAND/RESUME) to one agent; returns it."""
        self._command_seq += 1
        msg = self.signer.sign(AgentCommand(**header(self.cfg.station_id, self._command_seq, self.clock.now()),
                                            agent_id=agent_id, command=CommandKind(command), reason=reason))
        self.t.put(keys.agent_command(agent_id), codec.encode(msg), keys.QOS_COMMAND)
        return msg

    def _expire_recovered(self) -> None:
        """Episodes open at the last stop whose re-send did not come in time are marked lost."""
        now = time.monotonic()
        for e in [e for e, deadline in self._recovered.items() if deadline < now]:
            del self._recovered[e]
            if e not in self._episodes and e not in self.stats.episodes_trained and e not in self.stats.episodes_lost:
                self.stats.episodes_lost.append(e)
                log.warning("episode %d marked lost: open when the station last stopped and not re-sent within %.0f s",
                            e, self.cfg.episode_timeout_s)

    def _keep_ledger(self, write) -> None:
        """Write the episode ledger; a refused write (a full disk) is logged, counted as
        "ledger/failed" and the station goes on. Holding the status back instead would stall
        the whole fleet on a disk problem; what it costs is that a crash before the disk is
        fixed makes the restarted station wait for, then mark lost, episodes it had trained
        (the bank's versions still say which, so their numbers are never reused)."""
        try:
            write()
        except OSError as e:
            self._failed("ledger", e)

    def publish_status(self) -> None:
        # On disk before any status acknowledging it leaves: an acknowledged episode is never
        # asked for again, so a restarted station must know it too.
        self._keep_ledger(lambda: self.ledger.update(self.stats.episodes_trained, self.stats.episodes_lost))
        self._last_status = codec.encode(self.status())
        self.t.put(keys.station_status(self.cfg.station_id), self._last_status, keys.QOS_STATUS)
        self._last_status_wall = time.monotonic()

    # -- the loop ----------------------------------------------------------------------------
    def step(self) -> None:
        """One pass: ingest, plan if the period is due, announce what the worker trained, hand
        it a due episode, publish status if due. Never waits for training; timed (`cycles`)."""
        t0 = time.perf_counter()
        training = self.trainer.busy_since is not None
        try:
            self._step()
        finally:
            self.cycles.record(time.perf_counter() - t0, training)

    def _step(self) -> None:
        self._collect_seeding()
        self._forget_departed()
        self._ingest_statuses()
        self._ingest_reports()
        self._ingest_trajectories()
        self._plan_if_due()
        self._collect_training()
        e = self._due_episode()
        if e is not None:
            self._submit_episode(e)  # returns at once: the worker trains, this loop goes on
        if time.monotonic() - self._last_status_wall > self.cfg.status_period_s:
            self._expire_silent()
            self._expire_recovered()
            self.check_detectors()  # new releases appear as files: look on the status cadence
            self.publish_status()

    def close(self, timeout_s: float = 10.0) -> bool:
        """Stop the seeding (at its next gradient step; only whole versions are in the bank)
        and the training worker (an update in progress ends at its next minibatch and is
        stored) and the recording (its queue written, the file closed: readable); returns whether
        all ended within `timeout_s`. The transport is the caller's."""
        seeding_ended = self.seeder.stop(timeout_s)
        res = self.seeder.collect()  # ended by this stop: not announced, only said
        if res is not None:
            self._log_seeding(res)
        trained = self.trainer.stop(timeout_s)
        recorded = True
        if self.recorder is not None:
            recorded = self.recorder.close(timeout_s)
            log.info("recording closed: %s", self.recorder.stats.as_dict())
        return trained and seeding_ended and recorded

    def run(self, stop: threading.Event) -> None:
        log.info("station %s serving; bank %s%s", self.cfg.station_id, self.bank.served_versions(),
                 " (seeding the rest in the background)" if self.seeder.running else "")
        try:
            while not stop.is_set():
                try:
                    self.step()
                except Exception as e:  # the loop never dies from a message: log, count, go on
                    self._failed("loop", e)
                    stop.wait(0.05)
                stop.wait(0.002)
        finally:
            self.close()
