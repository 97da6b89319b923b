"""`ExactDistributor` ("exact"): the proven optimum of the objective in `costs`, the
yardstick every other distributor is measured against (issue 9, item 4(b)).

Same objective and constraints as `lsap` (capability, r(w), kappa(a), travel time by the
group's speed, over-capability penalty, stickiness as the switching cost, the slots' fill
rewards), solved exactly by column generation:

1. Candidate arcs: each agent's `knn` nearest capable activities, each activity's `knn`
   nearest agents of every capable group, the previous pairs, a maximum-cardinality
   backbone (so the subset can staff as many slots as the full problem), and the arcs that
   mattered in the previous call (warm start: last flow + arcs added by pricing).
2. Solve on the candidates with a maintained solver: kappa = 1 is an LSAP over agents x
   slots, scipy's sparse LAPJVsp (`min_weight_full_bipartite_matching`); kappa > 1 is the
   min-cost flow LP for HiGHS (a network matrix: the simplex vertex is integral).
3. Prove it on every capable pair: node potentials from the residual network
   (`duals.potentials`), reduced costs of all pairs outside the subset (`duals.price`).
   Pairs with negative reduced cost join the candidates and step 2 runs again; when none is
   left the staffing is optimal for the full problem (to `tolerance_s` per arc).
4. Agents left idle join as extras exactly as in `lsap` (`costs.place_extras`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from scipy.optimize import linprog
from scipy.sparse import coo_array
from scipy.sparse.csgraph import min_weight_full_bipartite_matching
from scipy.spatial import cKDTree

from shared.activities import Activity
from shared.groups import Group
from ground_station.phase1.costs import (
    FILL_S,
    PRIORITY_S,
    AssignConfig,
    Problem,
    backbone_matching,
    build_problem,
    finite_inputs,
    pair_cost,
    place_extras,
    slot_start,
    slots,
)
from ground_station.phase1.decompose import AgentInfo
from ground_station.phase1.duals import Flow, potentials, price

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExactConfig:
    knn: int = 8
    """Initial candidates: nearest capable activities per agent, nearest agents per group per activity."""
    warm_start: bool = True
    """Seed the candidates with the arcs that mattered in the previous call (by agent and activity id)."""
    tolerance_s: float = 1e-6
    """Reduced cost below -tolerance_s (seconds) makes a pair enter."""
    max_rounds: int = 50
    """Solve/price rounds before giving up; in practice 1-3."""


@dataclass
class ExactStats:
    """What the last `assign` did: rounds of solve + price, arcs, where the time went."""

    rounds: int = 0
    arcs: int = 0
    added: int = 0
    bf_rounds: int = 0
    seconds: dict[str, float] = field(default_factory=dict)

    def tick(self, part: str, t0: float) -> float:
        t1 = time.perf_counter()
        self.seconds[part] = self.seconds.get(part, 0.0) + t1 - t0
        return t1


class ExactDistributor:
    """The exact optimum by column generation (see the module docstring)."""

    name = "exact"

    def __init__(self, config: AssignConfig | None = None, exact: ExactConfig | None = None) -> None:
        self.cfg = config or AssignConfig()
        self.exact = exact or ExactConfig()
        self.stats = ExactStats()
        self._warm: set[tuple[str, str]] = set()
        self._priced: np.ndarray = np.zeros(0, dtype=np.int64)
        """Keys i * m + j of the arcs pricing added in the last `staff` call."""

    def assign(
        self,
        activities: Sequence[Activity],
        agents: Sequence[AgentInfo],
        kappa: int = 1,
        previous: Mapping[str, str] | None = None,
    ) -> dict[str, list[Activity]]:
        if kappa < 1:
            raise ValueError(f"kappa must be >= 1, got {kappa}")
        ids = [a.agent_id for a in agents]
        if len(set(ids)) != len(ids):
            raise ValueError("duplicate agent ids")
        out: dict[str, list[Activity]] = {aid: [] for aid in ids}
        ag, acts = finite_inputs(activities, agents)
        if not ag or not acts:
            return out
        p = build_problem(acts, ag, previous or {})
        warm = self._warm_arcs(ag, acts) if self.exact.warm_start else None
        held, flow = self.staff(p, kappa, warm)
        if self.exact.warm_start:
            self._remember(flow, self._priced, ag, acts)
        place_extras(self.cfg, p, held)
        for i, js in enumerate(held):
            out[ag[i].agent_id] = [acts[j] for j in js]
        return out

    # ------------------------------------------------------------------ solve
    def staff(self, p: Problem, kappa: int, warm: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[list[list[int]], Flow]:
        """The optimal staffing (agent index -> activity indices, extras not placed)."""
        st = self.stats = ExactStats()
        priced: list[np.ndarray] = []
        t = time.perf_counter()
        trees = _group_trees(p)
        ai, aj = self._candidates(p, trees, warm)
        t = st.tick("candidates", t)
        for st.rounds in range(1, self.exact.max_rounds + 1):
            c = pair_cost(self.cfg, p, p.pos, ai, aj)
            x = _solve_lsap(p, ai, aj, c) if kappa == 1 else _solve_flow_lp(p, ai, aj, c, kappa)
            flow = Flow(ai, aj, c, x)
            t = st.tick("solve", t)
            pot = potentials(p, flow, kappa, tol=self.exact.tolerance_s)
            st.bf_rounds += pot.rounds
            t = st.tick("potentials", t)
            ni, nj = price(self.cfg, p, pot, ai * p.m + aj, trees, tol=self.exact.tolerance_s)
            t = st.tick("pricing", t)
            if ni.size == 0:
                break
            st.added += ni.size
            priced.append(ni * p.m + nj)
            key = np.union1d(ai * p.m + aj, priced[-1])
            ai, aj = key // p.m, key % p.m
        else:
            log.warning("exact distributor: still improving after %d rounds; returning the last staffing", self.exact.max_rounds)
        st.arcs = ai.size
        # Remember for the next call the arcs no nearest-neighbour list would give: those
        # priced in now, and the remembered ones still near tight (reduced cost < 1 s).
        keep = np.concatenate(priced) if priced else np.zeros(0, dtype=np.int64)
        if warm is not None and warm[0].size:
            wi, wj = warm
            red = pair_cost(self.cfg, p, p.pos, wi, wj) + pot.agent[wi] - pot.activity[wj]
            keep = np.union1d(keep, (wi * p.m + wj)[red < 1.0])
        self._priced = keep
        held: list[list[int]] = [[] for _ in range(p.n)]
        for i, j in zip(flow.ai[flow.x].tolist(), flow.aj[flow.x].tolist()):
            held[i].append(j)
        return held, flow

    def _candidates(self, p: Problem, trees: dict[int, tuple[np.ndarray, cKDTree]], warm: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
        k = self.exact.knn
        ci: list[np.ndarray] = []
        cj: list[np.ndarray] = []
        for g, (members, tree) in trees.items():
            aj = np.flatnonzero(p.act_min <= g)
            if aj.size == 0:
                continue
            ka, kw = min(k, aj.size), min(k, members.size)
            _, nn = cKDTree(p.act_pos[aj]).query(p.pos[members], k=list(range(1, ka + 1)))
            ci.append(np.repeat(members, ka))
            cj.append(aj[nn.ravel()])
            _, nn = tree.query(p.act_pos[aj], k=list(range(1, kw + 1)))
            ci.append(members[nn.ravel()])
            cj.append(np.repeat(aj, kw))
        has_prev = np.flatnonzero(p.prev >= 0)
        ci.append(has_prev)
        cj.append(p.prev[has_prev])
        slot_act, _ = slots(p)
        bi, bs = backbone_matching(p, p.pos, np.arange(p.n), np.arange(slot_act.size), slot_act)
        ci.append(bi)
        cj.append(slot_act[bs])
        if warm is not None:
            ci.append(warm[0])
            cj.append(warm[1])
        i, j = np.concatenate(ci).astype(np.int64), np.concatenate(cj).astype(np.int64)
        ok = p.group[i] >= p.act_min[j]
        key = np.unique(i[ok] * p.m + j[ok])
        return key // p.m, key % p.m

    # ------------------------------------------------------------------ warm start
    def _remember(self, flow: Flow, priced: np.ndarray, ag: Sequence[AgentInfo], acts: Sequence[Activity]) -> None:
        """Keep the arcs that carried flow or had to be priced in (the ones no nearest-
        neighbour list finds); arcs the candidate lists give anyway need no memory."""
        m = len(acts)
        keys = np.union1d(flow.ai[flow.x] * m + flow.aj[flow.x], priced)
        self._warm = {(ag[i].agent_id, acts[j].id) for i, j in zip((keys // m).tolist(), (keys % m).tolist())}

    def _warm_arcs(self, ag: Sequence[AgentInfo], acts: Sequence[Activity]) -> tuple[np.ndarray, np.ndarray] | None:
        if not self._warm:
            return None
        a_index = {a.agent_id: i for i, a in enumerate(ag)}
        w_index = {w.id: j for j, w in enumerate(acts)}
        pairs = [(a_index[a], w_index[w]) for a, w in self._warm if a in a_index and w in w_index]
        if not pairs:
            return None
        arr = np.array(pairs, dtype=np.int64)
        return arr[:, 0], arr[:, 1]


def _group_trees(p: Problem) -> dict[int, tuple[np.ndarray, cKDTree]]:
    """Agent indices and a KD-tree of their positions, per group present."""
    out: dict[int, tuple[np.ndarray, cKDTree]] = {}
    for g in Group:
        members = np.flatnonzero(p.group == int(g))
        if members.size:
            out[int(g)] = (members, cKDTree(p.pos[members]))
    return out


def _short_of_agents(p: Problem) -> bool:
    """Whether some slots cannot be staffed at all: capabilities nest, so every slot can be
    staffed iff for every level L the slots needing >= L are at most the agents >= L."""
    for level in Group:
        if int((p.req * (p.act_min >= level)).sum()) > int((p.group >= level).sum()):
            return True
    return False


def _solve_lsap(p: Problem, ai: np.ndarray, aj: np.ndarray, c: np.ndarray) -> np.ndarray:
    """kappa = 1: the LSAP agents x slots on the candidate arcs (scipy's LAPJVsp); which arcs carry flow.

    Every column (slot) must be matched, so a slot that may stay open gets a dummy row at
    the cost of leaving it open. Dummies are only needed when agents are short somewhere:
    otherwise the optimum staffs every slot (the fill reward dominates) and the backbone in
    the candidates guarantees the full matching; the dummies would double the rows.
    """
    slot_act, bonus = slots(p)
    first = slot_start(p)
    n_slots = slot_act.size
    reps = p.req[aj]
    arc = np.repeat(np.arange(ai.size), reps)
    rank = np.arange(arc.size) - np.repeat(np.cumsum(reps) - reps, reps)
    col = first[aj[arc]] + rank
    # A constant per slot keeps the weights positive without changing the optimum: every
    # full matching matches each slot once.
    offset = FILL_S + 2.0 * PRIORITY_S + float(np.abs(c).max(initial=0.0)) + 1.0
    w = offset + c[arc] - bonus[col]
    rows = ai[arc]
    dummies = _short_of_agents(p)
    for attempt in (dummies, True):
        if attempt:
            r = np.concatenate([rows, p.n + np.arange(n_slots)])
            cc = np.concatenate([col, np.arange(n_slots)])
            ww = np.concatenate([w, np.full(n_slots, offset)])
        else:
            r, cc, ww = rows, col, w
        graph = coo_array((ww, (r, cc)), shape=(p.n + n_slots * attempt, n_slots)).tocsr()
        try:
            mr, mc = min_weight_full_bipartite_matching(graph)
            break
        except ValueError:
            if attempt:
                raise
            log.debug("no full matching on the candidates: retrying with dummy rows")
    real = mr < p.n
    staffed = np.full(p.n, -1, dtype=np.int64)
    staffed[mr[real]] = slot_act[mc[real]]
    return staffed[ai] == aj


def _solve_flow_lp(p: Problem, ai: np.ndarray, aj: np.ndarray, c: np.ndarray, kappa: int) -> np.ndarray:
    """kappa > 1: the min-cost flow LP on the candidate arcs (HiGHS); which arcs carry flow."""
    slot_act, bonus = slots(p)
    nv, ns = ai.size, slot_act.size
    cost = np.r_[c, -bonus]
    # activity j: sum_i x_ij - sum_slots(j) y = 0 (flow conservation at the activity)
    a_eq = coo_array(
        (np.r_[np.ones(nv), -np.ones(ns)], (np.r_[aj, slot_act], np.r_[np.arange(nv), nv + np.arange(ns)])),
        shape=(p.m, nv + ns),
    ).tocsr()
    a_ub = coo_array((np.ones(nv), (ai, np.arange(nv))), shape=(p.n, nv + ns)).tocsr()
    res = linprog(cost, A_ub=a_ub, b_ub=np.full(p.n, float(kappa)), A_eq=a_eq, b_eq=np.zeros(p.m), bounds=(0.0, 1.0), method="highs-ds")
    if res.status != 0:
        raise RuntimeError(f"exact distributor: the flow LP failed ({res.message})")
    x = res.x[:nv]
    if np.abs(x - np.rint(x)).max(initial=0.0) > 1e-6:
        raise RuntimeError("exact distributor: the flow LP returned a fractional vertex")
    return x > 0.5


__all__ = ["ExactConfig", "ExactStats", "ExactDistributor"]
