"""A per-drone difference reward for training in simulation: the fire threat a drone's own
water removed.

Why: with a reward shared by every drone on an activity (`team_reward`), one drone's choice
moves the shared number by a fraction of the noise the other drones and the fire add, so the
policy gradient learns slowly and then drifts (docs/results.md). The multi-agent literature's
answer is a *difference reward* D_i = G(z) - G(z without i) (Wolpert & Tumer 2001; Agogino &
Tumer 2004): what the team's outcome owes to agent i alone. Here G is the fire's future
growth, and the fire without drone i's water differs, to first order, only on the cells its
water hit: they keep the intensity dI the water took, and burn on, igniting their receptive
neighbours at the model's own spread hazard. So

    D_i ~= sum over the cells c drone i wetted of  share_i(c) * dI_c * (1 + H * S_c)

where share_i(c) is its part of the litres on c in that fire step, S_c the ignition rate per
unit intensity that c exerts on its receptive 8-neighbours (the fire model's wind-, fuel- and
moisture-dependent kernel: `sim.fire.model.FireModel.step`), and H the horizon over which an
ignition averted counts (a linear look-ahead, not a re-simulation). Water on a cell with fuel
downwind of it is worth more than water on a cell deep in the burnt area: the head of the fire
pays, which is what the scripted "downwind-first" variant showed to be 37 % better.

It needs the simulator's fuel and moisture, so it is a *training-time* reward (the world is
the simulator); the policies it trains fly anywhere. A station learning from real drones uses
the team reward, which needs only the fused map. Scaled by `SCALE` so a typical step is O(1)
after PPO's reward scaling.
"""

from __future__ import annotations

import numpy as np

from edge_agent.runtime import AgentRuntime
from edge_agent.sensors import SensedFire
from sim.fire.model import BURNING_THRESHOLD, FireModel

_OFFSETS = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)]

HORIZON_S = 300.0
"""Seconds over which an averted ignition is counted (the episode length of training)."""
SCALE = 100.0
"""Reward units per unit of threat-weighted intensity removed."""


def spread_rate(fire: FireModel, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """S_c: ignitions per second per unit intensity that cells (rows, cols) exert on their receptive neighbours."""
    f, s, p = fire, fire.s, fire.p
    h, w = f.shape
    dry = np.clip(1.0 - s.moisture / p.moisture_of_extinction, 0.0, 1.0)
    receptive = s.burnable & ~s.burnt & (s.intensity <= BURNING_THRESHOLD) & (s.fuel > 0.05) & (dry > 0)
    wind = f.wind_en_mps
    out = np.zeros(len(rows))
    for dr, dc in _OFFSETS:
        r, c = rows + dr, cols + dc
        ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        rr, cc = np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)
        dist = np.hypot(dr, dc)
        gain = np.exp(p.wind_coupling_s_per_m * float(np.array([dc, dr]) / dist @ wind)) / dist
        out += np.where(ok & receptive[rr, cc], gain * p.spread_rate_per_s * s.fuel[rr, cc] * dry[rr, cc], 0.0)
    return out


def threat_grid(fire: FireModel, horizon_s: float = HORIZON_S) -> np.ndarray:
    """The threat of every cell: intensity * (1 + H * S_c) where it burns, 0 elsewhere."""
    out = np.zeros(fire.shape, np.float64)
    r, c = np.nonzero(fire.burning())
    if len(r):
        out[r, c] = fire.s.intensity[r, c] * (1.0 + horizon_s * spread_rate(fire, r, c))
    return out


class ThreatReward:
    """Accumulates each drone's credit over the fire steps of one decision step."""

    def __init__(self, fire: FireModel, n_agents: int, horizon_s: float = HORIZON_S, scale: float = SCALE) -> None:
        self.fire = fire
        self.horizon_s = horizon_s
        self.scale = scale
        self.credit = np.zeros(n_agents, np.float64)
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def spread_rate(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """S_c of cells (rows, cols) in this reward's fire (see `spread_rate`)."""
        return spread_rate(self.fire, rows, cols)

    def before_water(self, pos_en_m: np.ndarray, liters: np.ndarray) -> None:
        liters = np.asarray(liters, dtype=np.float64)
        rows, cols = self.fire.cells_of(pos_en_m)
        h, w = self.fire.shape
        agents = np.flatnonzero((liters > 0) & (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w))
        if len(agents) == 0:
            self._pending = None
            return
        r, c = rows[agents], cols[agents]
        self._pending = (agents, r, c, self.fire.s.intensity[r, c].astype(np.float64), liters[agents])

    def after_water(self) -> None:
        if self._pending is None:
            return
        agents, r, c, before, lit = self._pending
        self._pending = None
        removed = np.maximum(0.0, before - self.fire.s.intensity[r, c])  # per agent, of its cell
        if not removed.any():
            return
        # Several drones on one cell share what the water there removed by their litres.
        cell = r.astype(np.int64) * self.fire.shape[1] + c
        uniq, inv = np.unique(cell, return_inverse=True)
        total = np.zeros(len(uniq))
        np.add.at(total, inv, lit)
        share = lit / total[inv]
        worth = 1.0 + self.horizon_s * self.spread_rate(r, c)
        np.add.at(self.credit, agents, share * removed * worth)

    def __call__(self, rt: AgentRuntime, prev: SensedFire | None, cur: SensedFire) -> np.ndarray:
        """The credit earned since the last decision step (the runtime's reward hook)."""
        out = (self.credit * self.scale).astype(np.float32)
        self.credit[:] = 0.0
        return out


def fly_and_spray(vehicles, fire: FireModel, dt_s: float, credit: ThreatReward | None) -> np.ndarray:
    """One tick: the vehicles fly and spray, the water lands on the fire, and the threat credit
    (when training with it) sees what each drone's water removed. Returns the litres sprayed
    per vehicle. `vehicles`: sim's SimulatedVehicleArray (anything with step/pos_en)."""
    sprayed = vehicles.step(dt_s)
    if credit is not None:
        credit.before_water(vehicles.pos_en, sprayed)
    fire.apply_water(vehicles.pos_en, sprayed)
    if credit is not None:
        credit.after_water()
    return sprayed

