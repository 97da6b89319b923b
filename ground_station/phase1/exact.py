"""`ExactDistributor` ("exact"): the proven optimum of the objective in `costs`, the
yardstick every other distributor is measured against (issue 9, item 4(b)).

Same objective and constraints as `lsap` (capability, r(w), kappa(a), travel time by the
group's speed, over-capability penalty, stickiness as the switching cost, the slots' fill
rewards), solved exactly by column generation on the min-cost flow of `duals`:

1. Candidate arcs. Cold: each agent's `knn` nearest capable activities, each activity's
   `knn` nearest agents of every capable group, the previous pairs. Warm (the previous
   call's memory, by agent and activity id): its staffing, the pairs its proof priced in,
   a few per activity (`remember_per_activity`) of those it found within `near_s` of
   entering, the previous pairs -- the instance moves a little between
   cycles, so these stand in for the nearest-neighbour lists (`warm_knn` = 0).
2. A staffing optimal on the candidates. Warm: last call's staffing (trimmed to today's
   r(w) and kappa) repaired by `duals.settle` -- label-correcting from last call's
   potentials, every negative cycle cancelled as it shows -- which needs no solver when
   little changed. Cold, or when the repair does not settle in `repair_rounds`: the solver,
   kappa = 1 an LSAP over agents x slots (scipy's sparse LAPJVsp), kappa > 1 the min-cost
   flow LP for HiGHS (a network matrix: the simplex vertex is integral), on the candidates
   plus a maximum-cardinality backbone (so the subset can staff as many slots as the
   full problem).
   Crowded (kappa = 1): on a real fire the fleet waits on a few staging points, every
   activity's nearest agents are the same crowd and the optimum sends agents far past
   them (its seats' rank among an activity's nearest agents reaches 300 of 3000), so the
   nearest-neighbour candidates are poor and column generation needs many rounds of huge
   networks. When the first pricing of a sample of activities finds more than
   `dense_above` negative pairs per slot, one dense LSAP over every capable agent x slot
   pair (scipy's LAPJV, `_solve_dense`) gives the optimum; the proof then starts from its
   seats alone and only has to find its prices. The next call goes dense at once while
   the optimum stays outside the nearest-neighbour lists (`crowded_share`): a warm repair
   of a crowded staffing, even one whose ids all carried over, took longer than the solve.
3. Prove it on every capable pair: node potentials of the residual network (from
   `potentials` or `settle`: each node's smallest feasible potential, then the agents'
   raised to the most their in-arcs allow, `duals.raise_agents`), reduced costs of all
   pairs outside the subset (`duals.price`). Negative pairs join the candidates (partial
   pricing: each activity's `enter_per_activity` most negative; all of them after a dense
   solve), the staffing is repaired (or re-solved when more than `resolve_above` entered)
   and priced again -- then, when every negative pair entered, only the pairs whose agent's
   potential fell or whose activity's rose, the only ones that can have turned negative.
   When no pair is left the staffing is optimal for the full problem (to `tolerance_s` per
   arc): `last_proof` keeps the flow and the potentials that show it.
4. Agents left idle join as extras exactly as in `lsap` (`costs.place_extras`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment, linprog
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
from ground_station.phase1.duals import Flow, Potentials, potentials, price, raise_agents, settle, unique_keys

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExactConfig:
    knn: int = 6
    """Initial candidates: nearest capable activities per agent, nearest agents per group per activity."""
    warm_knn: int = 0
    """Nearest-neighbour candidates when warm: last call's near-tight pairs stand in for them."""
    warm_start: bool = True
    """Start from the previous call (by agent and activity id): its staffing, its potentials
    and the arcs that mattered. Needs no equal instance: whatever changed, the proof decides."""
    tolerance_s: float = 1e-6
    """Reduced cost below -tolerance_s (seconds) makes a pair enter."""
    near_s: float = 10.0
    """Pairs within this reduced cost (seconds) of entering are offered to the next call
    (warm start): the instance moves a little, and a proof that needs no new pair saves a
    round of pricing."""
    max_rounds: int = 50
    """Proof rounds (potentials + pricing) before giving up; in practice 1-3 (5-8 after a
    dense solve of a crowded fire: the prices of an optimum found without them)."""
    resolve_above: int = 1000
    """A pricing round that adds more pairs than this re-solves instead of repairing."""
    enter_per_activity: int = 32
    """Partial pricing: per activity, at most this many of its most negative outside pairs
    enter per round; the rest are priced again next round."""
    remember_per_activity: int = 8
    """Per activity, at most this many of the pairs within `near_s` of entering are offered
    to the next call (a crowded staging point puts hundreds of idle agents within seconds)."""
    dense_above: float = 30.0
    """kappa = 1: when the first pricing (of a sample of activities, scaled up) finds more
    negative pairs than this many per slot, solve once densely (scipy's LAPJV on every
    capable agent x slot pair) ..."""
    dense_sample: int = 8
    """... pricing every dense_sample-th activity for that test ..."""
    warm_carry_share: float = 0.9
    """... except in a warm call that kept at least this share of the slots' seats (same
    ids): it tests its full first pricing, which it runs anyway ..."""
    crowded_share: float = 0.05
    """... and the next call solves densely at once while more than this share of the
    optimal seats lies outside the cold nearest-neighbour lists."""
    dense_max_entries: int = 6_000_000
    """... when agents x slots is at most this (float64, 8 bytes each; twice that at the peak
    of building it: ~96 MB at 6M)."""
    repair_rounds: int = 400
    """Label-correcting rounds (`duals.settle`, with negative-cycle cancelling) allowed to
    make a staffing optimal that was not solved on its current arcs -- the previous call's,
    or one that pricing just gave new arcs; past them the solver runs (always safe)."""


@dataclass
class ExactStats:
    """What the last `assign` did: rounds of proof, solver calls, arcs, where the time went."""

    rounds: int = 0
    solves: int = 0
    """Solver (LAPJVsp / flow LP) calls; 0 when the previous staffing was proven optimal as it is."""
    arcs: int = 0
    added: int = 0
    cancelled: int = 0
    """Negative cycles cancelled while repairing a warm or extended staffing."""
    bf_rounds: int = 0
    dense: bool = False
    """The dense LSAP solved this call (a crowded instance: see `ExactConfig.dense_above`)."""
    seconds: dict[str, float] = field(default_factory=dict)

    def tick(self, part: str, t0: float) -> float:
        t1 = time.perf_counter()
        self.seconds[part] = self.seconds.get(part, 0.0) + t1 - t0
        return t1


@dataclass
class Warm:
    """The previous call, mapped onto this call's indices (agents i, activities j)."""

    flow_i: np.ndarray
    flow_j: np.ndarray
    """The previous staffing's seats."""
    arc_i: np.ndarray
    arc_j: np.ndarray
    """Arcs no nearest-neighbour list gives but the last proof needed."""
    start: Potentials | None
    """The previous potentials (inf for agents and activities that are new)."""


@dataclass
class _Memory:
    agent_ids: list[str]
    act_ids: list[str]
    flow_i: np.ndarray
    flow_j: np.ndarray
    arc_i: np.ndarray
    arc_j: np.ndarray
    pot: Potentials


class ExactDistributor:
    """The exact optimum by column generation (see the module docstring)."""

    name = "exact"

    def __init__(self, config: AssignConfig | None = None, exact: ExactConfig | None = None) -> None:
        self.cfg = config or AssignConfig()
        self.exact = exact or ExactConfig()
        self.stats = ExactStats()
        self._memory: _Memory | None = None
        self._kept = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
        self._pot: Potentials | None = None
        self._crowded = False
        """The last call needed the dense solve and will again (see `ExactConfig.crowded_share`)."""
        self.last_proof: tuple[Flow, Potentials] | None = None
        """The last staffing (on its arcs) and the potentials that prove it optimal: for checks."""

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
        agent_ids, act_ids = [a.agent_id for a in ag], [w.id for w in acts]
        warm = self._warm(agent_ids, act_ids) if self.exact.warm_start else None
        held, flow = self.staff(p, kappa, warm)
        if self.exact.warm_start:
            self._remember(flow, agent_ids, act_ids)
        place_extras(self.cfg, p, held)
        for a, js in zip(ag, held):
            if js:
                out[a.agent_id] = [acts[js[0]]] if len(js) == 1 else [acts[j] for j in js]
        return out

    # ------------------------------------------------------------------ solve
    def staff(self, p: Problem, kappa: int, warm: Warm | None = None) -> tuple[list[list[int]], Flow]:
        """The optimal staffing (agent index -> activity indices, extras not placed)."""
        X = self.exact
        st = self.stats = ExactStats()
        m = p.m
        n_slots = int(p.req.sum())
        t = time.perf_counter()
        can_dense = kappa == 1 and p.n * n_slots <= X.dense_max_entries
        start = warm.start if warm is not None else None
        # Solve densely at once when last call was crowded (on a real fire's later rounds,
        # with stable activity ids, the warm repair of a crowded staffing did not settle in
        # `repair_rounds` and cost a sparse solve before the dense one anyway).
        carried = 0 if warm is None else int(warm.flow_i.size)
        dense = can_dense and self._crowded
        if dense:
            # Last call was crowded (its optimum lay beyond the nearest-neighbour lists):
            # solve densely at once; the proof starts from the seats (and stickiness pairs).
            keys, c, x = self._dense_start(p, np.zeros(0, dtype=np.int64))
            start = None  # last call's prices, on another crowd, make far more pairs negative
            st.solves += 1
            t = st.tick("solve", t)
        else:
            keys = self._candidates(p, warm)
            c = pair_cost(self.cfg, p, p.pos, keys // m, keys % m)
            x = _seats(p, keys, warm.flow_i, warm.flow_j, kappa) if warm is not None else None
            t = st.tick("candidates", t)
        ai, aj = keys // m, keys % m
        solved = False
        priced: list[np.ndarray] = []
        pot: Potentials | None = None
        priced_pot: Potentials | None = None  # the last potentials every outside pair was priced under
        tested = False
        for st.rounds in range(1, X.max_rounds + 1):
            if x is None:
                keys, c = self._with_backbone(p, keys, c)
                ai, aj = keys // m, keys % m
                x = _solve_lsap(p, ai, aj, c) if kappa == 1 else _solve_flow_lp(p, ai, aj, c, kappa)
                st.solves += 1
                solved = True
                t = st.tick("solve", t)
            flow = Flow(ai, aj, c, x)
            if solved:  # optimal on these arcs: its potentials must settle
                pot = potentials(p, flow, kappa, tol=X.tolerance_s, start=start, reverse=True)
            else:  # warm, dense, or with new arcs: repair it (cancel negative cycles) or solve afresh
                done = settle(p, flow, kappa, tol=X.tolerance_s, max_rounds=X.repair_rounds, start=start, reverse=True)
                if done is None:
                    st.bf_rounds += X.repair_rounds
                    x = None
                    t = st.tick("potentials", t)
                    continue
                x, pot = done.x, done.pot
                flow = Flow(ai, aj, c, x)
                st.cancelled += done.cancelled
            st.bf_rounds += pot.rounds
            start = pot  # the minimal potentials: the next label-correcting starts there
            pot = raise_agents(p, flow, kappa, pot)  # ... and the raised ones are priced
            t = st.tick("potentials", t)
            first, tested = not tested, True  # the first pricing of this call decides on dense
            if can_dense and not dense and first and carried < X.warm_carry_share * n_slots:
                # A sample of the activities first: when their outside pairs are negative by
                # the thousand, the candidates miss the long moves (agents crowded at staging
                # points, the nearest ones all taken) and column generation would need many
                # rounds of huge networks: one dense LSAP (scipy's LAPJV, every capable
                # pair) gives the optimum instead, and the proof only has to find its prices.
                sample = np.zeros(m, dtype=bool)
                sample[:: X.dense_sample] = True
                si, _, _ = price(self.cfg, p, pot, keys, tol=X.tolerance_s, activities=sample)
                if si.size * (m / max(int(sample.sum()), 1)) > X.dense_above * n_slots:
                    keys, c, x = self._dense_start(p, keys)
                    ai, aj = keys // m, keys % m
                    dense, solved = True, False
                    st.solves += 1
                    t = st.tick("solve", t)
                    continue
                t = st.tick("pricing", t)
            # Priced in full once; after that only the pairs whose potentials moved the wrong
            # way (the rest cannot have turned negative: see `duals.price`). After a dense
            # solve only the negatives: the crowd within near_s of entering is large there.
            ni, nj, near = price(self.cfg, p, pot, keys, tol=X.tolerance_s, near_s=0.0 if dense else X.near_s, since=priced_pot)
            t = st.tick("pricing", t)
            if ni.size == 0:
                break
            if can_dense and not dense and first and ni.size > X.dense_above * n_slots:
                # (the same test on a warm call's full pricing, which had to run anyway)
                keys, c, x = self._dense_start(p, keys)
                ai, aj = keys // m, keys % m
                dense, solved = True, False
                st.solves += 1
                t = st.tick("solve", t)
                continue
            if dense:  # optimal already: every negative pair enters, only the prices move
                near, complete = unique_keys(ni * m + nj), True
            else:
                # Partial pricing: each activity's `enter_per_activity` most negative pairs.
                # Entering every negative (and near) pair of a crowded instance made 700k-arc
                # networks, whose solves and potentials took seconds.
                near, complete = _cheapest_per_activity(self.cfg, p, pot, ni * m + nj, X.enter_per_activity, X.tolerance_s)
            # `since` needs every outside pair priced >= -tol: only when all negatives entered.
            priced_pot = pot if complete else None
            st.added += near.size
            priced.append(near)
            keys, c, x = _merge(keys, c, x, near, pair_cost(self.cfg, p, p.pos, near // m, near % m))
            ai, aj = keys // m, keys % m
            # The staffing may no longer be optimal on the larger set: repair it, or -- when
            # many pairs entered (a cold start) -- solve again, which is then quicker.
            solved = False
            if near.size > X.resolve_above and not dense:
                x = None
        else:
            raise RuntimeError(f"exact distributor: not proven optimal after {X.max_rounds} rounds")
        assert pot is not None
        st.arcs, st.dense = keys.size, dense
        if can_dense:
            self._crowded = dense and self._outside_knn(p, flow) > X.crowded_share
        # Remember for the next call the arcs no nearest-neighbour list would give: those
        # priced in now, the remembered ones still near tight, and (a few per activity) the
        # pairs outside the candidates that came within near_s of entering.
        near, _ = _cheapest_per_activity(self.cfg, p, pot, near, X.remember_per_activity, X.tolerance_s)
        keep = np.concatenate(priced + [near]) if priced else near
        if warm is not None and warm.arc_i.size:
            wi, wj = warm.arc_i, warm.arc_j
            red = pair_cost(self.cfg, p, p.pos, wi, wj) + pot.agent[wi] - pot.activity[wj]
            keep = np.concatenate([keep, (wi * m + wj)[red < X.near_s]])
        keep = unique_keys(keep)
        self._kept = (keep // m, keep % m)
        self._pot = start  # minimal: see `duals.raise_agents`
        self.last_proof = (flow, pot)
        held: list[list[int]] = [[] for _ in range(p.n)]
        for i, j in zip(flow.ai[flow.x].tolist(), flow.aj[flow.x].tolist()):
            held[i].append(j)
        return held, flow

    def _dense_start(self, p: Problem, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The dense optimum's seats as a flow on `keys` + the seats + the stickiness pairs
        (which `price` never prices, so they must be candidates)."""
        m = p.m
        seats = _solve_dense(self.cfg, p)
        has_prev = np.flatnonzero(p.prev >= 0)
        ok = p.group[has_prev] >= p.act_min[p.prev[has_prev]]
        keys = unique_keys(np.concatenate([keys, seats, has_prev[ok] * m + p.prev[has_prev[ok]]]))
        x = np.zeros(keys.size, dtype=bool)
        x[np.searchsorted(keys, seats)] = True
        return keys, pair_cost(self.cfg, p, p.pos, keys // m, keys % m), x

    def _outside_knn(self, p: Problem, flow: Flow) -> float:
        """Share of the seats that no cold nearest-neighbour list holds (crowding)."""
        seats = unique_keys(flow.ai[flow.x] * p.m + flow.aj[flow.x])
        if seats.size == 0:
            return 0.0
        knn = self._candidates(p, None)
        at = np.minimum(np.searchsorted(knn, seats), max(knn.size - 1, 0))
        return float(np.mean(knn[at] != seats)) if knn.size else 1.0

    def _candidates(self, p: Problem, warm: Warm | None) -> np.ndarray:
        """Sorted keys i * m + j of the initial candidate arcs (capable pairs only)."""
        # Warm, last call's near-tight pairs stand in for the nearest-neighbour lists.
        k = self.exact.knn if warm is None or warm.arc_i.size == 0 else self.exact.warm_knn
        ci: list[np.ndarray] = []
        cj: list[np.ndarray] = []
        for g, (members, tree) in _group_trees(p).items() if k > 0 else ():
            aj = np.flatnonzero(p.act_min <= g)
            if aj.size == 0:
                continue
            ka, kw = min(k, aj.size), min(k, members.size)
            _, nn = cKDTree(p.act_pos[aj]).query(p.pos[members], k=ka)
            ci.append(np.repeat(members, ka))
            cj.append(aj[np.asarray(nn).reshape(-1)])
            _, nn = tree.query(p.act_pos[aj], k=kw)
            ci.append(members[np.asarray(nn).reshape(-1)])
            cj.append(np.repeat(aj, kw))
        has_prev = np.flatnonzero(p.prev >= 0)
        ci.append(has_prev)
        cj.append(p.prev[has_prev])
        if warm is not None:
            ci += [warm.flow_i, warm.arc_i]
            cj += [warm.flow_j, warm.arc_j]
        i, j = np.concatenate(ci).astype(np.int64), np.concatenate(cj).astype(np.int64)
        ok = p.group[i] >= p.act_min[j]
        return unique_keys(i[ok] * p.m + j[ok])

    def _with_backbone(self, p: Problem, keys: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Add a maximum-cardinality matching's arcs, so that the solver on the subset can
        staff as many slots as the full problem (only needed when the solver runs)."""
        slot_act, _ = slots(p)
        bi, bs = backbone_matching(p, p.pos, np.arange(p.n), np.arange(slot_act.size), slot_act)
        bk = unique_keys(bi * p.m + slot_act[bs])
        at = np.minimum(np.searchsorted(keys, bk), max(keys.size - 1, 0))
        bk = bk[keys[at] != bk] if keys.size else bk
        if bk.size == 0:
            return keys, c
        keys2, c2, _ = _merge(keys, c, np.zeros(keys.size, dtype=bool), bk, pair_cost(self.cfg, p, p.pos, bk // p.m, bk % p.m))
        return keys2, c2

    # ------------------------------------------------------------------ warm start
    def _remember(self, flow: Flow, agent_ids: list[str], act_ids: list[str]) -> None:
        """Keep (by index into this call's id lists) the staffing, its potentials and the
        arcs that had to be priced in (the ones no nearest-neighbour list finds)."""
        assert self._pot is not None
        self._memory = _Memory(
            agent_ids=agent_ids, act_ids=act_ids,  # for `_warm`
            flow_i=flow.ai[flow.x].copy(), flow_j=flow.aj[flow.x].copy(),
            arc_i=self._kept[0], arc_j=self._kept[1], pot=self._pot,
        )

    def _warm(self, agent_ids: list[str], act_ids: list[str]) -> Warm | None:
        mem = self._memory
        if mem is None:
            return None
        a_map = _index_map(mem.agent_ids, agent_ids)
        w_map = _index_map(mem.act_ids, act_ids)

        def pairs(i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            ni, nj = a_map[i], w_map[j]
            ok = (ni >= 0) & (nj >= 0)
            return ni[ok], nj[ok]

        fi, fj = pairs(mem.flow_i, mem.flow_j)
        wi, wj = pairs(mem.arc_i, mem.arc_j)
        agent = np.full(len(agent_ids), np.inf)
        act = np.full(len(act_ids), np.inf)
        agent[a_map[a_map >= 0]] = mem.pot.agent[a_map >= 0]
        act[w_map[w_map >= 0]] = mem.pot.activity[w_map >= 0]
        return Warm(fi, fj, wi, wj, Potentials(agent, act, 0, mem.pot.snk))


def _index_map(old: list[str], new: list[str]) -> np.ndarray:
    """Old index -> new index of the same id (-1 if gone); the same list (the usual case
    between cycles) maps to itself without a dictionary."""
    if old == new:
        return np.arange(len(new), dtype=np.int64)
    where = {x: i for i, x in enumerate(new)}
    return np.array([where.get(x, -1) for x in old], dtype=np.int64)


def _seats(p: Problem, keys: np.ndarray, fi: np.ndarray, fj: np.ndarray, kappa: int) -> np.ndarray | None:
    """The previous seats as a flow on `keys`, trimmed to today's r(w) and kappa (None if
    there are none): a feasible staffing whose optimality the proof then decides."""
    if fi.size == 0:
        return None
    ok = p.group[fi] >= p.act_min[fj]
    fi, fj = fi[ok], fj[ok]
    o = np.lexsort((fi, fj))
    fi, fj = fi[o], fj[o]
    rank_j = np.arange(fj.size) - np.searchsorted(fj, fj)
    keep = rank_j < p.req[fj]
    fi, fj = fi[keep], fj[keep]
    o = np.lexsort((fj, fi))
    fi, fj = fi[o], fj[o]
    keep = (np.arange(fi.size) - np.searchsorted(fi, fi)) < kappa
    fk = unique_keys(fi[keep] * p.m + fj[keep])
    at = np.minimum(np.searchsorted(keys, fk), keys.size - 1)
    x = np.zeros(keys.size, dtype=bool)
    x[at[keys[at] == fk]] = True
    return x


def _solve_dense(cfg: AssignConfig, p: Problem) -> np.ndarray:
    """kappa = 1: the optimal seats (sorted keys i * m + j) by scipy's dense LSAP over every
    capable agent x slot pair; a slot that may stay open gets a dummy column (as the dummy
    rows of `_solve_lsap`).

    The matrix is slots x agents (scipy's rows are the smaller side; it would transpose a
    copy), slots ordered by their nearest capable agent's cost: scipy augments row by row,
    and on a crowded fire placing the slots next to the crowd first shortens the later
    augmenting paths (0-33 % less time on the probe's rounds, same optimum)."""
    slot_act, bonus = slots(p)
    order = np.argsort(_nearest_cost(cfg, p)[slot_act], kind="stable")
    sa = slot_act[order]
    # `pair_cost` - bonus, written out in place (hypot and broadcast temporaries cost
    # several times this); rounding may differ in the last bit, which the proof (on
    # `pair_cost`) then settles.
    w = p.act_pos[sa, 0][:, None] - p.pos[None, :, 0]
    w *= w
    dy = p.act_pos[sa, 1][:, None] - p.pos[None, :, 1]
    dy *= dy
    w += dy
    del dy
    np.sqrt(w, out=w)
    w *= (1.0 / p.speed)[None, :]
    levels = np.arange(int(p.group.max()) + 1)[None, :]
    over = levels - p.act_min[sa][:, None]  # (slot, group level)
    extra = np.where(over < 0, np.inf, cfg.overcapability_penalty_s * np.maximum(over, 0)) - bonus[order][:, None]
    w += extra[:, p.group]
    has_prev = np.flatnonzero(p.prev >= 0)
    if has_prev.size:  # stickiness on every slot of the agent's previous activity
        reps = p.req[p.prev[has_prev]]
        slot = np.repeat(slot_start(p)[p.prev[has_prev]], reps) + (np.arange(reps.sum()) - np.repeat(np.cumsum(reps) - reps, reps))
        row_of = np.empty_like(order)
        row_of[order] = np.arange(order.size)
        w[row_of[slot], np.repeat(has_prev, reps)] -= cfg.stickiness_bonus_s
    if _short_of_agents(p):
        dummy = np.full((sa.size, sa.size), np.inf)
        np.fill_diagonal(dummy, 0.0)
        w = np.hstack([w, dummy])
    rows, cols = linear_sum_assignment(w)
    real = cols < p.n
    return unique_keys(cols[real] * p.m + sa[rows[real]])


def _nearest_cost(cfg: AssignConfig, p: Problem) -> np.ndarray:
    """Per activity, C to its nearest capable agent (without stickiness): KD-trees per group."""
    best = np.full(p.m, np.inf)
    for g, (members, tree) in _group_trees(p).items():
        aj = np.flatnonzero(p.act_min <= g)
        if aj.size == 0:
            continue
        d, _ = tree.query(p.act_pos[aj], k=1)
        cost = d / float(p.speed[members[0]]) + cfg.overcapability_penalty_s * (g - p.act_min[aj])
        best[aj] = np.minimum(best[aj], cost)
    return best


def _cheapest_per_activity(cfg: AssignConfig, p: Problem, pot: Potentials, keys: np.ndarray, k: int, tol: float
                           ) -> tuple[np.ndarray, bool]:
    """The keys (sorted) of each activity's k pairs of least reduced cost, and whether every
    negative one is among them."""
    ai, aj = keys // p.m, keys % p.m
    red = pair_cost(cfg, p, p.pos, ai, aj) + pot.agent[ai] - pot.activity[aj]
    o = np.lexsort((red, aj))
    rank = np.arange(o.size) - np.searchsorted(aj[o], aj[o])
    take = o[rank < k]
    left = o[rank >= k]
    return unique_keys(keys[take]), not bool((red[left] < -tol).any())


def _merge(keys: np.ndarray, c: np.ndarray, x: np.ndarray, new: np.ndarray, new_c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sorted keys with `new` (not present) added, their costs, and the flow (new arcs empty)."""
    k = np.concatenate([keys, new])
    o = np.argsort(k, kind="stable")
    return k[o], np.concatenate([c, new_c])[o], np.concatenate([x, np.zeros(new.size, dtype=bool)])[o]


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


__all__ = ["ExactConfig", "ExactStats", "ExactDistributor", "Warm"]
