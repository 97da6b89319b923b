"""The non-learning baseline fleet: nearest-fire greedy with fixed spraying.

It stands in for the paper's firefighter containment records (Figures 3-4), which are not
reachable offline. Every drone, at every decision step (the agents' own period), flies
straight to the burning cell nearest to it and runs its pump at its group's fixed rate while
it is within one cell of that target. Nothing else:

- no phase-1 planning: no activities, no assignment, no station (the world skips its report
  rounds for this fleet);
- no learning and no policy: the rule above is the whole controller;
- the fire it sees is the simulator's ground truth (an incident map with every burning
  cell), which favours the baseline, never the fleet it is compared with;
- the same vehicles, the same refill cycle and failsafe as the learning fleet
  (`AgentRuntime.prepare` and `edge_agent.failsafe.command`), so water and flight limits
  are identical: an empty tank flies home, refills for the same time, and resumes.

Deterministic: no randomness at all (ties between equidistant cells go to the first in
raster order), so one scenario seed gives one run.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from edge_agent.failsafe import command

if TYPE_CHECKING:
    from firefleet.world import World


class NearestFireController:
    """`World` controller: replaces phase 1 and the policies with the nearest-fire rule."""

    name = "nearest"

    def __init__(self, spray_range_cells: float = 1.0) -> None:
        self.spray_range_cells = spray_range_cells

    def targets(self, world: "World") -> np.ndarray | None:
        """(N, 2) east/north of each drone's nearest burning cell centre; None if none burns."""
        fire = world.fire
        rows, cols = np.nonzero(fire.burning())
        if len(rows) == 0:
            return None
        centres = fire.origin_en_m[None, :] + (np.stack([cols, rows], axis=1) + 0.5) * fire.cell_m
        _, idx = cKDTree(centres).query(world.vehicles.pos_en, k=1)
        return centres[idx]

    def decide(self, world: "World", now_s: float) -> None:
        rt, v = world.runtime, world.vehicles
        # The runtime's first half: observations (unused), the refill cycle and the failsafe,
        # exactly as for the learning fleet. Who is free to fight: not refilling, no hold.
        step = rt.prepare(now_s)
        free = ~rt.refilling & ~rt.hold
        n = len(v)
        vel = np.zeros((n, 2))
        spray = np.zeros(n, dtype=bool)
        target = self.targets(world)
        if target is not None:
            d = target - v.pos_en
            dist = np.hypot(d[:, 0], d[:, 1])
            # at most the group's speed, slowing so as not to overshoot within one decision period
            speed = np.minimum(rt.max_speed, dist / rt.cfg.decision_period_s)
            vel[free] = (d / np.maximum(dist, 1e-6)[:, None] * speed[:, None])[free]
            spray[free] = dist[free] <= self.spray_range_cells * world.fire.cell_m
        vel, spray, _ = command(step.decision, vel, spray, v.pos_en, v.home_en, rt.max_speed,
                                rt.cfg.decision_period_s, rt.cfg.home_radius_m, rt.failsafe.fence)
        v.command_velocity(vel)
        v.command_spray(spray)
