"""`firefleet ground train-forecaster`: rollouts (generated if missing) -> training -> held-out
metrics -> ONNX release, and optionally the docs/results.md table. The flags are parsed before
torch is imported, so a bad flag or `--help` answers at once."""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

from shared.cliutil import OneLineParser, fail

log = logging.getLogger(__name__)

QUICK = {"train": 6, "heldout": 3, "duration_s": 540.0, "steps": 120, "crop": 48}
FULL = {"train": 24, "heldout": 8, "duration_s": 720.0, "steps": 400, "crop": 48}


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=(
        "Train the station's hotspot forecaster (conv encoder + temporal transformer) on simulator rollouts, "
        "evaluate it on held-out fires against persistence and the threshold ablation, export ONNX (verified "
        "against torch) and store a new version under --out."))
    p.add_argument("--out", type=Path, required=True, help="forecaster release directory (versions v00001, ...)")
    p.add_argument("--dataset", type=Path, help="rollout directory (default OUT/dataset; generated if it has no index.json)")
    p.add_argument("--quick", action="store_true", help=f"a small run: {QUICK}")
    p.add_argument("--steps", type=int, help="training steps (default 400, quick 120)")
    p.add_argument("--train-rollouts", type=int, help="rollouts to generate for training (default 24, quick 6)")
    p.add_argument("--heldout-rollouts", type=int, help="held-out rollouts to generate (default 8, quick 3)")
    p.add_argument("--horizon-s", type=float, default=180.0)
    p.add_argument("--history", type=int, default=6, help="frames of history (30 s apart)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--crop", type=int, help="training crop side in cells (default 48)")
    p.add_argument("--fire-model", choices=("grid", "rothermel"), default="grid",
                   help="fire of the generated rollouts (default grid: the fire World evaluations fly)")
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--results-md", type=Path, help="write the held-out table into this Markdown file (docs/results.md)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--log-level", default="INFO")
    return p


def cli_main(argv: list[str] | None = None, prog: str = "firefleet ground train-forecaster") -> int:
    parser = build_parser(prog)
    a = parser.parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    preset = QUICK if a.quick else FULL
    steps = a.steps if a.steps is not None else preset["steps"]
    n_train = a.train_rollouts if a.train_rollouts is not None else preset["train"]
    n_held = a.heldout_rollouts if a.heldout_rollouts is not None else preset["heldout"]
    crop = a.crop if a.crop is not None else preset["crop"]
    if steps < 1 or n_train < 1 or n_held < 1 or a.history < 2 or not a.horizon_s > 0 or a.batch_size < 1 or crop < 16 \
            or a.threads < 1:
        parser.error("need --steps, --train-rollouts, --heldout-rollouts >= 1, --history >= 2, --horizon-s > 0, "
                     "--batch-size >= 1, --crop >= 16, --threads >= 1")
    dataset = a.dataset or a.out / "dataset"
    from ground_station.forecast.train import (DatasetError, ForecastExportMismatch, generate_dataset, results_markdown,
                                               train_forecaster, write_results)

    try:
        if not (dataset / "index.json").is_file():
            generate_dataset(dataset, n_train, n_held, preset["duration_s"], a.seed, not a.no_progress, a.fire_model)
        res = train_forecaster(dataset, a.out, steps, batch_size=a.batch_size, crop=crop, lr=a.lr, history=a.history,
                               horizon_s=a.horizon_s, seed=a.seed, threads=a.threads, progress=not a.no_progress)
    except (DatasetError, ForecastExportMismatch) as e:
        return fail(prog, e)
    except subprocess.CalledProcessError as e:
        return fail(prog, f"rollout generation failed (exit {e.returncode})")
    if a.results_md is not None:
        import platform

        cmd = "firefleet ground train-forecaster " + " ".join(argv if argv is not None else sys.argv[1:])
        load = os.getloadavg()[0]
        machine = f"{platform.machine()}, {os.cpu_count()} cores, load {load:.1f}, 2026-12-17"
        write_results(a.results_md, results_markdown(res, cmd, machine))
    m = res.metrics
    print(json.dumps({"version": res.version, "path": str(res.path), "prob_threshold": res.manifest["prob_threshold"],
                      "model": {k: round(v, 4) for k, v in m["model"].items() if isinstance(v, float)},
                      "persistence_f1": round(m["persistence"]["all_f1"], 4),
                      "threshold_f1": round(m["threshold"]["all_f1"], 4),
                      "torch_onnx_max_abs_diff": res.torch_onnx_max_abs_diff, "wall_s": round(res.wall_s, 1)}, indent=1))
    return 0
