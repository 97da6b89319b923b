"""The training worker in a process of its own (`train_process = true` in the station's config).

Same seam as `phase2.worker.TrainingWorker` (submit / has_room / collect / in_flight /
busy_since / stop / alive), so the station's loop does not know which one it has. Inside the
spawned process the unchanged thread worker runs the unchanged learner on its own instance of
the bank (the bank's file lock serialises it with the station's writes: phase2.bank); episodes
go in and outcomes come back through two `multiprocessing` queues (pickled).

Why: a 3000-drone fleet keeps the trainer busy ~90 % of the time (a PPO update per episode of
each line), and a trainer thread shares the loop's GIL, so every report round's ingest and
plan waits behind Adam steps (docs/benchmarks.md, "Swarm"). A process gives the loop its own
interpreter. The cost: ~3 s of interpreter and torch start-up once, in the background (spawned:
Zenoh's Rust threads do not survive a fork; the first episode waits in the queue meanwhile),
and each episode pickled across (~0.1 s for 3000 drones).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import queue
from pathlib import Path

from ground_station.config import StationConfig
from ground_station.phase2.bank import PolicyBank
from ground_station.phase2.budget import UpdateBudget
from ground_station.phase2.learner import SharedLearner
from ground_station.phase2.merge import MergeStrategy
from ground_station.phase2.ppo import PPOConfig
from ground_station.phase2.worker import EpisodeOutcome, TrainingJob, TrainingWorker, drain_outcomes

log = logging.getLogger(__name__)

POLL_S = 0.02
"""How often the training process hands finished outcomes back while it waits for jobs."""

_RELEASE = "release"
"""Put after each job: multiprocessing.Queue's feeder thread keeps the last item it sent (the
pickled episode, 20-30 MiB at 3000 agents) referenced until the next item comes, so the station
held one episode's pickle from one episode to the next (seen with tracemalloc in the soak, issue
10 item 7); this few-byte item takes its place at once. The training process skips it."""


def station_learner(cfg: StationConfig, bank: PolicyBank) -> SharedLearner:
    """The station's learner for `cfg` (one definition for the thread and the process worker)."""
    return SharedLearner(bank, PPOConfig(seed=cfg.seed, max_minibatches=cfg.update_max_minibatches),
                         MergeStrategy.parse(cfg.merge), cfg.merge_n,
                         budget=UpdateBudget(cfg.update_max_transitions, cfg.update_max_seconds),
                         once_per_episode=True)


def _portable(outcome: EpisodeOutcome) -> EpisodeOutcome:
    """An outcome whose error survives pickling (an exception type the parent cannot rebuild
    would otherwise lose the whole outcome)."""
    if outcome.error is not None:
        outcome.error = RuntimeError(f"{type(outcome.error).__name__}: {outcome.error}")
    return outcome


def _train_main(cfg: StationConfig, jobs, outcomes, busy) -> None:
    """The training process: the thread worker over this process's own bank instance."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s train-process %(name)s: %(message)s")
    bank = PolicyBank(Path(cfg.bank_dir))
    worker = TrainingWorker(station_learner(cfg, bank), bank, cfg.promotion, cfg.train_queue_max, cfg.train_threads,
                            release_heap=True)
    worker.start()
    waiting: list[TrainingJob] = []  # taken from the pipe, not yet in the thread worker's queue
    stopping = False
    while not stopping:  # episodes still queued at a stop are not trained (as with the thread worker)
        try:
            job = jobs.get(timeout=POLL_S)
        except queue.Empty:
            job = False
        if job is None:
            stopping = True
        elif job is not False and job != _RELEASE:
            waiting.append(job)
        while waiting and worker.submit(waiting[0]):
            waiting.pop(0)
        for outcome in worker.collect():
            outcomes.put(_portable(outcome))
        busy.value = worker.busy_since or 0.0
    worker.stop()
    for outcome in worker.collect():
        outcomes.put(_portable(outcome))


class ProcessTrainingWorker:
    """`TrainingWorker`'s interface; the learner in a spawned process (module docstring)."""

    def __init__(self, cfg: StationConfig) -> None:
        self.cfg = cfg
        self._ctx = mp.get_context("spawn")
        self._jobs = self._ctx.Queue()
        self._outcomes = self._ctx.Queue()
        self._busy = self._ctx.Value("d", 0.0, lock=False)
        self._proc: mp.process.BaseProcess | None = None
        self._stopped = False
        self.in_flight: set[int] = set()
        """Episodes submitted and not yet collected. Loop thread only."""

    def start(self) -> None:
        if self._proc is None:
            self._proc = self._ctx.Process(target=_train_main, args=(self.cfg, self._jobs, self._outcomes, self._busy),
                                           name="phase2-training", daemon=True)
            self._proc.start()

    @property
    def busy_since(self) -> float | None:
        """`time.monotonic()` (system-wide on Linux) when the running update started; None when idle."""
        return self._busy.value or None

    def submit(self, job: TrainingJob) -> bool:
        """Queue an episode; False at once when `train_queue_max` episodes wait or it is stopped."""
        if not self.has_room() or job.episode in self.in_flight:
            return False
        self.start()
        self._jobs.put(job)
        self._jobs.put(_RELEASE)
        self.in_flight.add(job.episode)
        return True

    def has_room(self) -> bool:
        # the thread worker's queue holds train_queue_max episodes beside the one training
        return not self._stopped and len(self.in_flight) <= self.cfg.train_queue_max

    def collect(self) -> list[EpisodeOutcome]:
        return drain_outcomes(self._outcomes, self.in_flight)

    def stop(self, timeout_s: float = 10.0) -> bool:
        """Stop taking episodes; the process ends its running update at its next minibatch."""
        self._stopped = True
        if self._proc is None:
            return True
        self._jobs.put(None)
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            log.warning("training process did not stop within %.1f s; killed", timeout_s)
            self._proc.kill()
            self._proc.join(5)
            return False
        return True

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()
