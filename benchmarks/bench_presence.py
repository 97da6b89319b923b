"""Presence benchmark (issue 10): the cost of one Zenoh put against the number of agents a host
session carries, presence per host (one liveliness token per process, what `AgentLink`
declares now) against presence per agent (one token per agent, what it declared before).

    python benchmarks/bench_presence.py [--new 0,300,3000,10000] [--old 0,300,3000] [--puts 2000]
                                        [--out benchmarks/results/presence.json]

Two peer sessions on tcp/127.0.0.1 in this process: a "station" that listens, subscribes to
every report and watches host (and, for the old way, agent) tokens, and a "host" that connects.
New way: a real `AgentLink` over an `AgentRuntime` of N simulated agents (its one host token and
its subscriptions). Old way: N agent tokens `agent/{id}/alive` declared on a bare host session
(the link no longer declares them). Each case puts `--puts` reports of ~600 bytes round-robin
over the N agents' report keys (after 200 warm-up puts) and times each `put` call; the figures
are the median and p90 in microseconds, and the reports the station received.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from edge_agent.link import AgentLink  # noqa: E402
from edge_agent.policy.store import PolicyStore  # noqa: E402
from edge_agent.runtime import AgentRuntime  # noqa: E402
from edge_agent.sensors import NullEnvironmentSensor, NullFireSensor  # noqa: E402
from edge_agent.vehicle.simulated import SimulatedVehicleArray  # noqa: E402
from shared import keys  # noqa: E402
from shared.groups import fleet_groups  # noqa: E402
from shared.ids import swarm_agent_id  # noqa: E402
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port  # noqa: E402

PAYLOAD = bytes(600)
WARMUP = 200
PREFIX = "bp"


def _ids(n: int) -> list[str]:
    return [swarm_agent_id(PREFIX, i) for i in range(n)]


def _new_way(host: ZenohTransport, n: int) -> AgentLink | None:
    """A real link for N agents: presence as shipped (one token, `keys.host_alive`)."""
    if n == 0:
        return None
    groups = fleet_groups(n)
    vehicles = SimulatedVehicleArray.from_groups(groups, np.zeros((n, 2)))
    store = PolicyStore()
    rt = AgentRuntime(_ids(n), groups, vehicles, NullFireSensor(), NullEnvironmentSensor(), store,
                      np.random.default_rng(0))
    return AgentLink(host, rt, store, id_prefix=PREFIX)


def _old_way(host: ZenohTransport, n: int) -> None:
    """What the link declared before issue 10: one token per agent."""
    for aid in _ids(n):
        host.declare_alive(f"{keys.ROOT}/agent/{aid}/alive")


def measure(way: str, n: int, puts: int) -> dict:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    received = [0]
    lock = threading.Lock()

    def count(key: str, payload: bytes) -> None:
        with lock:
            received[0] += 1

    with ZenohTransport(TransportConfig(listen=[ep])) as station, ZenohTransport(TransportConfig(connect=[ep])) as host:
        station.subscribe(keys.ALL_REPORTS, count)
        tokens: list[int] = [0]
        station.watch_alive(keys.ALL_HOSTS_ALIVE, lambda k, a: tokens.__setitem__(0, tokens[0] + (1 if a else -1)))
        station.watch_alive(f"{keys.ROOT}/agent/*/alive", lambda k, a: tokens.__setitem__(0, tokens[0] + (1 if a else -1)))
        t0 = time.perf_counter()
        if way == "new":
            _new_way(host, n)
        else:
            _old_way(host, n)
        want = (1 if n else 0) if way == "new" else n
        deadline = time.monotonic() + 120
        while tokens[0] < want and time.monotonic() < deadline:  # the station holds them all
            time.sleep(0.01)
        setup_s = time.perf_counter() - t0
        report_keys = [keys.agent_report(a) for a in _ids(max(n, 1))]
        qos = keys.QOS_REPORT
        for i in range(WARMUP):
            host.put(report_keys[i % len(report_keys)], PAYLOAD, qos)
        lat: list[float] = []
        for i in range(puts):
            k = report_keys[i % len(report_keys)]
            s = time.perf_counter_ns()
            host.put(k, PAYLOAD, qos)
            lat.append((time.perf_counter_ns() - s) / 1000.0)
        deadline = time.monotonic() + 30
        while received[0] < WARMUP + puts and time.monotonic() < deadline:
            time.sleep(0.01)
        lat.sort()
        return {"way": way, "agents": n, "tokens_seen_by_station": tokens[0], "puts": puts,
                "put_us_median": round(statistics.median(lat), 1), "put_us_p90": round(lat[int(0.9 * (len(lat) - 1))], 1),
                "received": received[0] - WARMUP, "setup_s": round(setup_s, 2)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--new", default="0,300,3000,10000", help="agent counts, presence per host (comma separated)")
    p.add_argument("--old", default="0,300,3000", help="agent counts, presence per agent ('' for none)")
    p.add_argument("--puts", type=int, default=2000)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "presence.json")
    a = p.parse_args()
    cases = [("new", int(n)) for n in a.new.split(",") if n] + [("old", int(n)) for n in a.old.split(",") if n]
    rows = []
    print(f"{'way':4} {'agents':>7} {'tokens':>7} {'put µs p50':>11} {'p90':>8} {'received':>9} {'setup s':>8}")
    for way, n in cases:
        r = measure(way, n, a.puts)
        rows.append(r)
        print(f"{way:4} {n:7d} {r['tokens_seen_by_station']:7d} {r['put_us_median']:11.1f} {r['put_us_p90']:8.1f} "
              f"{r['received']:9d} {r['setup_s']:8.2f}", flush=True)
    import zenoh

    result = {"machine": f"{platform.machine()}, {len(__import__('os').sched_getaffinity(0))} cores",
              "python": platform.python_version(), "zenoh": getattr(zenoh, "__version__", "?"),
              "payload_bytes": len(PAYLOAD), "cases": rows}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"written to {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
