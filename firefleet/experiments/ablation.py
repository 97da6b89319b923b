"""Ablation of phase 1 (the paper's Figure 5, appendix A.3.4): one part swapped at a time
against the full system, on the held-out fires, with the same policy bank in every arm.

The full system is the paper's: the A* distributor, edge progression and forecast hotspots
(`FULL_SYSTEM`), restricted to what the world can select today (`ARM_OVERRIDES` in
firefleet/evaluate.py). Every other value of every selectable part is one arm, e.g.
`distributor=rules` (A* replaced by the rule-based assigner) or `edges=contour`. Hotspots
are ablated only with `--forecaster RELEASE` (the forecast needs a trained release); without
it every arm flies `threshold` and the section says so.

Every arm flies through `firefleet.evaluate.evaluate` (the arms are `bank:DIR+KEY=VALUE`, as
`firefleet eval --arms` takes them); differences are paired over the same fire and seed:
the evaluation return (`return/all`, mean over agents of the reward the eval world pays) as a
difference, containment time and water as a % change, each with a 95 % CI.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from firefleet.evaluate import (ARM_OVERRIDES, EVAL_SET_VERSION, FIRE_SIZES_FU, HOTSPOT_COUNTS, Arm, EpisodeMetrics,
                                MeanCI, evaluate, held_out_set, mean_ci, paired_change, write_csv)
from firefleet.experiments.containment import Scale
from firefleet.experiments.output import Section, machine_line, write_rows

NAME = "ablation"
FULL = "full"
FULL_SYSTEM: dict[str, str] = {"distributor": "astar", "edges": "progression", "hotspots": "forecast"}
"""The paper's full phase 1 (A*, edge progression, transformer-forecast hotspots)."""
FALLBACK = {"hotspots": "threshold"}
"""What the world flies for a part it cannot select yet."""
METRICS = (("return", "evaluation return"), ("containment_s", "containment time, s"), ("water_l", "water, L"))


FULL_SCALE = Scale(list(FIRE_SIZES_FU), list(HOTSPOT_COUNTS), 10, 300, 1800.0, 200)
QUICK = Scale(["small"], [10], 1, 30, 300.0, 60)
"""CI-sized: one small fire, 30 drones, 5 simulated minutes per arm (censored containment)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bank", type=Path, default=None, help="the policy bank every arm flies (its served versions)")
    p.add_argument("--sizes", nargs="+", choices=list(FIRE_SIZES_FU), default=None, help="fire sizes (default all; quick: small)")
    p.add_argument("--hotspots", nargs="+", type=int, default=None, help="hotspot counts (default 10 30; quick: 10)")
    p.add_argument("--agents", type=int, default=None, help="fleet size (default 300; quick: 30)")
    p.add_argument("--cap-s", type=float, default=None, help="simulated seconds per episode (default 1800; quick: 300)")
    p.add_argument("--grid-cells", type=int, default=None, help="fire grid cells per side (default 200; quick: 60)")
    p.add_argument("--forecaster", type=Path, default=None, metavar="RELEASE",
                   help="a hotspot forecaster release (`firefleet ground train-forecaster`): with it the full system "
                        "flies forecast hotspots and `hotspots=threshold` is an arm; without it hotspots are not ablated")


def scale_of(args: argparse.Namespace) -> Scale:
    base = QUICK if args.quick else FULL_SCALE
    s = Scale(args.sizes or base.sizes, args.hotspots or base.hotspots, args.seeds or base.seeds,
              args.agents or base.agents, args.cap_s or base.cap_s, args.grid_cells or base.grid_cells)
    if s.seeds < 1 or s.agents < 1 or s.cap_s <= 0 or s.grid_cells < 20 or any(h < 0 for h in s.hotspots):
        raise ValueError("--seeds and --agents must be >= 1, --cap-s > 0, --grid-cells >= 20, --hotspots >= 0")
    return s


def selectable(forecaster: bool = False) -> dict[str, tuple[str, ...]]:
    """The parts this run can ablate: `ARM_OVERRIDES`, less hotspots without a forecaster release
    (its `forecast` value needs one)."""
    return {k: v for k, v in ARM_OVERRIDES.items() if forecaster or k != "hotspots"}


def reference(forecaster: bool = False) -> dict[str, str]:
    """The full system as far as the world can select it."""
    parts = selectable(forecaster)
    return {k: v for k, v in FULL_SYSTEM.items() if k in parts and v in parts[k]}


def not_selectable(forecaster: bool = False) -> dict[str, str]:
    """Parts of the full system the world cannot select in this run -> what it flies instead."""
    return {k: FALLBACK.get(k, "its default") for k in FULL_SYSTEM if k not in reference(forecaster)}


def ablation_arms(bank: str, forecaster: bool = False) -> list[Arm]:
    """The full system, then one arm per other value of each selectable part."""
    ref = reference(forecaster)
    full = Arm(FULL, "bank", bank).with_world(FULL, **ref)
    arms = [full]
    for key, values in selectable(forecaster).items():
        for v in values:
            if v != ref.get(key):
                arms.append(full.with_world(f"{key}={v}", **{key: v}))
    return arms


def _value(r: EpisodeMetrics, metric: str) -> float:
    return r.returns.get("all", float("nan")) if metric == "return" else float(getattr(r, metric))


def paired_difference(base: dict, other: dict) -> MeanCI:
    keys = sorted(set(base) & set(other))
    return mean_ci(other[k] - base[k] for k in keys)


def summarise(rows: list[EpisodeMetrics], arms: list[Arm]) -> list[dict]:
    """Per arm and metric: mean [95 % CI] over episodes and the paired change against `full`
    (return: difference; containment, water: % change)."""
    out = []
    for arm in arms:
        for metric, _ in METRICS:
            vals = {(r.scenario, r.seed): _value(r, metric) for r in rows if r.arm == arm.name}
            base = {(r.scenario, r.seed): _value(r, metric) for r in rows if r.arm == FULL}
            m = mean_ci(vals.values())
            if arm.name == FULL:
                ch = MeanCI(float("nan"), float("nan"), float("nan"), 0)
            else:
                ch = paired_difference(base, vals) if metric == "return" else paired_change(base, vals)
            out.append({"arm": arm.name, "swapped": "" if arm.name == FULL else arm.name, "metric": metric, "n": m.n,
                        "mean": m.mean, "ci_lo": m.lo, "ci_hi": m.hi,
                        "vs_full": ch.mean, "vs_full_ci_lo": ch.lo, "vs_full_ci_hi": ch.hi,
                        "vs_full_unit": "difference" if metric == "return" else "%",
                        "contained": sum(r.contained for r in rows if r.arm == arm.name)})
    return out


def _fmt(mean: float, lo: float, hi: float, digits: int) -> str:
    return MeanCI(mean, lo, hi, 2).fmt(digits) if mean == mean else "—"


def table(summary: list[dict]) -> str:
    key = {(d["arm"], d["metric"]): d for d in summary}
    lines = ["| arm (swapped part) | evaluation return | Δ return vs `full` | containment, s | contained | "
             "containment vs `full`, % | water, L | water vs `full`, % |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for arm in dict.fromkeys(d["arm"] for d in summary):
        r, c, w = key[(arm, "return")], key[(arm, "containment_s")], key[(arm, "water_l")]
        lines.append(f"| `{arm}` | {_fmt(r['mean'], r['ci_lo'], r['ci_hi'], 3)} | {_fmt(r['vs_full'], r['vs_full_ci_lo'], r['vs_full_ci_hi'], 3)} | "
                     f"{_fmt(c['mean'], c['ci_lo'], c['ci_hi'], 0)} | {c['contained']}/{c['n']} | "
                     f"{_fmt(c['vs_full'], c['vs_full_ci_lo'], c['vs_full_ci_hi'], 1)} | {_fmt(w['mean'], w['ci_lo'], w['ci_hi'], 0)} | "
                     f"{_fmt(w['vs_full'], w['vs_full_ci_lo'], w['vs_full_ci_hi'], 1)} |")
    return "\n".join(lines) + "\n"


def plot(summary: list[dict], out: Path) -> Path:
    """One panel per metric: each swapped part's paired change against the full system, 95 % CI."""
    from matplotlib.figure import Figure

    arms = [a for a in dict.fromkeys(d["arm"] for d in summary) if a != FULL]
    key = {(d["arm"], d["metric"]): d for d in summary}
    fig = Figure(figsize=(11.0, 3.8))
    for k, (metric, label) in enumerate(METRICS):
        ax = fig.add_subplot(1, len(METRICS), k + 1)
        ys = [key[(a, metric)]["vs_full"] for a in arms]
        err = [[y - key[(a, metric)]["vs_full_ci_lo"] if key[(a, metric)]["vs_full_ci_lo"] == key[(a, metric)]["vs_full_ci_lo"] else 0.0
                for a, y in zip(arms, ys)],
               [key[(a, metric)]["vs_full_ci_hi"] - y if key[(a, metric)]["vs_full_ci_hi"] == key[(a, metric)]["vs_full_ci_hi"] else 0.0
                for a, y in zip(arms, ys)]]
        ax.bar(range(len(arms)), [y if y == y else 0.0 for y in ys], yerr=err, capsize=3)
        ax.axhline(0.0, color="grey", lw=0.8)
        ax.set_xticks(range(len(arms)), arms, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(("Δ " + label) if metric == "return" else f"{label}: change, %")
        ax.set_title(label, fontsize=9)
    fig.suptitle("Ablation: one phase-1 part swapped, paired change against the full system (95 % CI)", fontsize=10)
    fig.tight_layout()
    path = out / f"{NAME}_vs_full.png"
    fig.savefig(path, dpi=100)
    return path


def run(args: argparse.Namespace, out: Path) -> Section:
    from firefleet.experiments.containment import fleet_bank

    scale = scale_of(args)
    t0 = time.monotonic()
    bank, bank_note = fleet_bank(args, out, scale, needs="a policy bank")
    forecaster = getattr(args, "forecaster", None)
    if forecaster is not None and not forecaster.is_dir():
        raise ValueError(f"--forecaster {forecaster}: no forecaster release there")
    arms = ablation_arms(str(bank), forecaster is not None)
    scenarios = held_out_set(scale.sizes, scale.hotspots, scale.seeds)
    rows = evaluate(arms, scenarios, scale.agents, scale.cap_s, grid_cells=scale.grid_cells,
                    forecaster_dir=str(forecaster or ""))
    wall = time.monotonic() - t0
    write_csv(rows, out / f"{NAME}.csv")
    summary = summarise(rows, arms)
    files = [out / f"{NAME}.csv", write_rows(out / f"{NAME}_summary.csv", summary), plot(summary, out)]
    ref = reference(forecaster is not None)
    missing = not_selectable(forecaster is not None)
    arm_specs = ", ".join(f"`{a.name}` = `bank:DIR+" + "+".join(f"{k}={v}" for k, v in a.world) + "`" for a in arms)
    md = (f"### Ablation (Figure 5): one phase-1 part swapped at a time\n\n"
          f"Held-out set v{EVAL_SET_VERSION}: sizes {scale.sizes} × hotspots {scale.hotspots} × {scale.seeds} seeds, "
          f"{scale.agents} agents (50:35:15), grid {scale.grid_cells} cells, cap {scale.cap_s:.0f} s"
          f"{' (--quick)' if args.quick else ''}; every arm flies {bank_note}. "
          f"`full` = the paper's full phase 1 as far as the world selects it: "
          + ", ".join(f"{k} = {v}" for k, v in ref.items())
          + (". **Not ablated yet:** " + ", ".join(f"{k} (not selectable in this run, so every arm flies "
                                                  f"`{v}`; the paper's `{FULL_SYSTEM[k]}` arm needs "
                                                  + ("`--forecaster RELEASE`" if k == "hotspots" else
                                                     f"`ARM_OVERRIDES` in firefleet/evaluate.py to list `{k}`") + ")"
                                                  for k, v in missing.items()) if missing else "")
          + f". Arms: {arm_specs}. Means with 95 % CIs over episodes; changes are paired against `full` on the same "
          "fire and seed (return: difference; containment and water: % change, negative = the swapped arm is faster "
          "/ uses less). The return is `return/all` of the evaluation world (mean over agents of the reward it pays: "
          "the onboard `view` reward), as `firefleet eval` reports it; an episode still burning at the cap counts with "
          "the cap.\n\n"
          + table(summary)
          + "\nThe paper (Figure 5) finds the transformer, A* and edge progression best (no numbers are printed "
          "beside the figure).\n"
          + f"\n![vs full]({NAME}_vs_full.png)\n\n"
          f"Wall time {wall:.0f} s on {machine_line()}. Command: `{args.command_line}`.\n")
    return Section(NAME, md, files)
