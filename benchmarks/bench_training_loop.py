"""Round planning while phase 2 trains: does the station keep its planning period?

    python benchmarks/bench_training_loop.py [--quick] [--agents 300] [--steps 60] [--period-s 1.0]
                                             [--rounds 12] [--out benchmarks/results/training_loop.json]

A real `Station` runs its loop (`Station.run`) on a thread, on a real Zenoh session on
127.0.0.1, with a freshly seeded policy bank. A second session plays the fleet: every
`--period-s` wall seconds it publishes one report round (`--agents` reports with fire
patches, the 50:35:15 group mix) and notes when the station has planned it
(the station's last plan holds the round's reports; planning period 0.02 s). Three phases, `--rounds` rounds each:

* idle: no training;
* thread: an episode of `--agents` x `--steps` transitions (both activities, every group:
  six policy updates, 18 000 transitions at 300 x 60, what 300 drones record in a 300 s
  episode at one decision per 5 s) trains on the station's worker thread; new episodes are
  handed over while the rounds go on, so every round of the phase is planned during training;
* process: the same updates run in a separate spawned process on a copy of the bank, the
  station's worker idle: what moving training out of the process would buy.

Per phase: planning latency (last report published -> round planned), its median/p90/max,
and the period between successive plannings. Prints and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import msgspec
import numpy as np

from shared import codec, keys
from shared.action import N_ACTIONS
from shared.activities import ActivityType
from shared.groups import Group
from shared.messages import SensorReport, TrajectoryBatch, header
from shared.observation import OBS_DIM
from shared.testing import example_messages

MIX = [(Group.SMALL, 0.50), (Group.MEDIUM, 0.35), (Group.LARGE, 0.15)]
PLAN_PERIOD_S = 0.02
"""The station's planning period here: short, so the latency measured is the loop's, not the
wait for the next boundary (`ground_station.phase1.periodic`)."""


def fleet(n: int) -> list[tuple[str, Group]]:
    out, i = [], 0
    for g, share in MIX:
        for _ in range(round(n * share) if g != Group.LARGE else n - i):
            out.append((f"bt-{i:05d}", g))
            i += 1
    return out[:n]


def reports(agents: list[tuple[str, Group]], sent_s: float, rng: np.random.Generator) -> list[tuple[str, bytes]]:
    base: SensorReport = example_messages()["report"]
    out = []
    for aid, g in agents:
        e, n = rng.uniform(-600, 600, 2)
        fire = msgspec.structs.replace(base.fire, origin_east_m=float(e) - 165.0, origin_north_m=float(n) - 165.0)
        rep = msgspec.structs.replace(base, sender=aid, agent_id=aid, group=g, sent_s=sent_s, east_m=float(e),
                                      north_m=float(n), fire=fire, detections=[])
        out.append((keys.agent_report(aid), codec.encode(rep)))
    return out


def episode_batches(agents: list[tuple[str, Group]], episode: int, steps: int, seed: int) -> list[TrajectoryBatch]:
    rng = np.random.default_rng(seed)
    out = []
    for i, (aid, g) in enumerate(agents):
        act = ActivityType.FIGHT_EDGE if i % 2 == 0 else ActivityType.FIGHT_HOTSPOT
        out.append(TrajectoryBatch(
            **header(aid, 1, 300.0), agent_id=aid, group=g, activity_type=act, policy_version=1, episode=episode,
            part=0, final=True, obs=codec.pack_array(rng.uniform(-1, 1, (steps + 1, OBS_DIM)).astype(np.float32)),
            actions=codec.pack_array(rng.integers(0, N_ACTIONS, steps).astype(np.int64)),
            logp=codec.pack_array(np.full(steps, -np.log(N_ACTIONS), np.float32)),
            rewards=codec.pack_array(rng.normal(0.0, 10.0, steps).astype(np.float32)), terminated=False))
    return out


def _train_in_child(bank_dir: str, agents: list[tuple[str, Group]], steps: int, episodes: int, done) -> None:
    """The process arm: the station's updates, in another interpreter (spawned)."""
    import torch

    from ground_station.phase2.bank import PolicyBank
    from ground_station.phase2.learner import SharedLearner

    torch.set_num_threads(1)
    learner = SharedLearner(PolicyBank(Path(bank_dir)))
    done.set()  # imported and ready: the parent starts its rounds now
    for ep in range(episodes):
        by_key: dict = {}
        for b in episode_batches(agents, ep, steps, seed=ep):
            by_key.setdefault((b.group, b.activity_type), []).append(b)
        for (g, a), bs in sorted(by_key.items()):
            learner.update(g, a, bs, ep, 0.0)


def measure_rounds(station, ag_t, agents, rounds: int, period_s: float, first_round_s: float, while_fn=None) -> dict:
    rng = np.random.default_rng(1)
    lat, planned_at = [], []
    sent_s = first_round_s
    for _ in range(rounds):
        t_round = time.monotonic()  # the period includes feeding the station's next episode
        if while_fn is not None:
            while_fn()
        for k, p in reports(agents, sent_s, rng):
            ag_t.put(k, p, keys.QOS_REPORT)
        t_sent = time.monotonic()
        # planned = the station's last plan holds this round (`_round_s`: its newest report time);
        # these agents have no host token, so a round may be split over two plans: the second counts
        while station._round_s < sent_s and time.monotonic() - t_sent < 30:
            time.sleep(0.001)
        t_plan = time.monotonic()
        lat.append(t_plan - t_sent)
        planned_at.append(t_plan)
        sent_s += 15.0
        time.sleep(max(0.0, period_s - (time.monotonic() - t_round)))
    periods = np.diff(planned_at).tolist()
    lat_ms = sorted(x * 1e3 for x in lat)
    return {"rounds": rounds, "latency_ms_median": round(statistics.median(lat_ms), 1),
            "latency_ms_p90": round(float(np.percentile(lat_ms, 90)), 1), "latency_ms_max": round(lat_ms[-1], 1),
            "period_s_median": round(statistics.median(periods), 3) if periods else None,
            "period_s_max": round(max(periods), 3) if periods else None, "next_sent_s": sent_s}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="60 agents x 20 steps, 4 rounds per phase")
    p.add_argument("--agents", type=int, default=300)
    p.add_argument("--steps", type=int, default=60, help="transitions per agent per episode")
    p.add_argument("--period-s", type=float, default=1.0, help="wall seconds between report rounds")
    p.add_argument("--rounds", type=int, default=12, help="rounds per phase")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "training_loop.json")
    a = p.parse_args()
    if a.quick:
        a.agents, a.steps, a.rounds = 60, 20, 4
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from ground_station.config import StationConfig
    from ground_station.phase2.bank import PolicyBank
    from ground_station.phase2.seed import seed_actor
    from ground_station.station import Station
    from shared.clock import ManualClock
    from shared.transport import ZenohTransport, loopback_pair_configs

    agents = fleet(a.agents)
    tmp = Path(tempfile.mkdtemp(prefix="bench-training-loop-"))
    try:
        bank_dir = tmp / "bank"
        PolicyBank(bank_dir).ensure_seeded(lambda: seed_actor(seed=0, steps=50), created_s=0.0)
        shutil.copytree(bank_dir, tmp / "bank-child")
        st_cfg, ag_cfg = loopback_pair_configs()
        res: dict = {"agents": a.agents, "steps_per_agent": a.steps, "transitions_per_episode": a.agents * a.steps,
                     "period_s": a.period_s}
        with ZenohTransport(st_cfg) as st_t, ZenohTransport(ag_cfg) as ag_t:
            station = Station(StationConfig(bank_dir=str(bank_dir), round_timeout_s=5.0,
                                                plan_period_s=PLAN_PERIOD_S), st_t, ManualClock())
            stop = threading.Event()
            loop = threading.Thread(target=station.run, args=(stop,), name="station", daemon=True)
            loop.start()
            try:
                warm = measure_rounds(station, ag_t, agents, 2, a.period_s, 0.0)  # fleet known, caches warm
                res["idle"] = idle = measure_rounds(station, ag_t, agents, a.rounds, a.period_s, warm["next_sent_s"])

                # thread: keep the worker busy for the whole phase (a new episode whenever it is idle)
                ep = [0]
                updates_t0 = len(station.stats.updates)
                busy_rounds = [0]

                def keep_training() -> None:
                    if station.trainer.busy_since is None and not station.trainer.in_flight:
                        for b in episode_batches(agents, ep[0], a.steps, seed=ep[0]):
                            ag_t.put(keys.agent_trajectory(b.agent_id, b.episode, b.part), codec.encode(b), keys.QOS_TRAJECTORY)
                        ep[0] += 1
                        deadline = time.monotonic() + 30
                        while station.trainer.busy_since is None and time.monotonic() < deadline:
                            time.sleep(0.002)
                    busy_rounds[0] += int(station.trainer.busy_since is not None)

                t0 = time.monotonic()
                res["thread"] = measure_rounds(station, ag_t, agents, a.rounds, a.period_s, idle["next_sent_s"], keep_training)
                res["thread"]["rounds_started_while_training"] = busy_rounds[0]
                wait = time.monotonic() + 120
                while station.trainer.in_flight and time.monotonic() < wait:
                    time.sleep(0.05)
                ups = station.stats.updates[updates_t0:]
                res["thread"]["episodes_trained"] = ep[0]
                res["thread"]["updates"] = len(ups)
                res["thread"]["phase_s"] = round(time.monotonic() - t0, 1)
                secs = [u.get("data/epochs", 0) for u in ups]
                res["thread"]["mean_epochs"] = round(float(np.mean(secs)), 2) if secs else None

                # process: same updates in a spawned interpreter
                ctx = mp.get_context("spawn")
                ready = ctx.Event()
                child = ctx.Process(target=_train_in_child, args=(str(tmp / "bank-child"), agents, a.steps, 50, ready), daemon=True)
                t_spawn = time.monotonic()
                child.start()
                ready.wait(120)
                res["process_start_s"] = round(time.monotonic() - t_spawn, 2)
                res["process"] = measure_rounds(station, ag_t, agents, a.rounds, a.period_s, res["thread"]["next_sent_s"])
                res["process"]["child_still_training"] = child.is_alive()
                child.terminate()
                child.join(10)
            finally:
                stop.set()
                loop.join(30)
        res["machine"] = f"{platform.machine()} cores={os.cpu_count()} load1={os.getloadavg()[0]:.2f}"
        res["python"] = platform.python_version()
        print(json.dumps(res, indent=2))
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(res, indent=2))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
