"""How long the station loop's steps take, kept apart for steps taken while an update trains.

`Station.step` records every step's duration here: a bounded window of the most recent
(`window` per kind) for percentiles, a running maximum since the last `take_max` (what each
status reports as `cycle_max_ms`). A benchmark reads `summary()`; nothing here waits or locks
(loop thread only).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np


@dataclass
class CycleStats:
    window: int = 20_000
    idle: deque[float] = field(init=False)
    training: deque[float] = field(init=False)
    """Durations in seconds of recent steps taken with no update running / while one ran."""
    _max_s: float = 0.0

    def __post_init__(self) -> None:
        self.idle = deque(maxlen=self.window)
        self.training = deque(maxlen=self.window)

    def record(self, seconds: float, training: bool) -> None:
        (self.training if training else self.idle).append(seconds)
        self._max_s = max(self._max_s, seconds)

    def take_max(self) -> float:
        """The longest step since the previous call, seconds; resets it."""
        m, self._max_s = self._max_s, 0.0
        return m

    def reset(self) -> None:
        self.idle.clear()
        self.training.clear()
        self._max_s = 0.0

    @staticmethod
    def _summary(xs: deque[float]) -> dict[str, float]:
        if not xs:
            return {"steps": 0}
        a = np.asarray(xs) * 1000.0
        return {"steps": len(a), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
                "max_ms": float(a.max()), "mean_ms": float(a.mean())}

    def summary(self) -> dict[str, dict[str, float]]:
        """Per kind ("idle", "training"): steps, p50/p99/max/mean milliseconds of the window."""
        return {"idle": self._summary(self.idle), "training": self._summary(self.training)}
