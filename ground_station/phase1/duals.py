"""Optimality proof for a staffing solved on a subset of the (agent, activity) pairs.

The staffing problem (see `costs`) is the min-cost circulation on

    SRC -> agent i          capacity kappa, cost 0
    agent i -> activity j   capacity 1, cost C(i, j)          (only capable pairs)
    activity j -> SNK       one arc per slot rank k, capacity 1, cost -bonus(j, k)
    SNK -> SRC              unbounded, cost 0

A flow that is optimal on a subset of the agent -> activity arcs is optimal on all of them
iff node potentials pi exist with reduced cost c + pi(tail) - pi(head) >= 0 on every residual
arc of the full network. `potentials` computes pi as shortest-path distances from SRC in
the residual network of the subset (Bellman-Ford, vectorised per round; no negative cycle
exists because the subset's flow is optimal); `price` then evaluates C(i, j) + pi_i - pi_j
for every capable pair outside the subset and returns those below -tolerance: the arcs
that could still improve the flow. None left means the flow is optimal on the full network.

Why our own shortest paths: scipy's sparse LSAP and OR-Tools' min-cost flow return no
potentials through Python, HiGHS does (LP duals) but solving the LP costs several times the
LSAP; scipy's Bellman-Ford always runs |V| rounds (seconds here), while the vectorised
rounds below stop at the first round that changes nothing (~20-30 at 3000 agents).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ground_station.phase1.costs import CostParams, Problem, pair_cost, slot_start, slots

_INF = np.inf


class NotOptimalError(RuntimeError):
    """The residual network has a negative cycle: the flow handed in was not optimal."""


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
    agent: np.ndarray  # (n,) pi_i; inf where unreachable from SRC
    activity: np.ndarray  # (m,) pi_j
    rounds: int


@dataclass
class _Segments:
    """Values grouped by a sorted key, prepared once: `min(values)` per key each round."""

    heads: np.ndarray
    starts: np.ndarray
    size: int

    @classmethod
    def of(cls, keys_sorted: np.ndarray, size: int) -> "_Segments":
        heads, starts = np.unique(keys_sorted, return_index=True)
        return cls(heads, starts, size)

    def min(self, values: np.ndarray) -> np.ndarray:
        out = np.full(self.size, _INF)
        if self.heads.size:
            out[self.heads] = np.minimum.reduceat(values, self.starts)
        return out


def potentials(p: Problem, flow: Flow, kappa: int, tol: float = 1e-6, max_rounds: int | None = None) -> Potentials:
    """Shortest-path distances from SRC in the residual network of `flow` (pi_SRC = 0)."""
    n, m = p.n, p.m
    _, bonus = slots(p)
    first = slot_start(p)
    f = flow.staffed(m)
    load = flow.load(n)
    nxt = np.where(f < p.req, -bonus[np.minimum(first + f, bonus.size - 1)], _INF)  # j -> SNK, next rank
    back = np.where(f > 0, bonus[np.maximum(first + f - 1, 0)], _INF)  # SNK -> j, last rank used
    # forward residual arcs i -> j (no flow), grouped by j; backward j -> i (flow), grouped by i
    free = ~flow.x
    o = np.argsort(flow.aj[free], kind="stable")
    fi, fj, fc = flow.ai[free][o], flow.aj[free][o], flow.c[free][o]
    o = np.argsort(flow.ai[flow.x], kind="stable")
    bi, bj, bc = flow.ai[flow.x][o], flow.aj[flow.x][o], flow.c[flow.x][o]

    into_w, into_a = _Segments.of(fj, m), _Segments.of(bi, n)
    pa = np.where(load < kappa, 0.0, _INF)  # SRC -> i while i has capacity left
    pw = np.full(m, _INF)
    psnk = 0.0 if load.sum() > 0 else _INF  # SRC -> SNK, the reverse of the circulation's flow
    limit = max_rounds or (n + m + 3)
    for rounds in range(1, limit + 1):
        new_w = np.minimum(np.minimum(pw, into_w.min(pa[fi] + fc)), psnk + back)
        new_s = min(psnk, float(np.min(new_w + nxt, initial=_INF)))
        new_a = np.minimum(pa, into_a.min(new_w[bj] - bc))
        changed = bool(np.any(new_w < pw - tol) or np.any(new_a < pa - tol) or new_s < psnk - tol)
        pw, pa, psnk = new_w, new_a, new_s
        if not changed:
            break
    else:
        raise NotOptimalError(f"potentials did not settle in {limit} rounds (negative cycle)")
    # Arcs into SRC (i -> SRC while i carries flow, SNK -> SRC) need pi >= pi_SRC = 0.
    if psnk < -tol or (np.any(load > 0) and float(pa[load > 0].min()) < -tol):
        raise NotOptimalError("negative cycle through SRC: the flow is not optimal")
    return Potentials(pa, pw, rounds)


def price(
    cfg: CostParams,
    p: Problem,
    pot: Potentials,
    have: np.ndarray,
    trees: dict[int, tuple[np.ndarray, cKDTree]],
    tol: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """Capable pairs outside `have` (sorted keys i * m + j) with reduced cost < -tol.

    C(i, j) + pi_i - pi_j < 0 needs distance(i, j) < speed_g * (pi_j - penalty - pi_i)
    (stickiness pairs are always candidates, so never priced), so for every group g each
    activity's ball of radius speed_g * (pi_j - penalty_gj - min pi over g) in g's agent tree
    holds every pair that can enter; the balls are small because pi_j is about the cost of
    the marginal agent near j. The pairs found are then priced exactly.
    """
    m = p.m
    found_i: list[np.ndarray] = []
    found_j: list[np.ndarray] = []
    for g, (members, tree) in trees.items():
        pa = pot.agent[members]
        reach = np.isfinite(pa)
        if not reach.any():
            continue  # no agent of g is reachable: arcs out of them cannot be negative
        aj = np.flatnonzero(p.act_min <= g)
        slack = pot.activity[aj] - cfg.overcapability_penalty_s * (g - p.act_min[aj]) - float(pa[reach].min())
        live = slack > 0
        if not live.any():
            continue
        aj = aj[live]
        speed = float(p.speed[members[0]])
        radius = np.minimum(speed * slack[live] * (1.0 + 1e-9) + 1e-3, 1e12)  # inf -> every agent
        balls = tree.query_ball_point(p.act_pos[aj], radius, return_sorted=False)
        sizes = np.fromiter(map(len, balls), dtype=np.int64, count=len(balls))
        if sizes.sum() == 0:
            continue
        local = np.fromiter(itertools.chain.from_iterable(balls), dtype=np.int64, count=int(sizes.sum()))
        found_i.append(members[local])
        found_j.append(np.repeat(aj, sizes))
    if not found_i:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ci, cj = np.concatenate(found_i), np.concatenate(found_j)
    key = ci * m + cj
    new = ~np.isin(key, have, assume_unique=False)
    ci, cj = ci[new], cj[new]
    red = pair_cost(cfg, p, p.pos, ci, cj) + pot.agent[ci] - pot.activity[cj]
    neg = red < -tol
    return ci[neg], cj[neg]


__all__ = ["Flow", "Potentials", "NotOptimalError", "potentials", "price"]
