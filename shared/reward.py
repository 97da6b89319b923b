"""The paper's reward: R = alpha * min(dI/I, k1) + beta * min(dA/A, k2).

dI and dA are the *reductions* of fire intensity and burning area (positive when the fire
shrinks) over one decision step, in a set of cells the drone observed at both steps:

- region "view" (the first build): every such cell. Most of what happens there is the fire's
  own dynamics, not the drone's doing: cells burn out (reward) and ignite (penalty) whatever
  it does, so the return is dominated by where the drone looks, the critic cannot predict it
  (explained variance 0.0-0.3 measured), and fleeing the growing front pays.
- region "sprayed": the cells on the drone's path during a step in which it sprayed (zero
  otherwise) -- the cells its water reached. The formula is unchanged; only the credit is
  the drone's own. The paper caps the ratios
from above only; a growing fire in a cell that was nearly out would make the ratio
unbounded below, so we also floor each ratio at `-floor` (default 1, i.e. "the fire
doubled"), which keeps PPO's value targets finite. Set floor=inf for the paper's form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


REGIONS = ("view", "sprayed")


@dataclass(frozen=True)
class RewardConfig:
    alpha: float = 2500.0
    beta: float = 3500.0
    k1: float = 0.02
    k2: float = 0.02
    floor: float = 1.0
    region: str = "view"
    """Cells the ratios are computed over: "view" or "sprayed" (see the module docstring)."""

    def __post_init__(self) -> None:
        if self.region not in REGIONS:
            raise ValueError(f"reward region must be one of {REGIONS}, got {self.region!r}")


DEFAULT_REWARD = RewardConfig()


def reward(
    intensity_before: np.ndarray,
    intensity_after: np.ndarray,
    area_before: np.ndarray,
    area_after: np.ndarray,
    cfg: RewardConfig = DEFAULT_REWARD,
) -> np.ndarray:
    """Per-agent reward float32[N]; zero where nothing was burning before."""
    i0 = np.asarray(intensity_before, dtype=np.float64)
    a0 = np.asarray(area_before, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ri = np.where(i0 > 0, (i0 - intensity_after) / i0, 0.0)
        ra = np.where(a0 > 0, (a0 - area_after) / a0, 0.0)
    ri = np.clip(ri, -cfg.floor, cfg.k1)
    ra = np.clip(ra, -cfg.floor, cfg.k2)
    return (cfg.alpha * ri + cfg.beta * ra).astype(np.float32)
