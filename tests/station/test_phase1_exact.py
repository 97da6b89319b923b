"""The exact distributor: brute force agrees on small instances, HiGHS/dense LSA agree on
larger ones, and every registered distributor's output passes the independent checker."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ground_station.phase1.assign import DISTRIBUTORS, AssignConfig, LsapDistributor, make_distributor
from ground_station.phase1.check import check_assignment
from ground_station.phase1.costs import build_problem, staffing_objective
from ground_station.phase1.decompose import AgentInfo
from ground_station.phase1.duals import Flow, NotOptimalError, min_reduced_cost, potentials, price
from ground_station.phase1.exact import ExactConfig, ExactDistributor
from shared.activities import Activity, ActivityType
from shared.groups import Group, fleet_groups

CFG = AssignConfig()


def act(i: str, e: float, n: float, g: Group = Group.SMALL, r: int = 1, c: float = 1.0) -> Activity:
    return Activity(id=i, type=ActivityType.FIGHT_EDGE, target_east_m=e, target_north_m=n, radius_m=10.0,
                    complexity=c, min_group=g, required_agents=r)


def random_instance(rng: np.random.Generator, n: int, m: int, side: float = 2000.0):
    acts = [act(f"w{j}", *rng.uniform(0, side, 2), Group(int(rng.choice(3, p=[0.5, 0.3, 0.2]))), int(rng.integers(1, 4)),
                float(rng.uniform(0.1, 5))) for j in range(m)]
    agents = [AgentInfo(f"a{i}", Group(int(rng.integers(0, 3))), *map(float, rng.uniform(0, side, 2))) for i in range(n)]
    previous = {a.agent_id: f"w{rng.integers(0, m)}" for a in agents if rng.random() < 0.3}
    return acts, agents, previous


def value(acts, agents, previous, held_by_id) -> float:
    p = build_problem(acts, agents, previous)
    index = {w.id: j for j, w in enumerate(acts)}
    return staffing_objective(CFG, p, [[index[w.id] for w in held_by_id[a.agent_id]] for a in agents]).total


def brute_force(acts, agents, previous, kappa: int) -> float:
    """The optimum over every assignment: each agent takes a capable subset of <= kappa activities."""
    p = build_problem(acts, agents, previous)
    options = []
    for a in agents:
        capable = [j for j, w in enumerate(acts) if a.group >= w.min_group]
        options.append([s for k in range(kappa + 1) for s in itertools.combinations(capable, k)])
    return min(staffing_objective(CFG, p, [list(s) for s in choice]).total for choice in itertools.product(*options))


@pytest.mark.parametrize("kappa", [1, 2])
def test_matches_brute_force_on_small_random_instances(kappa):
    rng = np.random.default_rng(kappa)
    for _ in range(12 if kappa == 1 else 6):
        n, m = int(rng.integers(1, 6)), int(rng.integers(1, 4))
        acts, agents, previous = random_instance(rng, n, m)
        d = ExactDistributor(exact=ExactConfig(knn=1))  # tiny candidate lists: pricing must find the rest
        p = build_problem(acts, agents, previous)
        held, _ = d.staff(p, kappa)
        got = staffing_objective(CFG, p, held).total
        assert got == pytest.approx(brute_force(acts, agents, previous, kappa), rel=1e-12, abs=1e-6)


def test_matches_dense_lsa_and_the_flow_lp_on_larger_instances():
    rng = np.random.default_rng(7)
    acts, agents, previous = random_instance(rng, 120, 60)
    exact = ExactDistributor(exact=ExactConfig(knn=2)).assign(acts, agents, previous=previous)
    dense = LsapDistributor(AssignConfig(dense_max_pairs=10**12)).assign(acts, agents, previous=previous)
    assert value(acts, agents, previous, exact) == pytest.approx(value(acts, agents, previous, dense), rel=1e-12)
    exact2 = ExactDistributor(exact=ExactConfig(knn=2)).assign(acts, agents, kappa=2, previous=previous)
    lp2 = LsapDistributor().assign(acts, agents, kappa=2, previous=previous)  # all pairs fit the exact flow LP
    assert value(acts, agents, previous, exact2) == pytest.approx(value(acts, agents, previous, lp2), rel=1e-12)


def test_pricing_adds_the_long_move_no_neighbour_list_has():
    # Only the far large drone may take the medium job: with knn=1 the initial candidates
    # still hold it (backbone), but a cheaper swap needs a pair no list contains.
    rng = np.random.default_rng(3)
    acts, agents, previous = random_instance(rng, 400, 200, side=6000.0)
    d = ExactDistributor(exact=ExactConfig(knn=1, warm_start=False))
    got = d.assign(acts, agents, previous=previous)
    assert d.stats.added > 0 and d.stats.rounds > 1
    ref = ExactDistributor(exact=ExactConfig(knn=30, warm_start=False)).assign(acts, agents, previous=previous)
    assert value(acts, agents, previous, got) == pytest.approx(value(acts, agents, previous, ref), rel=1e-12)
    assert check_assignment(acts, agents, got).total == 0


def test_warm_start_gives_the_same_optimum_in_fewer_rounds():
    rng = np.random.default_rng(5)
    acts, agents, previous = random_instance(rng, 300, 150, side=5000.0)
    d = ExactDistributor(exact=ExactConfig(knn=2))
    first = d.assign(acts, agents, previous=previous)
    cold_rounds = d.stats.rounds
    again = d.assign(acts, agents, previous=previous)
    assert value(acts, agents, previous, again) == pytest.approx(value(acts, agents, previous, first), rel=1e-12)
    assert d.stats.rounds <= cold_rounds and d.stats.rounds == 1


def test_potentials_refuse_a_flow_that_is_not_optimal():
    acts = [act("w", 0.0, 0.0)]
    agents = [AgentInfo("near", Group.SMALL, 10.0, 0.0), AgentInfo("far", Group.SMALL, 5000.0, 0.0)]
    p = build_problem(acts, agents, {})
    from ground_station.phase1.costs import pair_cost

    ai, aj = np.array([0, 1]), np.array([0, 0])
    flow = Flow(ai, aj, pair_cost(CFG, p, p.pos, ai, aj), np.array([False, True]))  # the far one staffs it
    with pytest.raises(NotOptimalError):
        potentials(p, flow, kappa=1)


def test_registered_and_validated_by_name():
    assert "exact" in DISTRIBUTORS and isinstance(make_distributor("exact"), ExactDistributor)
    assert make_distributor("exact").assign([], [AgentInfo("a", Group.SMALL, 0.0, 0.0)]) == {"a": []}
    with pytest.raises(ValueError):
        make_distributor("exact").assign([act("w", 0.0, 0.0)], [], kappa=0)


instances = st.fixed_dictionaries({
    "acts": st.lists(st.tuples(st.floats(0, 3000), st.floats(0, 3000), st.sampled_from(list(Group)), st.integers(1, 3),
                               st.floats(0.1, 5)), min_size=1, max_size=14),
    "agents": st.lists(st.tuples(st.floats(0, 3000), st.floats(0, 3000), st.sampled_from(list(Group))), min_size=1, max_size=25),
    "prev": st.lists(st.integers(-1, 13), max_size=25),
})


@settings(max_examples=60, deadline=None)
@given(inst=instances, kappa=st.integers(1, 3), name=st.sampled_from(sorted(DISTRIBUTORS)))
def test_every_distributor_keeps_capability_r_and_kappa(inst, kappa, name):
    """Property: for every registered distributor the checker finds no capability, kappa or
    unknown violation and no avoidable unstaffed slot; no agent sits twice on one activity."""
    acts = [act(f"w-{j}", e, n, g, r, c) for j, (e, n, g, r, c) in enumerate(inst["acts"])]
    agents = [AgentInfo(f"a-{i}", g, e, n) for i, (e, n, g) in enumerate(inst["agents"])]
    previous = {f"a-{i}": f"w-{j}" for i, j in enumerate(inst["prev"]) if j >= 0 and i < len(agents)}
    asg = make_distributor(name).assign(acts, agents, kappa=kappa, previous=previous)
    assert set(asg) == {a.agent_id for a in agents}
    v = check_assignment(acts, agents, asg, kappa=kappa)
    assert v.capability == 0 and v.kappa == 0 and v.unknown == 0, v.details
    for held in asg.values():
        assert len({w.id for w in held}) == len(held)
    if name == "exact" or kappa == 1 or sum(w.required_agents for w in acts) <= len(agents):
        assert v.coverage == 0, v.details  # lsap's greedy kappa rounds are the documented exception


def test_every_distributor_passes_the_checker_at_3000_agents():
    rng = np.random.default_rng(11)
    side = 6000.0
    agents = [AgentInfo(f"a{i}", g, *map(float, rng.uniform(0, side, 2))) for i, g in enumerate(fleet_groups(3000))]
    acts = [act(f"w{j}", *rng.uniform(0, side, 2), Group(int(rng.choice(3, p=[0.6, 0.3, 0.1]))), int(rng.integers(1, 4)))
            for j in range(1500)]
    values = {}
    for name in sorted(DISTRIBUTORS):
        asg = make_distributor(name).assign(acts, agents)
        assert check_assignment(acts, agents, asg).total == 0, name
        values[name] = value(acts, agents, {}, asg)
    assert all(values["exact"] <= v + 1e-6 for v in values.values())  # nothing beats the optimum


def test_configs_accept_exact_and_refuse_unknown_names():
    from firefleet.train import load_train_config
    from ground_station.config import load_station_config
    from shared.errors import ConfigError

    assert load_station_config(None, {"distributor": "exact"}).distributor == "exact"
    assert load_train_config(None, {"distributor": "exact"}).distributor == "exact"
    with pytest.raises(ConfigError, match="distributor"):
        load_station_config(None, {"distributor": "nope"})
    with pytest.raises(ConfigError, match="distributor"):
        load_train_config(None, {"distributor": "nope"})


def test_the_station_plans_with_the_distributor_its_config_names(seeded_bank):
    from ground_station.config import StationConfig
    from ground_station.station import Station
    from shared.clock import ManualClock
    from tests.faults.fuzzkit import FakeTransport

    for name, cls in (("exact", ExactDistributor), ("lsap", LsapDistributor)):
        st_ = Station(StationConfig(bank_dir=str(seeded_bank), distributor=name), FakeTransport(), ManualClock())
        try:
            assert isinstance(st_.distributor, cls)
        finally:
            st_.close()


def _moved(acts, agents, rng, shift_m: float):
    """The instance a cycle later: every agent and activity moved by up to shift_m, same ids."""
    agents2 = [AgentInfo(a.agent_id, a.group, a.east_m + float(rng.normal(0, shift_m)), a.north_m + float(rng.normal(0, shift_m)))
               for a in agents]
    acts2 = [act(w.id, w.target_east_m + float(rng.normal(0, shift_m)), w.target_north_m + float(rng.normal(0, shift_m)),
                 w.min_group, w.required_agents, w.complexity) for w in acts]
    return acts2, agents2


@pytest.mark.parametrize("kappa", [1, 2])
def test_warm_start_on_a_perturbed_instance_gives_the_cold_optimum(kappa):
    # The warm path repairs last call's staffing (negative-cycle cancelling from last call's
    # potentials) instead of solving; whatever it did, its result must equal a cold solve's.
    rng = np.random.default_rng(11 + kappa)
    acts, agents, previous = random_instance(rng, 240, 110, side=4000.0)
    warm = ExactDistributor(exact=ExactConfig(knn=3))
    warm.assign(acts, agents, kappa=kappa, previous=previous)
    repaired = 0
    for shift in (40.0, 150.0, 400.0):
        acts, agents = _moved(acts, agents, rng, shift)
        agents = agents[:-3] + [AgentInfo(f"new{shift}", Group.LARGE, 100.0, 100.0)]  # one leaves, one joins
        acts = acts[1:]  # an activity ends
        got = warm.assign(acts, agents, kappa=kappa, previous=previous)
        repaired += warm.stats.solves == 0
        cold = ExactDistributor(exact=ExactConfig(warm_start=False, knn=8)).assign(acts, agents, kappa=kappa, previous=previous)
        assert value(acts, agents, previous, got) == pytest.approx(value(acts, agents, previous, cold), rel=1e-12, abs=1e-6)
        assert check_assignment(acts, agents, got, kappa=kappa).total == 0
        # The proof itself, priced afresh on every capable pair (no shortcut since the last call).
        flow, pot = warm.last_proof
        p = build_problem(acts, agents, previous)
        assert min_reduced_cost(p, flow, kappa, pot) >= -1e-6
        ni, _, _ = price(CFG, p, pot, np.sort(flow.ai * p.m + flow.aj))
        assert ni.size == 0
    assert repaired >= 1  # the repair path (no solver call) was taken at least once


def test_settle_cancels_the_negative_cycle_of_a_swapped_staffing():
    from ground_station.phase1.costs import pair_cost
    from ground_station.phase1.duals import min_reduced_cost, settle

    # Two agents, two activities, staffed crosswise: one cycle (swap) makes it optimal.
    acts = [act("w0", 0.0, 0.0), act("w1", 1000.0, 0.0)]
    agents = [AgentInfo("a0", Group.SMALL, 10.0, 0.0), AgentInfo("a1", Group.SMALL, 990.0, 0.0)]
    p = build_problem(acts, agents, {})
    ai, aj = np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])
    flow = Flow(ai, aj, pair_cost(CFG, p, p.pos, ai, aj), np.array([False, True, True, False]))
    with pytest.raises(NotOptimalError):
        potentials(p, flow, kappa=1)
    done = settle(p, flow, kappa=1)
    assert done is not None and done.cancelled == 1
    assert done.x.tolist() == [True, False, False, True]
    fixed = Flow(ai, aj, flow.c, done.x)
    assert min_reduced_cost(p, fixed, 1, done.pot) >= -1e-6


@settings(max_examples=40, deadline=None)
@given(first=instances, second=instances, kappa1=st.integers(1, 3), kappa2=st.integers(1, 3))
def test_warm_start_from_any_previous_call_gives_the_cold_optimum(first, second, kappa1, kappa2):
    """Property: whatever the previous call was (other agents and activities under the same
    ids, other r(w), fewer agents than slots, another kappa), the warm call's staffing is the
    proven optimum: the value of a cold solve, checker-clean."""
    def build(inst):
        acts = [act(f"w-{j}", e, n, g, r, c) for j, (e, n, g, r, c) in enumerate(inst["acts"])]
        agents = [AgentInfo(f"a-{i}", g, e, n) for i, (e, n, g) in enumerate(inst["agents"])]
        previous = {f"a-{i}": f"w-{j}" for i, j in enumerate(inst["prev"]) if j >= 0 and i < len(agents)}
        return acts, agents, previous

    d = ExactDistributor(exact=ExactConfig(knn=1))
    d.assign(*build(first)[:2], kappa=kappa1, previous=build(first)[2])
    acts, agents, previous = build(second)
    got = d.assign(acts, agents, kappa=kappa2, previous=previous)
    cold = ExactDistributor(exact=ExactConfig(warm_start=False, knn=30)).assign(acts, agents, kappa=kappa2, previous=previous)
    assert value(acts, agents, previous, got) == pytest.approx(value(acts, agents, previous, cold), rel=1e-12, abs=1e-6)
    v = check_assignment(acts, agents, got, kappa=kappa2)
    assert v.capability == 0 and v.kappa == 0 and v.unknown == 0 and v.coverage == 0, v.details


@pytest.mark.parametrize("near_s", [0.0, 10.0])
def test_pricing_finds_exactly_the_pairs_a_dense_scan_finds(near_s):
    # price's KD-tree search (k nearest, ball queries where k ran out) against every
    # capable pair priced densely: the same set, and only agents that changed when `since`.
    from ground_station.phase1.costs import pair_cost
    from ground_station.phase1.duals import Potentials

    rng = np.random.default_rng(21)
    acts, agents, previous = random_instance(rng, 400, 150, side=3000.0)
    p = build_problem(acts, agents, previous)
    pot = Potentials(rng.uniform(-60, 60, p.n), rng.uniform(0, 200, p.m), 0)
    ii, jj = np.meshgrid(np.arange(p.n), np.arange(p.m), indexing="ij")
    ii, jj = ii.ravel(), jj.ravel()
    ok = p.group[ii] >= p.act_min[jj]
    ii, jj = ii[ok], jj[ok]
    have = np.sort(np.unique(np.r_[rng.choice(ii * p.m + jj, 2000, replace=False), np.flatnonzero(p.prev >= 0) * p.m + p.prev[p.prev >= 0]]))
    red = pair_cost(CFG, p, p.pos, ii, jj) + pot.agent[ii] - pot.activity[jj]
    key = ii * p.m + jj
    outside = ~np.isin(key, have)
    ni, nj, near = price(CFG, p, pot, have, near_s=near_s)
    assert set(near.tolist()) == set(key[outside & (red < max(near_s, -1e-6))].tolist())
    assert set((ni * p.m + nj).tolist()) == set(key[outside & (red < -1e-6)].tolist())
    # since: potentials that only fell for agents 0..49 -> only their pairs are looked at
    since = Potentials(pot.agent.copy(), pot.activity.copy(), 0)
    since.agent[50:] = pot.agent[50:]
    since.agent[:50] = pot.agent[:50] + 5.0
    _, _, near2 = price(CFG, p, pot, have, near_s=near_s, since=since)
    assert set(near2.tolist()) == set(key[outside & (red < max(near_s, -1e-6)) & (ii < 50)].tolist())
    # since: potentials that only rose for activities 0..29 (and fell for agents 0..49)
    since.activity[:30] = pot.activity[:30] - 5.0
    _, _, near3 = price(CFG, p, pot, have, near_s=near_s, since=since)
    assert set(near3.tolist()) == set(key[outside & (red < max(near_s, -1e-6)) & ((ii < 50) | (jj < 30))].tolist())
    # activities: a mask of the activities to price
    mask = np.zeros(p.m, dtype=bool)
    mask[::7] = True
    ni4, nj4, near4 = price(CFG, p, pot, have, near_s=near_s, activities=mask)
    assert set(near4.tolist()) == set(key[outside & (red < max(near_s, -1e-6)) & mask[jj]].tolist())
    assert set((ni4 * p.m + nj4).tolist()) == set(key[outside & (red < -1e-6) & mask[jj]].tolist())


def crowded_instance(seed: int, n: int = 600, m: int = 250, points: int = 3, side: float = 4000.0, jitter_m: float = 0.0):
    """A real fire's shape: every agent at one of a few staging points (exactly on it when
    jitter_m = 0: hundreds of agents tied at identical costs), activities spread round."""
    rng = np.random.default_rng(seed)
    stage = rng.uniform(0, side, (points, 2))
    pos = stage[rng.integers(0, points, n)] + rng.normal(0.0, jitter_m, (n, 2)) * (jitter_m > 0)
    agents = [AgentInfo(f"a{i}", g, float(pos[i, 0]), float(pos[i, 1])) for i, g in enumerate(fleet_groups(n))]
    acts = [act(f"w{seed}-{j}", float(e), float(nn), Group(int(rng.choice(2, p=[0.6, 0.4]))), int(rng.integers(1, 3)),
                float(rng.uniform(0.1, 5))) for j, (e, nn) in enumerate(rng.uniform(0, side, (m, 2)))]
    return acts, agents


def expanded_lsa_optimum(acts, agents, previous) -> float:
    """The reference: scipy's dense LSA on the agents x slots matrix (every capable pair)."""
    from scipy.optimize import linear_sum_assignment

    from ground_station.phase1.costs import pair_cost, slots

    p = build_problem(acts, agents, previous)
    slot_act, bonus = slots(p)
    w = pair_cost(CFG, p, p.pos, np.arange(p.n)[:, None], slot_act[None, :]) - bonus[None, :]
    w[p.group[:, None] < p.act_min[slot_act][None, :]] = np.inf
    rows, cols = linear_sum_assignment(w)
    held = [[] for _ in range(p.n)]
    for i, s in zip(rows.tolist(), cols.tolist()):
        held[i].append(int(slot_act[s]))
    return staffing_objective(CFG, p, held).total


def test_crowded_staging_points_give_the_optimum_on_a_small_network():
    # Hundreds of agents tied on three staging points: the nearest agents of every activity
    # are the same few crowds, the optimum sends agents far past them. The exact optimum
    # (against scipy's LSA on the expanded matrix), a proof that prices every capable pair,
    # and -- what the previous pricing did not do: it entered every pair within near_s of
    # entering, half of all capable pairs here -- a network that stays a small share of them.
    d = ExactDistributor()
    for seed, jitter in ((1, 0.0), (2, 15.0), (3, 0.0)):  # one distributor: the calls chain warm
        acts, agents = crowded_instance(seed, jitter_m=jitter)
        got = d.assign(acts, agents)
        assert check_assignment(acts, agents, got).total == 0
        assert value(acts, agents, {}, got) == pytest.approx(expanded_lsa_optimum(acts, agents, {}), rel=1e-12, abs=1e-6)
        p = build_problem(acts, agents, {})
        flow, pot = d.last_proof
        assert min_reduced_cost(p, flow, 1, pot) >= -1e-6
        ni, _, _ = price(CFG, p, pot, np.sort(flow.ai * p.m + flow.aj))
        assert ni.size == 0
        capable = int((p.group[:, None] >= p.act_min[None, :]).sum())
        assert d.stats.arcs < 0.15 * capable, (d.stats.arcs, capable)


def test_a_crowded_fire_is_solved_densely_and_stays_exact_with_previous_activities():
    # The dense LSAP route (taken when the candidates miss the long moves); the next call on
    # new activity ids (nothing carries over: solved densely at once) with stickiness pairs
    # (previous activities) in play; then the same instance again (the warm repair route).
    acts, agents = crowded_instance(4, n=800, m=300, points=2, side=6000.0)
    d = ExactDistributor()
    got = d.assign(acts, agents)
    assert d.stats.dense
    assert value(acts, agents, {}, got) == pytest.approx(expanded_lsa_optimum(acts, agents, {}), rel=1e-12, abs=1e-6)
    rng = np.random.default_rng(4)
    acts2 = [act(f"w4b-{j}", w.target_east_m + 25.0, w.target_north_m, w.min_group, w.required_agents, w.complexity)
             for j, w in enumerate(acts)]
    previous = {a.agent_id: acts2[int(rng.integers(0, len(acts2)))].id for a in agents if rng.random() < 0.3}
    for call in range(2):
        got = d.assign(acts2, agents, previous=previous)
        assert value(acts2, agents, previous, got) == pytest.approx(expanded_lsa_optimum(acts2, agents, previous), rel=1e-12, abs=1e-6)
        assert check_assignment(acts2, agents, got).total == 0
        if call == 0:
            assert d.stats.dense and d.stats.solves == 1  # at once: no sparse solve first
