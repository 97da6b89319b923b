"""The danger-quotient A* distributor and the rule-based ablation: A* is the optimum where
its search is exhaustive and within a stated gap at 300 agents; rules is deterministic and
staffs the dangerous activities first."""

from __future__ import annotations

import numpy as np
import pytest

from ground_station.phase1.assign import DISTRIBUTORS, make_distributor
from ground_station.phase1.astar import AStarConfig, AStarDistributor
from ground_station.phase1.check import check_assignment
from ground_station.phase1.costs import build_problem
from ground_station.phase1.decompose import AgentInfo
from ground_station.phase1.exact import ExactDistributor
from ground_station.phase1.rules import RulesDistributor, danger_order
from shared.groups import Group, fleet_groups
from tests.station.test_phase1_exact import act, random_instance, value


def test_registered_by_name():
    assert isinstance(make_distributor("astar"), AStarDistributor) and isinstance(make_distributor("rules"), RulesDistributor)
    assert {"lsap", "exact", "astar", "rules"} <= set(DISTRIBUTORS)
    for name in ("astar", "rules"):
        with pytest.raises(ValueError, match="kappa"):
            make_distributor(name).assign([act("w", 0.0, 0.0)], [], kappa=0)


@pytest.mark.parametrize("kappa", [1, 2])
def test_astar_equals_the_exact_optimum_where_its_search_is_exhaustive(kappa):
    rng = np.random.default_rng(10 + kappa)
    for _ in range(8):
        acts, agents, previous = random_instance(rng, int(rng.integers(2, 8)), int(rng.integers(1, 5)))
        d = AStarDistributor()
        got = d.assign(acts, agents, kappa=kappa, previous=previous)
        assert d.stats.exhaustive, "small instance: the frontier was never truncated"
        best = ExactDistributor().assign(acts, agents, kappa=kappa, previous=previous)
        assert value(acts, agents, previous, got) == pytest.approx(value(acts, agents, previous, best), rel=1e-12, abs=1e-6)


def test_astar_within_the_stated_gap_at_300_agents():
    """Bounded search + chain repair at 300 agents x 150 activities (297 slots: tight): within
    the issue's 2 % of the optimum's travel cost (docs/benchmarks.md), every slot the optimum
    staffs staffed; the search alone is far off (what the repair is for)."""
    rng = np.random.default_rng(3)
    agents = [AgentInfo(f"a{i}", g, *map(float, rng.uniform(0, 2000, 2))) for i, g in enumerate(fleet_groups(300))]
    acts = [act(f"w{j}", *rng.uniform(0, 2000, 2), Group(int(rng.choice(3, p=[0.6, 0.3, 0.1]))), int(rng.integers(1, 4)),
                float(rng.uniform(0.1, 5))) for j in range(150)]
    d = AStarDistributor()
    got = d.assign(acts, agents)
    assert not d.stats.exhaustive and check_assignment(acts, agents, got).total == 0
    best = ExactDistributor().assign(acts, agents)
    p = build_problem(acts, agents, {})
    from ground_station.phase1.costs import staffing_objective
    from tests.station.test_phase1_exact import CFG
    index = {w.id: j for j, w in enumerate(acts)}
    o_best = staffing_objective(CFG, p, [[index[w.id] for w in best[a.agent_id]] for a in agents])
    o_got = staffing_objective(CFG, p, [[index[w.id] for w in got[a.agent_id]] for a in agents])
    assert o_got.staffed == o_best.staffed
    assert 0 <= (o_got.total - o_best.total) / o_best.cost_s < 0.02
    assert d.stats.chains > 0  # the repair cancelled chains: the search alone left them
    bare = AStarDistributor(astar=AStarConfig(chain_rounds=0)).assign(acts, agents)
    o_bare = staffing_objective(CFG, p, [[index[w.id] for w in bare[a.agent_id]] for a in agents])
    assert (o_bare.total - o_best.total) / o_best.cost_s > 0.02
    assert check_assignment(acts, agents, bare).total == 0


def test_rules_is_deterministic():
    rng = np.random.default_rng(5)
    acts, agents, previous = random_instance(rng, 60, 30)
    a = RulesDistributor().assign(acts, agents, previous=previous)
    b = RulesDistributor().assign(list(acts), list(agents), previous=dict(previous))
    assert {k: [w.id for w in v] for k, v in a.items()} == {k: [w.id for w in v] for k, v in b.items()}


def test_rules_staffs_the_dangerous_activities_first():
    """Two small drones, three activities one seat each: the two most complex get them,
    even though the calm one is right next to the drones."""
    agents = [AgentInfo("a0", Group.SMALL, 0.0, 0.0), AgentInfo("a1", Group.SMALL, 5.0, 0.0)]
    acts = [act("calm", 1.0, 0.0, c=0.2), act("hot", 900.0, 0.0, c=4.0), act("warm", -900.0, 0.0, c=2.0)]
    got = RulesDistributor().assign(acts, agents)
    assert sorted(w.id for held in got.values() for w in held) == ["hot", "warm"]
    p = build_problem(acts, agents, {})
    assert [acts[j].id for j in danger_order(p)] == ["hot", "warm", "calm"]


def test_rules_gives_the_most_demanding_group_first():
    """A large-only activity is staffed before a more complex small one spends the large drone."""
    agents = [AgentInfo("big", Group.LARGE, 0.0, 0.0)]
    acts = [act("small-hot", 0.0, 0.0, g=Group.SMALL, c=5.0), act("large-only", 500.0, 0.0, g=Group.LARGE, c=1.0)]
    assert [w.id for w in RulesDistributor().assign(acts, agents)["big"]] == ["large-only"]


@pytest.mark.parametrize("name", ["astar", "rules"])
def test_kappa_above_one_gives_a_flight_order(name):
    """kappa 2: a drone holding two activities lists them nearest-first from where it is."""
    agents = [AgentInfo("a0", Group.SMALL, 0.0, 0.0)]
    acts = [act("far", 1000.0, 0.0), act("near", 100.0, 0.0)]
    got = make_distributor(name).assign(acts, agents, kappa=2)
    assert [w.id for w in got["a0"]] == ["near", "far"]
