"""The assignment objective, written once: every distributor that optimises it (`lsap`,
`exact`) and the benchmark that compares them price a pair with these functions.

Objective (kappa(a) >= 1, paper 3.1): every activity w offers r(w) *slots*; staffing slot k
of w earns `bonus[slot]` (a fill reward that dwarfs any travel time, plus a priority that
favours first slots and complex activities), and putting agent a on w costs

    C(a, w) = distance / the group's max speed
              + overcapability_penalty_s per capability level above w's min_group
              - stickiness_bonus_s if w is the agent's previous activity.

A feasible X_t never puts an agent below w's min_group on w, gives an agent at most kappa
activities and at most one seat on each; minimise sum C(a, w) - bonus over staffed slots.
Slots of one activity differ only in their bonus, which falls with the rank, so an activity
staffed by f agents always earns its first f bonuses (`staffing_objective`).

Agents beyond sum r(w) are placed afterwards as load-balanced extras (`place_extras`); that
step is outside the objective and shared by the distributors, so it is the same for all.
"""

from __future__ import annotations

import logging
import math
from itertools import chain
from dataclasses import dataclass
from typing import Mapping, Protocol, Sequence

import numpy as np
from scipy.spatial import cKDTree

from shared.activities import Activity
from shared.groups import CAPABILITIES, Group
from ground_station.phase1.decompose import AgentInfo

log = logging.getLogger(__name__)

FILL_S = 1.0e7
"""Reward for staffing a slot, in seconds of travel: larger than any real travel time."""
PRIORITY_S = 1.0e5
"""Spread of slot priorities (first slot of the most complex activity highest)."""


class CostParams(Protocol):
    """The cost weights a distributor's config must carry (`AssignConfig` does)."""

    overcapability_penalty_s: float
    stickiness_bonus_s: float
    extra_balance_s: float
    extra_candidates: int


@dataclass(frozen=True)
class AssignConfig:
    """The objective's weights (shared by every distributor) and the lsap solver's knobs."""

    overcapability_penalty_s: float = 5.0
    """Per capability level above an activity's min_group, in seconds of travel."""
    stickiness_bonus_s: float = 10.0
    """Bonus for keeping an agent on its previous activity id, in seconds of travel."""
    extra_balance_s: float = 30.0
    """Cost of each extra agent already on an activity, for agents beyond sum r(w)."""
    dense_max_pairs: int = 250_000
    """Agents x slots up to which the lsap distributor uses the exact dense solver."""
    lp_max_pairs: int = 200_000
    """With kappa > 1, feasible agent x activity pairs up to which lsap uses the exact flow LP."""
    knn_activities: int = 12
    knn_agents_per_group: int = 8
    transport_tiles: int = 8
    """Tiles per side of the coarse transport plan that guides the sparse solver."""
    transport_knn: int = 6
    extra_candidates: int = 8
    # (new fields go last: positional construction stays as it was)
    dense_short_side: int = 200
    """Also dense when the shorter side (agents or slots) is at most this and agents x slots is
    at most 8 x dense_max_pairs (dense_max_pairs = 0 still means never dense): the dense
    solve's time grows with short^2 x long, and on each activity's nearest agents
    (`LsapDistributor._cheapest_rows`) 3000 agents x 178 slots solve exactly in ~40 ms CPU
    against ~60 ms for the sparse graph; at ~250 slots the two cost the same (measured on this
    2-core machine, 2026-12-18)."""
    dense_candidates: bool = True
    """Dense solves on each activity's nearest agents of every group (exact: see
    `LsapDistributor._cheapest_rows`) where that is much less than every pair; False: every pair."""


@dataclass
class Problem:
    """Arrays for one assignment call; agent index i, activity index j, slot index s."""

    pos: np.ndarray  # (n, 2) agent east, north
    group: np.ndarray  # (n,) int
    speed: np.ndarray  # (n,) m/s
    prev: np.ndarray  # (n,) activity index or -1
    act_pos: np.ndarray  # (m, 2)
    act_min: np.ndarray  # (m,) int
    req: np.ndarray  # (m,) r(w)
    complexity: np.ndarray  # (m,)

    @property
    def n(self) -> int:
        return len(self.group)

    @property
    def m(self) -> int:
        return len(self.req)


def finite_inputs(activities: Sequence[Activity], agents: Sequence[AgentInfo]) -> tuple[list[AgentInfo], list[Activity]]:
    """The agents and activities with finite positions (the others are logged and left out)."""
    fin = math.isfinite  # per record: math's is ~20x numpy's on a Python float
    ag = [a for a in agents if fin(a.east_m) and fin(a.north_m)]
    acts = [w for w in activities if fin(w.target_east_m) and fin(w.target_north_m)]
    if len(ag) < len(agents) or len(acts) < len(activities):
        log.warning("ignoring %d agents and %d activities with non-finite positions", len(agents) - len(ag), len(activities) - len(acts))
    return ag, acts


_SPEED = np.array([CAPABILITIES[g].max_speed_mps for g in sorted(Group)], dtype=np.float64)
"""Max speed by group value (groups are 0..len-1)."""


def build_problem(acts: Sequence[Activity], agents: Sequence[AgentInfo], previous: Mapping[str, str]) -> Problem:
    # Built column by column with fromiter: at 3000 agents the per-record Python is most of
    # the cost of a call that the solver itself makes in milliseconds.
    index: dict[str, int] = {}
    for j, w in enumerate(acts):
        index.setdefault(w.id, j)
    n, m = len(agents), len(acts)
    f64, i64 = np.float64, np.int64
    group = np.fromiter((int(a.group) for a in agents), dtype=i64, count=n)
    if n and (group.min() < 0 or group.max() >= _SPEED.size):
        raise ValueError(f"unknown agent group {int(group.min() if group.min() < 0 else group.max())}")
    return Problem(
        pos=np.fromiter(chain.from_iterable((a.east_m, a.north_m) for a in agents), f64, 2 * n).reshape(-1, 2),
        group=group,
        speed=_SPEED[group],
        prev=np.fromiter((index.get(previous.get(a.agent_id, ""), -1) for a in agents), dtype=i64, count=n),
        act_pos=np.fromiter(chain.from_iterable((w.target_east_m, w.target_north_m) for w in acts), f64, 2 * m).reshape(-1, 2),
        act_min=np.fromiter((int(w.min_group) for w in acts), dtype=i64, count=m),
        req=np.fromiter((max(1, int(w.required_agents)) for w in acts), dtype=i64, count=m),
        complexity=np.fromiter((max(0.0, float(w.complexity)) for w in acts), dtype=f64, count=m),
    )


def pair_cost(cfg: CostParams, p: Problem, origin: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """C(a, w) for agent/activity index arrays (broadcast), without the fill reward."""
    d = np.hypot(origin[i, 0] - p.act_pos[j, 0], origin[i, 1] - p.act_pos[j, 1])
    c = d / p.speed[i]
    c = c + cfg.overcapability_penalty_s * np.maximum(0, p.group[i] - p.act_min[j])
    return c - cfg.stickiness_bonus_s * (p.prev[i] == j)


def pair_cost_matrix(cfg: CostParams, p: Problem, origin: np.ndarray, rows: np.ndarray, acts: np.ndarray) -> np.ndarray:
    """C(a, w) for every activity of `acts` (distinct) x agent of `rows`, activities down:
    `pair_cost(cfg, p, origin, rows[None, :], acts[:, None])` to the bit, in fewer passes over
    the matrix -- the capability penalty is read from an (activity, group) table and the
    stickiness bonus is taken off the previous pairs only (elsewhere it subtracts 0.0)."""
    o = origin[rows]
    d = np.hypot(o[None, :, 0] - p.act_pos[acts, 0][:, None], o[None, :, 1] - p.act_pos[acts, 1][:, None])
    c = d / p.speed[rows][None, :]
    table = cfg.overcapability_penalty_s * np.maximum(0, np.arange(_SPEED.size)[None, :] - p.act_min[acts][:, None])
    c += table[:, p.group[rows]]
    col = np.full(p.m + 1, -1, dtype=np.int64)  # activity -> its row in c; index -1 (no previous) -> -1
    col[acts] = np.arange(acts.size)
    ja = col[p.prev[rows]]
    r = np.flatnonzero(ja >= 0)
    c[ja[r], r] -= cfg.stickiness_bonus_s
    return c


def slots(p: Problem) -> tuple[np.ndarray, np.ndarray]:
    """Each activity's r(w) slots (their activity index) and each slot's fill reward: it
    dominates travel, and favours first slots and complex activities when agents are
    short (starting two activities beats two of three seats on one). Slots of activity j
    are contiguous, in rank order, from `slot_start(p)[j]`."""
    slot_act = np.repeat(np.arange(len(p.req)), p.req)
    slot_rank = np.arange(slot_act.size) - np.repeat(np.cumsum(p.req) - p.req, p.req)
    cmax = p.complexity.max() if p.complexity.size and p.complexity.max() > 0 else 1.0
    bonus = FILL_S + PRIORITY_S * (1.0 + p.complexity[slot_act] / cmax) / (1.0 + slot_rank)
    return slot_act, bonus


def slot_start(p: Problem) -> np.ndarray:
    """Index of each activity's first slot in `slots(p)`."""
    return np.concatenate([[0], np.cumsum(p.req)])[:-1]


@dataclass(frozen=True)
class Objective:
    """An assignment's value under the objective: `total` = `cost_s` - `reward`."""

    total: float
    cost_s: float
    """Sum of C(a, w) over the counted (staffed) seats: travel + penalties - stickiness."""
    reward: float
    """Sum of the fill rewards of the staffed slots."""
    staffed: int


def staffing_objective(cfg: CostParams, p: Problem, held: Sequence[Sequence[int]]) -> Objective:
    """The objective of `held` (agent index -> activity indices). On each activity the
    cheapest r(w) seats count, in rank order; extras beyond r(w) are outside the objective."""
    slot_act, bonus = slots(p)
    first = slot_start(p)
    ii = np.array([i for i, js in enumerate(held) for _ in js], dtype=np.int64)
    jj = np.array([j for js in held for j in js], dtype=np.int64)
    if ii.size == 0:
        return Objective(0.0, 0.0, 0.0, 0)
    c = pair_cost(cfg, p, p.pos, ii, jj)
    order = np.lexsort((c, jj))
    jj, c = jj[order], c[order]
    rank = np.arange(jj.size) - np.searchsorted(jj, jj)  # position among the seats of one activity
    keep = rank < p.req[jj]
    cost = float(c[keep].sum())
    reward = float(bonus[first[jj[keep]] + rank[keep]].sum())
    return Objective(cost - reward, cost, reward, int(keep.sum()))


def place_extras(cfg: CostParams, p: Problem, held: list[list[int]]) -> None:
    """Agents still without an activity join the nearest feasible activity as extras, load
    balanced: every extra already on an activity costs `extra_balance_s` of travel time.
    Closest agents choose first (they are the ones an activity benefits from soonest), each the
    first of its candidates with the least travel + balance cost given the choices before it."""
    idle = np.flatnonzero(np.fromiter((not h for h in held), dtype=bool, count=len(held)))
    if idle.size == 0:
        return
    k = min(cfg.extra_candidates, p.m)
    cand_rows: list[np.ndarray] = []
    base_rows: list[np.ndarray] = []
    who: list[np.ndarray] = []
    for g in Group:
        ai = idle[p.group[idle] == g]
        aj = np.flatnonzero(p.act_min <= g)
        if ai.size == 0 or aj.size == 0:
            continue  # no feasible activity: these agents stay idle ([])
        kg = min(cfg.extra_candidates, aj.size)
        _, nn = cKDTree(p.act_pos[aj]).query(p.pos[ai], k=list(range(1, kg + 1)))
        cj = aj[nn]
        base = pair_cost(cfg, p, p.pos, ai[:, None], cj)
        if kg < k:  # fewer feasible activities than candidates elsewhere: pad with never-chosen ones
            cj = np.pad(cj, ((0, 0), (0, k - kg)), mode="edge")
            base = np.pad(base, ((0, 0), (0, k - kg)), constant_values=np.inf)
        cand_rows.append(cj)
        base_rows.append(base)
        who.append(ai)
    if not who:
        return
    agents = np.concatenate(who)
    cand = np.concatenate(cand_rows)
    base = np.concatenate(base_rows)
    nearest = base.min(axis=1)
    order = np.lexsort((agents, nearest))
    cand, base, agents = cand[order], base[order], agents[order]
    # Plain Python over lists (k candidates each): per agent, numpy calls cost more than they save.
    count = [0] * p.m
    bal = cfg.extra_balance_s
    choice: list[int] = []
    for cj, bs in zip(cand.tolist(), base.tolist()):
        best, best_v = cj[0], bs[0] + bal * count[cj[0]]
        for j, b in zip(cj, bs):
            v = b + bal * count[j]
            if v < best_v:  # strictly: the first of equal values, as argmin
                best, best_v = j, v
        choice.append(best)
        count[best] += 1
    for i, j in zip(agents.tolist(), choice):
        held[i].append(j)


def backbone_matching(p: Problem, origin: np.ndarray, rows: np.ndarray, slots: np.ndarray, slot_act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A maximum-cardinality matching (capabilities nest, so serving the most demanding
    slots first with the least capable agent that qualifies is optimal), paired by angle
    round the work so that it is also a sensible fallback."""
    centre = p.act_pos[slot_act[slots]].mean(axis=0)
    a_ang = np.arctan2(origin[rows, 1] - centre[1], origin[rows, 0] - centre[0])
    s_pos = p.act_pos[slot_act[slots]]
    s_ang = np.arctan2(s_pos[:, 1] - centre[1], s_pos[:, 0] - centre[0])
    used = np.zeros(rows.size, dtype=bool)
    out_i: list[np.ndarray] = []
    out_s: list[np.ndarray] = []
    grp = p.group[rows]
    for level in sorted({int(g) for g in Group}, reverse=True):
        sl = np.flatnonzero(p.act_min[slot_act[slots]] == level)
        if sl.size == 0:
            continue
        elig = np.flatnonzero(~used & (grp >= level))
        elig = elig[np.lexsort((a_ang[elig], grp[elig]))][: sl.size]
        if elig.size == 0:
            continue
        used[elig] = True
        elig = elig[np.argsort(a_ang[elig], kind="stable")]
        sl = sl[np.argsort(s_ang[sl], kind="stable")][: elig.size]
        out_i.append(rows[elig])
        out_s.append(slots[sl])
    if not out_i:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return np.concatenate(out_i), np.concatenate(out_s)


__all__ = [
    "FILL_S", "PRIORITY_S", "AssignConfig", "CostParams", "backbone_matching", "Problem", "Objective", "finite_inputs", "build_problem", "pair_cost",
    "pair_cost_matrix",
    "slots", "slot_start", "staffing_objective", "place_extras",
]
