"""The activity-level team reward: the paper's formula over the fire of each agent's activity.

R = alpha * min(dI/I, k1) + beta * min(dA/A, k2) (shared.reward), where I and A are the fused
fire intensity and burning area inside the activity's region -- a square of side
2 * max(radius, `min_half_m`) around its target -- on the *station's fused fire map*, between
one decision step and the next. Every agent on the activity gets it, wherever it flies, so
fleeing the fire no longer pays, and the burn-out or ignition of cells a drone merely
watches is shared by everyone sent there instead of decided by where one drone looks.

It uses only what the station knows (its fused map, the assignment), so the station could
relabel uploaded trajectories with it; in-process it is plugged into `RuntimeConfig.reward_fn`.
The fused map changes at report rounds, so the reward is non-zero on the step after each round.
"""

from __future__ import annotations

import numpy as np

from edge_agent.runtime import AgentRuntime
from edge_agent.sensors import SensedFire
from ground_station.phase1.fusion import FireMap
from shared.reward import RewardConfig, reward


class TeamReward:
    def __init__(self, firemap: FireMap, cfg: RewardConfig = RewardConfig(), min_half_m: float = 90.0,
                 burning: float = 0.05) -> None:
        self.map = firemap
        self.cfg = cfg
        self.min_half_m = min_half_m
        self.burning = burning
        self._prev: tuple[np.ndarray, np.ndarray, list] | None = None

    def _region_sums(self, rt: AgentRuntime) -> tuple[np.ndarray, np.ndarray]:
        """(intensity sum, burning cells) in each agent's activity region, via integral images."""
        inten = self.map.intensity.astype(np.float64)
        burn = (inten >= self.burning).astype(np.float64)
        ii = np.pad(inten.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
        ib = np.pad(burn.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
        half = np.maximum(rt.activity_radius, self.min_half_m)
        h, w = inten.shape
        r0, c0 = self.map.cell_of(rt.target_en[:, 0] - half, rt.target_en[:, 1] - half)
        r1, c1 = self.map.cell_of(rt.target_en[:, 0] + half, rt.target_en[:, 1] + half)
        r0, r1 = np.clip(r0, 0, h), np.clip(r1 + 1, 0, h)
        c0, c1 = np.clip(c0, 0, w), np.clip(c1 + 1, 0, w)

        def box(t: np.ndarray) -> np.ndarray:
            return t[r1, c1] - t[r0, c1] - t[r1, c0] + t[r0, c0]

        return box(ii), box(ib)

    def __call__(self, rt: AgentRuntime, prev: SensedFire | None, cur: SensedFire) -> np.ndarray:
        i_now, a_now = self._region_sums(rt)
        acts = list(rt.activity_id)
        out = np.zeros(rt.n, np.float32)
        if self._prev is not None:
            i0, a0, acts0 = self._prev
            same = np.array([a is not None and a == b for a, b in zip(acts, acts0)]) & rt.has_activity
            r = reward(i0, i_now, a0, a_now, self.cfg)
            out = np.where(same, r, 0.0).astype(np.float32)
        self._prev = (i_now, a_now, acts)
        return out
