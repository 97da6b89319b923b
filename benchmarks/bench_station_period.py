"""Does a live station keep its period? Planning passes per round and the loop's cycle time
while an update trains, for a swarm on loopback Zenoh.

    python benchmarks/bench_station_period.py [--quick] [--agents 300 1000] [--iterations 2]
                                              [--episode-s 150] [--out benchmarks/results/station_period.json]

The `firefleet demo` shape: a real `Station` (its loop on a thread, `Station.run`) and a
`SwarmHost` of N agents, two Zenoh sessions on 127.0.0.1, a fresh bank seeded from the seed
cache. The swarm sends a report round every 15 simulated seconds and waits for its plan;
after each episode it uploads its trajectories and the station trains on its worker thread.
Per N: report rounds the swarm sent, planning passes the station made, passes per round,
host rounds planned, late reports, the swarm's late rounds, wall time and simulated seconds
per wall second, and the loop's step times (`Station.cycles`) apart for steps taken while
an update trained, with the statuses published during training and the longest gap between
two of them within one update (the status period is 0.5 s). The swarm itself waits while the
station trains, so the steps during training ingest uploads and publish status; planning
latency under training with reports flowing is `bench_training_loop.py`. Prints and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def run_one(agents: int, iterations: int, episode_s: float, seed: int, tmp: Path) -> dict:
    import firefleet.demo as demo
    from firefleet.demo import build_parser
    from ground_station.loop_stats import CycleStats
    from ground_station.config import StationConfig
    from ground_station.station import Station
    from shared.clock import WallClock
    from shared.signing import StationSigner
    from shared.transport import ZenohTransport, loopback_pair_configs
    from sim.cli import scenario_from_args, swarm_config_from_args
    from sim.swarm import SwarmHost

    args = build_parser("bench").parse_args(["--agents", str(agents), "--iterations", str(iterations),
                                             "--episode-s", str(episode_s), "--seed", str(seed), "--no-progress",
                                             "--no-record", "--out", str(tmp / f"a{agents}")])
    scenario = scenario_from_args(args)
    DEMO_PLAN_PERIOD_S = getattr(demo, "DEMO_PLAN_PERIOD_S", None)
    period = {"plan_period_s": DEMO_PLAN_PERIOD_S} if DEMO_PLAN_PERIOD_S else {}  # None: a tree from before
    scfg = StationConfig(bank_dir=str(tmp / f"a{agents}" / "bank"), map_size_m=scenario.extent_m,
                         map_cell_m=scenario.config.cell_m, seed=seed, **period)
    signer = StationSigner.generate()
    sw_cfg = swarm_config_from_args(args)
    sw_cfg.station_public_key = signer.public_hex
    st_c, sw_c = loopback_pair_configs()
    with ZenohTransport(st_c) as st_t, ZenohTransport(sw_c) as sw_t:
        station = Station(scfg, st_t, WallClock(), signer=signer)
        statuses: list[tuple[float, bool]] = []
        publish = station.publish_status

        def timed_publish() -> None:  # when each status left, and whether an update was training
            publish()
            statuses.append((time.monotonic(), station.trainer.busy_since is not None))

        station.publish_status = timed_publish  # type: ignore[method-assign]
        cycles = CycleStats()
        step = station.step

        def timed_step() -> None:  # timed here too, so the same script measures a tree from before
            t0 = time.perf_counter()
            busy = station.trainer.busy_since is not None
            step()
            cycles.record(time.perf_counter() - t0, busy)

        station.step = timed_step  # type: ignore[method-assign]
        stop = threading.Event()
        loop = threading.Thread(target=station.run, args=(stop,), name="station", daemon=True)
        loop.start()
        try:
            host = SwarmHost(scenario, sw_cfg, sw_t)
            sent = [0]
            report_round = host._report_round

            def counted(now_s, result) -> None:
                sent[0] += 1
                report_round(now_s, result)

            host._report_round = counted  # type: ignore[method-assign]
            cycles.reset()
            res = host.run()
        finally:
            stop.set()
            loop.join(30)
    passes = getattr(station.stats, "planning_passes", None) or getattr(station.stats, "rounds_planned", 0)
    train_times = [t for t, busy in statuses if busy]
    gaps = [b - a for (a, busy_a), (b, busy_b) in zip(statuses, statuses[1:]) if busy_a and busy_b]
    c = station.planner.counters if hasattr(station, "planner") else None
    return {
        "agents": agents, "iterations": iterations, "episode_s": episode_s,
        "report_rounds_sent": sent[0], "planning_passes": passes,
        "passes_per_round": round(passes / sent[0], 3) if sent[0] else None,
        **({"host_rounds_planned": c.rounds_planned, "late_reports": c.late_reports, "rounds_held": c.rounds_held,
            "rounds_released_incomplete": c.rounds_released_incomplete} if c is not None else {}),
        "swarm_late_rounds": res.late_rounds, "swarm_late_trainings": res.late_trainings,
        "episodes_trained": station.stats.episodes_trained, "updates": len(station.stats.updates),
        "wall_s": round(res.wall_seconds, 1), "sim_s_per_wall_s": round(res.sim_seconds / res.wall_seconds, 2),
        "cycle_ms": {k: {m: round(v, 2) if isinstance(v, float) else v for m, v in d.items()}
                     for k, d in cycles.summary().items()},
        "statuses_while_training": len(train_times),
        "status_gap_s_max_while_training": round(max(gaps), 3) if gaps else None,
        "plan_period_s": getattr(scfg, "plan_period_s", None),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="60 agents, 2 episodes of 60 s")
    p.add_argument("--agents", type=int, nargs="+", default=[300, 1000])
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--episode-s", type=float, default=150.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "station_period.json")
    a = p.parse_args()
    if a.quick:
        a.agents, a.episode_s = [60], 60.0
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-station-period-") as tmp:
        for n in a.agents:
            r = run_one(n, a.iterations, a.episode_s, a.seed, Path(tmp))
            print(json.dumps(r), flush=True)
            runs.append(r)
    out = {"machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                       "load_avg": os.getloadavg()}, "runs": runs}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2))
    print(f"written to {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
