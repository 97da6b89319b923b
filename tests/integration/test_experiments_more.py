"""`firefleet experiment ablation|merge|adaptation|scalability` at CI scale (well-formed results
only), the eval harness's per-arm world overrides, and the scalability scenario's metric."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from firefleet.adaptation import adaptation_iterations
from firefleet.evaluate import ARM_OVERRIDES, HELD_OUT_SEED_BASE, Arm, EvalScenario, evaluate
from firefleet.experiments.ablation import FULL, ablation_arms, not_selectable, reference
from firefleet.experiments.cli import main
from firefleet.experiments.scalability import fought, hotspot_tiles
from shared.groups import fleet_groups

pytestmark = pytest.mark.timeout(600)
PNG = b"\x89PNG\r\n\x1a\n"


def test_an_arm_override_reaches_the_world_it_flies() -> None:
    seen = {}

    def hook(arm, sc, world, res) -> None:
        seen[arm.name] = (world.distributor.name, world.decompose_cfg.edges)

    arms = [Arm.parse("teacher"), Arm.parse("teacher+edges=progression+distributor=rules")]
    evaluate(arms, [EvalScenario("small", 10, HELD_OUT_SEED_BASE)], 10, 30.0, grid_cells=40, on_episode=hook)
    assert seen == {"teacher": ("lsap", "contour"), "teacher+edges=progression+distributor=rules": ("rules", "progression")}


@pytest.mark.parametrize("text,message", [
    ("nearest+distributor=astar", "plans nothing"),
    ("bank:b+distributor=simplex", "distributor must be one of"),
    ("teacher+edges=contour+edges=progression", "given twice"),
])
def test_a_bad_arm_override_is_refused_in_one_line(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Arm.parse(text)


@pytest.mark.parametrize("forecaster", [False, True])
def test_the_ablation_swaps_one_part_at_a_time_against_the_full_system(forecaster: bool) -> None:
    arms = ablation_arms("B", forecaster)
    full = dict(arms[0].world)
    assert arms[0].name == FULL and full == reference(forecaster) and full["distributor"] == "astar" and full["edges"] == "progression"
    for a in arms[1:]:
        diff = {k for k, v in dict(a.world).items() if full[k] != v}
        assert len(diff) == 1 and a.name == f"{diff.pop()}={dict(a.world)[a.name.split('=')[0]]}"
    parts = {k: v for k, v in ARM_OVERRIDES.items() if forecaster or k != "hotspots"}
    assert len(arms) == 1 + sum(len(v) - 1 for v in parts.values())
    if forecaster:  # the paper's full system: forecast hotspots, and the threshold ablation as an arm
        assert full["hotspots"] == "forecast" and "hotspots=threshold" in [a.name for a in arms] and not not_selectable(True)
    else:  # without a release hotspots are not ablated, and the section says so
        assert "hotspots" not in full and not_selectable() == {"hotspots": "threshold"}


def test_quick_ablation_writes_a_paired_table_plot_and_section(tmp_path: Path) -> None:
    results = tmp_path / "results.md"
    results.write_text("# R\n")
    out = tmp_path / "out"
    assert main(["ablation", "--quick", "--out", str(out), "--results-md", str(results)]) == 0
    episodes = list(csv.DictReader(open(out / "ablation.csv")))
    assert [e["arm"] for e in episodes] == [a.name for a in ablation_arms("x")]
    summary = list(csv.DictReader(open(out / "ablation_summary.csv")))
    assert {r["metric"] for r in summary} == {"return", "containment_s", "water_l"}
    for r in summary:
        assert math.isfinite(float(r["mean"]))
        assert (r["arm"] == FULL) == (not math.isfinite(float(r["vs_full"])))  # every swap has its paired change
    assert (out / "ablation_vs_full.png").read_bytes()[:8] == PNG
    text = results.read_text()
    assert "<!-- experiment:ablation -->" in text and "Not ablated yet" in text and "](img/ablation_vs_full.png)" in text


def test_quick_merge_and_adaptation_write_table1_beside_the_paper(tmp_path: Path) -> None:
    out = tmp_path / "m"
    assert main(["merge", "--quick", "--out", str(out)]) == 0
    summary = {r["strategy"]: r for r in csv.DictReader(open(out / "merge_summary.csv"))}
    assert set(summary) == {"best", "hybrid", "weighted"}
    for r in summary.values():
        assert float(r["stability_kl"]) >= 0 and float(r["adaptation_kl"]) >= 0 and int(r["episodes"]) == 1
    assert summary["weighted"]["paper_adaptation_iterations"] == "8"
    runs = list(csv.DictReader(open(out / "merge_runs.csv")))
    assert len(runs) == 3 and len({r["run"] for r in runs}) == 3
    for r in runs:  # adaptation iterations on the growth relative to the same fires without drones
        none_pre, none_post = json.loads(r["no_drone_growth_km2"])
        assert none_post > none_pre > 0  # the quick config's shift (a stronger wind, drier fuel) grows them faster
        rel = json.loads(r["post_change_relative_growth"])
        assert rel[0] == pytest.approx(json.loads(r["post_change_growth_km2"])[0] / none_post)
        want = adaptation_iterations(float(r["pre_change_relative_growth"]), list(enumerate(rel)))
        assert r["adaptation_iterations"] == ("" if want is None else str(want))
    md = (out / "merge.md").read_text()
    assert "ANOVA" in md and "13.92" in md and "Table 1, lowest stability KL" in md and "fewest adaptation iterations" in md
    assert "the wind turned by 90°, its speed ×2, fuel moisture −0.03" in md and "without drones" in md
    for png in ("merge_improvement.png", "merge_table1.png"):
        assert (out / png).read_bytes()[:8] == PNG
    # the same command again reuses the three runs instead of training them anew
    assert main(["merge", "--quick", "--out", str(out)]) == 0
    assert "3 of 3 runs reused" in (out / "merge.md").read_text()
    # adaptation: a thin wrapper over measure_run, on one of those runs
    a = tmp_path / "a"
    assert main(["adaptation", "--quick", "--run", runs[2]["run"], "--out", str(a)]) == 0
    row = next(csv.DictReader(open(a / "adaptation.csv")))
    assert row["merge"] == runs[2]["strategy"] and float(row["stability_kl"]) == pytest.approx(float(runs[2]["stability_kl"]))
    assert (a / "adaptation_curve.png").read_bytes()[:8] == PNG


def test_adaptation_refuses_a_run_without_a_wind_shift(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "r"
    run.mkdir()
    (run / "config.toml").write_text("iterations = 2\n")
    (run / "curve.csv").write_text("iteration,shifted\n")
    assert main(["adaptation", "--quick", "--run", str(run), "--out", str(tmp_path / "o")]) == 2
    assert "no wind shift" in capsys.readouterr().err


def test_the_scalability_scenario_gives_each_agent_its_own_hotspot_and_counts_only_water() -> None:
    sc = hotspot_tiles(7, 1, fu_per_agent=0.01)
    fire = sc.fire
    k, tile = sc.tiles_per_side, sc.tile_cells
    pos = sc.staging(fleet_groups(7))
    rows, cols = fire.cells_of(pos)
    assert sorted(((rows // tile) * k + cols // tile).tolist()) == list(range(7))  # agent i on tile i
    per_tile = [fire.burning()[r * tile:(r + 1) * tile, c * tile:(c + 1) * tile].sum() for r in range(k) for c in range(k)]
    assert all(n > 0 for n in per_tile[:7]) and all(n == 0 for n in per_tile[7:])
    ever = fire.burning().copy()
    assert fought(fire, ever)[0] == 0.0
    r, c = np.argwhere(fire.burning())[0]
    fire.apply_water(np.array([[(c + 0.5) * fire.cell_m, (r + 0.5) * fire.cell_m]]), np.array([500.0]))
    assert fought(fire, ever)[0] == pytest.approx(fire.cell_area_m2 / 1e6)  # exactly the one cell put out


def test_quick_scalability_fits_a_line_over_the_ladder(tmp_path: Path) -> None:
    out = tmp_path / "s"
    assert main(["scalability", "--quick", "--out", str(out), "--agents", "5", "10", "--steps", "120"]) == 0
    rows = list(csv.DictReader(open(out / "scalability.csv")))
    assert [(r["agents"], r["status"]) for r in rows] == [("5", "ran"), ("10", "ran")]
    assert all(float(r["fought_fu"]) >= 0 and float(r["water_l"]) > 0 for r in rows)
    f = next(csv.DictReader(open(out / "scalability_fit.csv")))
    r2 = float(f["r2"])
    assert math.isfinite(float(f["slope"])) and (0.0 <= r2 <= 1.0 or (math.isnan(r2) and float(f["slope"]) == 0.0))
    assert (out / "scalability.png").read_bytes()[:8] == PNG


def test_a_forecast_arm_without_a_forecaster_release_is_a_one_line_error(tmp_path: Path, capsys) -> None:
    from firefleet.eval_cli import main as eval_main

    bank = tmp_path / "bank"
    bank.mkdir()
    assert eval_main(["--arms", "none", f"bank:{bank}+hotspots=forecast", "--no-progress", "--out", str(tmp_path / "o")]) == 2
    assert "needs --forecaster" in capsys.readouterr().err
    assert eval_main(["--arms", "none", f"bank:{bank}+hotspots=forecast", "--forecaster", str(tmp_path / "nothing"),
                      "--no-progress", "--out", str(tmp_path / "o")]) == 2
    assert "no forecaster release there" in capsys.readouterr().err


def test_the_adaptation_iterations_verdict_counts_a_run_that_never_adapted_past_the_budget() -> None:
    from firefleet.evaluate import mean_ci
    from firefleet.experiments.merge import verdicts

    def row(strategy: str, its: list) -> dict:
        return {"strategy": strategy, "stability_kl": 0.01, "adaptation_kl": 0.1, "adaptation_iterations": json.dumps(its)}

    imp = {s: mean_ci([1.0, 2.0, 3.0]) for s in ("best", "hybrid", "weighted")}
    # weighted adapts in 2 + 3 cycles but never in its third run: (2 + 3 + 17) / 3 > best's 5
    summary = [row("best", [5, 5, 5]), row("hybrid", [9, 9, 9]), row("weighted", [2, 3, None])]
    line = [v for v in verdicts(summary, imp, 1.0, 0.5, post=16) if "fewest adaptation" in v][0]
    assert "ours (mean over seeds: Best-N 5, Hybrid-N 9, Weighted-N 7.33) is Best-N: **disagrees**" in line
    summary[2] = row("weighted", [2, 3, 4])
    line = [v for v in verdicts(summary, imp, 1.0, 0.5, post=16) if "fewest adaptation" in v][0]
    assert "is Weighted-N: **agrees**" in line
    assert not [v for v in verdicts(summary, imp, 1.0, 0.5) if "fewest adaptation" in v]  # no budget given: no line
