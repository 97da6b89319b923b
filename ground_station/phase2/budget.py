"""The per-update budget of a shared-learning update: how much data and how much time.

Two limits, both checked here so PPO, A2C and DQN share one implementation:

- `trim_oldest`: at most `max_transitions` per update. The newest transitions are kept and
  the oldest dropped (a segment that crosses the cap keeps its last steps). Newest, because
  the drones' latest experience was recorded under the policy closest to the one being
  trained, so its importance ratios are the least stale; whole agents are not dropped, so
  the merge still ranks every agent that reported late in the episode.
- `Deadline`: at most `max_seconds` of gradient steps. The update loops call its
  `expired()` between minibatches (never before the first one, so every update moves the
  policy) and stop their epochs early; what was done is still a valid version. The
  deadline bounds the gradient steps only: export, ONNX verification and the bank write
  come after it (a few hundred milliseconds for the 2x128 networks).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from ground_station.phase2.ppo import Segment

ShouldStop = Callable[[], bool]
"""What the update loops ask between minibatches: stop now?"""


@dataclass(frozen=True)
class UpdateBudget:
    max_transitions: int | None = None
    """Most transitions one update learns from (None: no cap)."""
    max_seconds: float | None = None
    """Most wall seconds of gradient steps in one update (None: no limit)."""

    def __post_init__(self) -> None:
        if self.max_transitions is not None and self.max_transitions < 1:
            raise ValueError(f"max_transitions must be >= 1, got {self.max_transitions}")
        if self.max_seconds is not None and not (math.isfinite(self.max_seconds) and self.max_seconds > 0):
            raise ValueError(f"max_seconds must be a finite number > 0, got {self.max_seconds}")


class Deadline:
    """`max_seconds` from construction (None: never), optionally also when `also()` says so
    (the training worker passes its stop event, so a shutdown ends an update at the next
    minibatch). `expired()` is what the update loops call."""

    def __init__(self, max_seconds: float | None, also: ShouldStop | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._end = None if max_seconds is None else clock() + max_seconds
        self._also = also
        self.hit = False
        """Whether `expired()` ever returned True (the update was cut short)."""

    def expired(self) -> bool:
        if (self._end is not None and self._clock() >= self._end) or (self._also is not None and self._also()):
            self.hit = True
        return self.hit


def trim_oldest(segments: Sequence[Segment], order: Sequence[float], max_transitions: int | None
                ) -> tuple[list[Segment], list[int], int]:
    """Keep the newest `max_transitions` transitions of `segments`.

    `order[i]` ranks segment i by recording time (larger is newer). Returns (kept segments
    in their original order, the indices they came from, transitions dropped). A segment
    that crosses the cap keeps its last steps: still a valid segment (its observations stay
    one longer than its actions, and a terminated one still ends the episode).
    """
    if max_transitions is None or sum(s.steps for s in segments) <= max_transitions:
        return list(segments), list(range(len(segments))), 0
    left = max_transitions
    keep: dict[int, Segment] = {}
    for i in sorted(range(len(segments)), key=lambda i: order[i], reverse=True):
        seg = segments[i]
        if left <= 0:
            break
        if seg.steps <= left:
            keep[i] = seg
        else:
            t = left
            keep[i] = dataclasses.replace(seg, obs=seg.obs[-(t + 1):], actions=seg.actions[-t:],
                                          logp=seg.logp[-t:], rewards=seg.rewards[-t:],
                                          state=None if seg.state is None else seg.state[-(t + 1):])
        left -= keep[i].steps
    idx = sorted(keep)
    dropped = sum(s.steps for s in segments) - sum(keep[i].steps for i in idx)
    return [keep[i] for i in idx], idx, dropped
