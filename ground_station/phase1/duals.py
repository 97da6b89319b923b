"""Optimality proof for a staffing solved on a subset of the (agent, activity) pairs.

The staffing problem (see `costs`) is the min-cost circulation on

    SRC -> agent i          capacity kappa, cost 0
    agent i -> activity j   capacity 1, cost C(i, j)          (only capable pairs)
    activity j -> SNK       one arc per slot rank k, capacity 1, cost -bonus(j, k)
    SNK -> SRC              unbounded, cost 0

A flow is optimal on the full network iff node potentials pi exist with reduced cost
c + pi(tail) - pi(head) >= 0 on every residual arc. `potentials` finds such pi for the
residual network of the candidate subset by label-correcting (Bellman-Ford) rounds,
vectorised, that stop at the first round that changes nothing: the fixed point is exactly
"every residual arc has reduced cost >= -tol". The labels are distances *to* SRC (on the
reversed network) and pi = -label: each node's smallest feasible potential. Distances
*from* SRC (the largest) gave an activity that only SNK reaches a price near its 1e7 slot
reward, and on a real fire nearly every outside pair priced negative. It starts from
infinity or from a guess -- last cycle's potentials: the instance changes little between
cycles, so a few rounds repair them. Every round only lowers labels, so a start needs no
care; a negative cycle (the flow is not optimal on the subset) never settles, and
`max_rounds` bounds the attempt (`NotOptimalError`). `raise_agents` then lifts each agent
to the most its in-arcs allow (still feasible; a seated agent's moves priced honestly),
and `price` evaluates C(i, j) + pi_i - pi_j for every capable pair outside the subset and
returns those below -tolerance: the arcs that could still improve the flow. None left
means the flow is optimal on the full network.

Why our own label-correcting: scipy's sparse and dense LSAP and OR-Tools' min-cost flow
return no potentials through Python, HiGHS does (LP duals) but solving the LP costs several
times the LSAP; scipy's Bellman-Ford always runs |V| rounds and takes no start.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ground_station.phase1.costs import CostParams, Problem, pair_cost, slot_start, slots

_INF = np.inf
_PRICE_K = 8
"""Nearest agents fetched per activity and group by `price` before it falls back to a ball query."""


class NotOptimalError(RuntimeError):
    """The residual network has a negative cycle (or did not settle in the rounds allowed):
    the flow handed in is not (proven) optimal on its arcs."""


@dataclass
class Flow:
    """A staffing on candidate arcs: arc a = (ai[a], aj[a]) with cost c[a] carries x[a]."""

    ai: np.ndarray
    aj: np.ndarray
    c: np.ndarray
    x: np.ndarray  # bool

    def load(self, n: int) -> np.ndarray:
        return np.bincount(self.ai[self.x], minlength=n)

    def staffed(self, m: int) -> np.ndarray:
        return np.bincount(self.aj[self.x], minlength=m)


@dataclass
class Potentials:
    agent: np.ndarray  # (n,) pi_i relative to pi_SRC = 0; inf where unreachable
    activity: np.ndarray  # (m,) pi_j
    rounds: int
    snk: float = _INF
    shift: float = 0.0
    """The label of SRC before the potentials were shifted to pi_SRC = 0: raw label = value +
    shift. Labels only fall from their start, so raw - start <= 0 per node (`price`'s `since`)."""


def residual_arcs(p: Problem, flow: Flow, kappa: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The residual network of `flow` as arc arrays (tail, head, cost, flow arc): nodes are
    agents 0..n-1, activities n..n+m-1, SRC = n+m, SNK = n+m+1; `flow arc` is the index of
    the agent -> activity arc a residual arc stands for (-1 for the SRC and SNK arcs, whose
    flow follows from the seats)."""
    n, m = p.n, p.m
    src, snk = n + m, n + m + 1
    _, bonus = slots(p)
    first = slot_start(p)
    f = flow.staffed(m)
    load = flow.load(n)
    free, held = ~flow.x, flow.x
    agents, acts = np.arange(n), np.arange(m)
    can_take, carries = load < kappa, load > 0
    nxt, last = f < p.req, f > 0
    top = max(bonus.size - 1, 0)
    parts = [
        (flow.ai[free], n + flow.aj[free], flow.c[free]),  # i -> j, no flow yet
        (n + flow.aj[held], flow.ai[held], -flow.c[held]),  # j -> i, undo a seat
        (np.full(int(can_take.sum()), src), agents[can_take], np.zeros(int(can_take.sum()))),
        (agents[carries], np.full(int(carries.sum()), src), np.zeros(int(carries.sum()))),
        (n + acts[nxt], np.full(int(nxt.sum()), snk), -bonus[np.minimum(first[nxt] + f[nxt], top)]),  # next rank
        (np.full(int(last.sum()), snk), n + acts[last], bonus[np.maximum(first[last] + f[last] - 1, 0)]),  # last rank used
        (np.array([snk]), np.array([src]), np.zeros(1)),
    ]
    if load.sum() > 0:
        parts.append((np.array([src]), np.array([snk]), np.zeros(1)))
    u = np.concatenate([q[0] for q in parts]).astype(np.int64)
    v = np.concatenate([q[1] for q in parts]).astype(np.int64)
    c = np.concatenate([q[2] for q in parts]).astype(np.float64)
    fa = np.full(u.size, -1, dtype=np.int64)
    nf = int(free.sum())
    fa[:nf] = np.flatnonzero(free)
    fa[nf : flow.x.size] = np.flatnonzero(held)
    return u, v, c, fa


def potentials(
    p: Problem,
    flow: Flow,
    kappa: int,
    tol: float = 1e-6,
    max_rounds: int | None = None,
    start: Potentials | None = None,
    reverse: bool = False,
) -> Potentials:
    """Potentials with every residual arc's reduced cost >= -tol (`NotOptimalError` if the
    rounds do not settle: a negative cycle, or `max_rounds` too few for this start).

    `reverse` (what `exact` uses): the labels are distances *to* SRC (label-correcting on
    the reversed residual network), pi = -label: each node's smallest feasible potential given pi_SRC = 0. That is the choice
    that certifies the most outside pairs: an activity's price is what its costliest seat
    pays, not the 1e7 slot reward a distance *from* SRC gives an activity reached only
    through SNK, which made nearly every outside pair "negative" on a real fire (staging
    points: hundreds of idle agents near every activity). Idle agents with no candidate arc
    (they cannot reach SRC) get pi_SRC, their largest feasible value.

    Without `reverse` (the default, as before): distances from SRC, pi = label, each node's
    largest feasible potential; nodes SRC cannot reach stay inf.

    Without `start`: from SRC alone. With `start`: label-correcting from those potentials
    (inf entries unknown); labels only fall from their start (so reversed, potentials only
    rise; forward, they only fall)."""
    net = _Network(p, flow, kappa, reverse)
    net.update(flow.x)
    pi = _initial(p, start, reverse)
    got, rounds, _ = net.relax(pi, np.flatnonzero(np.isfinite(pi)), tol, max_rounds or (p.n + p.m + 3), detect=0)
    if got is None:
        raise NotOptimalError(f"potentials did not settle in {rounds} rounds (negative cycle, or too few rounds)")
    return _normal(p, got, rounds, net.idle(flow.x), reverse)


@dataclass
class Settled:
    """What `settle` did: the seats it ended with, their potentials, the work."""

    x: np.ndarray
    pot: Potentials
    rounds: int
    cancelled: int
    """Negative cycles cancelled (each one strictly lowers the objective)."""


def settle(
    p: Problem,
    flow: Flow,
    kappa: int,
    tol: float = 1e-6,
    max_rounds: int = 400,
    start: Potentials | None = None,
    check_every: int = 4,
    reverse: bool = False,
) -> Settled | None:
    """Make `flow` optimal on its arcs and return it with its potentials, or None when
    `max_rounds` label-correcting rounds (all attempts together) did not get there.

    Label-correcting as in `potentials`, remembering which arc last lowered each label: a
    cycle of those predecessor arcs is a negative cycle of the residual network (the
    classical Bellman-Ford lemma), so it is cancelled at once -- its seats flipped, which
    strictly improves the staffing -- and the labels go on from where they are (only the
    nodes whose arcs changed, and those still falling, relax again). Cancelling every such
    cycle found (they are node-disjoint) repairs a staffing that changed a little, e.g. last
    cycle's optimum on this cycle's costs, in a few rounds, where a solver would start
    again from nothing. Each cancelled cycle lowers the objective, so this terminates.
    `check_every`: rounds between looks for cycles (each look costs a round's work; a
    staffing with many cycles -- a heuristic's, cold -- wants 1, a warm one rarely has any).
    `reverse`: as in `potentials` (`exact` prices with the reversed labels; the default keeps
    `astar`'s chain repair on the labels it was tuned with)."""
    x = flow.x.copy()
    net = _Network(p, flow, kappa, reverse)
    net.update(x)
    pi = _initial(p, start, reverse)
    active = np.flatnonzero(np.isfinite(pi))
    used = cancelled = 0
    while used < max_rounds:
        got, rounds, found = net.relax(pi, active, tol, max_rounds - used, detect=max(1, check_every))
        used += rounds
        if got is not None:
            return Settled(x, _normal(p, got, used, net.idle(x), reverse), used, cancelled)
        if found is None:
            return None
        pi, active, rings = found
        for ring in rings:
            x[ring] = ~x[ring]
        cancelled += len(rings)
        net.update(x)
    return None


def _initial(p: Problem, start: Potentials | None, reverse: bool) -> np.ndarray:
    """Labels from potentials: distances to SRC (reverse) label = -pi, unknown (non-finite)
    = inf; distances from SRC label = pi."""
    n, m = p.n, p.m
    lab = np.full(n + m + 2, _INF)
    if start is not None:
        pi = np.concatenate([start.agent, start.activity, [0.0, start.snk]])
        if reverse:
            ok = np.isfinite(pi)
            lab[ok] = -pi[ok]
        else:
            lab = pi
    lab[n + m] = 0.0
    return lab


def _normal(p: Problem, lab: np.ndarray, rounds: int, idle: np.ndarray, reverse: bool) -> Potentials:
    """Potentials pi = -label, shifted to pi_SRC = 0 (`shift`: the raw pi_SRC). A node that
    cannot reach SRC is an idle agent without candidate arcs (every activity reaches SNK or
    a seated agent, every seated agent SRC): its only residual in-arc is SRC -> it, cost 0,
    so pi_SRC is its largest feasible potential."""
    n, m = p.n, p.m
    if not reverse:
        shift = float(lab[n + m])
        pi = lab - shift
        return Potentials(pi[:n], pi[n : n + m], rounds, float(pi[n + m + 1]), shift)
    pi = -lab
    shift = float(pi[n + m])
    pi = pi - shift
    lost = ~np.isfinite(lab)
    if lost[n:].any() or (lost[:n] & ~idle).any():
        raise RuntimeError("duals: a node other than an idle agent cannot reach SRC (residual network malformed)")
    pi[:n][lost[:n]] = 0.0
    return Potentials(pi[:n], pi[n : n + m], rounds, float(pi[n + m + 1]), shift)


class _Network:
    """Every arc the residual network of a staffing on these candidate arcs can have,
    (`reverse`: reversed, labels are distances to SRC) sorted by tail once; `update(x)` says which exist for seats x and what the SNK arcs cost (the
    slot bonuses follow an activity's staffed count), so cancelling a cycle needs no rebuild."""

    def __init__(self, p: Problem, flow: Flow, kappa: int, reverse: bool = True) -> None:
        n, m = p.n, p.m
        self.p, self.kappa, self.flow = p, kappa, flow
        src, snk = n + m, n + m + 1
        e = flow.ai.size
        agents, acts = np.arange(n), np.arange(m)
        self.nodes = n + m + 2
        u = np.concatenate([flow.ai, n + flow.aj, np.full(n, src), agents, n + acts, np.full(m, snk), [snk, src]]).astype(np.int64)
        v = np.concatenate([n + flow.aj, flow.ai, agents, np.full(n, src), np.full(m, snk), n + acts, [src, snk]]).astype(np.int64)
        if reverse:  # labels are distances to SRC (see `potentials`)
            u, v = v, u
        self.fa_orig = np.concatenate([np.arange(e), np.arange(e), np.full(2 * n + 2 * m + 2, -1)]).astype(np.int64)
        self.cut = np.cumsum([0, e, e, n, n, m, m, 1, 1])
        o = np.argsort(u, kind="stable")
        self.order = o
        self.u, self.v, self.fa = u[o], v[o], self.fa_orig[o]
        self.indptr = np.searchsorted(self.u, np.arange(self.nodes + 1))
        _, self.bonus = slots(p)
        self.first = slot_start(p)
        self.depth = max(1, int(np.ceil(np.log2(self.nodes + 1))))

    def idle(self, x: np.ndarray) -> np.ndarray:
        """Agents carrying no seat under x."""
        return np.bincount(self.flow.ai[x], minlength=self.p.n) == 0

    def update(self, x: np.ndarray) -> None:
        p, flow, k = self.p, self.flow, self.cut
        f = np.bincount(flow.aj[x], minlength=p.m)
        load = np.bincount(flow.ai[x], minlength=p.n)
        top = max(self.bonus.size - 1, 0)
        alive = np.concatenate([~x, x, load < self.kappa, load > 0, f < p.req, f > 0, [True, bool(load.sum() > 0)]])
        cost = np.concatenate([
            flow.c, -flow.c, np.zeros(2 * p.n),
            -self.bonus[np.minimum(self.first + f, top)],  # j -> SNK: the next slot's reward
            self.bonus[np.maximum(self.first + f - 1, 0)],  # SNK -> j: give back the last slot's
            [0.0, 0.0],
        ])
        self.alive, self.c = alive[self.order], cost[self.order]

    def relax(self, pi: np.ndarray, active: np.ndarray, tol: float, limit: int, detect: int):
        """Rounds of relaxation from labels `pi` (copied), `active` the nodes whose out-arcs
        may be violated. Returns (labels, rounds, None) when no arc improves any label by more
        than tol; otherwise (None, rounds, found): with `detect` (> 0: look every `detect`
        rounds), `found` = (labels, nodes to
        relax next, the flow arcs of each negative cycle) at the round the predecessor graph
        first holds a cycle; None when `limit` ran out."""
        u, v, c, alive, indptr = self.u, self.v, self.c, self.alive, self.indptr
        pi = pi.copy()
        pred = np.full(self.nodes, -1, dtype=np.int64)
        for rounds in range(1, limit + 1):
            lo, hi = indptr[active], indptr[active + 1]
            size = hi - lo
            total = int(size.sum())
            if total == 0:
                return pi, rounds, None
            arc = np.repeat(lo - np.cumsum(size) + size, size) + np.arange(total)
            arc = arc[alive[arc]]
            head = v[arc]
            cand = pi[u[arc]] + c[arc]
            better = cand < pi[head] - tol
            if not better.any():
                return pi, rounds, None
            arc, head, cand = arc[better], head[better], cand[better]
            np.minimum.at(pi, head, cand)
            hit = cand == pi[head]
            active, first = np.unique(head[hit], return_index=True)
            pred[active] = arc[hit][first]
            if detect and rounds % detect == 0:
                rings = self._cycles(pred, tol)
                if rings:
                    nodes = np.concatenate([active, np.concatenate([r[1] for r in rings]), [self.p.n + self.p.m, self.p.n + self.p.m + 1]])
                    return None, rounds, (pi, np.unique(nodes), [r[0] for r in rings])
        return None, limit, None

    def _cycles(self, pred: np.ndarray, tol: float) -> list[tuple[np.ndarray, np.ndarray]]:
        """Negative cycles of the predecessor graph: (flow arcs to flip, nodes) each."""
        nodes = self.nodes
        parent = np.append(np.where(pred >= 0, self.u[np.maximum(pred, 0)], nodes), nodes)  # sentinel: none
        jump = parent
        for _ in range(self.depth):  # 2^depth >= nodes steps: a walk that never ends is on a cycle
            jump = jump[jump]
        on = jump[:nodes]
        reps = np.unique(on[on < nodes])
        if reps.size == 0:
            return []
        out: list[tuple[np.ndarray, np.ndarray]] = []
        seen: set[int] = set()
        par = parent.tolist()
        for r in reps.tolist():
            if r in seen:
                continue
            ring = [r]
            k = par[r]
            while k != r:
                ring.append(k)
                k = par[k]
            seen.update(ring)
            ring_a = np.array(ring)
            arcs = pred[ring_a]
            if float(self.c[arcs].sum()) < -tol:
                flip = self.fa[arcs]
                out.append((flip[flip >= 0], ring_a))
        return out


def raise_agents(p: Problem, flow: Flow, kappa: int, pot: Potentials) -> Potentials:
    """`pot` with every agent's potential raised to the most its residual in-arcs allow
    (SRC -> i at 0 while it has room, j -> i at pi_j - C(i, j) for each seat), activities
    kept: still feasible (an agent's out-arcs only gain; its in-arcs are the bound).

    For pricing: the minimal potentials of `potentials` price a seated agent's move as if
    leaving its seat were free; raised, its pair (i, j') costs C(i, j') - C(i, seat) +
    pi_seat - pi_j', the honest price of the move, and several times fewer pairs look
    negative. Not as a `start`: from raised agents the activities' labels would ratchet
    up call after call."""
    load = flow.load(p.n)
    top = np.where(load < kappa, 0.0, _INF)
    np.minimum.at(top, flow.ai[flow.x], pot.activity[flow.aj[flow.x]] - flow.c[flow.x])
    agent = np.where(np.isfinite(top), np.maximum(top, pot.agent), pot.agent)
    return Potentials(agent, pot.activity, pot.rounds, pot.snk, pot.shift)


def min_reduced_cost(p: Problem, flow: Flow, kappa: int, pot: Potentials) -> float:
    """The smallest reduced cost over the residual arcs whose ends have finite potentials:
    >= -tol means `pot` certifies the flow on its arcs (what `potentials` settles on)."""
    u, v, c, _ = residual_arcs(p, flow, kappa)
    pi = np.concatenate([pot.agent, pot.activity, [0.0, pot.snk]])
    ok = np.isfinite(pi[u]) & np.isfinite(pi[v])
    return float(np.min(c[ok] + pi[u[ok]] - pi[v[ok]], initial=_INF))


def price(
    cfg: CostParams,
    p: Problem,
    pot: Potentials,
    have: np.ndarray,
    trees: dict[int, tuple[np.ndarray, cKDTree]] | None = None,
    tol: float = 1e-6,
    near_s: float = 0.0,
    since: Potentials | None = None,
    activities: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capable pairs outside `have` (sorted keys i * m + j) with reduced cost < -tol, as
    (agents, activities), and the keys of those with reduced cost < near_s (a superset:
    the pairs worth offering the next, slightly changed, instance).

    C(i, j) + pi_i - pi_j < 0 needs distance(i, j) + w_i < R_j with, for group g,
    w_i = speed_g * (pi_i - min pi over g) >= 0 and R_j = speed_g * (pi_j - penalty_gj -
    min pi over g) (stickiness pairs are always candidates, so never priced). As
    sqrt(d^2 + w^2) <= d + w, every such pair lies in the ball of radius R_j about
    (x_j, y_j, 0) among the points (x_i, y_i, w_i): one 3-d KD-tree query per group finds a
    small superset (agents whose potential is high drop out), which is then priced exactly.
    `trees` is accepted for compatibility and unused.

    `since`: potentials under which every pair outside `have` was already priced >= -tol
    (`pot`'s raw values, `pot` + `pot.shift`, on the same scale: `pot` was label-corrected
    from `since`). A pair's reduced cost changed by (change of pi_i) - (change of pi_j), so
    only pairs whose agent's potential fell or whose activity's rose can have turned
    negative: only they are priced (`potentials` raises potentials, so mostly activities).
    `activities` (a mask, without `since`): only the pairs of those activities.
    """
    del trees
    if activities is not None:
        if since is not None:
            raise ValueError("price: activities and since together are not supported")
        return _price(cfg, p, pot, have, tol, near_s, None, activities)
    if since is None:
        return _price(cfg, p, pot, have, tol, near_s, None, None)
    with np.errstate(invalid="ignore"):  # inf - inf (never reached): unchanged
        fell = ((pot.agent + pot.shift) - since.agent < 0) | (np.isfinite(pot.agent) & ~np.isfinite(since.agent))
        rose = ((pot.activity + pot.shift) - since.activity > 0) | (np.isfinite(pot.activity) != np.isfinite(since.activity))
    parts = [_price(cfg, p, pot, have, tol, near_s, fell, None), _price(cfg, p, pot, have, tol, near_s, None, rose)]
    ni, nj, near = (np.concatenate(x) for x in zip(*parts))
    if parts[0][2].size and parts[1][2].size:  # a pair of a fallen agent and a risen activity is in both
        neg, near = unique_keys(ni * p.m + nj), unique_keys(near)
        ni, nj = neg // p.m, neg % p.m
    return ni, nj, near


def _price(cfg: CostParams, p: Problem, pot: Potentials, have: np.ndarray, tol: float, near_s: float,
           agents: np.ndarray | None, acts: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`price` over the agents (mask) x activities (mask) given; None: all."""
    m = p.m
    found_i: list[np.ndarray] = []
    found_j: list[np.ndarray] = []
    if acts is not None and not acts.any():
        none = np.zeros(0, dtype=np.int64)
        return none, none, none
    for g in np.unique(p.group).tolist():
        members = np.flatnonzero(p.group == g)
        if agents is not None:
            members = members[agents[members]]
            if members.size == 0:
                continue
        pa = pot.agent[members]
        reach = np.isfinite(pa)
        if not reach.any():
            continue  # no agent of g is reachable: arcs out of them cannot be negative
        members, pa = members[reach], pa[reach]
        aj = np.flatnonzero((p.act_min <= g) if acts is None else (p.act_min <= g) & acts)
        if aj.size == 0:
            continue
        base = float(pa.min())
        speed = float(p.speed[members[0]])
        slack = pot.activity[aj] - cfg.overcapability_penalty_s * (g - p.act_min[aj]) - base + max(near_s, 0.0)
        live = slack > tol
        if not live.any():
            continue
        aj, slack = aj[live], slack[live]
        wide = ~np.isfinite(slack)  # unreachable activity: every capable agent may enter
        if wide.any():
            found_i.append(np.tile(members, int(wide.sum())))
            found_j.append(np.repeat(aj[wide], members.size))
            aj, slack = aj[~wide], slack[~wide]
            if aj.size == 0:
                continue
        pts = np.column_stack([p.pos[members], speed * (pa - base)])
        tree = cKDTree(pts)
        q = np.column_stack([p.act_pos[aj], np.zeros(aj.size)])
        radius = speed * slack * (1.0 + 1e-9) + 1e-3
        # The k nearest within the largest radius, as arrays (ball queries return a Python
        # list per activity: thousands of objects per call for the garbage collector); the
        # activities whose k-th neighbour is still inside their ball get a ball query.
        k = min(_PRICE_K, members.size)
        dist, idx = tree.query(q, k=k, distance_upper_bound=float(radius.max()))
        dist, idx = dist.reshape(aj.size, k), idx.reshape(aj.size, k)
        inside = dist <= radius[:, None]
        full = inside[:, -1].copy() if members.size > k else np.zeros(aj.size, dtype=bool)  # not a view: rows are cleared next
        inside[full] = False
        rows, cols = np.nonzero(inside)
        found_i.append(members[idx[rows, cols]])
        found_j.append(aj[rows])
        if full.any():
            balls = tree.query_ball_point(q[full], radius[full], return_sorted=False)
            sizes = np.fromiter(map(len, balls), dtype=np.int64, count=len(balls))
            local = np.fromiter(itertools.chain.from_iterable(balls), dtype=np.int64, count=int(sizes.sum()))
            found_i.append(members[local])
            found_j.append(np.repeat(aj[full], sizes))
    none = np.zeros(0, dtype=np.int64)
    if not found_i:
        return none, none, none
    ci, cj = np.concatenate(found_i), np.concatenate(found_j)
    red = pair_cost(cfg, p, p.pos, ci, cj) + pot.agent[ci] - pot.activity[cj]
    near = red < max(near_s, -tol)
    ci, cj, red = ci[near], cj[near], red[near]
    key = ci * m + cj
    if key.size and have.size:
        at = np.minimum(np.searchsorted(have, key), have.size - 1)
        new = have[at] != key
        ci, cj, red, key = ci[new], cj[new], red[new], key[new]
    neg = red < -tol
    return ci[neg], cj[neg], key


def unique_keys(keys: np.ndarray) -> np.ndarray:
    """Sorted unique int64 keys (sort + mask: numpy's hash-based `unique` is several times
    slower on these arrays)."""
    k = np.sort(keys.astype(np.int64, copy=False))
    if k.size < 2:
        return k
    return k[np.r_[True, k[1:] != k[:-1]]]


__all__ = ["Flow", "Potentials", "NotOptimalError", "Settled", "settle", "potentials", "price", "raise_agents", "residual_arcs", "min_reduced_cost", "unique_keys"]
