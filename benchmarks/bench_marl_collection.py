"""MAPPO on mpe2 simple_spread (the algorithms experiment's validation): training time per
10 000 frames with BenchMARL collecting from a SerialEnv of torchrl PettingZooWrappers (the
YAML's 8 copies) and from one `firefleet.marl.batched.SyncedEpisodesEnv` (the paper's 128
copies in lockstep), at the paper's batch of 3200 frames, 10 epochs, 1 minibatch.

    python benchmarks/bench_marl_collection.py [--frames 32000] [--out benchmarks/results/marl_collection.json]

Both paths train the same settings on the same env; wall and process CPU seconds per 10k frames
are printed and written. On a machine shared with other jobs, compare the CPU columns.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def measure(batched: int, frames: int) -> dict:
    from firefleet.marl.bench import EnvSpec, train_arm

    env = EnvSpec("simple_spread", {"N": 3, "max_cycles": 25, "local_ratio": 0.5}, 25, batched=batched)
    with tempfile.TemporaryDirectory() as tmp:
        t, c = time.monotonic(), time.process_time()
        r = train_arm("mappo", env, 0, frames, [7000], frames, Path(tmp))
        wall, cpu = time.monotonic() - t, time.process_time() - c
    return {"collection": f"SyncedEpisodesEnv x {batched}" if batched else "SerialEnv of 8 PettingZooWrapper",
            "frames": r.frames, "wall_s_per_10k": round(wall / r.frames * 1e4, 2), "cpu_s_per_10k": round(cpu / r.frames * 1e4, 2),
            "eval_return": round(float(r.final[0]), 2)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=32_000)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "marl_collection.json")
    a = p.parse_args()
    import torch

    torch.set_num_threads(1)
    load0 = os.getloadavg()[0]
    rows = []
    for batched in (0, 128):
        rows.append(measure(batched, a.frames))
        print(f"{rows[-1]['collection']}: {rows[-1]['frames']} frames, {rows[-1]['wall_s_per_10k']} s wall / "
              f"{rows[-1]['cpu_s_per_10k']} s CPU per 10k frames", flush=True)
    speedup = rows[0]["cpu_s_per_10k"] / rows[1]["cpu_s_per_10k"]
    hours_20m = rows[1]["wall_s_per_10k"] * 2000 / 3600
    print(f"CPU speed-up {speedup:.1f}x; the paper's 20M frames at this pace: {hours_20m:.1f} h")
    out = {"rows": rows, "cpu_speedup": round(speedup, 2), "hours_for_20M_batched": round(hours_20m, 2),
           "load_before": load0, "load_after": os.getloadavg()[0], "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
           "python": platform.python_version()}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
