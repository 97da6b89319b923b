"""Adaptation metrics (the paper's Table 1 columns, appendix A.3.6) of one training run with a
90° wind shift: a thin wrapper over `firefleet eval --adaptation` (`firefleet.adaptation.measure_run`).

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


def plot_curve(run: Path, shift_at: int, out: Path) -> Path:
    from matplotlib.figure import Figure

    rows = list(csv.DictReader(open(run / "curve.csv")))
    fig = Figure(figsize=(6.0, 3.8))
    ax = fig.add_subplot(1, 1, 1)
    for shifted, style, label in (("False", "o-", "before the shift"), ("True", "s--", "after the 90° wind shift")):
        pts = [r for r in rows if r["shifted"] == shifted]
        ax.plot([int(r["iteration"]) for r in pts], [float(r["growth_km2"]) for r in pts], style, label=label)
    ax.axvline(shift_at, color="grey", lw=0.8)
    ax.set_xlabel("training iteration")
    ax.set_ylabel("validation growth, km²")
    ax.legend(fontsize=8)
    ax.set_title("Validation around the wind shift", fontsize=10)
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
    files = [write_rows(out / f"{NAME}.csv", [row]), out / f"{NAME}.json", plot_curve(run_dir, cfg.shift_at, out)]
    paper = PAPER_TABLE1.get(m["merge"])
    its = m["adaptation_iterations"]
    its_s = str(its) if its is not None else f"> {m['post_shift_iterations']} (not within the budget)"
    md = (f"### Adaptation metrics (Table 1 columns) of one run with a 90° wind shift\n\n"
          f"Measured on {how}: merge {LABEL.get(m['merge'], m['merge'])}, wind turned after {cfg.shift_at} of "
          f"{cfg.iterations} iterations ({cfg.agents} agents, reward {cfg.reward_region}); "
          f"`firefleet eval --adaptation` computes the same (firefleet/adaptation.py).\n\n"
          "| metric (A.3.6) | this run | paper, " + LABEL.get(m["merge"], m["merge"]) + " (Table 1) |\n| --- | --- | --- |\n"
          f"| stability KL (served policies; wind ±10 %/±10°, intensities ±0.02) | {m['stability_kl']:.4f} | {paper[0] if paper else '—'} |\n"
          f"| adaptation KL (policies at the shift vs served after it, on the turned wind) | {m['adaptation_kl']:.4f} | {paper[1] if paper else '—'} |\n"
          f"| adaptation iterations | {its_s} | {paper[2] if paper else '—'} |\n\n"
          f"Validation growth before the shift {m['pre_change_growth_km2']:.3f} km², after it: "
          + ", ".join(f"{g:.3f}" for g in m["post_change_growth_km2"]) + f" km² ({m['observations']} observations).\n"
          f"\n![curve]({NAME}_curve.png)\n\nWall time {wall:.0f} s on {machine_line()}. Command: `{args.command_line}`.\n")
    return Section(NAME, md, files)
