"""The evaluation harness and the training regime, end to end at a small scale.

Real components throughout: the simulated fire, the edge-agent runtime, the station's
phase-1 planner, ONNX Runtime policies from a real bank, real PPO updates.
"""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from firefleet.evaluate import HELD_OUT_SEED_BASE, Arm, EvalScenario, evaluate, held_out_set, markdown_table, mean_ci, training_scenario, write_csv
from firefleet.train import TrainConfig, load_train_config, train
from ground_station.phase2.bank import PolicyBank
from shared.activities import ActivityType
from shared.errors import ConfigError
from shared.groups import Group

SMALL = dict(agents=40, grid_cells=80)
pytestmark = pytest.mark.timeout(900)  # a few small training runs; seconds on an idle 2-core machine
CAP_S = 150.0


def _scen(seed: int) -> EvalScenario:
    return EvalScenario("small", 10, seed)


def _eval(arms: list[Arm], seeds: list[int]) -> list:
    return evaluate(arms, [_scen(s) for s in seeds], SMALL["agents"], CAP_S, grid_cells=SMALL["grid_cells"])


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("train")
    cfg = load_train_config(None, {"iterations": 2, "episode_s": 120.0, "eval_every": 1, "eval_seeds": 1,
                                   "eval_cap_s": CAP_S, "train_sizes": ["small"], "eval_sizes": ["small"], "seed_steps": 300, **SMALL})
    train(cfg, out)
    return out


def test_held_out_set_is_versioned_and_disjoint_from_training() -> None:
    hs = held_out_set(seeds=10)
    assert len(hs) == 3 * 2 * 10 and min(s.seed for s in hs) >= HELD_OUT_SEED_BASE
    assert {(s.size, s.hotspots) for s in hs} == {(a, b) for a in ("small", "medium", "large") for b in (10, 30)}
    with pytest.raises(ValueError, match="held-out"):
        training_scenario(HELD_OUT_SEED_BASE + 3)


def test_episode_metrics_are_deterministic_for_a_seed_and_differ_across_seeds() -> None:
    a = _eval([Arm.parse("teacher")], [HELD_OUT_SEED_BASE, HELD_OUT_SEED_BASE])
    assert a[0].row() == {**a[1].row(), "wall_s": a[0].wall_s}
    b = _eval([Arm.parse("teacher")], [HELD_OUT_SEED_BASE + 1])
    assert (b[0].burnt_km2, b[0].water_l) != (a[0].burnt_km2, a[0].water_l)


def test_no_drones_arm_sprays_nothing_and_the_teacher_contains_more(tmp_path: Path) -> None:
    rows = _eval([Arm.parse("none"), Arm.parse("teacher")], [HELD_OUT_SEED_BASE, HELD_OUT_SEED_BASE + 1])
    none = [r for r in rows if r.arm == "none"]
    teacher = [r for r in rows if r.arm == "teacher"]
    assert all(r.water_l == 0 and r.agents == 0 for r in none)
    assert all(r.water_l > 0 for r in teacher)
    assert sum(r.growth_km2 for r in teacher) < sum(r.growth_km2 for r in none)
    write_csv(rows, tmp_path / "eval.csv")
    got = list(csv.DictReader(open(tmp_path / "eval.csv")))
    assert len(got) == 4 and {"arm", "scenario", "seed", "containment_s", "burnt_km2", "water_l", "return/all"} <= set(got[0])
    table = markdown_table(rows, "none")
    assert "`teacher`" in table and "`none`" in table and "[" in table  # CIs over the two seeds


def test_mean_ci_covers_the_mean_and_narrows_with_samples() -> None:
    wide, narrow = mean_ci([1.0, 2.0, 3.0]), mean_ci([1.0, 2.0, 3.0] * 10)
    assert wide.lo < 2.0 < wide.hi and narrow.hi - narrow.lo < wide.hi - wide.lo
    assert mean_ci([5.0]).n == 1


def test_arm_parsing_and_errors() -> None:
    arm = Arm.parse("bank:runs/x@3:greedy")
    assert (arm.kind, arm.bank_dir, arm.version, arm.greedy) == ("bank", "runs/x", 3, True)
    for bad in ("bank:", "bank:x@v2", "heuristic"):
        with pytest.raises(ValueError):
            Arm.parse(bad)


def test_training_writes_curve_lineage_and_serves_a_validated_version(trained: Path) -> None:
    curve = list(csv.DictReader(open(trained / "curve.csv")))
    assert [int(r["iteration"]) for r in curve] == [0, 1, 2]
    assert (trained / "curve.png").stat().st_size > 0 and (trained / "config.toml").is_file()
    updates = list(csv.DictReader(open(trained / "updates.csv")))
    assert {u["iteration"] for u in updates} == {"0", "1"}
    assert all(float(u["data/transitions"]) > 0 for u in updates)
    assert all(float(u["export/max_abs_diff"]) < 1e-4 for u in updates)  # ONNX matches torch
    bank = PolicyBank(trained / "bank")
    for g in Group:
        for a in ActivityType:
            served = bank.served(g, a)
            newest = bank.latest(g, a)
            assert served is not None and newest is not None
            # Every served version has a score, and none scored better than it.
            scores = [bank.eval_score(e) for e in bank.all_versions(g, a)]
            assert bank.eval_score(served) == max(s for s in scores if s is not None)
            if newest.manifest.version > 1:
                lin = bank.lineage(newest)
                assert lin["algorithm"] == "ppo" and lin["merge"] == "weighted" and lin["parent_version"] >= 1


def test_a_frozen_arm_never_stores_a_version(trained: Path) -> None:
    bank = PolicyBank(trained / "bank")
    before = {(g, a): [e.manifest.version for e in bank.all_versions(g, a)] for g in Group for a in ActivityType}
    rows = _eval([Arm.parse(f"bank:{trained / 'bank'}@1"), Arm.parse(f"bank:{trained / 'bank'}")], [HELD_OUT_SEED_BASE])
    assert len(rows) == 2
    after = {(g, a): [e.manifest.version for e in bank.all_versions(g, a)] for g in Group for a in ActivityType}
    assert after == before


def test_no_learning_run_keeps_the_seed_policies(tmp_path: Path) -> None:
    cfg = load_train_config(None, {"iterations": 1, "episode_s": 60.0, "eval_every": 0, "learning": False,
                                   "train_sizes": ["small"], "seed_steps": 50, **SMALL})
    res = train(cfg, tmp_path)
    assert res.updates == [] and set(res.served.values()) == {1}


def test_train_config_rejects_unknown_keys_and_bad_values(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("iterations = 3\nlearning_rat = 0.1\n")
    with pytest.raises(ConfigError, match="learning_rat"):
        load_train_config(bad)
    bad.write_text("[ppo]\nlr = 0.1\n")
    with pytest.raises(ConfigError, match="'lr'"):
        load_train_config(bad)
    for over in ({"mode": "forever"}, {"algorithm": "sarsa"}, {"iterations": 0}, {"scenario_seed": 10},
                 {"reward_region": "everywhere"}, {"merge": "median"}):
        with pytest.raises(ConfigError):
            load_train_config(None, over)
    assert isinstance(load_train_config(None), TrainConfig)


def test_staged_rollout_keeps_its_share_and_records_both_versions(trained: Path) -> None:
    from firefleet.evaluate import store_from_bank
    from firefleet.world import StagedPolicies, World, WorldConfig
    from ground_station.phase2.rollout import compare_rollout

    bank = PolicyBank(trained / "bank")
    staged = StagedPolicies(store_from_bank(bank, version=1), store_from_bank(bank, versions=bank.versions()),
                            SMALL["agents"], 0.25, seed=3)
    assert staged.on_candidate.sum() == 10  # 25 % of 40, fixed for the run
    world = World(training_scenario(5, "small", 10, SMALL["grid_cells"]), staged, WorldConfig(agents=SMALL["agents"], seed=5))
    world.run(120.0, stop_when_contained=False)
    batches = [b for b in world.end_episode(0) if b.actions.shape[0] > 0]
    newest = bank.versions()
    for b in batches:
        i = world.runtime.index[b.agent_id]
        key = f"{b.group.key}/{b.activity_type.key}"
        assert b.policy_version == (newest[key] if staged.on_candidate[i] else 1)
    key = max(newest, key=lambda k: sum(b.actions.shape[0] for b in batches if f"{b.group.key}/{b.activity_type.key}" == k))
    inc_r, cand_r, inc_n, cand_n = compare_rollout(batches, key, 1, newest[key])
    assert inc_n > 0 and cand_n > 0 and inc_n > cand_n


def test_staged_promotion_in_the_operations_case_compares_live_returns(tmp_path: Path) -> None:
    cfg = load_train_config(None, {"iterations": 2, "episode_s": 60.0, "eval_every": 0, "mode": "continue",
                                   "promotion": "staged", "train_sizes": ["small"], "seed_steps": 50, **SMALL})
    res = train(cfg, tmp_path)
    rows = list(csv.DictReader(open(tmp_path / "rollouts.csv")))
    assert rows and {r["iteration"] for r in rows} == {"1"}  # the first candidates fly in iteration 1
    bank = PolicyBank(tmp_path / "bank")
    for r in rows:
        g, a = r["policy"].split("/")
        promoted = r["promoted"] == "True"
        # promoted only when its live reward per step was not worse than the incumbent's
        assert promoted == (int(r["candidate_steps"]) > 0 and int(r["incumbent_steps"]) > 0
                            and float(r["candidate_reward"]) >= float(r["incumbent_reward"]))
        assert res.served[r["policy"]] == (int(r["candidate"]) if promoted else int(r["incumbent"]))
