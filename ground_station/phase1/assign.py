"""Assignment X_t of agents to activities (paper 3.1): minimise sum C(a, w) x_aw subject to
sum_a x_aw >= r(w) (staff every activity) and sum_w x_aw <= kappa(a) (bounded workload).

`Distributor` is the seam: anything with `assign(activities, agents, kappa, previous)` can be
the station's task distributor. `LsapDistributor` ("lsap") is the fast one;
`ExactDistributor` ("exact", phase1.exact) proves the optimum of the same objective
(phase1.costs, one source of truth) and is the yardstick; `AStarDistributor` ("astar",
phase1.astar) is the paper's heuristic A* over partial assignments with the danger
quotient, and `RulesDistributor` ("rules", phase1.rules) the rule-based ablation. All four
register in `DISTRIBUTORS`.

LsapDistributor, step by step:

1. Every activity w contributes r(w) identical *slots*. Agents x slots is a linear sum
   assignment problem with cost = travel time (distance / the group's max speed)
   + a small penalty per capability level above what the activity needs (keep the big
   drones for what only they can do) - a stickiness bonus for the agent's previous activity
   (a reassignment costs a transit, and churn confuses the operators) - a fill reward per
   slot that dwarfs any travel time, so the solver first staffs as many slots as the
   capabilities allow (with a priority on first slots and on complex activities when there
   are not enough agents) and only then minimises travel. Infeasible pairs (agent group <
   min_group) are forbidden.
   Small problems go to scipy.optimize.linear_sum_assignment on the dense matrix, and so do
   long thin ones (one side at most `dense_short_side`: 3000 agents round a young fire with
   ~170 slots), whose dense solve is quick; there the matrix holds only each activity's S
   nearest agents of every group and the previous pairs (S = the number of slots), which
   contain an optimum (`_cheapest_rows`), so it stays exact at a fraction of the distances.
   Large ones (thousands of agents and slots, where the dense solver takes seconds, and far longer
   when all drones start from one base) go to scipy's sparse LSAP solver (LAPJVsp) on a
   candidate graph: each agent's nearest feasible activities, each activity's nearest
   agents of every capable group, the pairs a coarse transportation plan (an LP over
   spatial bins) routes agents along, the previous pairs, and a maximum-cardinality
   backbone matching so the sparse graph never staffs fewer slots than the dense one
   would. Measured: within ~1-2 % of the exact travel time, in well under a second.
2. With kappa > 1 an agent may hold several activities, which is no longer an assignment
   problem. Up to `lp_max_pairs` feasible (agent, activity) pairs it is solved exactly as
   the min-cost flow it is (source -> agent, capacity kappa -> activity, capacity 1 ->
   one arc per slot with that slot's fill reward -> sink), written as an LP for HiGHS:
   the matrix is a network matrix, so the simplex vertex is integral. Above that, rounds
   of the LSAP give agents with spare capacity the slots still open (travel measured from
   the agent's last assigned activity): greedy, but exact whenever round one staffs every
   slot, as it does for `decompose` output (sum r(w) <= agents).
3. Agents still without an activity join the nearest feasible activity as extras, load
   balanced: every extra already on an activity costs `extra_balance_s` of travel time.
"""

from __future__ import annotations

import logging
from typing import Mapping, Protocol, Sequence, runtime_checkable

import numpy as np
from scipy.optimize import linear_sum_assignment, linprog
from scipy.sparse import coo_array
from scipy.sparse.csgraph import min_weight_full_bipartite_matching
from scipy.spatial import cKDTree

from shared.activities import Activity
from shared.groups import CAPABILITIES, Group
from ground_station.phase1.costs import (
    AssignConfig,
    backbone_matching,
    FILL_S,
    PRIORITY_S,
    Problem,
    build_problem,
    finite_inputs,
    pair_cost,
    pair_cost_matrix,
    place_extras,
    slots,
)
from ground_station.phase1.decompose import AgentInfo
from ground_station.phase1.astar import AStarDistributor
from ground_station.phase1.exact import ExactDistributor
from ground_station.phase1.rules import RulesDistributor

log = logging.getLogger(__name__)

_FORBIDDEN = 1.0e12
_LP_FILL_S = 1.0e5
"""The fill reward in the coarse transport LP: larger than travel, small enough for HiGHS."""


Assignment = dict[str, list[Activity]]


@runtime_checkable
class Distributor(Protocol):
    """A task distributor: activities + agents -> at most kappa activities per agent.

    Must return an entry (possibly []) for every agent, never give an agent an activity
    whose min_group exceeds its group, and prefer `previous` (agent_id -> activity id) when
    it costs nothing.
    """

    name: str

    def assign(
        self,
        activities: Sequence[Activity],
        agents: Sequence[AgentInfo],
        kappa: int = 1,
        previous: Mapping[str, str] | None = None,
    ) -> Assignment: ...


class LsapDistributor:
    """Linear-sum-assignment distributor (see the module docstring)."""

    name = "lsap"

    def __init__(self, config: AssignConfig | None = None) -> None:
        self.cfg = config or AssignConfig()

    # ------------------------------------------------------------------ public
    def assign(
        self,
        activities: Sequence[Activity],
        agents: Sequence[AgentInfo],
        kappa: int = 1,
        previous: Mapping[str, str] | None = None,
    ) -> Assignment:
        if kappa < 1:
            raise ValueError(f"kappa must be >= 1, got {kappa}")
        ids = [a.agent_id for a in agents]
        if len(set(ids)) != len(ids):
            raise ValueError("duplicate agent ids")
        out: Assignment = {aid: [] for aid in ids}
        ag, acts = finite_inputs(activities, agents)
        if not ag or not acts:
            return out
        prob = build_problem(acts, ag, previous or {})
        held = self._staff_slots(prob, kappa)
        place_extras(self.cfg, prob, held)
        for i, js in enumerate(held):
            out[ag[i].agent_id] = [acts[j] for j in js]
        return out

    # ------------------------------------------------------------------ setup
    def _pair_cost(self, p: Problem, origin: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """C(a, w) for agent/activity index arrays (broadcast), without the fill reward."""
        return pair_cost(self.cfg, p, origin, i, j)

    # ------------------------------------------------------------------ step 1 + 2
    def _staff_slots(self, p: Problem, kappa: int) -> list[list[int]]:
        if kappa > 1:
            held_lp = self._staff_flow_lp(p, kappa)
            if held_lp is not None:
                return held_lp
        held: list[list[int]] = [[] for _ in range(len(p.group))]
        slot_act, bonus = slots(p)
        open_slots = np.arange(slot_act.size)
        origin = p.pos.copy()
        for rnd in range(kappa):
            cap_left = np.array([len(h) < kappa for h in held])
            rows = np.flatnonzero(cap_left)
            if rows.size == 0 or open_slots.size == 0:
                break
            pairs = self._solve(p, origin, rows, open_slots, slot_act, bonus, held if rnd else None)
            if not pairs:
                break
            filled = np.zeros(slot_act.size, dtype=bool)
            for i, s in pairs:
                j = int(slot_act[s])
                held[i].append(j)
                origin[i] = p.act_pos[j]  # the next round's travel starts where this ends
                filled[s] = True
            open_slots = open_slots[~filled[open_slots]]
        if open_slots.size:
            log.debug("%d slots left unstaffed (not enough capable agents)", open_slots.size)
        return held

    def _staff_flow_lp(self, p: Problem, kappa: int) -> list[list[int]] | None:
        """Exact kappa > 1 staffing as a min-cost flow LP; None if too big or not integral."""
        n, m = len(p.group), len(p.req)
        pi, pj = np.nonzero(p.group[:, None] >= p.act_min[None, :])
        nv = pi.size
        if nv == 0 or nv > self.cfg.lp_max_pairs:
            return None
        slot_act, bonus = slots(p)
        ns = slot_act.size
        cost = np.r_[self._pair_cost(p, p.pos, pi, pj), -bonus]
        # activity j: sum_i x_ij - sum_slots(j) y = 0 (flow conservation at the activity)
        a_eq = coo_array(
            (np.r_[np.ones(nv), -np.ones(ns)], (np.r_[pj, slot_act], np.r_[np.arange(nv), nv + np.arange(ns)])),
            shape=(m, nv + ns),
        ).tocsr()
        a_ub = coo_array((np.ones(nv), (pi, np.arange(nv))), shape=(n, nv + ns)).tocsr()
        res = linprog(cost, A_ub=a_ub, b_ub=np.full(n, float(kappa)), A_eq=a_eq, b_eq=np.zeros(m), bounds=(0.0, 1.0), method="highs-ds")
        if res.status != 0:
            log.warning("kappa flow LP failed (%s): falling back to LSAP rounds", res.message)
            return None
        x = res.x[:nv]
        if np.abs(x - np.rint(x)).max() > 1e-6:
            log.warning("kappa flow LP returned a fractional vertex: falling back to LSAP rounds")
            return None
        held: list[list[int]] = [[] for _ in range(n)]
        for v in np.flatnonzero(x > 0.5).tolist():
            held[int(pi[v])].append(int(pj[v]))
        return held

    def _solve(
        self,
        p: Problem,
        origin: np.ndarray,
        rows: np.ndarray,
        slots: np.ndarray,
        slot_act: np.ndarray,
        bonus: np.ndarray,
        held: list[list[int]] | None,
    ) -> list[tuple[int, int]]:
        """One LSAP round over agents `rows` x `slots`; returns feasible (agent, slot) pairs."""
        pairs = rows.size * slots.size
        if pairs <= self.cfg.dense_max_pairs or (
                min(rows.size, slots.size) <= self.cfg.dense_short_side and pairs <= 8 * self.cfg.dense_max_pairs):
            return self._solve_dense(p, origin, rows, slots, slot_act, bonus, held)
        return self._solve_sparse(p, origin, rows, slots, slot_act, bonus, held)

    def _solve_dense(self, p, origin, rows, slots, slot_act, bonus, held) -> list[tuple[int, int]]:
        # Slots down, agents across: an activity's slots share its row of C(a, w) (computed
        # once per activity), and the solver wants the shorter side first (it would copy a
        # transpose otherwise). The matrix is the agents x slots one transposed, value for value.
        acts = slot_act[slots]
        uacts, inv = np.unique(acts, return_inverse=True)
        cand = self._cheapest_rows(p, origin, rows, uacts, slots.size) if held is None and self.cfg.dense_candidates else None
        if cand is None:
            cost = pair_cost_matrix(self.cfg, p, origin, rows, uacts)[inv]
            cost -= bonus[slots][:, None]
            bad = (np.arange(len(Group))[None, :] < p.act_min[acts][:, None])[:, p.group[rows]]
            if held is not None:
                for r, i in enumerate(rows.tolist()):
                    if held[i]:
                        bad[:, r] |= np.isin(acts, held[i])
            cost[bad] = _FORBIDDEN
        else:
            # only the candidates' agents, and only candidate pairs priced (the rest forbidden)
            ri, ui = cand
            mark = np.zeros(rows.size, dtype=bool)
            mark[ri] = True
            keep = np.flatnonzero(mark)
            ri = (np.cumsum(mark) - 1)[ri]
            rows = rows[keep]
            c = pair_cost(self.cfg, p, origin, rows[ri], uacts[ui])
            # each candidate pair on every slot of its activity (slots sorted by activity)
            by_act = np.argsort(inv, kind="stable")
            n_open = np.bincount(inv, minlength=uacts.size)
            first = np.r_[0, np.cumsum(n_open)][:-1]
            reps = n_open[ui]
            within = np.arange(reps.sum()) - np.repeat(np.cumsum(reps) - reps, reps)
            ss = by_act[np.repeat(first[ui], reps) + within]
            cost = np.full((slots.size, rows.size), _FORBIDDEN)
            cost[ss, np.repeat(ri, reps)] = np.repeat(c, reps) - bonus[slots][ss]
            bad = cost >= _FORBIDDEN
        si, ri = linear_sum_assignment(cost)
        ok = ~bad[si, ri]
        si, ri = si[ok], ri[ok]
        order = np.argsort(ri, kind="stable")  # by agent, as an agents x slots solve lists them
        return list(zip(rows[ri[order]].tolist(), slots[si[order]].tolist()))

    def _cheapest_rows(self, p: Problem, origin, rows, uacts, n_slots: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Candidate (position in rows, position in uacts) pairs that hold an optimum, or None
        when they would not be much fewer than all pairs.

        With S slots in all, some optimum gives every slot one of its S cheapest capable
        agents: were a slot's agent dearer than S others, one of those is free (the other
        S - 1 slots hold at most S - 1 of them) and taking it costs no more. Within a group
        C(a, w) grows with the distance (same speed, same capability penalty) except for the
        stickiness bonus, so each activity's S nearest agents of every capable group plus the
        previous pairs contain its S cheapest: 3 x 172 pairs per activity instead of 3000
        (the distances, not the solver, were most of a 3000 x 172 dense solve)."""
        grp = p.group[rows]
        n_g = np.minimum(n_slots, np.bincount(grp, minlength=len(Group)))
        if np.cumsum(n_g[::-1])[::-1][p.act_min[uacts]].sum() * 2 > uacts.size * rows.size:
            return None  # not much fewer than all pairs: the plain matrix is as quick
        out_r: list[np.ndarray] = []
        out_u: list[np.ndarray] = []
        for g in Group:
            ai = np.flatnonzero(grp == g)
            uj = np.flatnonzero(p.act_min[uacts] <= g)
            if ai.size == 0 or uj.size == 0:
                continue
            k = min(n_slots, ai.size)
            _, nn = cKDTree(origin[rows[ai]]).query(p.act_pos[uacts[uj]], k=list(range(1, k + 1)))
            out_r.append(ai[nn.ravel()])
            out_u.append(np.repeat(uj, k))
        # previous pairs (the stickiness bonus can make a farther agent the cheaper one)
        col = np.full(p.m + 1, -1, dtype=np.int64)
        col[uacts] = np.arange(uacts.size)
        pu = col[p.prev[rows]]
        sticky = np.flatnonzero(pu >= 0)
        sticky = sticky[grp[sticky] >= p.act_min[uacts[pu[sticky]]]]
        out_r.append(sticky)
        out_u.append(pu[sticky])
        return np.concatenate(out_r), np.concatenate(out_u)

    def _solve_sparse(self, p, origin, rows, slots, slot_act, bonus, held) -> list[tuple[int, int]]:
        cfg = self.cfg
        acts_open = np.unique(slot_act[slots])
        grp = p.group[rows]
        cand_i: list[np.ndarray] = []
        cand_j: list[np.ndarray] = []
        # (a) each agent's nearest feasible open activities
        for g in Group:
            ai = rows[grp == g]
            aj = acts_open[p.act_min[acts_open] <= g]
            if ai.size == 0 or aj.size == 0:
                continue
            k = min(cfg.knn_activities, aj.size)
            _, nn = cKDTree(p.act_pos[aj]).query(origin[ai], k=list(range(1, k + 1)))
            cand_i.append(np.repeat(ai, k))
            cand_j.append(aj[nn.ravel()])
        # (b) each open activity's nearest agents of every capable group
        for g in Group:
            ai = rows[grp == g]
            aj = acts_open[p.act_min[acts_open] <= g]
            if ai.size == 0 or aj.size == 0:
                continue
            k = min(cfg.knn_agents_per_group, ai.size)
            _, nn = cKDTree(origin[ai]).query(p.act_pos[aj], k=list(range(1, k + 1)))
            cand_i.append(ai[nn.ravel()])
            cand_j.append(np.repeat(aj, k))
        # (c) pairs the coarse transport plan routes agents along (long-range moves that no
        # nearest-neighbour list contains), (d) stickiness pairs, (e) a max-cardinality backbone
        gi, gj = self._guided(p, origin, rows, slots, slot_act)
        cand_i.append(gi)
        cand_j.append(gj)
        has_prev = rows[p.prev[rows] >= 0]
        cand_i.append(has_prev)
        cand_j.append(p.prev[has_prev])
        bi, bs = backbone_matching(p, origin, rows, slots, slot_act)
        cand_i.append(bi)
        cand_j.append(slot_act[bs])
        ci = np.concatenate(cand_i)
        cj = np.concatenate(cand_j)
        # keep feasible pairs whose activity still has open slots, once each
        open_count = np.bincount(slot_act[slots], minlength=len(p.req))
        ok = (p.group[ci] >= p.act_min[cj]) & (open_count[cj] > 0)
        if held is not None:
            ok &= np.array([j not in held[i] for i, j in zip(ci.tolist(), cj.tolist())], dtype=bool)
        key = np.unique(ci[ok] * len(p.req) + cj[ok])
        ci, cj = key // len(p.req), key % len(p.req)

        # expand activity pairs to that activity's open slots
        slots_sorted = slots[np.argsort(slot_act[slots], kind="stable")]
        first = np.concatenate([[0], np.cumsum(open_count)])[:-1]
        reps = open_count[cj]
        ei = np.repeat(ci, reps)
        within = np.arange(reps.sum()) - np.repeat(np.cumsum(reps) - reps, reps)
        es = slots_sorted[np.repeat(first[cj], reps) + within]
        offset = FILL_S + 2.0 * PRIORITY_S + cfg.stickiness_bonus_s + 1.0
        ec = offset + self._pair_cost(p, origin, ei, slot_act[es]) - bonus[es]

        # local indices: rows 0..n-1 real agents, n..n+S-1 one "leave it open" dummy per slot
        row_local = np.full(len(p.group), -1, dtype=np.int64)
        row_local[rows] = np.arange(rows.size)
        col_local = np.full(slot_act.size, -1, dtype=np.int64)
        col_local[slots] = np.arange(slots.size)
        r = np.concatenate([row_local[ei], rows.size + np.arange(slots.size)])
        c = np.concatenate([col_local[es], np.arange(slots.size)])
        w = np.concatenate([ec, np.full(slots.size, offset)])
        graph = coo_array((w, (r, c)), shape=(rows.size + slots.size, slots.size)).tocsr()
        mr, mc = min_weight_full_bipartite_matching(graph)
        real = mr < rows.size
        return [(int(rows[a]), int(slots[b])) for a, b in zip(mr[real], mc[real])]

    def _guided(self, p: Problem, origin, rows, slots, slot_act) -> tuple[np.ndarray, np.ndarray]:
        """Candidate pairs from a coarse transportation plan.

        Nearest-neighbour candidates are local; the optimum is not when agents and work are
        unevenly spread (agents inside a big fire, work on its edge; medium drones needed
        on the downwind flank). Agents are binned by (tile, group), slots by (tile,
        min_group), and the bins' transportation problem (an LP; its matrix is totally
        unimodular, so the optimum is integral) says which bins should send agents where.
        Every routed (agent bin, slot bin) pair then contributes, for the agents the plan
        sends (and a few nearest the destination), their nearest slots there, and for each
        destination slot its nearest agents among them.
        """
        cfg = self.cfg
        s_act = slot_act[slots]
        a_pos, s_pos = origin[rows], p.act_pos[s_act]
        lo = np.minimum(a_pos.min(axis=0), s_pos.min(axis=0))
        hi = np.maximum(a_pos.max(axis=0), s_pos.max(axis=0))
        tile = max(float((hi - lo).max()) / cfg.transport_tiles, 1.0)
        n_lv = len(Group)

        def bins(pos: np.ndarray, level: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            t = np.minimum(((pos - lo) // tile).astype(np.int64), cfg.transport_tiles - 1)
            key = (t[:, 0] * cfg.transport_tiles + t[:, 1]) * n_lv + level
            return np.unique(key, return_inverse=True)

        a_keys, a_bin = bins(a_pos, p.group[rows])
        s_keys, s_bin = bins(s_pos, p.act_min[s_act])
        na, ns = a_keys.size, s_keys.size
        a_cnt = np.bincount(a_bin, minlength=na)
        s_cnt = np.bincount(s_bin, minlength=ns)
        a_cen = np.stack([np.bincount(a_bin, weights=a_pos[:, d], minlength=na) for d in (0, 1)], 1) / a_cnt[:, None]
        s_cen = np.stack([np.bincount(s_bin, weights=s_pos[:, d], minlength=ns) for d in (0, 1)], 1) / s_cnt[:, None]
        a_grp, s_lvl = a_keys % n_lv, s_keys % n_lv
        bi, bj = np.nonzero(a_grp[:, None] >= s_lvl[None, :])
        if bi.size == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        speed = np.array([CAPABILITIES[g].max_speed_mps for g in Group])
        cost = np.hypot(*(a_cen[bi] - s_cen[bj]).T) / speed[a_grp[bi]]
        cost += cfg.overcapability_penalty_s * (a_grp[bi] - s_lvl[bj]) - _LP_FILL_S
        nv = bi.size
        a_ub = coo_array(
            (np.ones(2 * nv), (np.r_[bi, na + bj], np.r_[np.arange(nv), np.arange(nv)])), shape=(na + ns, nv)
        ).tocsr()
        res = linprog(cost, A_ub=a_ub, b_ub=np.r_[a_cnt, s_cnt], bounds=(0, None), method="highs")
        if res.status != 0:
            log.debug("transport plan failed (%s): nearest-neighbour candidates only", res.message)
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        routed = np.flatnonzero(res.x > 0.5)
        a_members = np.argsort(a_bin, kind="stable")
        a_start = np.r_[0, np.cumsum(a_cnt)]
        s_members = np.argsort(s_bin, kind="stable")
        s_start = np.r_[0, np.cumsum(s_cnt)]
        out_i: list[np.ndarray] = []
        out_j: list[np.ndarray] = []
        k = cfg.transport_knn
        flow = np.rint(res.x).astype(np.int64)
        # Realise the plan with disjoint agents: within an agent bin, agents sorted by angle
        # round the bin's centre take its destinations (sorted by bearing) in runs of their
        # flow. Nearest-to-destination alone would give neighbouring destinations the same
        # few agents and the bin's far side none.
        share: dict[int, np.ndarray] = {}
        for b in np.unique(bi[routed]).tolist():
            ia = a_members[a_start[b] : a_start[b + 1]]
            vs = routed[bi[routed] == b]
            a_ang = np.arctan2(a_pos[ia, 1] - a_cen[b, 1], a_pos[ia, 0] - a_cen[b, 0])
            d_ang = np.arctan2(s_cen[bj[vs], 1] - a_cen[b, 1], s_cen[bj[vs], 0] - a_cen[b, 0])
            ia = ia[np.argsort(a_ang, kind="stable")]
            vs = vs[np.argsort(d_ang, kind="stable")]
            cut = np.r_[0, np.cumsum(flow[vs])]
            for t, v in enumerate(vs.tolist()):
                share[v] = ia[cut[t] : cut[t + 1]]
        for v in routed.tolist():
            ia = a_members[a_start[bi[v]] : a_start[bi[v] + 1]]
            js = s_members[s_start[bj[v]] : s_start[bj[v] + 1]]
            # Plus a little slack: the bin's agents nearest the destination.
            if ia.size > k:
                d = np.hypot(*(a_pos[ia] - s_cen[bj[v]]).T)
                ia = np.union1d(share[v], ia[np.argpartition(d, k - 1)[:k]])
            ka, ks = min(k, js.size), min(k, ia.size)
            _, nn = cKDTree(s_pos[js]).query(a_pos[ia], k=list(range(1, ka + 1)))
            out_i.append(np.repeat(rows[ia], ka))
            out_j.append(s_act[js[nn.ravel()]])
            _, nn = cKDTree(a_pos[ia]).query(s_pos[js], k=list(range(1, ks + 1)))
            out_i.append(rows[ia[nn.ravel()]])
            out_j.append(np.repeat(s_act[js], ks))
        if not out_i:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        return np.concatenate(out_i), np.concatenate(out_j)


DISTRIBUTORS: dict[str, type] = {
    LsapDistributor.name: LsapDistributor,
    ExactDistributor.name: ExactDistributor,
    AStarDistributor.name: AStarDistributor,
    RulesDistributor.name: RulesDistributor,
}
"""Distributor name -> class. `exact` (phase1.exact) is the proven optimum of the same
objective: the yardstick; `astar` (phase1.astar) the paper's danger-quotient A* over partial
assignments; `rules` (phase1.rules) the rule-based ablation."""


def make_distributor(name: str = "lsap", **kwargs) -> Distributor:
    try:
        return DISTRIBUTORS[name](**kwargs)
    except KeyError:
        raise ValueError(f"unknown distributor {name!r}; expected one of {sorted(DISTRIBUTORS)}") from None


def assign(
    activities: Sequence[Activity],
    agents: Sequence[AgentInfo],
    kappa: int = 1,
    previous: Mapping[str, str] | None = None,
) -> Assignment:
    """Assign with the default `LsapDistributor` (see the module docstring)."""
    return LsapDistributor().assign(activities, agents, kappa=kappa, previous=previous)


__all__ = ["AssignConfig", "Assignment", "Distributor", "LsapDistributor", "ExactDistributor", "AStarDistributor", "RulesDistributor", "DISTRIBUTORS", "make_distributor", "assign"]
