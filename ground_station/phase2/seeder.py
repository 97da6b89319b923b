"""Seeding a fresh policy bank beside the station's loop, so the station serves at once.

A bank without versions needs its seed policies (`phase2.seed`, cached by
`phase2.seed_cache`). Trained, that is tens of seconds to minutes; a station that waited
for it before declaring its liveliness token would leave agents that boot meanwhile without
a station, and they fail safe (HOLD, then RTL). So the station starts its loop, presence
and status at once and the `BankSeeder` thread fills the bank. Until a line's seed is
announced, agents assigned to it hover (`AgentRuntime.decide`: no policy, no motion) and the
status lists no version for it; the station's loop trains no episode until seeding ends.

Who owns what: the seeder thread calls `PolicyBank.ensure_seeded` (thread-safe; the bank's
lock is not held while the actor trains) and hands the new manifests back through `collect`,
which the loop drains and announces (signed as every announcement is). `stop` ends the
behaviour cloning at its next gradient step and joins: a station told to stop exits in
seconds and leaves only whole versions in the bank.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from ground_station.phase2.bank import PolicyBank
from ground_station.phase2.export import VerifiedExport
from ground_station.phase2.nets import Actor
from ground_station.phase2.seed import SeedingStopped
from shared.messages import PolicyManifest

log = logging.getLogger(__name__)


@dataclass
class SeedingResult:
    manifests: dict[str, PolicyManifest] = field(default_factory=dict)
    seconds: float = 0.0
    stopped: bool = False
    error: Exception | None = None


class BankSeeder:
    """Runs `bank.ensure_seeded(seed_fn)` once, on its own thread (`start`) or on the caller's (`run_now`).

    `seed_fn(should_stop)` returns the seed actor (or a verified export) and raises
    SeedingStopped when `should_stop()` turns True."""

    def __init__(self, bank: PolicyBank, seed_fn: Callable[[Callable[[], bool]], Actor | VerifiedExport],
                 created_s: float, torch_threads: int | None = None) -> None:
        self.bank = bank
        self.seed_fn = seed_fn
        self.created_s = created_s
        self.torch_threads = torch_threads
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._result: SeedingResult | None = None
        self._collected = False

    @property
    def running(self) -> bool:
        """Started and not finished yet (the bank may still lack some lines)."""
        return self._thread is not None and not self._done.is_set()

    def start(self) -> None:
        if self._thread is None:
            # daemon: a seeder that overstays `stop`'s timeout must not keep the process alive
            self._thread = threading.Thread(target=self._run, name="bank-seeding", daemon=True)
            self._thread.start()

    def run_now(self) -> SeedingResult:
        """Seed on the caller's thread (in-process hosts that need a seeded bank before they start)."""
        self._run()
        assert self._result is not None
        return self._result

    def _run(self) -> None:
        t0 = time.monotonic()
        result = SeedingResult()
        try:
            if self.torch_threads is not None:
                import torch

                torch.set_num_threads(self.torch_threads)  # process-wide; the training worker sets the same
            result.manifests = self.bank.ensure_seeded(lambda: self.seed_fn(self._stop.is_set), self.created_s,
                                                       should_stop=self._stop.is_set)
            result.stopped = self._stop.is_set()
        except SeedingStopped:
            result.stopped = True
        except Exception as e:  # handed to the loop, which logs and counts it
            result.error = e
        result.seconds = time.monotonic() - t0
        self._result = result
        self._done.set()

    def collect(self) -> SeedingResult | None:
        """The result, once, when seeding has finished (loop thread)."""
        if self._collected or not self._done.is_set():
            return None
        self._collected = True
        return self._result

    def stop(self, timeout_s: float = 10.0) -> bool:
        """End seeding at the next gradient step (or between lines) and join; whether it ended in time."""
        self._stop.set()
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()
