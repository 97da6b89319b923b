"""The centralised critic's agent-specific global state, computed from the simulator's fire.

Why: a critic of the drone's own observation (a 5 x 5 intensity patch, wind, water, target)
explains at most 0.39 of the return variance of a fire it has not seen
(experiments/critic_probe.py): what decides a drone's next minutes of threat credit is the
threat around it and ahead of it, the refill trip and the other drones competing for the same
cells, none of which the observation carries. MAPPO's answer is a value function of the
global state, used only in training (Yu et al. 2022); the world, being the simulator, can
give it. Layout and scaling: `shared.critic_state`.

One call per decision step for all agents: the threat raster once (vectorised over burning
cells), then patches and block sums by fancy indexing into a padded raster and its
integral image, so the cost is O(cells + agents), not O(agents^2).
"""

from __future__ import annotations

import numpy as np

from shared.critic_state import (NEAR_CELLS, STATE_DIM, STATE_LAYOUT, TARGET_BLOCK_CELLS, TARGET_BLOCKS, WIDE_BLOCK_CELLS,
                                 WIDE_BLOCKS)
from sim.fire.model import FireModel
from sim.threat_reward import HORIZON_S, threat_grid

_PAD = max(NEAR_CELLS // 2, (WIDE_BLOCKS * WIDE_BLOCK_CELLS) // 2, (TARGET_BLOCKS * TARGET_BLOCK_CELLS) // 2) + 1


def _block_sums(integral: np.ndarray, rows: np.ndarray, cols: np.ndarray, blocks: int, cells: int) -> np.ndarray:
    """(N, blocks*blocks) sums of `cells` x `cells` blocks tiling a square centred on (rows, cols)
    of the padded raster whose integral image (one leading zero row/col) is `integral`."""
    half = (blocks * cells) // 2
    k = np.arange(blocks) * cells - half
    r0 = rows[:, None, None] + k[None, :, None]
    c0 = cols[:, None, None] + k[None, None, :]
    r1, c1 = r0 + cells, c0 + cells
    s = integral[r1, c1] - integral[r0, c1] - integral[r1, c0] + integral[r0, c0]
    return s.reshape(len(rows), blocks * blocks)


class CriticState:
    """Callable hook for `edge_agent.runtime.RuntimeConfig.state_fn`: float32[N, STATE_DIM]."""

    def __init__(self, fire: FireModel, horizon_s: float = HORIZON_S) -> None:
        self.fire = fire
        self.horizon_s = horizon_s

    def compute(self, pos_en_m: np.ndarray, home_en_m: np.ndarray, target_en_m: np.ndarray) -> np.ndarray:
        fire = self.fire
        n = pos_en_m.shape[0]
        out = np.zeros((n, STATE_DIM), np.float32)
        if n == 0:
            return out
        h, w = fire.shape
        threat = threat_grid(fire, self.horizon_s)
        padded = np.pad(threat, _PAD)
        integral = np.zeros((h + 2 * _PAD + 1, w + 2 * _PAD + 1))
        integral[1:, 1:] = padded.cumsum(0).cumsum(1)
        # Off-raster positions see the raster's edge (clipped), as the fire sensor does.
        r, c = fire.cells_of(pos_en_m)
        r, c = np.clip(r, 0, h - 1) + _PAD, np.clip(c, 0, w - 1) + _PAD
        tr, tc = fire.cells_of(target_en_m)
        tr, tc = np.clip(tr, 0, h - 1) + _PAD, np.clip(tc, 0, w - 1) + _PAD
        sl = STATE_LAYOUT.slices
        d = np.arange(NEAR_CELLS) - NEAR_CELLS // 2
        near = padded[r[:, None, None] + d[None, :, None], c[:, None, None] + d[None, None, :]]
        out[:, sl["threat_near"]] = np.log1p(near.reshape(n, -1))
        # An integral image's differences can round to -1e-15 on empty blocks: a threat is never negative.
        out[:, sl["threat_wide"]] = np.log1p(np.maximum(_block_sums(integral, r, c, WIDE_BLOCKS, WIDE_BLOCK_CELLS), 0.0))
        out[:, sl["threat_target"]] = np.log1p(np.maximum(_block_sums(integral, tr, tc, TARGET_BLOCKS, TARGET_BLOCK_CELLS), 0.0))
        out[:, sl["home_dist"]] = (np.linalg.norm(pos_en_m - home_en_m, axis=1) / 1000.0)[:, None]
        # Drones per cell, then per 3 x 3 window, both without the drone itself.
        counts = np.zeros(padded.shape)
        np.add.at(counts, (r, c), 1.0)
        ci = np.zeros((counts.shape[0] + 1, counts.shape[1] + 1))
        ci[1:, 1:] = counts.cumsum(0).cumsum(1)
        around = _block_sums(ci, r, c, 1, 3)[:, 0]
        out[:, sl["crowd"]] = np.stack([counts[r, c] - 1.0, around - 1.0], axis=1) / 10.0
        out[:, sl["fire"]] = [np.log1p(threat.sum()), float(fire.burning().sum()) / 1000.0]
        return out

    def __call__(self, rt) -> np.ndarray:  # rt: edge_agent.runtime.AgentRuntime
        v = rt.vehicles
        return self.compute(np.asarray(v.pos_en, np.float64), np.asarray(v.home_en, np.float64), np.asarray(rt.target_en, np.float64))


__all__ = ["CriticState"]
