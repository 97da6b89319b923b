"""Injected time. Nothing in the agent, shared or sim reads the wall clock directly."""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Seconds on this clock's timeline (monotonic)."""

    def sleep(self, seconds: float) -> None:
        """Block until `now()` has advanced by `seconds`."""


class WallClock:
    """Real time (a drone in the air, a ground station in the field)."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class ScaledClock:
    """Wall time sped up `scale` times, for a vehicle emulator run with the same speed_scale:
    now() and sleep() agree, so every duration (decision period, ArduPilot's setpoint timeout)
    means the same to the agent and to the emulated vehicle."""

    def __init__(self, scale: float) -> None:
        if not scale > 0:
            raise ValueError(f"a clock's scale must be > 0, got {scale}")
        self.scale = scale
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.scale

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds / self.scale)


class ManualClock:
    """Simulated time advanced by its owner (the swarm host steps it)."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now = start_s
        self._cond = threading.Condition()

    def now(self) -> float:
        return self._now

    def advance(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError("a clock cannot go backwards")
        with self._cond:
            self._now += seconds
            self._cond.notify_all()

    def set(self, t_s: float) -> None:
        self.advance(t_s - self._now)

    def sleep(self, seconds: float) -> None:
        target = self._now + seconds
        with self._cond:
            while self._now < target:
                self._cond.wait(timeout=1.0)
