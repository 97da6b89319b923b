"""Per-round cost of the similarity-based policy pick (`ground_station.phase2.similarity`).

    python benchmarks/bench_matcher.py [--agents 3000] [--activities 300] [--rounds 50]
                                       [--out benchmarks/results/matcher.json]

The station calls `PolicyMatcher.after_round` after planning every report round: it records
what each (group, activity) line flew and starts new lines from the most similar learned one.
Here a bank with a learned version of every line (the steady state: nothing is new, the work is
the bookkeeping) and a round of `--agents` agents on `--activities` activities; prints the
median and max over `--rounds` calls and writes JSON. Per agent it does one dict update; the
profile arithmetic is per activity.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from ground_station.phase2.bank import PolicyBank  # noqa: E402
from ground_station.phase2.export import export_actor_onnx  # noqa: E402
from ground_station.phase2.nets import Actor, Critic  # noqa: E402
from ground_station.phase2.ppo import make_optimizer  # noqa: E402
from ground_station.phase2.similarity import PolicyMatcher  # noqa: E402
from shared.action import N_ACTIONS  # noqa: E402
from shared.activities import Activity, ActivityType  # noqa: E402
from shared.groups import Group  # noqa: E402
from shared.observation import OBS_DIM  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, default=3000)
    p.add_argument("--activities", type=int, default=300)
    p.add_argument("--rounds", type=int, default=50)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "matcher.json")
    args = p.parse_args(argv)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        bank = PolicyBank(Path(tmp) / "bank")
        actor, critic = Actor(OBS_DIM, N_ACTIONS), Critic(OBS_DIM)
        onnx = export_actor_onnx(actor, OBS_DIM)
        for g in Group:
            for a in ActivityType:
                for algorithm, parent in (("bc", 0), ("ppo", 1)):
                    bank.add(g, a, actor, critic, make_optimizer(actor, critic), onnx, parent, algorithm, parent - 1, 0.0)
        rng = np.random.default_rng(0)
        acts = [Activity(id=f"a{i}", type=ActivityType(i % 2), target_east_m=0.0, target_north_m=0.0,
                         radius_m=float(rng.uniform(20, 300)), complexity=float(rng.uniform(0, 3)),
                         min_group=Group.SMALL, required_agents=10) for i in range(args.activities)]
        assignment = {f"ag-{i:05d}": [acts[i % len(acts)]] for i in range(args.agents)}
        groups = {f"ag-{i:05d}": Group(i % 3) for i in range(args.agents)}
        matcher = PolicyMatcher(bank)
        matcher.after_round(assignment, groups)  # first call: settles every line, writes the book
        times = []
        for _ in range(args.rounds):
            t0 = time.perf_counter()
            matcher.after_round(assignment, groups)
            times.append(time.perf_counter() - t0)
    res = {"agents": args.agents, "activities": args.activities, "rounds": args.rounds,
           "median_ms": 1000 * statistics.median(times), "max_ms": 1000 * max(times),
           "machine": f"{platform.machine()}, {platform.python_version()}"}
    print(f"after_round, {args.agents} agents on {args.activities} activities: median {res['median_ms']:.2f} ms, "
          f"max {res['max_ms']:.2f} ms over {args.rounds} rounds")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
