"""`firefleet eval`: arms x held-out scenarios x seeds -> OUT/eval.csv, OUT/eval.md and
OUT/report.html (the per-arm metrics as charts, and every arm's first episode over time with
its final fire map).

Example (the table in docs/results.md):

    firefleet eval --arms none teacher bank:runs/train/bank@1 bank:runs/train/bank --seeds 10 --out runs/eval
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from firefleet.evaluate import (ARM_OVERRIDES, EVAL_SET_VERSION, FIRE_SIZES_FU, HOTSPOT_COUNTS, Arm, EvalScenario, evaluate, held_out_set,
                                markdown_table, write_csv)

if TYPE_CHECKING:  # annotations only: the report's types, without importing them at start
    from firefleet.world import RunResult, World
    from sim.timeline import FireSnapshot, Timeline


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=(
        "Evaluate fleets on the held-out scenarios (fresh fire per episode, run until out or --cap-s). "
        "Arms: none | teacher | nearest (nearest-fire greedy baseline, no phase 1, no policy) | bank:DIR[@VERSION], each "
        "optionally with :greedy, then any +KEY=VALUE phase-1 overrides of that arm's world ("
        + ", ".join(f"{k}={'|'.join(v)}" for k, v in ARM_OVERRIDES.items())
        + "; teacher and bank arms only), e.g. bank:runs/train/bank+distributor=astar+edges=progression. "
        "Deterministic for the seeds."))
    p.add_argument("--arms", nargs="+", default=["none", "teacher"],
                   help="arms to evaluate (default: none teacher); an arm's name in the tables is its text")
    p.add_argument("--sizes", nargs="+", default=list(FIRE_SIZES_FU), choices=list(FIRE_SIZES_FU), help="fire sizes (default all)")
    p.add_argument("--hotspots", nargs="+", type=int, default=list(HOTSPOT_COUNTS), help="hotspot counts (default 10 30)")
    p.add_argument("--seeds", type=int, default=10, help="held-out seeds per scenario (default 10)")
    p.add_argument("--agents", type=int, default=300, help="fleet size, mix 50:35:15 (default 300)")
    p.add_argument("--cap-s", type=float, default=1800.0, help="simulated seconds before an episode is cut (default 1800)")
    p.add_argument("--forecaster", type=Path, default=None, metavar="RELEASE",
                   help="the hotspot forecaster release (`firefleet ground train-forecaster --out DIR`) that arms with "
                        "+hotspots=forecast fly")
    p.add_argument("--baseline", default=None, help="arm the paired change is measured against (default: the third arm, else the first)")
    p.add_argument("--adaptation", type=Path, default=None, metavar="TRAIN_OUT",
                   help="instead of arms: the adaptation metrics (A.3.6) of a `firefleet train` run made with shift_at > 0")
    p.add_argument("--out", type=Path, default=Path("runs/eval"), help="output directory (default runs/eval)")
    p.add_argument("--no-progress", action="store_true", help="do not draw a progress bar")
    p.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    return p


def main(argv: list[str] | None = None, prog: str = "firefleet eval") -> int:
    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.adaptation is not None:
        return adaptation_main(args, prog)
    try:
        arms = [Arm.parse(a) for a in args.arms]
        if len({a.name for a in arms}) != len(arms):
            raise ValueError("--arms: an arm is listed twice")
        for a in arms:
            if a.kind == "bank" and not Path(a.bank_dir).is_dir():
                raise ValueError(f"--arms {a.name}: no policy bank at {a.bank_dir}")
        if any(dict(a.world).get("hotspots") == "forecast" for a in arms) and args.forecaster is None:
            raise ValueError("an arm with +hotspots=forecast needs --forecaster RELEASE (a train-forecaster output)")
        if args.forecaster is not None and not args.forecaster.is_dir():
            raise ValueError(f"--forecaster {args.forecaster}: no forecaster release there")
        if args.seeds < 1 or args.agents < 1 or args.cap_s <= 0:
            raise ValueError("--seeds and --agents must be >= 1 and --cap-s > 0")
        if any(h < 0 for h in args.hotspots):
            raise ValueError("--hotspots must be >= 0")
        baseline = args.baseline or (arms[2].name if len(arms) > 2 else arms[0].name)
        if baseline not in {a.name for a in arms}:
            raise ValueError(f"--baseline {baseline!r} is not one of the arms")
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(1)
    from firefleet.demo import _Progress

    scenarios = held_out_set(args.sizes, args.hotspots, args.seeds)
    bar = _Progress(not args.no_progress)
    t0 = time.monotonic()
    started = time.time()
    firsts = FirstEpisodes(scenarios[0])
    try:
        rows = evaluate(arms, scenarios, args.agents, args.cap_s, progress=bar, on_episode=firsts,
                        forecaster_dir=str(args.forecaster or ""))
    finally:
        bar.close()
    wall = time.monotonic() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, args.out / "eval.csv")
    table = markdown_table(rows, baseline)
    header = (f"Held-out set v{EVAL_SET_VERSION}: sizes {args.sizes} x hotspots {args.hotspots} x {args.seeds} seeds, "
              f"{args.agents} agents, cap {args.cap_s:.0f} s; means with 95 % CIs over seeds; {wall:.0f} s wall.\n\n")
    (args.out / "eval.md").write_text(header + table)
    (args.out / "eval_args.json").write_text(json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}, indent=1))
    from firefleet.report.html import RunInfo
    from firefleet.report.runs import eval_report

    config = {k: v for k, v in vars(args).items() if k not in ("no_progress", "log_level", "adaptation")}
    info = RunInfo.collect("eval", sys.argv[1:] if argv is None else argv, config, f"held-out v{EVAL_SET_VERSION}",
                           started, time.time() - started)
    firsts.add_no_drone_run(args.cap_s)
    eval_report(args.out / "report.html", info, rows, header + table, firsts.timelines, firsts.maps,
                f"{firsts.scenario.name} seed {firsts.scenario.seed}")
    print(header + table)
    print(f"rows in {args.out / 'eval.csv'}, report in {args.out / 'report.html'}", file=sys.stderr)
    return 0


class FirstEpisodes:
    """The `evaluate` hook that keeps, per arm, the time series and final fire of its episode
    on one scenario (the first of the set): the report's per-arm curves and maps. Every arm
    flies the same fire there, and the arm `none` is its no-drone run."""

    def __init__(self, scenario: EvalScenario) -> None:
        self.scenario = scenario
        self.timelines: dict[str, Timeline] = {}
        self.maps: dict[str, FireSnapshot] = {}

    def __call__(self, arm: Arm, sc: EvalScenario, world: World, res: RunResult) -> None:
        from sim.timeline import FireSnapshot

        if sc != self.scenario:
            return
        self.timelines[arm.name] = res.timeline
        self.maps[arm.name] = FireSnapshot.of(world.fire, world.now_s, world.vehicles.pos_en)

    def add_no_drone_run(self, cap_s: float) -> None:
        """Without a `none` arm, the same fire stepped alone to the cap (about a millisecond per
        simulated second), so the per-arm chart still has its no-drone curve."""
        from shared.units import REPORT_PERIOD_S
        from sim.timeline import no_drone_timeline

        if "none" in self.timelines or not self.timelines:
            return
        times = [k * REPORT_PERIOD_S for k in range(int(cap_s // REPORT_PERIOD_S) + 1)]
        self.timelines = {"none": no_drone_timeline(self.scenario.config(), times), **self.timelines}


def adaptation_main(args: argparse.Namespace, prog: str) -> int:
    """Stability KL, adaptation KL and adaptation iterations of one training run with a wind shift."""
    from firefleet.adaptation import AdaptationError, measure_run

    import torch

    torch.set_num_threads(1)
    try:
        result = measure_run(args.adaptation, args.agents)
    except AdaptationError as e:
        print(f"{prog}: --adaptation {args.adaptation}: {e}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "adaptation.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return 0
