"""The ground station service: phase 1 (refocus) and phase 2 (refine) over Zenoh.

One loop, one thread owns all state; Zenoh threads only queue payloads into inboxes.
- Every report round (the agents' 15 s reports) is fused into the fire map, decomposed
  into activities and assigned (phase 1); assignments go to every known agent.
- Every episode's trajectory uploads are merged per (group, activity) and the policy is
  updated with PPO, exported to ONNX, stored in the bank and announced (phase 2).
- Policy blobs are served by a queryable; status is published periodically.
- With `detector_dir`, the onboard fire detector's releases are served the same way
  (`detector/{version|latest}`) and each newer valid release is announced; the directory
  is re-checked every status period, and bad releases are skipped with a warning.
Bad inbound payloads are dropped and counted per key kind and reason; nothing stops.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path


from ground_station.config import StationConfig
from ground_station.detector.releases import DetectorRelease, DetectorReleases
from ground_station.phase1.assign import LsapDistributor
from ground_station.phase1.decompose import DecomposeConfig
from ground_station.phase1.fusion import FireMap
from ground_station.phase1.planner import plan_round
from ground_station.phase2.bank import PolicyBank
from ground_station.phase2.learner import SharedLearner
from ground_station.phase2.merge import MergeStrategy
from ground_station.phase2.ppo import PPOConfig
from ground_station.phase2.seed import seed_actor
from shared import codec, keys
from shared.activities import ActivityType
from shared.clock import Clock
from shared.errors import BadMessage
from shared.groups import Group
from shared.messages import (
    Assignment,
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


@dataclass
class _Round:
    first_wall_s: float
    reporters: set[str] = field(default_factory=set)


@dataclass
class _Episode:
    first_wall_s: float
    batches: list[TrajectoryBatch] = field(default_factory=list)
    finished: set[str] = field(default_factory=set)


@dataclass
class StationStats:
    rounds_planned: int = 0
    assignments_sent: int = 0
    assignment_violations: int = 0
    violations_by_kind: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    episodes_trained: list[int] = field(default_factory=list)
    updates: list[dict] = field(default_factory=list)


class Station:
    def __init__(self, cfg: StationConfig, transport: ZenohTransport, clock: Clock) -> None:
        self.cfg = cfg
        self.t = transport
        self.clock = clock
        self.drops = codec.DropCounter()
        self.stats = StationStats()
        self.bank = PolicyBank(Path(cfg.bank_dir))
        self.bank.ensure_seeded(lambda: seed_actor(seed=cfg.seed), created_s=clock.now())
        self.learner = SharedLearner(self.bank, PPOConfig(seed=cfg.seed), MergeStrategy.parse(cfg.merge), cfg.merge_n)
        n_cells = int(round(cfg.map_size_m / cfg.map_cell_m))
        self.firemap = FireMap(cfg.map_origin_east_m, cfg.map_origin_north_m, cfg.map_cell_m, (n_cells, n_cells))
        self.distributor = LsapDistributor()
        self.decompose_cfg = DecomposeConfig()
        self.fleet: dict[str, SensorReport] = {}
        self.alive: set[str] = set()
        self.previous: dict[str, str] = {}
        self._rounds: dict[float, _Round] = {}
        self._episodes: dict[int, _Episode] = {}
        self._round_s = -1.0
        self._seq = 0
        self._alive_lock = threading.Lock()
        self._departed: set[str] = set()
        self._blob_cache: dict[tuple[str, int], bytes] = {}
        self.reports_in = transport.inbox(keys.ALL_REPORTS)
        self.traj_in = transport.inbox(keys.ALL_TRAJECTORIES)
        transport.watch_alive(keys.ALL_ALIVE, self._on_alive)
        transport.queryable(keys.ALL_POLICY_BLOBS, self._serve_policy)
        self.detectors: DetectorReleases | None = None
        self._detector_blobs: dict[int, bytes] = {}
        self._detector_lock = threading.Lock()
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

    # -- presence ----------------------------------------------------------------------------
    def _on_alive(self, key: str, alive: bool) -> None:
        aid = keys.chunk(key, keys.AGENT_ID_CHUNK)
        with self._alive_lock:
            if alive:
                self.alive.add(aid)
                self._departed.discard(aid)
            else:
                self.alive.discard(aid)
                self._departed.add(aid)

    def _forget_departed(self) -> None:
        """Agents whose liveliness token went away leave the fleet (and stop holding up rounds)."""
        with self._alive_lock:
            gone, self._departed = self._departed, set()
        for aid in gone:
            self.fleet.pop(aid, None)
            self.previous.pop(aid, None)

    def known_agents(self) -> set[str]:
        with self._alive_lock:
            alive = set(self.alive)
        return alive | set(self.fleet)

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
                elif which.isdigit():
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
        blob = self._blob_cache.get(cache_key)
        if blob is None:
            blob = codec.encode(PolicyBlob(**header(self.cfg.station_id, 0, self.clock.now()),
                                           manifest=entry.manifest, onnx=entry.onnx))
            self._blob_cache[cache_key] = blob
        return blob

    def _announce(self, manifest) -> None:
        self._seq += 1
        msg = PolicyAnnouncement(**header(self.cfg.station_id, self._seq, self.clock.now()), manifest=manifest)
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
        msg = DetectorAnnouncement(**header(self.cfg.station_id, self._seq, self.clock.now()), manifest=rel.manifest)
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
        elif which.isdigit():
            rel = self.detectors.get(int(which))
            reply_key = keys.detector_blob(int(which))
        else:
            return []
        if rel is None:
            return []
        return [(reply_key, self._detector_blob(rel))]

    def _detector_blob(self, rel: DetectorRelease) -> bytes:
        v = rel.manifest.version
        with self._detector_lock:
            blob = self._detector_blobs.get(v)
            if blob is None:
                blob = codec.encode(DetectorBlob(**header(self.cfg.station_id, 0, self.clock.now()),
                                                 manifest=rel.manifest, onnx=rel.onnx))
                self._detector_blobs[v] = blob
        return blob

    # -- ingress -----------------------------------------------------------------------------
    def _ingest_reports(self) -> None:
        for key, payload in self.reports_in.drain():
            sender = keys.chunk(key, keys.AGENT_ID_CHUNK)
            try:
                rep = codec.decode_ingress(payload, SensorReport, sender_in_key=sender)
                if rep.fire is not None:
                    self.firemap.ingest(rep.fire, rep.sent_s)
            except BadMessage as e:
                self.drops.drop("report", e.reason, e.detail)
                continue
            self.fleet[rep.agent_id] = rep
            rnd = self._rounds.setdefault(rep.sent_s, _Round(time.monotonic()))
            rnd.reporters.add(rep.agent_id)

    def _ingest_trajectories(self) -> None:
        for key, payload in self.traj_in.drain():
            sender = keys.chunk(key, keys.AGENT_ID_CHUNK)
            try:
                batch = codec.decode_ingress(payload, TrajectoryBatch, sender_in_key=sender)
            except BadMessage as e:
                self.drops.drop("trajectory", e.reason, e.detail)
                continue
            if batch.agent_id not in self.known_agents():
                self.drops.drop("trajectory", codec.UNKNOWN_AGENT, batch.agent_id)
                continue
            ep = self._episodes.setdefault(batch.episode, _Episode(time.monotonic()))
            if batch.actions.shape and batch.actions.shape[0] > 0:
                ep.batches.append(batch)
            if batch.final:
                ep.finished.add(batch.agent_id)

    # -- phase 1 -----------------------------------------------------------------------------
    def _due_round(self) -> float | None:
        if not self._rounds:
            return None
        r = min(self._rounds)
        rnd = self._rounds[r]
        complete = self.known_agents() <= rnd.reporters
        if complete or time.monotonic() - rnd.first_wall_s > self.cfg.round_timeout_s:
            return r
        return None

    def plan_round(self, round_s: float) -> None:
        self._rounds.pop(round_s, None)
        plan = plan_round(self.firemap, self.fleet, self.previous, self.distributor, round_s,
                          self.cfg.kappa, self.decompose_cfg)
        self.stats.assignment_violations += plan.violations.total
        for kind in ("capability", "coverage", "kappa", "unknown"):
            self.stats.violations_by_kind[kind] += int(getattr(plan.violations, kind))
        self.previous = plan.previous()
        for a in plan.agents:
            acts = plan.assignment.get(a.agent_id, [])
            self._seq += 1
            msg = Assignment(**header(self.cfg.station_id, self._seq, self.clock.now()),
                             agent_id=a.agent_id, round_s=round_s, activities=acts)
            self.t.put(keys.agent_assignment(a.agent_id), codec.encode(msg), keys.QOS_ASSIGNMENT)
            self.stats.assignments_sent += len(acts)
        self.stats.rounds_planned += 1
        self._round_s = round_s
        self.publish_status()

    # -- phase 2 -----------------------------------------------------------------------------
    def _due_episode(self) -> int | None:
        for e in sorted(self._episodes):
            ep = self._episodes[e]
            if self.known_agents() <= ep.finished or time.monotonic() - ep.first_wall_s > self.cfg.episode_timeout_s:
                return e
        return None

    def train_episode(self, episode: int) -> None:
        ep = self._episodes.pop(episode)
        by_key: dict[tuple[Group, ActivityType], list[TrajectoryBatch]] = defaultdict(list)
        for b in ep.batches:
            by_key[(b.group, b.activity_type)].append(b)
        for (g, a), batches in sorted(by_key.items()):
            steps = sum(b.actions.shape[0] for b in batches)
            if steps < self.cfg.min_transitions:
                log.info("episode %d %s/%s: %d transitions, too few to update", episode, g.key, a.key, steps)
                continue
            served = self.bank.served(g, a)
            result = self.learner.update(g, a, batches, episode, self.clock.now(),
                                         parent_version=served.manifest.version if served is not None else None)
            if result.skipped_total:
                for reason, n in result.skipped.items():
                    for _ in range(n):
                        self.drops.drop("trajectory", reason, f"{g.key}/{a.key}")
            if result.manifest is None:
                log.warning("episode %d %s/%s: no new version (%s)", episode, g.key, a.key, result.reason)
                continue
            self.stats.updates.append({"episode": episode, "policy": f"{g.key}/{a.key}",
                                       "version": result.manifest.version, **result.stats})
            if self.cfg.promotion == "newest":
                self.bank.promote(g, a, result.manifest.version, f"trained on episode {episode}")
                self._announce(result.manifest)
            else:  # "manual": stored as a candidate; `firefleet ground bank promote` serves it
                log.info("episode %d %s/%s: v%d stored as a candidate (promotion = manual)", episode, g.key, a.key, result.manifest.version)
            log.info("episode %d %s/%s -> v%d (%d transitions)", episode, g.key, a.key, result.manifest.version, steps)
        self.stats.episodes_trained.append(episode)
        self.publish_status()

    # -- status ------------------------------------------------------------------------------
    def agents_on_latest(self) -> int:
        latest = self.bank.served_versions()
        n = 0
        for r in self.fleet.values():
            if r.activity_type is not None and r.policy_version == latest.get(f"{r.group.key}/{r.activity_type.key}", -1):
                n += 1
        return n

    def status(self) -> StationStatus:
        self._seq += 1
        return StationStatus(
            **header(self.cfg.station_id, self._seq, self.clock.now()),
            station_id=self.cfg.station_id,
            round_s=self._round_s,
            known_agents=len(self.known_agents()),
            episodes_trained=list(self.stats.episodes_trained),
            policy_versions=self.bank.served_versions(),
            drops=self.drops.snapshot(),
            assignments_sent=self.stats.assignments_sent,
            assignment_violations=self.stats.assignment_violations,
            agents_on_latest_policy=self.agents_on_latest(),
        )

    def publish_status(self) -> None:
        self._last_status = codec.encode(self.status())
        self.t.put(keys.station_status(self.cfg.station_id), self._last_status, keys.QOS_STATUS)
        self._last_status_wall = time.monotonic()

    # -- the loop ----------------------------------------------------------------------------
    def step(self) -> None:
        """One pass: ingest, plan a due round, train a due episode, publish status if due."""
        self._forget_departed()
        self._ingest_reports()
        self._ingest_trajectories()
        r = self._due_round()
        if r is not None:
            self.plan_round(r)
        e = self._due_episode()
        if e is not None:
            self.train_episode(e)
        if time.monotonic() - self._last_status_wall > self.cfg.status_period_s:
            self.check_detectors()  # new releases appear as files: look on the status cadence
            self.publish_status()

    def run(self, stop: threading.Event) -> None:
        log.info("station %s serving; bank %s", self.cfg.station_id, self.bank.served_versions())
        while not stop.is_set():
            self.step()
            stop.wait(0.002)
