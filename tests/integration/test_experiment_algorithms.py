"""`firefleet experiment algorithms`: the MARL baselines (BenchMARL) and the two-phase arms on
the PettingZoo fire world at CI scale, the MAPPO pieces BenchMARL lacks (value normalisation,
Huber value loss), and the env adapter the critics read."""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from firefleet.experiments.cli import main
from tests.conftest import needs_marl

pytestmark = pytest.mark.timeout(600)



def test_without_benchmarl_the_command_exits_2_naming_the_extra(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "benchmarl", None)  # import benchmarl -> ImportError
    assert main(["algorithms", "--quick", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "BenchMARL" in err and ".[marl]" in err and len(err.strip().splitlines()) == 1


def test_critic_features_are_each_agents_row_of_the_fire_worlds_state() -> None:
    from firefleet.marl.envs import firefleet

    env = firefleet(agents=4, size="small", grid_cells=40, max_cycles=3)
    obs, infos = env.reset(seed=3)
    state = env.state()
    rows = state.reshape(4, -1)
    for i, a in enumerate(env.possible_agents):
        assert env.observation_space(a).contains(obs[a])
        np.testing.assert_array_equal(obs[a]["critic"], rows[i])
    assert not np.array_equal(rows[0], rows[1])  # agent-specific, not one global vector
    obs, *_ = env.step({a: 0 for a in env.agents})
    np.testing.assert_array_equal(obs[env.possible_agents[2]]["critic"], env.state().reshape(4, -1)[2])


@needs_marl
def test_value_norm_tracks_the_targets_and_round_trips() -> None:
    import torch

    from firefleet.marl.mappo import ValueNorm, huber

    vn = ValueNorm()
    rng = np.random.default_rng(0)
    for _ in range(50):
        vn.update(torch.as_tensor(rng.normal(30.0, 4.0, 512)))
    mean, var = vn.stats()
    assert abs(float(mean) - 30.0) < 0.5 and abs(math.sqrt(float(var)) - 4.0) < 0.5  # debiased from the first batch on
    x = torch.tensor([10.0, 30.0, 50.0])
    torch.testing.assert_close(vn.denormalize(vn.normalize(x)), x)
    assert abs(float(vn.normalize(torch.tensor(30.0)))) < 0.15
    # Huber with delta 10 is 10 * torch's smooth_l1 with beta 10 (torchrl's "smooth_l1" has delta 1)
    d = torch.linspace(-40, 40, 81)
    torch.testing.assert_close(huber(d, 10.0), 10.0 * torch.nn.functional.smooth_l1_loss(d, torch.zeros_like(d), beta=10.0,
                                                                                            reduction="none"))


@needs_marl
def test_quick_algorithms_writes_well_formed_results_and_section(tmp_path: Path) -> None:
    results = tmp_path / "results.md"
    results.write_text("# Results\n\nbefore\n")
    out = tmp_path / "out"
    # one arm of each code path: BenchMARL on-policy (MA-A2C is the same class), off-policy, and firefleet train
    assert main(["algorithms", "--quick", "--arms", "mappo", "qmix", "ppo", "--out", str(out), "--results-md", str(results)]) == 0
    rows = list(csv.DictReader(open(out / "algorithms.csv")))
    assert [r["arm"] for r in rows] == ["random", "mappo", "qmix", "ppo"]
    for r in rows:
        assert math.isfinite(float(r["eval_return"]))
        assert r["arm"] == "random" or int(r["steps"]) > 0
    curve = list(csv.DictReader(open(out / "algorithms_curve.csv")))
    for arm in ("ppo", "mappo", "qmix"):
        steps = [int(c["steps"]) for c in curve if c["arm"] == arm]
        assert steps[0] == 0 and len(steps) >= 2 and steps == sorted(steps)  # before training, then checkpoints
    val = list(csv.DictReader(open(out / "algorithms_validation.csv")))
    assert [v["algorithm"] for v in val] == ["random", "mappo"] and all(math.isfinite(float(v["eval_return"])) for v in val)
    # simple_spread returns are negative distances: a random policy cannot score above 0
    assert float(val[0]["eval_return"]) < 0
    for png in ("algorithms_fire.png", "algorithms_validation.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = results.read_text()
    assert text.startswith("# Results\n\nbefore\n") and "<!-- experiment:algorithms -->" in text
    assert "--quick" in text and "Validation" in text and "MAPPO (BenchMARL)" in text
    assert "The runs whose CSVs this section reads" in text and "algorithms --quick --arms mappo qmix ppo" in text  # provenance
    assert "](img/algorithms_fire.png)" in text and (tmp_path / "img" / "algorithms_fire.png").exists()


def _write(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_a_second_budget_is_kept_beside_the_first_and_judged_on_its_own(tmp_path: Path) -> None:
    from firefleet.experiments.algorithms import _merge_rows, _read, _table, _verdict

    # rows written before the budget column (all of the default 2 400 steps): ours above theirs
    old = [{"arm": "random", "seed": 0, "steps": 0, "eval_return": 1.0, "wall_s": 0.0, "eval_s": 0.0}]
    old += [{"arm": a, "seed": s, "steps": 2400, "eval_return": v + s, "wall_s": 10.0, "eval_s": 1.0}
            for a, v in (("ppo", 200.0), ("mappo", 30.0)) for s in (0, 1)]
    path = tmp_path / "algorithms.csv"
    _write(path, old)
    # a 20 000-step run of the same arms and seeds in which MAPPO overtakes
    new = [{"arm": a, "seed": s, "budget": 20000, "steps": 20000, "eval_return": v + s, "wall_s": 80.0, "eval_s": 1.0}
           for a, v in (("ppo", 250.0), ("mappo", 300.0)) for s in (0, 1)]
    _merge_rows(path, new)
    rows = _read(path)
    assert sorted((r["arm"], r["budget"]) for r in rows if r["arm"] != "random") == sorted(
        [("ppo", "2400")] * 2 + [("mappo", "2400")] * 2 + [("ppo", "20000")] * 2 + [("mappo", "20000")] * 2)
    table = _table(rows, [])
    assert table.count("| 2400 |") == 2 and table.count("| 20000 |") == 2 and table.count("| random |") == 1
    text = _verdict(rows)
    at_low, at_high = text.split("At 2400 steps")[1].split("At 20000 steps")
    assert "every two-phase arm is above" in at_low and "the best MARL baseline is above the weakest two-phase arm" in at_high
    assert "not confirmed at every budget" in text
    assert "the two-phase arm significantly above" in at_low and "the MARL baseline significantly above" in at_high
    assert "two-phase PPO − MAPPO (BenchMARL) = -50.0" in at_high
    assert "with non-overlapping 95 % CIs" in at_low and "with non-overlapping 95 % CIs" in at_high  # either way round
    # the same budget again replaces its rows, the other budget's stay
    _merge_rows(path, [dict(r, eval_return=0.0) for r in new[:1]])
    rows = _read(path)
    assert len(rows) == 9 and sum(float(r["eval_return"]) == 0.0 for r in rows) == 1


@needs_marl
def test_a_stopped_validation_resumes_from_its_checkpoint_with_its_optimiser_state(tmp_path: Path) -> None:
    import torch

    from firefleet.marl.bench import latest_checkpoint

    out = tmp_path / "out"
    # 9 batches of 48, a checkpoint every 2: the run's end (432) is not on the interval and is kept too
    assert main(["algorithms", "--quick", "--part", "validation", "--mpe-frames", "432", "--out", str(out)]) == 0
    run_dir = out / "benchmarl" / "mpe_mappo_48"
    first = latest_checkpoint(run_dir)
    assert first is not None and first.stem == "checkpoint_432"
    steps_before = _adam_steps(torch.load(first, weights_only=False))
    assert steps_before > 0
    assert torch.load(first, weights_only=False)["buffer_agents"] is None  # on-policy: the batch is not kept
    # the same run carried on to twice the frames: one row, one curve from frame 0, the moments kept
    assert main(["algorithms", "--quick", "--part", "validation", "--resume", "--mpe-frames", "864", "--out", str(out)]) == 0
    val = [v for v in csv.DictReader(open(out / "algorithms_validation.csv")) if v["algorithm"] == "mappo"]
    assert len(val) == 1 and int(val[0]["frames"]) == 864
    frames = [int(c["frames"]) for c in csv.DictReader(open(out / "algorithms_validation_curve.csv"))]
    assert frames[0] == 0 and frames.count(0) == 1 and frames == sorted(frames) and frames[-1] == 864
    last = latest_checkpoint(run_dir)
    assert last.stem == "checkpoint_864" and last.parent == first.parent  # the same BenchMARL run folder
    assert _adam_steps(torch.load(last, weights_only=False)) == 2 * steps_before  # not restarted from fresh moments
    # fewer frames than the checkpoint holds: its policy evaluated as it is (a running run's snapshot), nothing trained
    assert main(["algorithms", "--quick", "--part", "validation", "--resume", "--mpe-frames", "48", "--out", str(out)]) == 0
    val = [v for v in csv.DictReader(open(out / "algorithms_validation.csv")) if v["algorithm"] == "mappo"]
    assert len(val) == 1 and int(val[0]["frames"]) == 864
    assert latest_checkpoint(run_dir) == last and _adam_steps(torch.load(last, weights_only=False)) == 2 * steps_before


@needs_marl
def test_resume_without_a_checkpoint_is_a_one_line_error(tmp_path: Path, capsys) -> None:
    assert main(["algorithms", "--quick", "--part", "validation", "--resume", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "no checkpoint" in err and len(err.splitlines()) == 1


def _adam_steps(checkpoint: dict) -> int:
    """Optimiser steps recorded in a firefleet.marl.bench checkpoint (the actor's Adam)."""
    opts = checkpoint["firefleet"]["optimizers"]
    states = next(iter(next(iter(opts.values())).values()))["state"]
    return int(max(float(s["step"]) for s in states.values()))


def test_validation_rows_from_same_seed_copies_stay_beside_the_new_ones_and_the_verdict_reads_the_new(tmp_path: Path) -> None:
    from firefleet.experiments.algorithms import SAME_SEED_COPIES, _merge_keyed, _read, _vtable, _vverdict, VALIDATION_KEY

    path, curve = tmp_path / "algorithms_validation.csv", tmp_path / "algorithms_validation_curve.csv"
    # written before the collection column: 8 serial copies that all played one layout
    _write(path, [{"algorithm": "random", "seed": 0, "frames": 0, "eval_return": -28.0, "wall_s": 0.0, "batch": 0},
                  {"algorithm": "mappo", "seed": 0, "frames": 1_600_000, "eval_return": -16.0, "wall_s": 5800.0, "batch": 3200}])
    _write(curve, [{"algorithm": "mappo", "seed": 0, "frames": f, "eval_return": v, "batch": 3200} for f, v in ((0, -28.0), (1_600_000, -16.0))])
    new = {"algorithm": "mappo", "seed": 0, "frames": 800_000, "eval_return": -11.0, "wall_s": 900.0, "batch": 3200,
           "collection": "128 copies in lockstep, own seeds"}
    _merge_keyed(path, [new], VALIDATION_KEY)
    _merge_keyed(curve, [dict(new, frames=f, eval_return=v) for f, v in ((0, -28.0), (400_000, -13.0), (800_000, -11.0))], VALIDATION_KEY)
    rows = _read(path)
    assert sorted(r["collection"] for r in rows) == sorted(["-", SAME_SEED_COPIES, "128 copies in lockstep, own seeds"])
    table = _vtable(rows)
    assert f"| {SAME_SEED_COPIES} | 1600000 | -16.00 |" in table and "| 128 copies in lockstep, own seeds | 800000 | -11.00 |" in table
    # the verdict reads the run with its own seeds even though the same-seed one is longer, and its own curve
    text = _vverdict(rows, _read(curve))
    assert "(128 copies in lockstep, own seeds): 800000 frames" in text and "at 400000 frames it was -13.00" in text
    # the same collection again replaces its row, the other stays
    _merge_keyed(path, [dict(new, frames=1_000_000)], VALIDATION_KEY)
    assert sorted(int(r["frames"]) for r in _read(path)) == [0, 1_000_000, 1_600_000]
