"""`RulesDistributor` ("rules"): the rule-based ablation (issue 9, item 4(c)) -- the greedy
an operator could write down and apply by hand, scored by the same objective (`costs`).

The rules, in order:

1. **Most dangerous first.** Activities are taken in *danger order* (`danger_order`): the
   most demanding required group first (a fire edge only a large drone may fight is
   staffed before smaller work spends the large drones: capabilities nest, so this order
   staffs as many slots as any assignment can when kappa = 1), then by complexity c(w)
   descending (decompose's danger quotient: intensity x spread towards what lies
   downwind), then by id so the order is total.
2. **Quickest capable drones.** Each activity takes, among the drones that qualify (group
   >= its min_group, fewer than kappa activities so far, not already on it), the r(w)
   with the smallest C(a, w) = travel time at the group's speed + the over-capability
   penalty - the stickiness bonus: the nearest in time, preferring the least
   over-qualified drone and the one already working there. Ties go to the lower agent
   index (input order), so the result is deterministic.
3. **Nobody idles.** Drones left without an activity join one as load-balanced extras,
   exactly as in every other distributor (`costs.place_extras`).
4. **kappa > 1** is supported, not refused (like `lsap` and `exact`): a drone stays
   available while it holds fewer than kappa activities, and its activities are listed in
   the order it should fly them (`flight_order`: nearest next, from where it is).

No look-ahead and no search: that is the ablation. `astar` (phase1.astar) searches over
the same choices; `exact` is the optimum.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from shared.activities import Activity
from ground_station.phase1.costs import (
    AssignConfig,
    Problem,
    build_problem,
    finite_inputs,
    pair_cost,
    place_extras,
)
from ground_station.phase1.decompose import AgentInfo


def danger_order(p: Problem) -> np.ndarray:
    """Activity indices, most dangerous first: required group desc, complexity desc, index."""
    return np.lexsort((np.arange(p.m), -p.complexity, -p.act_min))


def flight_order(p: Problem, i: int, js: list[int]) -> list[int]:
    """The order agent i flies its activities: nearest next, starting where it is. With
    kappa = 1 it is the one activity; the first listed is the one an agent flies now."""
    if len(js) < 2:
        return list(js)
    left, here, out = list(js), p.pos[i], []
    while left:
        d = [float(np.hypot(*(p.act_pos[j] - here))) for j in left]
        j = left.pop(int(np.argmin(d)))
        out.append(j)
        here = p.act_pos[j]
    return out


def check_inputs(activities: Sequence[Activity], agents: Sequence[AgentInfo], kappa: int) -> None:
    """The argument checks every distributor makes."""
    if kappa < 1:
        raise ValueError(f"kappa must be >= 1, got {kappa}")
    ids = [a.agent_id for a in agents]
    if len(set(ids)) != len(ids):
        raise ValueError("duplicate agent ids")


def finish(cfg: AssignConfig, p: Problem, held: list[list[int]], ag: Sequence[AgentInfo], acts: Sequence[Activity],
           out: dict[str, list[Activity]]) -> dict[str, list[Activity]]:
    """Place the extras, order each agent's activities for flight, map indices to records."""
    place_extras(cfg, p, held)
    for i, js in enumerate(held):
        out[ag[i].agent_id] = [acts[j] for j in flight_order(p, i, js)]
    return out


class StaffingDistributor:
    """What a distributor that only decides the staffing shares: the checks, the problem built
    from the shared objective (phase1.costs), the extras and the flight order. A subclass sets
    `cfg` and writes `staff(problem, kappa)` -> agent index -> activity indices."""

    cfg: AssignConfig

    def assign(
        self,
        activities: Sequence[Activity],
        agents: Sequence[AgentInfo],
        kappa: int = 1,
        previous: Mapping[str, str] | None = None,
    ) -> dict[str, list[Activity]]:
        check_inputs(activities, agents, kappa)
        out: dict[str, list[Activity]] = {a.agent_id: [] for a in agents}
        ag, acts = finite_inputs(activities, agents)
        if not ag or not acts:
            return out
        p = build_problem(acts, ag, previous or {})
        return finish(self.cfg, p, self.staff(p, kappa), ag, acts, out)

    def staff(self, p: Problem, kappa: int) -> list[list[int]]:
        raise NotImplementedError


class RulesDistributor(StaffingDistributor):
    """The rule-based ablation (see the module docstring)."""

    name = "rules"

    def __init__(self, config: AssignConfig | None = None) -> None:
        self.cfg = config or AssignConfig()


    def staff(self, p: Problem, kappa: int) -> list[list[int]]:
        """Rules 1 and 2: agent index -> activity indices (extras not placed)."""
        held: list[list[int]] = [[] for _ in range(p.n)]
        load = np.zeros(p.n, dtype=np.int64)
        everyone = np.arange(p.n)
        for j in danger_order(p).tolist():
            # one pass over the activities: nobody holds j yet, so no seat is taken twice
            ok = (p.group >= p.act_min[j]) & (load < kappa)
            cand = everyone[ok]
            if cand.size == 0:
                continue
            c = pair_cost(self.cfg, p, p.pos, cand, np.full(cand.size, j))
            take = cand[np.lexsort((cand, c))[: int(p.req[j])]]  # quickest first, ties by index
            for i in take.tolist():
                held[i].append(j)
            load[take] += 1
        return held


__all__ = ["RulesDistributor", "danger_order", "flight_order", "check_inputs", "finish"]
