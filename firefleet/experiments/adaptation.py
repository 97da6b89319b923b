"""Adaptation metrics (the paper's Table 1 columns, appendix A.3.6) of one training run with a
shift of its world (`firefleet.shift`: the wind turned by 90°, optionally stronger, the fuel drier): a thin wrapper over `firefleet eval --adaptation` (`firefleet.adaptation.measure_run`).

`--run TRAIN_OUT` measures a given `firefleet train` run (made with shift_at > 0); without it the
command trains one first with `--config` (default experiments/configs/adaptation_small.toml;
--quick: the merge experiment's tiny configuration) into OUT/train. The merge experiment
measures the same three numbers per strategy.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

from firefleet.experiments.merge import LABEL, PAPER_TABLE1, QUICK_OBSERVE_S, QUICK_TRAIN
from firefleet.experiments.output import Section, machine_line, write_rows

NAME = "adaptation"
DEFAULT_CONFIG = Path("experiments/configs/adaptation_small.toml")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", type=Path, default=None, metavar="TRAIN_OUT", help="measure this `firefleet train` run (shift_at > 0)")
    p.add_argument("--config", type=Path, default=None,
                   help=f"without --run: train this config first (default {DEFAULT_CONFIG}; quick: a built-in tiny one)")
    p.add_argument("--agents", type=int, default=None, help="agents flown to collect observations (default: the run's)")


def plot_curve(run: Path, shift_at: int, none_km2: tuple[float, float], out: Path) -> Path:
    """Validation growth around the shift: absolute (left) and relative to no drones (right)."""
    from matplotlib.figure import Figure

    rows = list(csv.DictReader(open(run / "curve.csv")))
    fig = Figure(figsize=(10.0, 3.8))
    for k, (rel, ylabel) in enumerate(((False, "validation growth, km²"), (True, "growth / growth without drones"))):
        ax = fig.add_subplot(1, 2, k + 1)
        for shifted, style, when, none in (("False", "o-", "before", none_km2[0]), ("True", "s--", "after", none_km2[1])):
            label = f"{when} the shift"
            pts = [r for r in rows if r["shifted"] == shifted]
            ax.plot([int(r["iteration"]) for r in pts], [float(r["growth_km2"]) / (none if rel else 1.0) for r in pts],
                    style, label=label)
            if not rel:
                ax.axhline(none, color="C0" if shifted == "False" else "C1", lw=0.8, ls=":", label=f"no drones, {when} the shift")
        if rel:  # the level the adaptation iterations count back to
            pre = [float(r["growth_km2"]) / none_km2[0] for r in rows if r["shifted"] == "False" and int(r["iteration"]) == shift_at]
            if pre:
                ax.axhline(pre[0], color="grey", lw=0.8, ls=":", label="pre-shift level")
        ax.axvline(shift_at, color="grey", lw=0.8)
        ax.set_xlabel("training iteration")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=7)
    fig.suptitle("Validation around the shift", fontsize=10)
    fig.tight_layout()
    path = out / f"{NAME}_curve.png"
    fig.savefig(path, dpi=100)
    return path


def run(args: argparse.Namespace, out: Path) -> Section:
    from firefleet.adaptation import AdaptationError, measure_run
    from firefleet.train import load_train_config, train

    t0 = time.monotonic()
    if args.run is not None:
        run_dir, how = args.run, f"the given run `{args.run}`"
    else:
        cfg = (load_train_config(None, dict(QUICK_TRAIN, merge="weighted")) if args.quick and args.config is None
               else load_train_config(args.config or DEFAULT_CONFIG))
        run_dir = out / "train"
        train(cfg, run_dir)
        how = (f"a run trained here with `{args.config or DEFAULT_CONFIG}`" if not (args.quick and args.config is None)
               else "a run trained here with a built-in tiny config (--quick: 20 agents, 2 iterations of 45 s)")
    cfg = load_train_config(run_dir / "config.toml") if (run_dir / "config.toml").is_file() else None
    try:
        m = measure_run(run_dir, args.agents or (cfg.agents if cfg else 300),
                        duration_s=QUICK_OBSERVE_S if args.quick else 300.0)
    except AdaptationError as e:
        raise ValueError(f"--run {run_dir}: {e}") from None
    wall = time.monotonic() - t0
    (out / f"{NAME}.json").write_text(json.dumps(m, indent=1))
    row = {k: (json.dumps(v) if isinstance(v, list) else ("" if v is None else v)) for k, v in m.items()}
    files = [write_rows(out / f"{NAME}.csv", [row]), out / f"{NAME}.json", plot_curve(run_dir, cfg.shift_at, tuple(m["no_drone_growth_km2"]), out)]
    paper = PAPER_TABLE1.get(m["merge"])
    its = m["adaptation_iterations"]
    its_s = str(its) if its is not None else f"> {m['post_shift_iterations']} (not within the budget)"
    md = (f"### Adaptation metrics (Table 1 columns) of one run with a shift of its world\n\n"
          f"Measured on {how}: merge {LABEL.get(m['merge'], m['merge'])}, the world shifted ({m['shift']}) after {cfg.shift_at} of "
          f"{cfg.iterations} iterations ({cfg.agents} agents, reward {cfg.reward_region}); "
          f"`firefleet eval --adaptation` computes the same (firefleet/adaptation.py).\n\n"
          "| metric (A.3.6) | this run | paper, " + LABEL.get(m["merge"], m["merge"]) + " (Table 1) |\n| --- | --- | --- |\n"
          f"| stability KL (served policies; wind ±10 %/±10°, intensities ±0.02) | {m['stability_kl']:.4f} | {paper[0] if paper else '—'} |\n"
          f"| adaptation KL (policies at the shift vs served after it, in the shifted world) | {m['adaptation_kl']:.4f} | {paper[1] if paper else '—'} |\n"
          f"| adaptation iterations (growth relative to no drones back at its pre-shift value) | {its_s} | {paper[2] if paper else '—'} |\n\n"
          f"Validation growth before the shift {m['pre_change_growth_km2']:.3f} km², after it: "
          + ", ".join(f"{g:.3f}" for g in m["post_change_growth_km2"]) + " km²; the same fires without drones grow "
          f"{m['no_drone_growth_km2'][0]:.3f} km² before the shift and {m['no_drone_growth_km2'][1]:.3f} km² after it, so the "
          f"relative growth is {m['pre_change_relative_growth']:.3f} before and "
          + ", ".join(f"{g:.3f}" for g in m["post_change_relative_growth"]) + f" after ({m['observations']} observations).\n"
          f"\n![curve]({NAME}_curve.png)\n\nWall time {wall:.0f} s on {machine_line()}. Command: `{args.command_line}`.\n")
    return Section(NAME, md, files)
