"""The training worker: phase-2 updates run beside the station's loop, never on it.

The station's loop (one thread) ingests reports, plans rounds and owns all station state
and every Zenoh put. When an episode is complete it groups the episode's batches by
(group, activity) into a `TrainingJob` and hands it to `TrainingWorker.submit` (a bounded
queue; a full queue returns False at once and the loop keeps the episode open). The worker
thread runs `SharedLearner.update` per (group, activity), stores each version in the bank
and, with promotion "newest", promotes it; it hands an `EpisodeOutcome` back through a
second queue that the loop drains every step (`TrainingWorker.collect`) to announce the
new versions, count skips and failures and publish `episodes_trained`.

Who owns what, and why:
- worker thread: the `SharedLearner` (torch state, one update at a time) and the bank
  writes of a version, `PolicyBank.add` then `promote`. `PolicyBank` is thread-safe (an
  RLock around its reads and writes, atomic file writes, versions immutable once their
  manifest exists), so the loop's and the Zenoh queryables' reads stay consistent. The
  promotion is done here rather than on the loop so that the next queued episode, which
  the worker may start before the loop has drained this one's outcome, refines the
  version just made and not the one before it (else one episode's learning would be lost).
- loop thread: everything else: the announcements, status and every other Zenoh put,
  the signer's sequence numbers, `StationStats`, the open and in-training episodes.
- The two share only the two queues and the bank.

Thread, not process (measured with benchmarks/bench_training_loop.py, docs/benchmarks.md
"Training beside the loop"): on the loaded 2-core VM, 300 agents' report rounds while the
worker thread ran update after update were planned 141 ms (median; 198 ms max) after their
last report, against 129 ms (172 ms) with no training and 108 ms (221 ms) with the same
updates in a separate process; run to run these move by as much as they differ. torch
releases the GIL inside its kernels and the Python between minibatches is short, so the
loop is slowed by tens of milliseconds, not blocked. A process would shield the loop from
the GIL entirely, but it costs 2.5-3.6 s of interpreter and torch start-up (spawned: the
Zenoh session's Rust threads do not survive a fork), the episodes pickled across, and the
bank's in-process lock would have to become a file lock (promotion on one side, new
versions on the other, `firefleet ground bank` as a third writer). The seam is
`TrainingWorker`: a process behind the same submit/collect/stop changes nothing in the
station. At 300 agents the thread is the better trade; at 3000 the trainer is busy ~90 % of
the time and the loop's plans wait behind it, so `train_process = true` runs this same worker
inside a spawned process (`phase2.worker_process.ProcessTrainingWorker`; the bank's lock is now
also a file lock, phase2.bank).

torch's intra-op thread count is process-wide: `train_threads` sets it when the worker
starts (1 leaves the second core to the loop, which plans with numpy/scipy).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field

from ground_station.phase2.bank import PolicyBank
from ground_station.phase2.learner import SharedLearner, UpdateResult
from shared.activities import ActivityType
from shared.groups import Group
from shared.heap import release_free_heap
from shared.messages import TrajectoryBatch

log = logging.getLogger(__name__)

PROMOTIONS = ("newest", "manual", "staged")
"""Only "newest" promotes here; "manual" and "staged" leave new versions to the operator / the loop."""


@dataclass(frozen=True)
class TrainingJob:
    """One finished episode: the batches to learn from, grouped by (group, activity)."""

    episode: int
    groups: list[tuple[Group, ActivityType, list[TrajectoryBatch]]]
    now_s: float
    """The station clock when the episode was handed over (the versions' `created_s`)."""


@dataclass
class PolicyUpdate:
    """One (group, activity) of an episode, as the worker left it."""

    group: Group
    activity: ActivityType
    result: UpdateResult
    transitions: int
    promoted: bool
    seconds: float


@dataclass
class EpisodeOutcome:
    episode: int
    updates: list[PolicyUpdate] = field(default_factory=list)
    """The updates done, in order; with `error`, those before the one that raised."""
    error: Exception | None = None
    seconds: float = 0.0


def warm_imports() -> None:
    """Import what the first update would otherwise import lazily: torch._dynamo (the first
    torch.optim optimizer imports it) and onnx (the first ONNX export). 1-2 s on an idle 2-core
    machine, 3-7 s loaded (docs/benchmarks.md, "Swarm"), paid once per process: on the worker's
    thread as the station starts rather than while a swarm waits for its first training."""
    import onnx  # noqa: F401
    import torch._dynamo  # noqa: F401


def drain_outcomes(outcomes, in_flight: set[int]) -> list[EpisodeOutcome]:
    """Every outcome queued now (a `queue` or `multiprocessing` queue), each episode taken out of
    `in_flight`."""
    out: list[EpisodeOutcome] = []
    while True:
        try:
            o = outcomes.get_nowait()
        except queue.Empty:
            return out
        in_flight.discard(o.episode)
        out.append(o)


class TrainingWorker:
    """Runs `SharedLearner.update` for queued episodes on its own thread."""

    def __init__(self, learner: SharedLearner, bank: PolicyBank, promotion: str = "newest",
                 queue_max: int = 4, torch_threads: int | None = 1, release_heap: bool = False) -> None:
        if promotion not in PROMOTIONS:
            raise ValueError(f"promotion must be one of {PROMOTIONS}, got {promotion!r}")
        if queue_max < 1:
            raise ValueError(f"queue_max must be >= 1, got {queue_max}")
        self.learner = learner
        self.bank = bank
        self.promotion = promotion
        self.torch_threads = torch_threads
        self.release_heap = release_heap
        """Give the freed heap back after each episode (`shared.heap`): for a process that only
        trains; a thread beside the station's loop would trim the heap the loop allocates from."""
        self._jobs: queue.Queue[TrainingJob | None] = queue.Queue(maxsize=queue_max)
        self._outcomes: queue.SimpleQueue[EpisodeOutcome] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.in_flight: set[int] = set()
        """Episodes submitted and not yet collected. Loop thread only."""
        self.busy_since: float | None = None
        """`time.monotonic()` when the current episode started training, None when idle (read-only outside the worker)."""

    # -- loop thread ---------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            # daemon: a worker that overstays `stop`'s timeout must not keep the process alive
            self._thread = threading.Thread(target=self._run, name="phase2-training", daemon=True)
            self._thread.start()

    def submit(self, job: TrainingJob) -> bool:
        """Queue an episode; False (at once, nothing queued) when the queue is full or stopped."""
        if self._stop.is_set() or job.episode in self.in_flight:
            return False
        self.start()
        try:
            self._jobs.put_nowait(job)
        except queue.Full:
            return False
        self.in_flight.add(job.episode)
        return True

    def has_room(self) -> bool:
        """Whether `submit` would queue an episode now (so the caller need not build one)."""
        return not self._stop.is_set() and not self._jobs.full()

    def collect(self) -> list[EpisodeOutcome]:
        """The outcomes finished since the last call, in the order the episodes were submitted."""
        return drain_outcomes(self._outcomes, self.in_flight)

    def stop(self, timeout_s: float = 10.0) -> bool:
        """Stop taking episodes, end a running update at its next minibatch, join.

        Episodes still queued are not trained (their trajectories are gone with the process;
        the swarm's training wait times out as it would for a station that went away). An
        update cut short by the stop is stored like one cut by its time budget. Returns
        whether the thread ended within `timeout_s`."""
        self._stop.set()
        try:
            self._jobs.put_nowait(None)  # wake a worker waiting for a job
        except queue.Full:
            pass  # it is busy; it checks the stop event before taking the next job
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("training worker did not stop within %.1f s; left behind (daemon thread)", timeout_s)
            return False
        return True

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- worker thread ---------------------------------------------------------------------
    def _run(self) -> None:
        if self.torch_threads is not None:
            import torch

            torch.set_num_threads(self.torch_threads)
        if not self._stop.is_set():
            try:
                warm_imports()
            except ImportError as e:  # the update that needs it fails as it would have, and says why
                log.warning("training worker: could not pre-import %s", e.name)
        while not self._stop.is_set():
            job = self._jobs.get()
            if job is None or self._stop.is_set():
                break
            self.busy_since = time.monotonic()
            try:
                self._outcomes.put(self._train(job))
            finally:
                self.busy_since = None
            job = None  # the episode's batches are garbage now: give their pages back (shared.heap)
            if self.release_heap:
                release_free_heap("training process")

    def _train(self, job: TrainingJob) -> EpisodeOutcome:
        t0 = time.monotonic()
        outcome = EpisodeOutcome(job.episode)
        try:
            for g, a, batches in job.groups:
                if self._stop.is_set():
                    break
                t1 = time.monotonic()
                served = self.bank.served(g, a)
                result = self.learner.update(g, a, batches, job.episode, job.now_s,
                                           parent_version=served.manifest.version if served is not None else None,
                                           should_stop=self._stop.is_set)
                promoted = False
                if result.manifest is not None and self.promotion == "newest":
                    self.bank.promote(g, a, result.manifest.version, f"trained on episode {job.episode}")
                    promoted = True
                outcome.updates.append(PolicyUpdate(g, a, result, sum(b.actions.shape[0] for b in batches),
                                                    promoted, time.monotonic() - t1))
        except Exception as e:  # noqa: BLE001 -- one bad update must not end the worker; the loop counts it
            outcome.error = e
        outcome.seconds = time.monotonic() - t0
        return outcome
