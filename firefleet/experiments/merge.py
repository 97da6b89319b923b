"""Merge strategies (the paper's Figure 7 and Table 1, appendix A.3.6-A.3.7): Best-N, Hybrid-N
and Weighted-N, each trained by `firefleet.train.train` with the same configuration, budget
and seeds (only `merge` differs), then

- Figure 7: the containment-time improvement of each strategy's policies at the budget (the
  versions validated at the wind shift, `shift_at` iterations) against the frozen seed
  policies (v1, the same for every strategy of a training seed), paired over the same
  held-out fires (`firefleet.evaluate.evaluate`), and a one-way ANOVA over the per-episode
  improvements of the three strategies (scipy.stats.f_oneway);
- Table 1: stability KL, adaptation KL and adaptation iterations after the shift (firefleet.shift) of
  the same runs (`firefleet.adaptation.measure_run`, what `firefleet eval --adaptation` prints).

A run whose OUT/train/STRATEGY-seedK holds the same resolved config.toml and a curve is reused
(`--retrain` trains again), so an interrupted full run resumes.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from firefleet.evaluate import EVAL_SET_VERSION, FIRE_SIZES_FU, Arm, MeanCI, evaluate, held_out_set, mean_ci, store_from_bank
from firefleet.experiments.output import Section, machine_line, write_rows
from ground_station.phase2.bank import PolicyBank

NAME = "merge"
STRATEGIES = ("best", "hybrid", "weighted")
LABEL = {"best": "Best-N", "hybrid": "Hybrid-N", "weighted": "Weighted-N"}
DEFAULT_CONFIG = Path("experiments/configs/merge_shift.toml")
PAPER_FIG7 = {"weighted_improvement_pct": 34.0, "F": 13.92, "p": 2.21e-5}
"""Figure 7's text: Weighted-N best, 'an average 34% improvement'; ANOVA F = 13.92, p = 0.0000221."""
PAPER_TABLE1 = {"weighted": (0.0181, 0.0681, 8), "hybrid": (0.0323, 0.0776, 11), "best": (0.0206, 0.0998, 13)}
"""Table 1: (stability KL, adaptation KL, adaptation iterations) per strategy."""
QUICK_TRAIN = {"iterations": 2, "shift_at": 1, "agents": 20, "grid_cells": 40, "episode_s": 45.0, "seed_steps": 50,
               "train_sizes": ["small"], "train_hotspots": [10], "eval_every": 1, "eval_sizes": ["small"],
               "eval_hotspots": [10], "eval_seeds": 1, "eval_cap_s": 60.0, "min_transitions": 8,
               "reward_region": "threat", "wind_shift_deg": 90.0, "wind_shift_speed_factor": 2.0, "moisture_shift": -0.03}
"""CI-sized training: 20 drones, two 45 s iterations, the world shifted after the first (as in
the default config: the wind turned by 90°, twice as strong, the fuel drier)."""
QUICK_OBSERVE_S = 60.0
"""--quick: simulated seconds flown per fire to collect the KLs' observations (full: 300)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None,
                   help=f"training configuration of every run (default {DEFAULT_CONFIG}; quick: a built-in tiny one); "
                        "it must have shift_at > 0 and eval_every = 1")
    p.add_argument("--train-seeds", type=int, default=None, help="training runs per strategy (policy_seed K, scenario_seed K+1; default 3; quick: 1)")
    p.add_argument("--sizes", nargs="+", choices=list(FIRE_SIZES_FU), default=None, help="held-out fire sizes (default: the config's eval_sizes)")
    p.add_argument("--hotspots", nargs="+", type=int, default=None, help="held-out hotspot counts (default 10 30; quick: 10)")
    p.add_argument("--cap-s", type=float, default=None, help="simulated seconds per held-out episode (default 900; quick: 120)")
    p.add_argument("--retrain", action="store_true", help="train again even where a matching run is in OUT/train")


def train_config(args: argparse.Namespace, strategy: str, seed: int):
    from firefleet.train import load_train_config

    overrides = {"merge": strategy, "policy_seed": seed, "scenario_seed": seed + 1}
    if args.quick and args.config is None:
        cfg = load_train_config(None, {**QUICK_TRAIN, **overrides})
    else:
        cfg = load_train_config(args.config or DEFAULT_CONFIG, overrides)
    if cfg.shift_at <= 0 or cfg.eval_every != 1 or not cfg.learning:
        raise ValueError("the merge experiment's training config needs shift_at > 0, eval_every = 1 and learning = true")
    return cfg


def train_run(args: argparse.Namespace, strategy: str, seed: int, root: Path) -> tuple[Path, float, bool]:
    """Train (or reuse) one run; returns (run dir, wall s, reused)."""
    from firefleet.train import to_toml, train

    cfg = train_config(args, strategy, seed)
    run = root / f"{strategy}-seed{seed}"
    if (not args.retrain and (run / "config.toml").is_file() and (run / "config.toml").read_text() == to_toml(cfg)
            and (run / "curve.csv").is_file() and (run / "curve.csv").stat().st_size > 0):
        return run, 0.0, True
    if run.exists():
        import shutil

        shutil.rmtree(run)  # a stale or partial run: the bank must start from the seed policies
    t0 = time.monotonic()
    print(f"merge: training {run} ({cfg.iterations} iterations, {cfg.agents} agents)", file=sys.stderr)
    train(cfg, run)
    print(f"merge: {run} trained in {time.monotonic() - t0:.0f} s", file=sys.stderr)
    return run, time.monotonic() - t0, False


def at_shift(run: Path, shift_at: int) -> dict[str, int]:
    """The versions the run validated just before the wind turned (curve.csv's pre-change row)."""
    import csv

    for r in csv.DictReader(open(run / "curve.csv")):
        if int(r["iteration"]) == shift_at and r["shifted"] == "False":
            return json.loads(r["versions"])
    raise ValueError(f"{run}: curve.csv has no pre-shift validation at iteration {shift_at}")


def _ci(x) -> MeanCI:
    return mean_ci(x)


def _fmt(c: MeanCI, digits: int) -> str:
    return c.fmt(digits) if c.n else "—"


def run(args: argparse.Namespace, out: Path) -> Section:
    from scipy import stats as sstats

    from firefleet.adaptation import NoDroneYardstick, measure_run

    n_train = args.train_seeds or (1 if args.quick else 3)
    if not 1 <= n_train <= 9:
        raise ValueError("--train-seeds must be within 1..9 (training seeds stay below the held-out range)")
    cfg0 = train_config(args, STRATEGIES[0], 0)
    sizes = args.sizes or cfg0.eval_sizes
    hotspots = args.hotspots or ([10] if args.quick else [10, 30])
    seeds = args.seeds or (1 if args.quick else 10)
    cap_s = args.cap_s or (120.0 if args.quick else 900.0)
    if seeds < 1 or cap_s <= 0:
        raise ValueError("--seeds must be >= 1 and --cap-s > 0")
    scenarios = held_out_set(sizes, hotspots, seeds)
    t0 = time.monotonic()
    episodes: list[dict] = []
    runs: list[dict] = []
    yardstick = NoDroneYardstick()  # every run is validated on the same fires and shift
    for k in range(n_train):
        trained = {s: train_run(args, s, k, out / "train") for s in STRATEGIES}
        v1_bank = trained[STRATEGIES[0]][0] / "bank"
        arms = [Arm("v1", "bank", str(v1_bank), version=1)] + [Arm(s, "bank", str(trained[s][0] / "bank")) for s in STRATEGIES]
        policies = {s: store_from_bank(PolicyBank(trained[s][0] / "bank"), versions=at_shift(trained[s][0], cfg0.shift_at)) for s in STRATEGIES}
        rows = evaluate(arms, scenarios, cfg0.agents, cap_s, grid_cells=cfg0.grid_cells, policies=policies)
        base = {(r.scenario, r.seed): r for r in rows if r.arm == "v1"}
        for r in rows:
            b = base[(r.scenario, r.seed)]
            imp = 100.0 * (b.containment_s - r.containment_s) / b.containment_s if r.arm != "v1" else float("nan")
            episodes.append({"train_seed": k, **r.row(), "containment_improvement_pct": imp})
        for s in STRATEGIES:
            m = measure_run(trained[s][0], cfg0.agents, duration_s=QUICK_OBSERVE_S if args.quick else 300.0, yardstick=yardstick)
            runs.append({"strategy": s, "train_seed": k, "run": str(trained[s][0]), "train_wall_s": round(trained[s][1], 1),
                         "reused": trained[s][2], "stability_kl": m["stability_kl"], "adaptation_kl": m["adaptation_kl"],
                         "adaptation_iterations": "" if m["adaptation_iterations"] is None else m["adaptation_iterations"],
                         "post_shift_iterations": m["post_shift_iterations"],
                         "pre_change_growth_km2": m["pre_change_growth_km2"],
                         "post_change_growth_km2": json.dumps(m["post_change_growth_km2"]),
                         "no_drone_growth_km2": json.dumps(m["no_drone_growth_km2"]),
                         "pre_change_relative_growth": m["pre_change_relative_growth"],
                         "post_change_relative_growth": json.dumps(m["post_change_relative_growth"])})
    wall = time.monotonic() - t0
    groups = {s: [e["containment_improvement_pct"] for e in episodes if e["arm"] == s] for s in STRATEGIES}
    if all(len(set(g)) <= 1 for g in groups.values()) and len({g[0] for g in groups.values() if g}) <= 1:
        f, p = float("nan"), float("nan")  # every episode the same (e.g. all censored at the cap): no variance to test
    else:
        res = sstats.f_oneway(*groups.values())
        f, p = float(res.statistic), float(res.pvalue)
    imp = {s: _ci(groups[s]) for s in STRATEGIES}
    summary = []
    for s in STRATEGIES:
        rs = [r for r in runs if r["strategy"] == s]
        its = [r["adaptation_iterations"] for r in rs]
        summary.append({"strategy": s, "episodes": imp[s].n, "containment_improvement_pct": imp[s].mean,
                        "ci_lo": imp[s].lo, "ci_hi": imp[s].hi,
                        "contained": sum(e["contained"] for e in episodes if e["arm"] == s),
                        "stability_kl": _ci(r["stability_kl"] for r in rs).mean,
                        "adaptation_kl": _ci(r["adaptation_kl"] for r in rs).mean,
                        "adaptation_iterations": json.dumps([None if i == "" else i for i in its]),
                        "paper_stability_kl": PAPER_TABLE1[s][0], "paper_adaptation_kl": PAPER_TABLE1[s][1],
                        "paper_adaptation_iterations": PAPER_TABLE1[s][2], "anova_F": f, "anova_p": p})
    files = [write_rows(out / f"{NAME}.csv", episodes), write_rows(out / f"{NAME}_runs.csv", runs),
             write_rows(out / f"{NAME}_summary.csv", summary), *plots(summary, out, cfg0.shift().describe())]
    return Section(NAME, markdown(args, summary, runs, imp, f, p, cfg0, n_train, sizes, hotspots, seeds, cap_s, wall,
                                  sum(r["train_wall_s"] for r in runs)), files)


def _iters(s: dict, post: int) -> str:
    its = json.loads(s["adaptation_iterations"])
    return ", ".join(str(i) if i is not None else f"> {post}" for i in its)


def _unique_extreme(vals: dict[str, float], pick) -> str | None:
    """The strategy with the max/min value, None when there is none or it is tied (at 4 significant digits)."""
    if not vals:
        return None
    top = pick(vals.values())
    winners = [s for s, v in vals.items() if f"{v:.4g}" == f"{top:.4g}"]
    return winners[0] if len(winners) == 1 else None


def verdicts(summary: list[dict], imp: dict[str, MeanCI], f: float, p: float, post: int | None = None) -> list[str]:
    """Plain agree/disagree sentences, computed from the numbers; `post` is the post-shift
    budget (a run that never adapted counts as post + 1 in the adaptation-iterations mean)."""
    out = []
    by = {s["strategy"]: s for s in summary}
    finite = {s: imp[s].mean for s in STRATEGIES if math.isfinite(imp[s].mean)}
    best = _unique_extreme(finite, max)
    w = imp["weighted"]
    inside = w.n >= 2 and math.isfinite(w.lo) and w.lo <= PAPER_FIG7["weighted_improvement_pct"] <= w.hi
    if w.n < 2 or not math.isfinite(w.lo):
        out.append(f"Figure 7, Weighted-N improvement: ours {_fmt(w, 1)} % over {w.n} episode(s) has no CI; the paper's "
                   f"{PAPER_FIG7['weighted_improvement_pct']:.0f} % cannot be tested against it.")
    else:
        out.append(f"Figure 7, Weighted-N improvement: the paper's {PAPER_FIG7['weighted_improvement_pct']:.0f} % is "
                   + ("inside" if inside else "outside") + f" our 95 % CI ({_fmt(w, 1)} %): **"
                   + ("agrees" if inside else "disagrees") + "**.")
    out.append("Figure 7, best strategy: the paper's is Weighted-N, ours is "
               + (f"{LABEL[best]}: **" + ("agrees" if best == "weighted" else "disagrees") + "**." if best
                  else "none (tied or no data): not testable."))
    sig = math.isfinite(p) and p < 0.05
    out.append(f"ANOVA: the paper finds the strategies different (F = {PAPER_FIG7['F']}, p = {PAPER_FIG7['p']:.3g}); ours "
               + ((f"F = {f:.3g}, p = {p:.3g}: " + ("**agrees** (p < 0.05)" if sig else "**disagrees** (no significant difference)"))
                  if math.isfinite(f) and math.isfinite(p) else "cannot be computed (no variance between episodes): not testable") + ".")
    for col, label, paper_idx in (("stability_kl", "stability KL", 0), ("adaptation_kl", "adaptation KL", 1)):
        vals = {s: by[s][col] for s in STRATEGIES if math.isfinite(by[s][col])}
        low = _unique_extreme(vals, min)
        paper_low = min(STRATEGIES, key=lambda s: PAPER_TABLE1[s][paper_idx])
        out.append(f"Table 1, lowest {label}: the paper's is {LABEL[paper_low]}, ours is "
                   + (f"{LABEL[low]}: **" + ("agrees" if low == paper_low else "disagrees") + "**." if low
                      else "none (tied or no data): not testable."))
    if post is not None:
        means = {}
        for st in STRATEGIES:
            its = [post + 1 if i is None else i for i in json.loads(by[st]["adaptation_iterations"])]
            if its:
                means[st] = sum(its) / len(its)
        low = _unique_extreme(means, min)
        paper_low = min(STRATEGIES, key=lambda st: PAPER_TABLE1[st][2])
        out.append(f"Table 1, fewest adaptation iterations: the paper's is {LABEL[paper_low]}, ours (mean over seeds: "
                   + ", ".join(f"{LABEL[st]} {m:.3g}" for st, m in means.items()) + ") is "
                   + (f"{LABEL[low]}: **" + ("agrees" if low == paper_low else "disagrees") + "**." if low
                      else "none (tied or no data): not testable."))
    return out


def markdown(args, summary, runs, imp, f, p, cfg, n_train, sizes, hotspots, seeds, cap_s, wall, train_wall) -> str:
    reused = sum(bool(r["reused"]) for r in runs)
    lines = [f"### Merge strategies (Figure 7, Table 1): Best-N, Hybrid-N, Weighted-N\n",
             f"Training: {n_train} seed(s) per strategy (policy_seed K, scenario_seed K+1), each run "
             f"`{'a built-in tiny config (--quick)' if args.quick and args.config is None else (args.config or DEFAULT_CONFIG)}` "
             f"with only `merge` changed: {cfg.agents} agents, {cfg.iterations} iterations of {cfg.episode_s:.0f} s, "
             f"algorithm {cfg.algorithm}, reward {cfg.reward_region}, N = {cfg.merge_n or 'a quarter of the reporting agents'}, "
             f"the world shifted after {cfg.shift_at} iterations ({cfg.shift().describe()}), validated every iteration on "
             f"{cfg.eval_seeds} {cfg.eval_sizes} fire(s). Containment: the policies at the shift ({cfg.shift_at} iterations, the "
             f"same budget for all) against the frozen seed policies v1, held-out set v{EVAL_SET_VERSION} {sizes} × {hotspots} × "
             f"{seeds} seeds, {cfg.agents} agents, cap {cap_s:.0f} s; improvement = (v1 − strategy) / v1 per episode, "
             "positive = faster; an episode still burning at the cap counts with the cap. "
             f"One-way ANOVA (scipy.stats.f_oneway) over the per-episode improvements of the three strategies.\n",
             "| strategy | containment-time improvement vs v1, % | contained | stability KL | adaptation KL | "
             "adaptation iterations (per seed) | paper: stability KL | paper: adaptation KL | paper: adaptation iterations |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    post = runs[0]["post_shift_iterations"] if runs else 0
    for s in summary:
        st = s["strategy"]
        lines.append(f"| {LABEL[st]} | {_fmt(imp[st], 1)} | {s['contained']}/{s['episodes']} | {s['stability_kl']:.4f} | "
                     f"{s['adaptation_kl']:.4f} | {_iters(s, post)} | {s['paper_stability_kl']} | {s['paper_adaptation_kl']} | "
                     f"{s['paper_adaptation_iterations']} |")
    lines.append("")
    lines.append(f"One-way ANOVA: ours F = {f:.3g}, p = {p:.3g}; the paper's F = {PAPER_FIG7['F']}, p = {PAPER_FIG7['p']:.3g} "
                 f"(Weighted-N ≈ {PAPER_FIG7['weighted_improvement_pct']:.0f} %). Adaptation iterations: post-shift "
                 "iterations until the validation growth, divided by the same validation fires' growth without drones in "
                 f"the world of the time, is back at its pre-shift value (> {post}: not within the budget). "
                 "KLs are means over training seeds, in nats (firefleet/adaptation.py).\n")
    lines += ["- " + v for v in verdicts(summary, imp, f, p, post)]
    lines.append(f"\n![improvement]({NAME}_improvement.png) ![table 1]({NAME}_table1.png)\n")
    lines.append(f"Wall time {wall:.0f} s ({train_wall:.0f} s of it training; {reused} of {len(runs)} runs reused from "
                 f"`{args.out}/train`) on {machine_line()}. Command: `{args.command_line}`.\n")
    return "\n".join(lines)


def plots(summary: list[dict], out: Path, shift_words: str) -> list[Path]:
    from matplotlib.figure import Figure

    labels = [LABEL[s["strategy"]] for s in summary]
    fig = Figure(figsize=(5.5, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    ys = [s["containment_improvement_pct"] for s in summary]
    err = [[(y - s["ci_lo"]) if math.isfinite(s["ci_lo"]) else 0.0 for y, s in zip(ys, summary)],
           [(s["ci_hi"] - y) if math.isfinite(s["ci_hi"]) else 0.0 for y, s in zip(ys, summary)]]
    ax.bar(range(len(summary)), [y if math.isfinite(y) else 0.0 for y in ys], yerr=err, capsize=4, label="ours (95 % CI)")
    wi = [s["strategy"] for s in summary].index("weighted")
    ax.plot([wi], [PAPER_FIG7["weighted_improvement_pct"]], "r*", ms=12, label="paper, Weighted-N")
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_xticks(range(len(summary)), labels)
    ax.set_ylabel("containment-time improvement vs v1, %")
    ax.legend(fontsize=8)
    ax.set_title("Figure 7: shared-experience merge strategies", fontsize=10)
    fig.tight_layout()
    a = out / f"{NAME}_improvement.png"
    fig.savefig(a, dpi=100)

    fig = Figure(figsize=(10.0, 3.6))
    for k, (col, pcol, title) in enumerate((("stability_kl", "paper_stability_kl", "stability KL"),
                                            ("adaptation_kl", "paper_adaptation_kl", "adaptation KL"))):
        ax = fig.add_subplot(1, 3, k + 1)
        x = range(len(summary))
        ax.bar([i - 0.2 for i in x], [s[col] for s in summary], 0.4, label="ours")
        ax.bar([i + 0.2 for i in x], [s[pcol] for s in summary], 0.4, label="paper")
        ax.set_xticks(list(x), labels, fontsize=8)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7)
    ax = fig.add_subplot(1, 3, 3)
    for i, s in enumerate(summary):
        its = [v for v in json.loads(s["adaptation_iterations"]) if v is not None]
        ax.plot([i - 0.2] * len(its), its, "o", color="C0")
        ax.bar(i + 0.2, s["paper_adaptation_iterations"], 0.4, color="C1")
    ax.set_xticks(range(len(summary)), labels, fontsize=8)
    ax.set_title("adaptation iterations\n(ours: dots, one per seed; paper: bars)", fontsize=8)
    fig.suptitle(f"Table 1 after the shift ({shift_words}): ours beside the paper's", fontsize=10)
    fig.tight_layout()
    b = out / f"{NAME}_table1.png"
    fig.savefig(b, dpi=100)
    return [a, b]
