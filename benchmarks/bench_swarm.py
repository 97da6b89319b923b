"""A whole swarm against a live station, faster than real time: how fast, and where the time goes.

    python benchmarks/bench_swarm.py [--quick] [--agents 300 1000 3000] [--hosts 1]
                                     [--distributor lsap] [--station thread] [--training wait]
                                     [--assignments at_report] [--iterations 2] [--episode-s 150] [--grid-cells 1024]
                                     [--out benchmarks/results/swarm.json]
    python benchmarks/bench_swarm.py --soak [--soak-sim-s 3600] [--episode-s 300] [--agents 3000]

The `firefleet demo` shape (firefleet/demo.py): a real `Station` (its loop on a thread) and
`--hosts` swarm hosts (`SwarmHost`, the unmodified edge-agent runtime over simulated
vehicles), every message between them over Zenoh on 127.0.0.1. Each agent count runs in a
fresh child process of this script (`--one`), so peak RSS and one-time costs (torch's lazy
imports at the first update) are that run's own. The bank is seeded (from the seed cache)
before the swarm starts; the figures are the swarm's run only.

Per run: simulated seconds per wall second; decision steps/s (agents x decision calls) and
policy decisions/s (agents that flew a policy); messages/s put and received by the station's
and the hosts' Zenoh sessions (`TransportCounters`) and logical items/s (reports in,
assignments out); the station loop's step times (`Station.cycles`: idle and while training,
p50/p99/max) and the largest `cycle_max_ms` a status carried; planning passes per report round
(with several hosts also per host round, `passes_per_host_round`: each host's batch of a round
may be planned on its own) and host rounds planned; after each training, the share of active
agents (those with an activity) that report the latest served version of their line, taken from
the status after the first plan after it (with several hosts: once every host has had its first
round planned after the training); peak RSS (`ru_maxrss`) and RSS sampled every second; where the host's
wall time went (building and sending the reports, waiting for plans, waiting for training,
deciding, flying and spraying, the fire, the rest); drops and inbox high-water marks.

`--assignments next_decision` (sim.swarm): a round's plan is awaited one decision period after
its reports went out, as the edge agent flies it; "round_wait" is then what is left of the
station's planning after that period's flight.

`--soak`: one long run (default 3000 agents, 3600 simulated s in episodes of `--episode-s`)
that also reports RSS growth from the end of the first training to the end, every counted
drop and every queue's high-water mark (Zenoh inboxes, the training queue).

`--hosts H` (H >= 2, issue 10 item 4, docs/multi-host.md): the fleet is split over H swarm hosts
(`--agents` in all; host i flies N/H, the first ones one more when N/H is not whole) that fly
over one fire owned by a simulation world (`sim.world_server.WorldServer`), the station, the
world and every host joined through a Zenoh router (`firefleet.router`), each a client session
of it. All of them run in the one child process (the station, the world and each host on its
own thread), so the hosts share one interpreter: on this 2-core machine that measures the
protocol's cost (lockstep round trips, routed messages) but not H hosts on H cores (a process
per host is what `benchmarks/bench_multi_host.py` times, without these figures). The figures
are the fleet's: decision steps and policy decisions summed over the hosts, host messages/s
summed over the hosts' sessions, wall time the slowest host's `SwarmHost.run`, peak RSS the
whole child process (station + world + router + every host); `host_wall_s` is the first host's
breakdown and `host_wall_s_per_host` every host's.

`--distributor NAME` (a name in `ground_station.phase1.assign.DISTRIBUTORS`, default "lsap"):
the station's phase-1 task distributor (`StationConfig.distributor`).

`--station process` (benchmarks/swarm_station.py): the same `Station` in a spawned process of its
own, as `firefleet ground` and `firefleet swarm` are deployed, instead of a thread of the run's
process (one interpreter, so one GIL for the station's loop, its trainer and the hosts). Its
figures (messages, plans, cycles, drops, inboxes, CPU, peak RSS) come back through a pipe at the
end; CPU is then both processes', `peak_rss_mb` the hosts' process and `station_peak_rss_mb` the
station's; `station_reports_of_this_round` is not known (None).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

QUICK_AGENTS = [60]
QUICK_EPISODE_S = 60.0
QUICK_GRID = 200


def rss_mb() -> float:
    """This process's resident set now (MiB), from /proc (no psutil needed)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


@dataclass
class Timers:
    """Wall seconds the host spent in each part of its run (wrapped calls, `timed`)."""

    seconds: dict[str, float] = field(default_factory=dict)
    calls: dict[str, int] = field(default_factory=dict)

    def timed(self, name: str, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0
                self.calls[name] = self.calls.get(name, 0) + 1
        return wrapper


class Sampler(threading.Thread):
    """Every `period_s`: RSS, simulated time and the training queue's depth (a daemon thread)."""

    def __init__(self, sim_now, train_depth, period_s: float = 1.0) -> None:
        super().__init__(name="bench-sampler", daemon=True)
        self.sim_now, self.train_depth, self.period_s = sim_now, train_depth, period_s
        self.samples: list[dict] = []
        self.train_queue_max = 0
        self._stop_ev = threading.Event()
        self.t0 = time.monotonic()

    def run(self) -> None:
        while not self._stop_ev.wait(self.period_s):
            self.sample()

    def sample(self) -> None:
        depth = self.train_depth()
        self.train_queue_max = max(self.train_queue_max, depth)
        self.samples.append({"wall_s": round(time.monotonic() - self.t0, 2), "sim_s": self.sim_now(),
                             "rss_mb": round(rss_mb(), 1), "train_queue": depth})

    def stop(self) -> None:
        self._stop_ev.set()
        self.join(5)
        self.sample()


@dataclass
class RunSpec:
    agents: int
    iterations: int
    episode_s: float
    grid_cells: int
    fire_units: float
    hotspots: int
    seed: int
    hosts: int
    bank_dir: str
    update_max_transitions: int | None = None
    update_max_seconds: float | None = None
    """The station's per-update budget (`phase2.budget`); None: StationConfig's defaults."""
    distributor: str = "lsap"
    """The station's phase-1 distributor (`StationConfig.distributor`)."""
    training: str = "wait"
    """The hosts' `SwarmConfig.training`: "wait" or "overlap"."""
    assignments: str = "at_report"
    """The hosts' `SwarmConfig.assignments`: "at_report" or "next_decision"."""
    station: str = "thread"
    """Where the station runs: "thread" (of the run's process) or "process" (its own; swarm_station)."""
    train_process: bool = False
    """The station's `train_process`: its training worker in a process of its own."""


def host_shares(agents: int, hosts: int) -> list[int]:
    """Agents per host: `agents` split as evenly as possible, the first hosts one more."""
    q, r = divmod(agents, hosts)
    return [q + (1 if i < r else 0) for i in range(hosts)]


def host_prefix(i: int) -> str:
    """Host i's id prefix: ha, hb, ... (none a prefix of another, as the world requires)."""
    return "h" + chr(97 + i)


def start_hosts(spec: RunSpec, args, scenario, signer_pub: str, transport_cfgs: list):
    """The swarm hosts of a run: [(SwarmHost, its transport)], and the world (None with one host).

    One host: a `SwarmHost` owning the fire in-process on `transport_cfgs[0]` (the swarm side of
    the loopback pair). Several: `transport_cfgs` are client configs of the router; a
    `WorldServer` on its own thread owns the fire and simulated time, and each host joins it
    (`WorldLink`) and flies its share of the agents over a replica of the world's fire."""
    from sim.cli import _join_world, swarm_config_from_args
    from sim.swarm import SwarmHost
    from sim.world_server import WorldServer, WorldServerConfig
    from shared.transport import ZenohTransport

    if spec.hosts == 1:
        sw_cfg = swarm_config_from_args(args)
        sw_cfg.station_public_key = signer_pub
        sw_cfg.release_heap = spec.station == "process"  # the host alone in this process, as `firefleet swarm`
        t = ZenohTransport(transport_cfgs[0]).open()
        return [(SwarmHost(scenario, sw_cfg, t), t)], None
    world_t = ZenohTransport(transport_cfgs[0]).open()
    server = WorldServer(scenario, WorldServerConfig(hosts=spec.hosts, iterations=spec.iterations, episode_s=spec.episode_s,
                                                     join_timeout_s=120.0), world_t)
    world_res: dict = {}

    def world_run() -> None:
        try:
            world_res["result"] = server.run()
        except BaseException as e:  # reported by the main thread
            world_res["error"] = e

    world_th = threading.Thread(target=world_run, name="world", daemon=True)
    world_th.start()
    out, joins = [], []
    for i, n in enumerate(host_shares(spec.agents, spec.hosts)):
        sw_cfg = swarm_config_from_args(args, host_prefix(i))
        sw_cfg.agents = n
        sw_cfg.seed = spec.seed + i  # each host's own agents' randomness, as separate hosts would have
        sw_cfg.station_public_key = signer_pub
        t = ZenohTransport(transport_cfgs[1 + i]).open()
        joins.append((sw_cfg, t))
    # every host must join before the world starts: join on threads (each waits for the start)
    links: list = [None] * len(joins)

    def join(i: int) -> None:
        links[i] = _join_world(joins[i][1], joins[i][0], 120.0)

    ths = [threading.Thread(target=join, args=(i,), daemon=True) for i in range(len(joins))]
    for th in ths:
        th.start()
    for th in ths:
        th.join(180)
    if any(lk is None for lk in links):
        raise SystemExit(f"bench_swarm: not every host joined the world ({world_res.get('error', 'timeout')})")
    for (sw_cfg, t), (link, sc) in zip(joins, links):
        out.append((SwarmHost(sc, sw_cfg, t, world=link), t))
    return out, (server, world_t, world_th, world_res)


def status_after_plans(t, station_id: str, round_s: float, rounds_planned: int, timeout_s: float = 10.0):
    """The station's status (its queryable) once it was built after the plan of every host's round
    at `round_s`: `rounds_planned` is the station's counter read once every host's round was
    answered, and only a status built after the last of those plans carries as many.
    `firefleet.demo._query_status` takes the first status with that `round_s`; with several hosts
    planned in several passes that can be the status after the first host's pass, built before
    the other host's batch was in the fleet, so the other host's agents counted with their previous
    round's report: the old version (the "50 %" of docs/benchmarks.md, "Swarm"). The station puts a
    plan's assignments before its status, so a host answered can still find the previous one."""
    from shared import codec, keys
    from shared.messages import StationStatus

    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        for _, payload in t.get(keys.station_status(station_id), timeout_s=2.0):
            last = codec.decode_ingress(payload, StationStatus)
        if last is not None and last.round_s >= round_s - 1e-6 and last.rounds_planned >= rounds_planned:
            return last
        time.sleep(0.02)
    raise TimeoutError(f"no station status after the plans of round {round_s:.0f} s within {timeout_s:.0f} s "
                       f"(last: round {getattr(last, 'round_s', None)}, rounds_planned {getattr(last, 'rounds_planned', None)} "
                       f"< {rounds_planned})")


def run_one(spec: RunSpec, soak: bool) -> dict:
    """One run in this process: station thread + host(s) (+ router and world with several); its figures."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import numpy as np

    import sim.swarm as swarm_mod
    from firefleet.demo import DEMO_PLAN_PERIOD_S, build_parser
    from firefleet.router import router_config
    from ground_station.config import StationConfig
    from shared.signing import StationSigner
    from swarm_station import LocalStation, StationProcess, cpu_mark, cpu_s_since
    from shared.transport import TransportConfig, ZenohTransport, free_tcp_port, loopback_pair_configs
    from sim.cli import scenario_from_args

    t_setup = time.monotonic()
    args = build_parser("bench").parse_args([
        "--agents", str(spec.agents), "--iterations", str(spec.iterations), "--episode-s", str(spec.episode_s),
        "--seed", str(spec.seed), "--grid-cells", str(spec.grid_cells), "--fire-units", str(spec.fire_units),
        "--hotspots", str(spec.hotspots), "--training", spec.training,
        "--assignments", spec.assignments, "--no-progress", "--no-record"])
    scenario = scenario_from_args(args)
    budget = {k: v for k, v in (("update_max_transitions", spec.update_max_transitions),
                                ("update_max_seconds", spec.update_max_seconds)) if v is not None}
    scfg = StationConfig(bank_dir=spec.bank_dir, map_size_m=scenario.extent_m, map_cell_m=scenario.config.cell_m,
                         seed=spec.seed, plan_period_s=DEMO_PLAN_PERIOD_S, distributor=spec.distributor,
                         train_process=spec.train_process, **budget)
    signer = StationSigner.generate()
    router = None
    if spec.hosts == 1:
        st_c, sw_c = loopback_pair_configs()
        host_cfgs = [sw_c]
    else:
        ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        router = ZenohTransport(router_config([ep])).open()
        st_c = TransportConfig(mode="client", connect=[ep])
        host_cfgs = [TransportConfig(mode="client", connect=[ep]) for _ in range(spec.hosts + 1)]  # world + hosts
    key_dir = tempfile.mkdtemp(prefix="bench-swarm-keys-")
    station = (StationProcess(scfg, st_c, signer, key_dir) if spec.station == "process"
               else LocalStation(scfg, st_c, signer))
    hosts, world = start_hosts(spec, args, scenario, signer.public_hex, host_cfgs)
    host0, sw_t0 = hosts[0]
    setup_s = time.monotonic() - t_setup

    def fleet_active() -> int:
        return int(sum(np.sum(h.runtime.has_activity) for h, _ in hosts))

    rounds = {"sent": 0}
    latest_share: list[dict] = []
    after_training: dict = {"trained": set(), "planned": set()}
    first_trained: dict = {}
    """The simulated time at which a host first held a training's versions (the soak's RSS base)."""
    """Hosts that have trained and not yet had a round planned since: when the last of them has,
    every host's agents had one plan after the training, and the status says who flies the latest."""
    share_lock = threading.Lock()
    per_iteration: list[dict] = []
    acting = {"n": 0}
    timers_of: dict[int, Timers] = {}  # thread ident -> that host's timers (fly_and_spray is module-wide)
    all_timers: list[Timers] = []
    marks: list[dict] = []  # per host: wall and round-wait seconds at the end of its last training
    acting_lock = threading.Lock()
    for i, (host, sw_t) in enumerate(hosts):
        timers = Timers()
        all_timers.append(timers)
        # A round is its send and its await (SwarmHost._send_round / _await_round): together with
        # --assignments at_report, one decision period apart with next_decision.
        await_round = timers.timed("round_wait", host._await_round)
        send_round = timers.timed("report_send", host._send_round)
        train_round = timers.timed("train_wait", host._train_round)
        mark = {"wall": time.monotonic(), "round_wait": 0.0}
        active_at: dict[float, int] = {}

        def counted_send(now_s, send_round=send_round, first=(i == 0), active_at=active_at) -> None:
            if first:  # rounds are the fleet's: every host sends each one; count the first host's
                rounds["sent"] += 1
            active_at[now_s] = fleet_active()  # what this round's reports say they fly
            send_round(now_s)

        def counted_round(now_s, result, await_round=await_round, first=(i == 0), sw_t=sw_t, i=i,
                          active_at=active_at) -> None:
            await_round(now_s, result)
            active = active_at.pop(now_s, 0)
            with share_lock:
                if i in after_training["trained"]:
                    after_training["planned"].add(i)
                last = len(after_training["planned"]) == len(hosts)
                if last:
                    after_training["trained"].clear()
                    after_training["planned"].clear()
            if last:  # every host's first plan after a training: who flies the latest version?
                try:
                    st = status_after_plans(sw_t, scfg.station_id, now_s, station.rounds_planned())
                    # the station's latest report per agent: how many are this round's (the rest are a
                    # round old); None with the station in its own process
                    fresh = station.fresh_reports(now_s)
                    latest_share.append({"sim_s": now_s, "active": active, "on_latest": st.agents_on_latest_policy,
                                         "share": round(st.agents_on_latest_policy / active, 4) if active else None,
                                         "station_reports_of_this_round": fresh})
                except TimeoutError:
                    latest_share.append({"sim_s": now_s, "active": active, "on_latest": None, "share": None})
                after_training["next_from"] = now_s
            elif first and after_training.get("next_from") is not None and now_s > after_training["next_from"]:
                # one fleet round later: a share below 1 that is a round's lag shows here as 1
                after_training["next_from"] = None
                try:
                    st = status_after_plans(sw_t, scfg.station_id, now_s, station.rounds_planned())
                    latest_share[-1]["share_next_round"] = round(st.agents_on_latest_policy / active, 4) if active else None
                except TimeoutError:
                    latest_share[-1]["share_next_round"] = None

        def counted_train(now_s, result, last=True, train_round=train_round, timers=timers, mark=mark, host=host,
                          first=(i == 0)) -> None:
            t0 = time.monotonic()
            train_round(now_s, result, last)
            if not first:
                return
            now = time.monotonic()
            rw = timers.seconds.get("round_wait", 0.0)
            per_iteration.append({"wall_s": round(now - mark["wall"], 2), "train_wait_s": round(now - t0, 2),
                                  "round_wait_s": round(rw - mark["round_wait"], 2),
                                  "fire_area_km2": round(host.sc.fire.burning_area_m2() / 1e6, 3),
                                  "active_agents": fleet_active()})
            mark["wall"], mark["round_wait"] = now, rw

        def counted_trained(episode, trained=host._trained, i=i, host=host) -> None:
            trained(episode)  # this host holds the episode's versions: its next round's reports fly them
            first_trained.setdefault("sim_s", host.clock.now())
            with share_lock:
                after_training["trained"].add(i)

        host._send_round = counted_send  # type: ignore[method-assign]
        host._await_round = counted_round  # type: ignore[method-assign]
        host._train_round = counted_train  # type: ignore[method-assign]
        host._trained = counted_trained  # type: ignore[method-assign]
        rt = host.runtime

        def counted_prepare(now_s, prepare=rt.prepare):
            step = prepare(now_s)
            with acting_lock:
                acting["n"] += int(np.sum(step.acting))
            return step

        rt.prepare = counted_prepare  # type: ignore[method-assign]
        rt.decide = timers.timed("decide", rt.decide)  # type: ignore[method-assign]
        host.sc.fire.step = timers.timed("fire_step", host.sc.fire.step)  # type: ignore[method-assign]
        if host.world is not None:
            # a replica's step: our vehicles fly (no fly_and_spray), our water goes out (with the
            # digest at a digest step), we wait for the world's merge, the replica steps: disjoint calls
            host.vehicles.step = timers.timed("fly_and_spray", host.vehicles.step)  # type: ignore[method-assign]
            host.world.send = timers.timed("world_send", host.world.send)  # type: ignore[method-assign]
            host.world._wait_merged = timers.timed("world_wait", host.world._wait_merged)  # type: ignore[method-assign]
        marks.append(mark)
    fly = swarm_mod.fly_and_spray
    fly_timed = {id(t): t.timed("fly_and_spray", fly) for t in all_timers}

    def fly_dispatch(*a, **k):
        t = timers_of.get(threading.get_ident(), all_timers[0])
        return fly_timed[id(t)](*a, **k)

    swarm_mod.fly_and_spray = fly_dispatch
    sampler = Sampler(lambda: host0.clock.now(), station.train_depth)
    station.begin()
    c0 = (sum(t.counters.puts for _, t in hosts), sum(t.counters.received for _, t in hosts))
    sampler.start()
    for mark in marks:
        mark["wall"] = time.monotonic()
    ru0 = cpu_mark()
    results: list = [None] * len(hosts)
    errors: list = []

    def run_host(i: int) -> None:
        timers_of[threading.get_ident()] = all_timers[i]
        try:
            results[i] = hosts[i][0].run()
        except BaseException as e:  # reported below
            errors.append(e)

    try:
        if len(hosts) == 1:
            timers_of[threading.get_ident()] = all_timers[0]
            results[0] = host0.run()
        else:
            ths = [threading.Thread(target=run_host, args=(i,), name=f"host-{host_prefix(i)}", daemon=True)
                   for i in range(len(hosts))]
            for th in ths:
                th.start()
            for th in ths:
                th.join()
            if errors:
                raise errors[0]
    finally:
        swarm_mod.fly_and_spray = fly
        sampler.stop()
        sf = station.finish()
    world_out = None
    if world is not None:
        server, world_t, world_th, world_res = world
        world_th.join(60)
        if "error" in world_res:
            raise world_res["error"]
        w = world_res.get("result")
        world_out = None if w is None else {"hosts": w.hosts, "steps": w.steps, "digest_rounds": w.digest_rounds,
                                            "divergences": w.divergences, "gone": w.gone, "water_l": round(w.water_l, 1),
                                            "wall_s": round(w.wall_seconds, 2)}
    res = results[0]
    wall = max(r.wall_seconds for r in results)
    cpu_s = cpu_s_since(ru0) + (sf["cpu_s"] or 0.0)  # with a training process: its CPU too, once joined
    decide_steps = sum(h.cfg.agents * t.calls.get("decide", 0) for (h, _), t in zip(hosts, all_timers))

    def parts_of(t: Timers, r) -> dict:
        parts = {k: round(v, 2) for k, v in t.seconds.items()}
        parts["other"] = round(r.wall_seconds - sum(t.seconds.values()), 2)
        return parts

    def boxes(prefix: str, host) -> dict:
        return {f"{prefix}/{name}": box for name, box in (("assignment_batches", host.link.assignment_batches_in),
                                                           ("station_status", host.link.station_in),
                                                           ("policy", host.link.policy_in))}

    host_boxes: dict = {}
    for i, (h, _) in enumerate(hosts):
        host_boxes.update(boxes("host" if i == 0 else f"host{i}", h))
    inboxes = {**sf["inboxes"], **{name: {"received": box.received, "dropped": box.dropped, "high_water": box.high_water,
                                          "high_water_mb": round(box.high_water_bytes / 2**20, 2),
                                          "max_messages": box.max_messages}
                                   for name, box in host_boxes.items()}}
    samples = sampler.samples
    hp = (sum(t.counters.puts for _, t in hosts) - c0[0], sum(t.counters.received for _, t in hosts) - c0[1])
    out = {
        "agents": spec.agents, "hosts": spec.hosts, "agents_per_host": [h.cfg.agents for h, _ in hosts],
        "distributor": scfg.distributor, "training": spec.training, "assignments": spec.assignments, "train_process": spec.train_process, "iterations": spec.iterations, "episode_s": spec.episode_s,
        "update_max_transitions": scfg.update_max_transitions, "update_max_seconds": scfg.update_max_seconds,
        "grid_cells": spec.grid_cells, "fire_units": spec.fire_units, "hotspots": spec.hotspots, "cell_m": scenario.config.cell_m, "decision_period_s": host0.cfg.decision_period_s,
        "setup_s": round(setup_s, 1), "wall_s": round(wall, 2), "sim_s": res.sim_seconds,
        "sim_s_per_wall_s": round(res.sim_seconds / wall, 2),
        "wall_s_per_sim_s_ms": round(1000 * wall / res.sim_seconds, 2),
        "cpu_s": round(cpu_s, 1), "cpu_ms_per_sim_s": round(1000 * cpu_s / res.sim_seconds, 1),
        "load_avg_end": os.getloadavg()[0],
        "decision_steps_per_s": round(decide_steps / wall),
        "policy_decisions_per_s": round(acting["n"] / wall),
        "agent_steps_per_s": round(spec.agents * res.sim_seconds / wall),
        "station": station.where,
        "station_msgs_per_s": {"put": round(sf["puts"] / wall), "received": round(sf["received"] / wall)},
        "host_msgs_per_s": {"put": round(hp[0] / wall), "received": round(hp[1] / wall)},
        "reports_per_s": round(spec.agents * rounds["sent"] / wall),
        "assignments_per_s": round(sf["assignments_sent"] / wall),
        "report_rounds": rounds["sent"], "planning_passes": sf["planning_passes"],
        "rounds_planned": sf["rounds_planned"], "late_reports": sf["late_reports"],
        "passes_per_round": round(sf["planning_passes"] / rounds["sent"], 3) if rounds["sent"] else None,
        "passes_per_host_round": (round(sf["planning_passes"] / (rounds["sent"] * spec.hosts), 3)
                                  if rounds["sent"] else None),
        "swarm_late_rounds": sum(r.late_rounds for r in results), "swarm_late_trainings": sum(r.late_trainings for r in results),
        "swarm_late_policies": sum(r.late_policies for r in results),
        "assignments_received_per_host": [r.assignments_received for r in results],
        "episodes_trained": sf["episodes_trained"], "updates": sf["updates"],
        "cycle_ms": sf["cycle_ms"], "status_cycle_max_ms": sf["status_cycle_max_ms"],
        "on_latest_after_training": latest_share,
        "host_wall_s": parts_of(all_timers[0], res), "host_calls": dict(all_timers[0].calls), "per_iteration": per_iteration,
        "peak_rss_mb": round(peak_rss_mb(), 1), "peak_rss_of": "the whole child process" + (
            (" (router, world and every host)" if spec.hosts > 1 else " (the host)") if sf["peak_rss_mb"] is not None else
            (" (station, router, world and every host)" if spec.hosts > 1 else " (station and host)")),
        "station_peak_rss_mb": None if sf["peak_rss_mb"] is None else round(sf["peak_rss_mb"], 1),
        "training_process_peak_rss_mb": (round(sf["children_peak_rss_mb"] or resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0, 1)
                                         if spec.train_process else None),
        "rss_mb_start": samples[0]["rss_mb"] if samples else None, "rss_mb_end": samples[-1]["rss_mb"] if samples else None,
        "drops": {"station": sf["drops"], "host_link": sum(h.link.drops.total for h, _ in hosts),
                  "swarm_messages_dropped": sum(r.messages_dropped for r in results)},
        "inboxes": inboxes, "train_queue_max": sampler.train_queue_max, "train_queue_cap": scfg.train_queue_max,
    }
    if spec.hosts > 1:
        out["host_wall_s_per_host"] = [parts_of(t, r) for t, r in zip(all_timers, results)]
        out["host_run_wall_s"] = [round(r.wall_seconds, 2) for r in results]
        out["world"] = world_out
    if soak:
        from rss_floor import floor_growth_pct, floors

        # growth from the end of the first training (one-time imports, caches and buffers are in
        # by then; with --training overlap that is later than the first episode's end) to the end
        base_sim_s = first_trained.get("sim_s", spec.episode_s)
        first_train_end = next((s for s in samples if s["sim_s"] > base_sim_s), samples[0] if samples else None)
        if first_train_end is not None and samples:
            base, end = first_train_end["rss_mb"], samples[-1]["rss_mb"]
            out["rss_growth_pct"] = round(100 * (end - base) / base, 2)
            after = [(s["sim_s"], s["rss_mb"]) for s in samples if s["sim_s"] >= first_train_end["sim_s"]]
            ends = [first_train_end["sim_s"] + k * spec.episode_s for k in range(spec.iterations + 1)]
            out["rss_floors_mb"] = floors(after, ends)  # the lowest RSS within each episode (benchmarks/rss_floor.py)
            out["rss_floor_growth_pct"] = floor_growth_pct(after, ends)
            out["rss_growth_from"] = first_train_end
        out["rss_samples"] = samples[:: max(1, len(samples) // 200)]
    for _, t in hosts:
        t.close()
    if world is not None:
        world[1].close()
    station.close()
    shutil.rmtree(key_dir, ignore_errors=True)
    if router is not None:
        router.close()
    return out


def child(spec: RunSpec, soak: bool, timeout_s: float) -> dict:
    """`run_one` in a fresh process of this script (its own peak RSS and one-time costs)."""
    cmd = [sys.executable, __file__, "--one", json.dumps(asdict(spec))] + (["--soak"] if soak else [])
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")})
    if p.returncode != 0:
        sys.stderr.write(p.stderr[-4000:])
        raise SystemExit(f"bench_swarm: the {spec.agents}-agent run failed (exit {p.returncode})")
    return json.loads(p.stdout.strip().splitlines()[-1])


def summary_line(r: dict) -> str:
    share = [s["share"] for s in r["on_latest_after_training"]]
    return (f"{r['agents']:5d} agents x{r['hosts']} host, {r['distributor']}, training {r.get('training', 'wait')}, assignments {r.get('assignments', 'at_report')}, station in a {r.get('station', 'thread')}{', training in a process' if r.get('train_process') else ''}: {r['sim_s']:.0f} sim s in {r['wall_s']:.1f} s = "
            f"{r['sim_s_per_wall_s']:.1f}x real time (CPU {r['cpu_ms_per_sim_s']:.0f} ms per sim s); {r['decision_steps_per_s']} decision steps/s, "
            f"{r['agent_steps_per_s']} agent-s/s; station msgs/s put {r['station_msgs_per_s']['put']} "
            f"recv {r['station_msgs_per_s']['received']}; passes/round {r['passes_per_round']}; "
            f"cycle p50 {r['cycle_ms']['idle'].get('p50_ms')} ms max {r['status_cycle_max_ms']} ms; "
            f"on latest after training {share}; peak RSS {r['peak_rss_mb']:.0f} MiB"
            + (f" (station process {r['station_peak_rss_mb']:.0f} MiB)" if r.get("station_peak_rss_mb") else "")
            + f"; host wall {r['host_wall_s']}")


def main() -> None:
    from sim.swarm import ASSIGNMENT_MODES, TRAINING_MODES  # the one list of modes
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help=f"{QUICK_AGENTS[0]} agents, 2 episodes of {QUICK_EPISODE_S:.0f} s, "
                                                         f"{QUICK_GRID}^2 fire (CI)")
    p.add_argument("--agents", type=int, nargs="+", default=[300, 1000, 3000])
    p.add_argument("--hosts", type=int, default=1,
                   help="swarm hosts (default 1); 2 or more split the fleet over hosts joined to one world through a router")
    p.add_argument("--distributor", default="lsap",
                   help="the station's phase-1 task distributor, a name in ground_station.phase1.assign.DISTRIBUTORS "
                        "(default lsap)")
    p.add_argument("--training", choices=TRAINING_MODES, default="wait",
                   help="the hosts' SwarmConfig.training: wait (time stops while the station trains) or overlap "
                        "(the next episode flies on; agents swap versions when announced) (default wait)")
    p.add_argument("--assignments", choices=ASSIGNMENT_MODES, default="at_report",
                   help="the hosts' SwarmConfig.assignments: at_report (a round's plan flown from the report instant) or "
                        "next_decision (from the decision after it, as the edge agent flies it) (default at_report)")
    p.add_argument("--station", choices=("thread", "process"), default="thread",
                   help="where the station runs: a thread of the run's process (one interpreter, one GIL for station, "
                        "trainer and hosts) or a process of its own, as `firefleet ground` is deployed (default thread)")
    p.add_argument("--train-process", action="store_true",
                   help="the station's train_process: its training worker in a process of its own (phase2.worker_process)")
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--episode-s", type=float, default=150.0)
    p.add_argument("--grid-cells", type=int, default=1024, help="fire grid side in 30 m cells (default 1024)")
    p.add_argument("--fire-units", type=float, default=1.0, help="initial burning area, km^2 (default 1, the demo's)")
    p.add_argument("--hotspots", type=int, default=10, help="hotspots in the initial fire (default 10)")
    p.add_argument("--update-max-transitions", type=int, default=None,
                   help="the station's per-update transition cap (default StationConfig's, 50 000)")
    p.add_argument("--update-max-seconds", type=float, default=None,
                   help="the station's per-update gradient-step time cap (default StationConfig's, 20 s)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--soak", action="store_true", help="one long run: --agents (default 3000) for --soak-sim-s")
    p.add_argument("--soak-sim-s", type=float, default=3600.0)
    p.add_argument("--bank", type=Path, default=None,
                   help="policy bank directory to reuse (default: a fresh one per agent count in a temporary directory)")
    p.add_argument("--timeout-s", type=float, default=3600.0, help="wall limit per run")
    p.add_argument("--out", type=Path, default=None, help="default benchmarks/results/swarm.json (swarm_soak.json)")
    p.add_argument("--one", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.one:
        print(json.dumps(run_one(RunSpec(**json.loads(a.one)), a.soak)), flush=True)
        return
    from ground_station.phase1.assign import DISTRIBUTORS
    from shared import limits
    from shared.cliutil import fail

    if not 1 <= a.hosts <= limits.MAX_WORLD_HOSTS:
        raise SystemExit(fail("bench_swarm", f"--hosts must be 1..{limits.MAX_WORLD_HOSTS}, got {a.hosts}"))
    if a.distributor not in DISTRIBUTORS:
        raise SystemExit(fail("bench_swarm", f"--distributor must be one of {sorted(DISTRIBUTORS)}, got {a.distributor!r}"))
    if a.quick:
        a.agents, a.episode_s, a.grid_cells, a.iterations = QUICK_AGENTS, QUICK_EPISODE_S, QUICK_GRID, 2
    if a.soak:
        if a.agents == [300, 1000, 3000]:
            a.agents = [3000]
        a.iterations = max(1, math.ceil(a.soak_sim_s / a.episode_s))
    if min(a.agents) < a.hosts:
        raise SystemExit(fail("bench_swarm", f"--agents: every count must be >= --hosts ({a.hosts}), got {min(a.agents)}"))
    out_path = a.out or ROOT / "benchmarks" / "results" / ("swarm_soak.json" if a.soak else "swarm.json")
    runs = []
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench-swarm-") as tmp:
        for n in a.agents:
            bank = str(a.bank) if a.bank else str(Path(tmp) / f"bank{n}")
            r = child(RunSpec(n, a.iterations, a.episode_s, a.grid_cells, a.fire_units, a.hotspots, a.seed, a.hosts, bank,
                              a.update_max_transitions, a.update_max_seconds, a.distributor, a.training,
                              a.assignments, a.station, a.train_process), a.soak, a.timeout_s)
            print(summary_line(r), flush=True)
            runs.append(r)
    scaling = None
    if len(runs) >= 2:
        lo, hi = runs[0], runs[-1]
        # cost per simulated second grows as N^k between the smallest and the largest fleet
        k = math.log(hi["wall_s_per_sim_s_ms"] / lo["wall_s_per_sim_s_ms"]) / math.log(hi["agents"] / lo["agents"])
        scaling = {"from": lo["agents"], "to": hi["agents"], "exponent": round(k, 2)}
        print(f"cost per simulated second ~ N^{k:.2f} from {lo['agents']} to {hi['agents']} agents", flush=True)
    out = {"machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                       "load_avg_end": os.getloadavg()},
           "command": " ".join(sys.argv), "wall_s": round(time.monotonic() - t0, 1), "scaling": scaling, "runs": runs}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(out, indent=2))
    print(f"written to {out_path}", file=sys.stderr)


if __name__ == "__main__":
    main()
