"""Phase-1 distributors side by side: time per cycle and objective relative to the exact optimum.

    python benchmarks/bench_assign.py [--sizes 25,300,3000] [--cycles 7] [--quick]
                                      [--only exact,astar] [--repeat K]
                                      [--out benchmarks/results/assign.json]

Per size n: n agents of the 3 groups (the fleet mix), n/2 activities with r(w) 1-3 and a
min_group of SMALL/MEDIUM/LARGE (60/30/10 %), uniform over a square whose side grows with
sqrt(n) (constant density). Then `--cycles` planning cycles: after each, every agent flies
15 s towards its first activity and the activities drift, so cycle t+1 is cycle t moved
on (same ids), as at the station; cycle 1 is cold, the others may use what a distributor
kept (`exact` warm-starts from its last arcs). Every distributor in DISTRIBUTORS (`exact`,
`lsap`, `astar`, `rules`) is run on the same cycles; every output must pass the independent checker. The objective is
`costs.staffing_objective`: `gap_pct` = (objective - exact objective) / exact cost_s, and
`unstaffed` = slots the exact optimum staffs and the distributor does not.
`--quick`: sizes 25 and 300, 3 cycles (seconds; CI checks the JSON). `--only`: these
distributors (and `exact`, the yardstick). `--repeat K`: each call made K times on copies of
the distributor's state, the fastest kept (a distributor alone, its caches warm: what the
process would see without the others between its calls).

Times: `ms` is wall time per call, `cpu_ms` the process CPU time of the same call (on a
machine shared with other jobs wall time grows with the load, CPU time much less: both are
printed, with the load average before and after the run, so runs compare honestly).
`exact parts` are the exact distributor's own phases (wall) and its `rounds` (proofs),
`solves` (solver calls: 0 when last cycle's staffing was repaired), `cancelled`
(negative cycles cancelled by the repair) and `dense` (1: the crowded route, one dense LSAP),
medians over the warm cycles.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from ground_station.phase1.assign import DISTRIBUTORS, AssignConfig, make_distributor  # noqa: E402
from ground_station.phase1.check import check_assignment  # noqa: E402
from ground_station.phase1.costs import build_problem, staffing_objective  # noqa: E402
from ground_station.phase1.decompose import AgentInfo  # noqa: E402
from shared.activities import Activity, ActivityType  # noqa: E402
from shared.groups import CAPABILITIES, Group, fleet_groups  # noqa: E402

CYCLE_S = 15.0


def instance(n: int, seed: int) -> tuple[list[Activity], list[AgentInfo]]:
    rng = np.random.default_rng(seed)
    side = 6000.0 * np.sqrt(n / 3000.0)
    m = max(1, n // 2)
    pos = rng.uniform(0.0, side, (n, 2))
    agents = [AgentInfo(f"a{i:05d}", g, float(pos[i, 0]), float(pos[i, 1])) for i, g in enumerate(fleet_groups(n))]
    ap = rng.uniform(0.0, side, (m, 2))
    mg = rng.choice(3, m, p=[0.6, 0.3, 0.1])
    r = rng.choice([1, 2, 3], m, p=[0.5, 0.3, 0.2])
    acts = [Activity(id=f"w{j:05d}", type=ActivityType(j % 2), target_east_m=float(ap[j, 0]), target_north_m=float(ap[j, 1]),
                     radius_m=20.0, complexity=float(rng.uniform(0.1, 5.0)), min_group=Group(int(mg[j])),
                     required_agents=int(r[j])) for j in range(m)]
    return acts, agents


def step(acts: list[Activity], agents: list[AgentInfo], asg: dict[str, list[Activity]], rng: np.random.Generator
         ) -> tuple[list[Activity], list[AgentInfo]]:
    """The world 15 s on: agents fly towards their first activity, activities drift ~30 m."""
    moved = []
    for a in agents:
        held = asg.get(a.agent_id) or []
        e, nn = a.east_m, a.north_m
        if held:
            d = np.array([held[0].target_east_m - e, held[0].target_north_m - nn])
            dist = float(np.hypot(*d))
            hop = min(dist, CAPABILITIES[a.group].max_speed_mps * CYCLE_S)
            if dist > 0:
                e, nn = e + d[0] / dist * hop, nn + d[1] / dist * hop
        moved.append(AgentInfo(a.agent_id, a.group, float(e), float(nn)))
    drift = rng.normal(0.0, 30.0, (len(acts), 2))
    acts = [Activity(id=w.id, type=w.type, target_east_m=w.target_east_m + float(drift[j, 0]),
                     target_north_m=w.target_north_m + float(drift[j, 1]), radius_m=w.radius_m, complexity=w.complexity,
                     min_group=w.min_group, required_agents=w.required_agents) for j, w in enumerate(acts)]
    return acts, moved


def objective(acts: list[Activity], agents: list[AgentInfo], asg: dict[str, list[Activity]], previous: dict[str, str]):
    p = build_problem(acts, agents, previous)
    index = {w.id: j for j, w in enumerate(acts)}
    held = [[index[w.id] for w in asg[a.agent_id]] for a in agents]
    return staffing_objective(AssignConfig(), p, held)


def run_size(n: int, cycles: int, seed: int, only: set[str] | None = None, repeat: int = 1) -> dict:
    names = sorted((k for k in DISTRIBUTORS if only is None or k in only or k == "exact"),
                   key=lambda k: (k != "exact", k))  # exact first: the yardstick
    dists = {k: make_distributor(k) for k in names}
    acts, agents = instance(n, seed)
    rng = np.random.default_rng(seed + 1)
    previous: dict[str, str] = {}
    rows = {k: {"ms": [], "cpu_ms": [], "gap_pct": [], "unstaffed": [], "violations": 0} for k in names}
    exact_parts: list[dict[str, float]] = []
    for _ in range(cycles):
        outs = {}
        for k in names:
            best = None
            for _ in range(max(1, repeat)):
                d = copy.deepcopy(dists[k]) if repeat > 1 else dists[k]
                t0, c0 = time.perf_counter(), time.process_time()
                got = d.assign(acts, agents, kappa=1, previous=previous)
                ms, cpu = 1000.0 * (time.perf_counter() - t0), 1000.0 * (time.process_time() - c0)
                if best is None or cpu < best[1]:
                    best = (ms, cpu)
            dists[k], outs[k] = d, got
            rows[k]["ms"].append(best[0])
            rows[k]["cpu_ms"].append(best[1])
            rows[k]["violations"] += check_assignment(acts, agents, outs[k]).total
        es = dists["exact"].stats
        exact_parts.append({part: 1000.0 * s for part, s in es.seconds.items()}
                           | {"rounds": es.rounds, "solves": getattr(es, "solves", 1), "cancelled": getattr(es, "cancelled", 0),
                              "dense": int(getattr(es, "dense", False))})
        best = objective(acts, agents, outs["exact"], previous)
        for k in names:
            o = objective(acts, agents, outs[k], previous)
            rows[k]["gap_pct"].append(100.0 * (o.total - best.total) / max(abs(best.cost_s), 1e-9))
            rows[k]["unstaffed"].append(best.staffed - o.staffed)
        previous = {a: h[0].id for a, h in outs["exact"].items() if h}
        acts, agents = step(acts, agents, outs["exact"], rng)
    out: dict = {"agents": n, "activities": len(acts), "slots": int(sum(w.required_agents for w in acts)), "cycles": cycles,
                 "distributors": {}}
    for k, r in rows.items():
        warm = r["ms"][1:] or r["ms"]
        warm_cpu = r["cpu_ms"][1:] or r["cpu_ms"]
        out["distributors"][k] = {
            "cold_ms": r["ms"][0], "median_ms": statistics.median(warm), "max_ms": max(warm),
            "cold_cpu_ms": r["cpu_ms"][0], "median_cpu_ms": statistics.median(warm_cpu),
            "gap_pct_median": statistics.median(r["gap_pct"]), "gap_pct_max": max(r["gap_pct"]),
            "unstaffed_max": max(r["unstaffed"]), "violations": r["violations"],
        }
    parts = exact_parts[1:] or exact_parts
    keys = sorted({part for d in parts for part in d})
    out["exact_parts_ms_median"] = {part: statistics.median(d.get(part, 0.0) for d in parts) for part in keys}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="25,300,3000")
    ap.add_argument("--cycles", type=int, default=7)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="sizes 25 and 300, 3 cycles")
    ap.add_argument("--only", default="", help="comma-separated distributors (exact is always run)")
    ap.add_argument("--repeat", type=int, default=1, help="time each call K times on copies, keep the fastest")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "assign.json")
    args = ap.parse_args(argv)
    sizes = [25, 300] if args.quick else [int(s) for s in args.sizes.split(",")]
    cycles = 3 if args.quick else args.cycles
    only = {x for x in args.only.split(",") if x} or None
    if only and not only <= set(DISTRIBUTORS):
        print(f"bench_assign: unknown distributor in --only: {sorted(only - set(DISTRIBUTORS))}", file=sys.stderr)
        return 2
    load_before = os.getloadavg()
    res = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}", "cycles": cycles,
           "repeat": args.repeat, "sizes": [run_size(n, cycles, args.seed, only, args.repeat) for n in sizes]}
    res["load_average_1min"] = {"before": load_before[0], "after": os.getloadavg()[0]}
    for s in res["sizes"]:
        print(f"{s['agents']} agents x {s['activities']} activities ({s['slots']} slots), {cycles} cycles:")
        for k, d in s["distributors"].items():
            print(f"  {k:8s} cold {d['cold_ms']:8.1f} ms  warm median {d['median_ms']:8.1f} ms (cpu {d['median_cpu_ms']:7.1f})  "
                  f"max {d['max_ms']:8.1f} ms  "
                  f"gap median {d['gap_pct_median']:+.3f} %  max {d['gap_pct_max']:+.3f} %  unstaffed {d['unstaffed_max']}  "
                  f"violations {d['violations']}")
        print("  exact parts (median ms): " + ", ".join(f"{k} {v:.1f}" for k, v in s["exact_parts_ms_median"].items()))
    print(f"load average (1 min): {res['load_average_1min']['before']:.2f} before, {res['load_average_1min']['after']:.2f} after")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
