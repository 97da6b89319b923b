"""`AStarDistributor` ("astar"): the paper's heuristic A* task distributor (issue 9, item
4(a); paper 3.3 and A.3.2), for the same objective and constraints as `lsap` and `exact`
(`costs`: slots from r(w), fill rewards, C(a, w), capability, kappa).

Search space (as the paper describes it):

* a *state* is a partial assignment: the activities 0..d-1 of the *danger order*
  (`rules.danger_order`: most demanding required group first, then complexity c(w) --
  decompose's danger quotient -- descending) have been given their agents; the state
  records each agent's load (how many activities it holds, packed in one integer);
* a *move* staffs the next activity in danger order with a set of capable agents that
  still have capacity (at most r(w), one seat each);
* g = the objective of the seats placed so far: sum of C(a, w) - the slots' fill rewards
  (which carry the danger quotient: complex activities' first slots are worth most);
* h = sum over the activities still to staff of the best that activity could do *alone*
  with the agents still free (its r(w) cheapest capable free agents, each seat's C - fill
  reward, or fewer seats if that is better). Dropping the agents' competition makes h a
  lower bound: **admissible**, so A* returns the optimum when it is allowed to finish.

What is exact and what is bounded:

1. **Exhaustive** (small instances, `exhaustive_max_agents`): A* with a priority queue,
   every subset of the free capable agents (0..r(w) of them) as a move, the admissible h
   above. If it reaches a complete assignment within `exhaustive_max_nodes` expansions
   the result is the proven optimum of the objective (`stats.exhaustive` is True).
2. **Bounded** (otherwise, or when the node budget runs out): the same g and h, but the
   frontier is a beam of `beam` states per depth (ranked by f = g + h, states with the
   same loads merged) and a move picks r(w) of the activity's r(w) + `extra` quickest
   free candidates; candidates are each capable group's `knn` nearest agents, and h
   bounds every agent outside those lists by the list's last cost (still admissible).
   Moves always staff as many seats as there are free capable agents (the fill reward
   dominates travel, and the danger order then staffs as many slots as possible when
   kappa = 1).

What is added to the paper's search (stated post-passes, not A*; measured in
bench_assign.py, docs/benchmarks.md): the sequential search fixes the most dangerous
activities first and cannot see what its early choices cost later ones (alone it is
+14-17 % above the optimum at 300-3000 agents). Two repairs keep every agent on the search's
own candidate lists:

* `_chain_repair` (default): the staffing as a flow on the (activity, listed agent) arcs,
  every negative cycle of its residual network cancelled (`duals.settle`): ejection chains
  (a takes b's seat, b takes c's, ... or a free agent starts the chain), which undo the
  early choices that cost most. It ends at the best staffing on those lists -- not the
  exact optimum, which prices every capable pair: +0.06 % above it at 300 and +0.23 % at
  3000 agents on a fresh instance (the issue's 2 % is met);
* `_repair` (off by default): replace and swap moves (2-chains and 2-cycles), the earlier
  post-pass: +3.1 % at 300, +4.6 % at 3000.

Nothing here proves optimality: the gap to `exact` is measured.

kappa > 1 is supported like `lsap` and `exact`: an agent stays free while its load is
below kappa, and it flies its activities nearest-next (`rules.flight_order`). Agents left
idle join as extras (`costs.place_extras`), as in every distributor.
"""

from __future__ import annotations

import heapq
import itertools
import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from shared.groups import Group
from ground_station.phase1.costs import AssignConfig, Problem, pair_cost, slot_start, slots
from ground_station.phase1.duals import Flow, settle, unique_keys
from ground_station.phase1.rules import StaffingDistributor, danger_order

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AStarConfig:
    exhaustive_max_agents: int = 12
    """Try the exhaustive A* (the optimum) up to this many agents."""
    exhaustive_max_nodes: int = 20_000
    """Expanded states after which the exhaustive search gives up for the bounded one."""
    beam: int = 1
    """Bounded search: states kept per depth. Measured at 300 agents (before the repair) a
    beam of 16 instead of 1 takes the gap from 13.5 % to 9.9 % at 12x the time; the repair
    gains more, so the default is 1."""
    extra: int = 1
    """Bounded search: a move picks r(w) of the activity's r(w) + extra quickest free candidates."""
    knn: int = 10
    """Bounded search: candidate agents per capable group per activity."""
    repair_passes: int = 0
    """Bounded search: passes of the replace/swap repair after the search (0: none). The
    chain repair below subsumes it (bench_assign's cold 3000 x 1500: search + swaps +4.6 %,
    search + chains +0.23 % above the optimum), so it is off."""
    chain_rounds: int = 2000
    """Bounded search: label-correcting rounds for the chain repair (`_chain_repair`, 0: none)."""


@dataclass
class AStarStats:
    exhaustive: bool = False
    """True when the exhaustive A* finished: the staffing is the optimum of the objective."""
    expanded: int = 0
    """States expanded (both searches together)."""
    chains: int = 0
    """Chains (negative cycles) the chain repair cancelled; -1 when it ran out of rounds."""


@dataclass
class _Node:
    """A state of the bounded search: the loads after staffing order[:depth]."""

    f: float
    g: float
    h: float
    load: int
    parent: "_Node | None"
    act: int
    picked: tuple[int, ...]


class _Loads:
    """Each agent's load packed in one Python int (`bits` per agent): immutable, so a
    child state costs one addition, and states with the same loads compare equal."""

    def __init__(self, n: int, kappa: int) -> None:
        self.n, self.kappa = n, kappa
        self.bits = next(b for b in (1, 2, 4, 8, 16) if (1 << b) > kappa)
        self.mask = (1 << self.bits) - 1

    def of(self, load: int, i: int) -> int:
        return (load >> (self.bits * i)) & self.mask

    def free(self, load: int, i: int) -> bool:
        return self.of(load, i) < self.kappa

    def add(self, load: int, agents: Sequence[int]) -> int:
        return load + sum(1 << (self.bits * i) for i in agents)

    def array(self, load: int) -> np.ndarray:
        raw = np.frombuffer(load.to_bytes((self.n * self.bits + 7) // 8 or 1, "little"), dtype=np.uint8)
        b = np.unpackbits(raw, bitorder="little")[: self.n * self.bits].reshape(self.n, self.bits)
        return b @ (1 << np.arange(self.bits))


def _best_alone(costs: Sequence[float], bonus: Sequence[float]) -> float:
    """The best an activity does alone with seats at `costs` (ascending): min over how many
    seats f of sum_{k<f} (cost_k - bonus_k); 0 if no seat pays."""
    best = total = 0.0
    for c, b in zip(costs, bonus):
        total += c - b
        best = min(best, total)
    return best


class AStarDistributor(StaffingDistributor):
    """The heuristic A* distributor with the danger-quotient order (see the module docstring)."""

    name = "astar"

    def __init__(self, config: AssignConfig | None = None, astar: AStarConfig | None = None) -> None:
        self.cfg = config or AssignConfig()
        self.astar = astar or AStarConfig()
        self.stats = AStarStats()


    def staff(self, p: Problem, kappa: int) -> list[list[int]]:
        """The staffing (agent index -> activity indices, extras not placed)."""
        self.stats = AStarStats()
        slot_act, bonus = slots(p)
        first = slot_start(p)
        self._bonus = [bonus[first[j] : first[j] + p.req[j]].tolist() for j in range(p.m)]
        self._order = danger_order(p).tolist()
        held = None
        if p.n <= self.astar.exhaustive_max_agents:
            held = self._exhaustive(p, kappa)
            self.stats.exhaustive = held is not None
        if held is None:
            held = self._bounded(p, kappa)
            if self.astar.repair_passes:
                self._repair(p, kappa, held)
            if self.astar.chain_rounds:
                held = self._chain_repair(p, kappa, held)
        return held

    # ------------------------------------------------------------------ exhaustive A*
    def _exhaustive(self, p: Problem, kappa: int) -> list[list[int]] | None:
        L = _Loads(p.n, kappa)
        c = pair_cost(self.cfg, p, p.pos, np.arange(p.n)[:, None], np.arange(p.m)[None, :])
        capable = [np.flatnonzero(p.group >= p.act_min[j]).tolist() for j in range(p.m)]
        order = self._order

        def alone(j: int, load: int) -> float:
            return _best_alone(sorted(c[i, j] for i in capable[j] if L.free(load, i))[: p.req[j]], self._bonus[j])

        def h(depth: int, load: int) -> float:
            return sum(alone(j, load) for j in order[depth:])

        tie = itertools.count()
        # (f, tie, depth, load, g, picks): picks is the path as nested tuples (cheap to share)
        frontier: list = [(h(0, 0), next(tie), 0, 0, 0.0, None)]
        while frontier:
            f, _, depth, load, g, path = heapq.heappop(frontier)
            if depth == p.m:
                held: list[list[int]] = [[] for _ in range(p.n)]
                while path is not None:
                    path, j, agents = path
                    for i in agents:
                        held[i].append(j)
                return held
            self.stats.expanded += 1
            if self.stats.expanded > self.astar.exhaustive_max_nodes:
                log.debug("astar: exhaustive search over its node budget; bounded search instead")
                return None
            j = order[depth]
            free = [i for i in capable[j] if L.free(load, i)]
            for s in range(min(p.req[j], len(free)) + 1):
                for agents in itertools.combinations(free, s):
                    g2 = g + _best_alone_exact(sorted(c[i, j] for i in agents), self._bonus[j])
                    load2 = L.add(load, agents)
                    heapq.heappush(frontier, (g2 + h(depth + 1, load2), next(tie), depth + 1, load2, g2, (path, j, agents)))
        return None  # unreachable: the empty move always exists

    # ------------------------------------------------------------------ bounded search
    def _candidates(self, p: Problem) -> tuple[list[list[int]], list[list[float]], list[float]]:
        """Per activity: candidate agents sorted by C(a, w), their costs, and a lower bound on
        C(a, w) for every agent not listed (inf when every capable agent is listed)."""
        k = self.astar.knn
        ci: list[np.ndarray] = []
        cj: list[np.ndarray] = []
        floor = np.full(p.m, np.inf)
        for g in Group:
            members = np.flatnonzero(p.group == int(g))
            aj = np.flatnonzero(p.act_min <= int(g))
            if members.size == 0 or aj.size == 0:
                continue
            kk = min(k, members.size)
            dist, nn = cKDTree(p.pos[members]).query(p.act_pos[aj], k=list(range(1, kk + 1)))
            ci.append(members[nn.ravel()])
            cj.append(np.repeat(aj, kk))
            if members.size > kk:  # unlisted agents of g are at least the kk-th distance away
                speed = p.speed[members[0]]
                bound = dist[:, -1] / speed + self.cfg.overcapability_penalty_s * (int(g) - p.act_min[aj])
                floor[aj] = np.minimum(floor[aj], bound)
        has_prev = np.flatnonzero(p.prev >= 0)  # the stickiness pairs: cheaper than distance says
        ci.append(has_prev)
        cj.append(p.prev[has_prev])
        i, j = np.concatenate(ci), np.concatenate(cj)
        ok = p.group[i] >= p.act_min[j]
        key = np.unique(i[ok] * p.m + j[ok])
        i, j = key // p.m, key % p.m
        c = pair_cost(self.cfg, p, p.pos, i, j)
        srt = np.lexsort((i, c, j))
        i, j, c = i[srt], j[srt], c[srt]
        cut = np.searchsorted(j, np.arange(p.m + 1))
        cands = [i[cut[a] : cut[a + 1]].tolist() for a in range(p.m)]
        costs = [c[cut[a] : cut[a + 1]].tolist() for a in range(p.m)]
        return cands, costs, floor.tolist()

    def _bounded(self, p: Problem, kappa: int) -> list[list[int]]:
        A = self.astar
        L = _Loads(p.n, kappa)
        cands, costs, floor = self._candidates(p)
        self._cands = cands
        order = self._order
        rank = {j: d for d, j in enumerate(order)}
        claims: list[list[int]] = [[] for _ in range(p.n)]  # agent -> activities listing it
        for j in range(p.m):
            for i in cands[j]:
                claims[i].append(j)
        bonus, req = self._bonus, p.req.tolist()

        def alone(j: int, load: int) -> float:
            seats: list[float] = []
            for i, c in zip(cands[j], costs[j]):
                if L.free(load, i):
                    seats.append(c)
                    if len(seats) == req[j]:
                        break
            if len(seats) < req[j] and floor[j] < np.inf:
                seats += [floor[j]] * (req[j] - len(seats))  # unlisted agents cost at least floor
            return _best_alone(seats, bonus[j])

        root_h = sum(alone(j, 0) for j in order)
        beam = [_Node(root_h, 0.0, root_h, 0, None, -1, ())]
        for depth, j in enumerate(order):
            children: dict[int, _Node] = {}
            for node in beam:
                self.stats.expanded += 1
                free = [(c, i) for i, c in zip(cands[j], costs[j]) if L.free(node.load, i)][: req[j] + A.extra]
                if len(free) < req[j] and floor[j] < np.inf:
                    free = self._scan(p, j, L, node.load, req[j] + A.extra)  # the lists ran dry
                h_rest = node.h - alone(j, node.load)
                s = min(req[j], len(free))
                for pick in itertools.combinations(free, s):
                    agents = tuple(i for _, i in pick)
                    g = node.g + _best_alone_exact([c for c, _ in pick], bonus[j])
                    load = L.add(node.load, agents)
                    h = h_rest
                    # only agents that are now full change what later activities can do alone
                    touched = {w for i in agents if not L.free(load, i) for w in claims[i] if rank[w] > depth}
                    for w in touched:
                        h += alone(w, load) - alone(w, node.load)
                    old = children.get(load)
                    if old is None or g < old.g:
                        children[load] = _Node(g + h, g, h, load, node, j, agents)
            if children:
                beam = heapq.nsmallest(A.beam, children.values(), key=lambda nd: nd.f)
        held: list[list[int]] = [[] for _ in range(p.n)]
        node: _Node | None = beam[0]
        while node is not None and node.act >= 0:
            for i in node.picked:
                held[i].append(node.act)
            node = node.parent
        return held

    # ------------------------------------------------------------------ local repair
    def _repair(self, p: Problem, kappa: int, held: list[list[int]]) -> None:
        """Improve the bounded search's staffing in place with moves that keep every
        activity's seat count (so the fill rewards, and the number of staffed slots, stay
        as the search left them; the objective then changes by the travel cost alone):

        * replace: a seat's agent gives way to a listed candidate with spare capacity;
        * swap: two seated agents exchange activities (capabilities and one seat per
          activity respected).

        A sequential search fixes early activities before it sees the later ones' needs;
        these exchanges undo the worst of those choices. Stops at a local optimum or after
        `repair_passes` passes. Not part of A*: a stated post-pass, measured in the bench."""
        cfg = self.cfg
        px, py = p.pos[:, 0].tolist(), p.pos[:, 1].tolist()
        wx, wy = p.act_pos[:, 0].tolist(), p.act_pos[:, 1].tolist()
        spd, grp, prev = p.speed.tolist(), p.group.tolist(), p.prev.tolist()
        amin = p.act_min.tolist()
        pen, stick = cfg.overcapability_penalty_s, cfg.stickiness_bonus_s

        def cost(i: int, j: int) -> float:
            d = ((px[i] - wx[j]) ** 2 + (py[i] - wy[j]) ** 2) ** 0.5 / spd[i]
            return d + pen * max(0, grp[i] - amin[j]) - (stick if prev[i] == j else 0.0)

        cands = self._cands
        holders: list[set[int]] = [set() for _ in range(p.m)]
        for i, js in enumerate(held):
            for j in js:
                holders[j].add(i)
        eps = 1e-9
        for _ in range(self.astar.repair_passes):
            improved = False
            for j in range(p.m):
                for i in list(holders[j]):
                    if i not in holders[j]:
                        continue
                    c_ij = cost(i, j)
                    for i2 in cands[j]:
                        if i2 == i or i2 in holders[j]:
                            continue
                        if len(held[i2]) < kappa:  # replace i by a free i2
                            if cost(i2, j) < c_ij - eps:
                                holders[j].discard(i); holders[j].add(i2)
                                held[i].remove(j); held[i2].append(j)
                                improved = True
                                break
                            continue
                        for j2 in held[i2]:  # swap: i takes i2's j2, i2 takes j
                            if grp[i] < amin[j2] or i in holders[j2]:
                                continue
                            if cost(i, j2) + cost(i2, j) < c_ij + cost(i2, j2) - eps:
                                holders[j].discard(i); holders[j].add(i2)
                                holders[j2].discard(i2); holders[j2].add(i)
                                held[i].remove(j); held[i].append(j2)
                                held[i2].remove(j2); held[i2].append(j)
                                improved = True
                                break
                        else:
                            continue
                        break
            if not improved:
                break

    def _chain_repair(self, p: Problem, kappa: int, held: list[list[int]]) -> list[list[int]]:
        """Exchanges along chains of seats on the search's own candidate lists (and each
        agent's `knn` nearest capable activities): the staffing as a flow on those arcs,
        every negative cycle of its residual
        network cancelled (`duals.settle`) -- a cycle is an ejection chain (agent a takes b's
        seat, b takes c's, ..., or a free agent starts it), the generalisation of `_repair`'s
        replace (a 2-chain) and swap (a 2-cycle). Ends at the best staffing on those lists or
        after `chain_rounds` rounds (then the staffing stays as it was). Not part of A*: a
        stated post-pass; it never looks at a pair outside the search's candidate lists, so it
        is not the exact optimum (which prices every capable pair)."""
        m = p.m
        ci = [np.asarray(c, dtype=np.int64) for c in self._cands] + [np.array([i for i, js in enumerate(held) for _ in js], dtype=np.int64)]
        cj = [np.full(len(c), j, dtype=np.int64) for j, c in enumerate(self._cands)] + [np.array([j for js in held for j in js], dtype=np.int64)]
        for g in np.unique(p.group).tolist():  # and each agent's nearest capable activities
            members, aj = np.flatnonzero(p.group == g), np.flatnonzero(p.act_min <= g)
            k = min(self.astar.knn, aj.size)
            if k == 0:
                continue
            _, nn = cKDTree(p.act_pos[aj]).query(p.pos[members], k=k)
            ci.append(np.repeat(members, k))
            cj.append(aj[np.asarray(nn).reshape(-1)])
        keys = unique_keys(np.concatenate(ci) * m + np.concatenate(cj))
        ai, aj = keys // m, keys % m
        seat = unique_keys(np.array([i * m + j for i, js in enumerate(held) for j in js], dtype=np.int64))
        x = np.zeros(keys.size, dtype=bool)
        x[np.searchsorted(keys, seat)] = True
        flow = Flow(ai, aj, pair_cost(self.cfg, p, p.pos, ai, aj), x)
        done = settle(p, flow, kappa, max_rounds=self.astar.chain_rounds, check_every=1)
        self.stats.chains = done.cancelled if done is not None else -1
        if done is None:
            return held
        out: list[list[int]] = [[] for _ in range(p.n)]
        for i, j in zip(ai[done.x].tolist(), aj[done.x].tolist()):
            out[i].append(j)
        return out

    def _scan(self, p: Problem, j: int, L: _Loads, load: int, k: int) -> list[tuple[float, int]]:
        """Every free capable agent's cost for activity j, the k quickest (the slow path)."""
        ok = np.flatnonzero((p.group >= p.act_min[j]) & (L.array(load) < L.kappa))
        if ok.size == 0:
            return []
        c = pair_cost(self.cfg, p, p.pos, ok, np.full(ok.size, j))
        srt = np.lexsort((ok, c))[:k]
        return list(zip(c[srt].tolist(), ok[srt].tolist()))


def _best_alone_exact(costs: list[float], bonus: Sequence[float]) -> float:
    """The objective of exactly these seats on one activity: cheapest seat takes the first slot."""
    return float(sum(c - b for c, b in zip(sorted(costs), bonus)))


__all__ = ["AStarConfig", "AStarStats", "AStarDistributor"]
