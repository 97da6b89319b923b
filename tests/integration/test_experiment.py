"""`firefleet experiment`: the framework, containment at CI scale, the nearest-fire baseline,
the records loader and the in-place results sections."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from firefleet.evaluate import HELD_OUT_SEED_BASE, Arm, EvalScenario, evaluate
from firefleet.experiments import EXPERIMENTS, Missing
from firefleet.experiments.cli import main
from firefleet.experiments.output import replace_section
from firefleet.experiments.records import RecordsError, load_records

pytestmark = pytest.mark.timeout(300)


def _records(path: Path, rows: list[str], header: str = "size,hotspots,containment_s,water_l") -> Path:
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


def test_quick_containment_writes_well_formed_csv_png_and_section(tmp_path: Path) -> None:
    results = tmp_path / "results.md"
    results.write_text("# Results\n\nbefore\n")
    recs = _records(tmp_path / "recs.csv", ["small,10,1200,15000", "small,10,1500,18000"])
    out = tmp_path / "out"
    assert main(["containment", "--quick", "--out", str(out), "--records", str(recs), "--results-md", str(results)]) == 0
    episodes = list(csv.DictReader(open(out / "containment.csv")))
    assert [(r["arm"], r["scenario"]) for r in episodes] == [("nearest", "small-h10"), ("two-phase", "small-h10")]
    assert {"containment_s", "water_l", "contained", "seed"} <= set(episodes[0])
    summary = list(csv.DictReader(open(out / "containment_summary.csv")))
    assert {(r["arm"], r["metric"]) for r in summary} == {(a, m) for a in ("nearest", "two-phase", "records")
                                                           for m in ("containment_s", "water_l")}
    fleet = next(r for r in summary if r["arm"] == "two-phase" and r["metric"] == "containment_s")
    assert float(fleet["improvement_vs_nearest_pct"]) == float(fleet["improvement_vs_nearest_pct"])  # a number
    assert float(fleet["improvement_vs_records_pct"]) == float(fleet["improvement_vs_records_pct"])
    for png in ("containment_bars.png", "containment_distribution.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "containment.md").read_text()
    assert "`nearest`" in md and "`two-phase`" in md and "`records`" in md and "Wall time" in md and "seed bank" in md
    text = results.read_text()
    assert text.startswith("# Results\n\nbefore\n") and "<!-- experiment:containment -->" in text
    # the plots the section links are beside the results file, where its links point
    for png in ("containment_bars.png", "containment_distribution.png"):
        assert f"](img/{png})" in text and (tmp_path / "img" / png).read_bytes() == (out / png).read_bytes()


def test_the_nearest_baseline_is_deterministic_and_contains_a_small_fire_sooner_than_no_drones() -> None:
    sc = EvalScenario("small", 10, HELD_OUT_SEED_BASE)
    rows = evaluate([Arm.parse("none"), Arm.parse("nearest"), Arm(name="again", kind="nearest")], [sc], 40, 900.0, grid_cells=80)
    none, near, again = rows
    assert near.contained and near.containment_s < none.containment_s and near.water_l > 0
    fields = ("contained", "containment_s", "burnt_km2", "growth_km2", "burning_end_fu", "water_l")
    assert [getattr(near, f) for f in fields] == [getattr(again, f) for f in fields]
    with pytest.raises(ValueError, match="greedy does not apply"):
        Arm.parse("nearest:greedy")


@pytest.mark.parametrize("header,row,message", [
    ("size,hotspots,water_l", "small,10,5", "missing column"),
    (None, "tiny,10,100,5", "size = 'tiny'"),
    (None, "small,ten,100,5", "hotspots = 'ten' is not a number"),
    (None, "small,10,0,5", "containment_s = 0 must be > 0"),
    (None, "small,10,100,-1", "water_l = -1 must be >= 0"),
])
def test_the_records_loader_rejects_a_malformed_csv_clearly(tmp_path: Path, header: str | None, row: str, message: str) -> None:
    path = _records(tmp_path / "r.csv", ["small,10,100,5", row], *([header] if header else []))
    with pytest.raises(RecordsError, match=message) as e:
        load_records(path)
    if header is None:
        assert f"{path}:3:" in str(e.value)  # file and line of the bad row


def test_a_malformed_records_file_exits_2_with_its_message(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = _records(tmp_path / "r.csv", ["small,10,abc,5"])
    assert main(["containment", "--quick", "--out", str(tmp_path / "o"), "--records", str(bad)]) == 2
    assert "containment_s = 'abc' is not a number" in capsys.readouterr().err


def test_the_full_run_without_a_bank_says_how_to_train_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["containment", "--out", str(tmp_path)]) == 2
    assert "firefleet train --config" in capsys.readouterr().err


def test_a_results_section_is_replaced_in_place_and_the_rest_kept(tmp_path: Path) -> None:
    md = tmp_path / "results.md"
    head, tail = "# R\n\n## 1. x\n\ntext ✓\n\n", "\n\n## 2. y\n\nmore\n"
    md.write_text(head + "<!-- experiment:containment -->\nold\n<!-- /experiment:containment -->" + tail)
    replace_section(md, "containment", "new table\n")
    assert md.read_text() == head + "<!-- experiment:containment -->\nnew table\n<!-- /experiment:containment -->" + tail
    replace_section(md, "merge", "m")  # no markers yet: appended once, then replaced
    replace_section(md, "merge", "m2")
    text = md.read_text()
    assert text.count("<!-- experiment:merge -->") == 1 and "m2\n<!-- /experiment:merge -->" in text
    assert text.startswith(head + "<!-- experiment:containment -->\nnew table")
    md.write_text("<!-- experiment:merge -->\nunclosed\n")
    with pytest.raises(ValueError, match="unbalanced"):
        replace_section(md, "merge", "x")


@pytest.mark.parametrize("name", [n for n, m in EXPERIMENTS.items() if isinstance(m, Missing)])
def test_an_unimplemented_experiment_exits_2_saying_what_it_needs(name: str, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert main([name, "--quick", "--out", str(tmp_path)]) == 2
    assert f"{name}: not implemented yet: it needs" in capsys.readouterr().err
