"""Containment (the paper's Figures 3-4): the two-phase fleet (mix 50:35:15) against the
non-learning baseline fleet (`nearest`: nearest-fire greedy with fixed spraying,
firefleet/baseline.py), on the held-out fires of the catalogue's sizes with 10 and 30
hotspots: containment time and water used, the improvement in % with 95 % CIs.

Both fleets fly through the held-out evaluation harness (`firefleet.evaluate.evaluate`,
the same episodes as `firefleet eval --arms nearest bank:DIR`); the improvement is paired
(same scenario and seed) and is `-paired_change`, so a positive number means the two-phase
fleet contained sooner / used less water. An episode still burning at the cap counts with the
cap as its containment time (censored; the table says how many were contained).

The fleet is a policy bank: `--bank DIR`. Without one, the full run stops and says how to
train it; `--quick` trains a seed bank in seconds (the policies distilled from the scripted
teacher, version 1, no PPO update) and says so in its section.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

from firefleet.evaluate import (EVAL_SET_VERSION, FIRE_SIZES_FU, HOTSPOT_COUNTS, Arm, EpisodeMetrics, MeanCI, evaluate,
                                held_out_set, mean_ci, paired_change, write_csv)
from firefleet.experiments.output import Section, write_rows
from firefleet.experiments.records import Record, load_records

NAME = "containment"
BASELINE = "nearest"
FLEET = "two-phase"
RECORDS = "records"
RECOMMENDED_TRAIN = ("firefleet train --config experiments/configs/ppo_threat_central_replay80_allsizes.toml "
                     "--out runs/train")


@dataclass(frozen=True)
class Scale:
    sizes: list[str]
    hotspots: list[int]
    seeds: int
    agents: int
    cap_s: float
    grid_cells: int


FULL = Scale(list(FIRE_SIZES_FU), list(HOTSPOT_COUNTS), 10, 300, 1800.0, 200)
QUICK = Scale(["small"], [10], 1, 40, 900.0, 80)
"""CI-sized: one small fire on an 80-cell grid, 40 drones, 15 simulated minutes (the baseline
contains the first held-out small fire at this scale in about 760 s)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bank", type=Path, default=None, help="the two-phase fleet's policy bank (its served versions)")
    p.add_argument("--records", type=Path, default=None,
                   help="real containment records, CSV with columns size,hotspots,containment_s,water_l (an extra arm)")
    p.add_argument("--sizes", nargs="+", choices=list(FIRE_SIZES_FU), default=None, help="fire sizes (default all; quick: small)")
    p.add_argument("--hotspots", nargs="+", type=int, default=None, help="hotspot counts (default 10 30; quick: 10)")
    p.add_argument("--agents", type=int, default=None, help="fleet size (default 300; quick: 40)")
    p.add_argument("--cap-s", type=float, default=None, help="simulated seconds per episode (default 1800; quick: 900)")
    p.add_argument("--grid-cells", type=int, default=None, help="fire grid cells per side (default 200; quick: 80)")


def scale_of(args: argparse.Namespace) -> Scale:
    base = QUICK if args.quick else FULL
    s = Scale(args.sizes or base.sizes, args.hotspots or base.hotspots, args.seeds or base.seeds,
              args.agents or base.agents, args.cap_s or base.cap_s, args.grid_cells or base.grid_cells)
    if s.seeds < 1 or s.agents < 1 or s.cap_s <= 0 or s.grid_cells < 10 or any(h < 0 for h in s.hotspots):
        raise ValueError("--seeds and --agents must be >= 1, --cap-s > 0, --grid-cells >= 10, --hotspots >= 0")
    return s


def seed_bank(out: Path, scale: Scale) -> Path:
    """A bank of seed policies only (no PPO update): what --quick flies without --bank."""
    from firefleet.train import load_train_config, train

    cfg = load_train_config(None, {"iterations": 1, "episode_s": 60.0, "eval_every": 0, "learning": False,
                                   "train_sizes": [scale.sizes[0]], "seed_steps": 50,
                                   "agents": scale.agents, "grid_cells": scale.grid_cells})
    train(cfg, out)
    return out / "bank"


def fleet_bank(args: argparse.Namespace, out: Path, scale: Scale, needs: str = "the two-phase fleet's bank") -> tuple[Path, str]:
    """The policy bank an experiment flies and the phrase its section says of it: `--bank`, else
    under --quick a seed bank trained in seconds; a full run without --bank is a clear error."""
    if args.bank is not None:
        if not args.bank.is_dir():
            raise ValueError(f"--bank {args.bank}: no policy bank there")
        return args.bank, f"the policy bank `{args.bank}` (its served versions)"
    if args.quick:
        return (seed_bank(out / "seed_train", scale),
                "a seed bank trained in seconds for --quick (policies distilled from the scripted teacher, no PPO update)")
    raise ValueError(f"the full run needs {needs}: train it with `{RECOMMENDED_TRAIN}`, then pass --bank runs/train/bank")


def improvement(base: dict, other: dict) -> MeanCI:
    """Paired reduction in %: positive when `other` is smaller than `base`."""
    ch = paired_change(base, other)
    return MeanCI(0.0 - ch.mean, 0.0 - ch.hi, 0.0 - ch.lo, ch.n)  # 0.0 - x: no "-0.0" in tables


def unpaired_improvement(records: list[float], other: list[float]) -> MeanCI:
    """Reduction in % of each episode against the records' mean (treated as known)."""
    ref = sum(records) / len(records)
    return mean_ci(100.0 * (ref - x) / ref for x in other) if ref else MeanCI(float("nan"), float("nan"), float("nan"), 0)


def summarise(rows: list[EpisodeMetrics], records: list[Record]) -> list[dict]:
    """Per scenario (and all pooled), per arm and metric: mean [95 % CI], and the improvement of
    the two-phase fleet against the baseline (paired) and against the records (unpaired)."""
    out: list[dict] = []
    scen = list(dict.fromkeys(r.scenario for r in rows))
    for sc in scen + (["all"] if len(scen) > 1 else []):
        sel = [r for r in rows if sc in ("all", r.scenario)]
        recs = [r for r in records if sc in ("all", r.scenario)]
        for metric in ("containment_s", "water_l"):
            by_arm = {a: {(r.scenario, r.seed): getattr(r, metric) for r in sel if r.arm == a} for a in (BASELINE, FLEET)}
            rec_vals = [getattr(r, metric) for r in recs]
            for arm, vals in [(BASELINE, list(by_arm[BASELINE].values())), (FLEET, list(by_arm[FLEET].values())),
                              *([(RECORDS, rec_vals)] if rec_vals else [])]:
                m = mean_ci(vals)
                imp = MeanCI(float("nan"), float("nan"), float("nan"), 0)
                imp_rec = MeanCI(float("nan"), float("nan"), float("nan"), 0)
                if arm == FLEET:
                    imp = improvement(by_arm[BASELINE], by_arm[FLEET])
                    if rec_vals:
                        imp_rec = unpaired_improvement(rec_vals, vals)
                contained = (sum(r.contained for r in sel if r.arm == arm) if arm != RECORDS else len(rec_vals))
                out.append({"scenario": sc, "arm": arm, "metric": metric, "n": m.n, "mean": m.mean, "ci_lo": m.lo,
                            "ci_hi": m.hi, "contained": contained,
                            "improvement_vs_nearest_pct": imp.mean, "improvement_ci_lo": imp.lo, "improvement_ci_hi": imp.hi,
                            "improvement_vs_records_pct": imp_rec.mean, "improvement_vs_records_ci_lo": imp_rec.lo,
                            "improvement_vs_records_ci_hi": imp_rec.hi})
    return out


def _fmt(mean: float, lo: float, hi: float, digits: int) -> str:
    return MeanCI(mean, lo, hi, 2).fmt(digits) if mean == mean else "—"


def table(summary: list[dict]) -> str:
    lines = ["| scenario | arm | containment, s | contained | water, L | containment time reduced vs `nearest`, % | "
             "water saved vs `nearest`, % |", "| --- | --- | --- | --- | --- | --- | --- |"]
    key = {(d["scenario"], d["arm"], d["metric"]): d for d in summary}
    for sc in dict.fromkeys(d["scenario"] for d in summary):
        for arm in dict.fromkeys(d["arm"] for d in summary if d["scenario"] == sc):
            t, w = key[(sc, arm, "containment_s")], key[(sc, arm, "water_l")]
            cells = [_fmt(t["mean"], t["ci_lo"], t["ci_hi"], 0), f"{t['contained']}/{t['n']}",
                     _fmt(w["mean"], w["ci_lo"], w["ci_hi"], 0),
                     _fmt(t["improvement_vs_nearest_pct"], t["improvement_ci_lo"], t["improvement_ci_hi"], 1),
                     _fmt(w["improvement_vs_nearest_pct"], w["improvement_ci_lo"], w["improvement_ci_hi"], 1)]
            lines.append(f"| {sc} | `{arm}` | " + " | ".join(cells) + " |")
    rec = [d for d in summary if d["arm"] == FLEET and d["improvement_vs_records_pct"] == d["improvement_vs_records_pct"]]
    if rec:
        lines += ["", "Against the records (unpaired: each episode against the records' mean for its scenario):", "",
                  "| scenario | metric | reduction vs `records`, % |", "| --- | --- | --- |"]
        lines += [f"| {d['scenario']} | {d['metric']} | {_fmt(d['improvement_vs_records_pct'], d['improvement_vs_records_ci_lo'], d['improvement_vs_records_ci_hi'], 1)} |"
                  for d in rec]
    return "\n".join(lines) + "\n"


def plots(rows: list[EpisodeMetrics], summary: list[dict], out: Path) -> list[Path]:
    """Bars with 95 % CIs per scenario (containment time, water), and the containment-time
    distribution per arm. matplotlib's object API: no pyplot global state."""
    from matplotlib.figure import Figure

    scen = [s for s in dict.fromkeys(d["scenario"] for d in summary) if s != "all"]
    arms = list(dict.fromkeys(d["arm"] for d in summary))
    key = {(d["scenario"], d["arm"], d["metric"]): d for d in summary}
    fig = Figure(figsize=(max(6.0, 1.6 * len(scen) * len(arms) / 2), 4.0))
    for k, (metric, label) in enumerate((("containment_s", "containment time, s"), ("water_l", "water used, L"))):
        ax = fig.add_subplot(1, 2, k + 1)
        width = 0.8 / len(arms)
        for i, arm in enumerate(arms):
            xs, ys, err = [], [], [[], []]
            for j, sc in enumerate(scen):
                d = key.get((sc, arm, metric))
                if d is None:
                    continue
                xs.append(j + i * width)
                ys.append(d["mean"])
                lo, hi = d["ci_lo"], d["ci_hi"]
                err[0].append(d["mean"] - lo if lo == lo else 0.0)
                err[1].append(hi - d["mean"] if hi == hi else 0.0)
            ax.bar(xs, ys, width, yerr=err, capsize=3, label=arm)
        ax.set_xticks([j + 0.4 - width / 2 for j in range(len(scen))], scen, rotation=20)
        ax.set_ylabel(label)
    fig.axes[0].legend()
    fig.suptitle("Containment: means with 95 % CIs over seeds")
    fig.tight_layout()
    bars = out / f"{NAME}_bars.png"
    fig.savefig(bars, dpi=100)

    fig = Figure(figsize=(6.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    fleet_arms = [a for a in (BASELINE, FLEET) if any(r.arm == a for r in rows)]
    ax.boxplot([[r.containment_s for r in rows if r.arm == a] for a in fleet_arms])
    ax.set_xticks(range(1, len(fleet_arms) + 1), fleet_arms)
    for i, a in enumerate(fleet_arms):
        ys = [r.containment_s for r in rows if r.arm == a]
        ax.plot([i + 1] * len(ys), ys, "o", alpha=0.5)
    ax.set_ylabel("containment time, s (the cap when still burning)")
    ax.set_title("Containment-time distribution over all episodes")
    fig.tight_layout()
    dist = out / f"{NAME}_distribution.png"
    fig.savefig(dist, dpi=100)
    return [bars, dist]


def run(args: argparse.Namespace, out: Path) -> Section:
    scale = scale_of(args)
    records = load_records(args.records) if args.records is not None else []
    t0 = time.monotonic()
    bank, fleet_note = fleet_bank(args, out, scale)
    arms = [Arm.parse(BASELINE), Arm(FLEET, "bank", str(bank))]
    scenarios = held_out_set(scale.sizes, scale.hotspots, scale.seeds)
    rows = evaluate(arms, scenarios, scale.agents, scale.cap_s, grid_cells=scale.grid_cells)
    wall = time.monotonic() - t0
    write_csv(rows, out / f"{NAME}.csv")
    summary = summarise(rows, records)
    files = [out / f"{NAME}.csv", write_rows(out / f"{NAME}_summary.csv", summary), *plots(rows, summary, out)]
    from firefleet.report.html import machine_info

    m = machine_info()
    md = (f"### Containment (Figures 3–4): two-phase fleet vs the nearest-fire baseline\n\n"
          f"Held-out set v{EVAL_SET_VERSION}: sizes {scale.sizes} × hotspots {scale.hotspots} × {scale.seeds} seeds, "
          f"{scale.agents} agents (50:35:15), grid {scale.grid_cells} cells, cap {scale.cap_s:.0f} s"
          f"{' (--quick)' if args.quick else ''}. `two-phase`: {fleet_note}. `nearest`: every drone flies to its nearest "
          "burning cell and sprays at its group's fixed rate within one cell of it, no phase 1, no learning "
          "(firefleet/baseline.py), standing in for the paper's firefighter records"
          + (f"; `records`: {len(records)} rows of `{args.records}`" if records else "") + ". "
          "Means with 95 % CIs over seeds; improvements are paired (same fire and seed) reductions, positive = "
          "the two-phase fleet is better; an episode still burning at the cap counts with the cap.\n\n"
          + table(summary)
          + "\nThe paper (Figure 3) reports containment more than 15 % faster than its firefighter records, more "
          "than 40 % for many units and hotspots; the baseline here is a simulated greedy fleet, not those records.\n"
          + f"\n![bars]({NAME}_bars.png) ![distribution]({NAME}_distribution.png)\n\n"
          f"Wall time {wall:.0f} s on {m['host']} ({m['platform']}, {m['cpus']} CPUs, Python {m['python']}, "
          f"commit {m['commit']}). Command: `{args.command_line}`.\n")
    return Section(NAME, md, files)
