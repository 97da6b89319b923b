"""Who flies the latest policy after a training, three ways: `bench_swarm.run_one` (two hosts) with
each host's reports checked against the bank's served versions as they are built, and at each of
the benchmark's share queries the status it read beside the station's fleet read at that moment
(with the agents whose report is behind). `--publish-delay-s` sleeps before every status publish,
a stand-in for a loaded station thread (the race that gave the "50 %" on the two-pass planner).
`--query first` reads the share as the benchmark did before (`firefleet.demo._query_status`: the
first status of the round); it also runs in a checkout whose bench_swarm predates
`status_after_plans` (copy this file there), e.g. `bench2`'s 3e9f1b1, where the two-pass planner
shows the race.

    python benchmarks/probe_latest_share.py [--agents 600] [--episode-s 75] [--grid-cells 512]
                                            [--publish-delay-s 0.0] [--query after-plans|first]

A probe, not a benchmark (docs/benchmarks.md, "Two hosts", latest-policy share): it patches the
host's round, the station's publish and the benchmark's status query in this process only.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bench_swarm as bs  # noqa: E402
import firefleet.demo as demo  # noqa: E402
import ground_station.station as gs  # noqa: E402
import sim.swarm as sw  # noqa: E402

T0 = time.monotonic()


def say(*a) -> None:
    print(f"[{time.monotonic() - T0:7.2f} {threading.current_thread().name}]", *a, flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", type=int, default=600)
    p.add_argument("--episode-s", type=float, default=75.0)
    p.add_argument("--grid-cells", type=int, default=512)
    p.add_argument("--publish-delay-s", type=float, default=0.0)
    p.add_argument("--query", choices=("after-plans", "first"), default="after-plans")
    a = p.parse_args()
    station: dict = {}
    init, publish, report_round = gs.Station.__init__, gs.Station.publish_status, sw.SwarmHost._report_round
    first, after_plans = demo._query_status, getattr(bs, "status_after_plans", None)
    if a.query == "after-plans" and after_plans is None:
        raise SystemExit("probe_latest_share: this bench_swarm has no status_after_plans; use --query first")

    def query(t, station_id, round_s, rounds_planned, timeout_s):
        if a.query == "first":
            return first(t, station_id, round_s, timeout_s)
        return after_plans(t, station_id, round_s, rounds_planned, timeout_s)

    def on_init(self, *args, **kw):
        init(self, *args, **kw)
        station["s"] = self

    def delayed_publish(self):
        time.sleep(a.publish_delay_s)
        publish(self)

    def line(r) -> str:
        return f"{r.group.key}/{r.activity_type.key}"

    def checked_round(self, now_s, result):
        served = station["s"].bank.served_versions()
        reps = [r for r in self.runtime.reports(now_s) if r.activity_type is not None]
        on = sum(1 for r in reps if r.policy_version == served.get(line(r), -1))
        say(f"{self.cfg.id_prefix} round {now_s:.0f}: reports built on the served version {on}/{len(reps)}")
        report_round(self, now_s, result)

    def checked_query(t, station_id, round_s, rounds_planned=0, timeout_s=10.0):
        st = query(t, station_id, round_s, rounds_planned, timeout_s)
        s = station["s"]
        served = s.bank.served_versions()
        behind = [(r.agent_id, line(r), r.policy_version, served.get(line(r))) for r in list(s.fleet.values())
                  if r.activity_type is not None and r.policy_version != served.get(line(r), -1)]
        say(f"query at {round_s:.0f}: status says {st.agents_on_latest_policy} on latest; the fleet now "
            f"{len([r for r in s.fleet.values() if r.activity_type is not None]) - len(behind)}; behind {behind[:8]}")
        return st

    gs.Station.__init__ = on_init  # type: ignore[method-assign]
    gs.Station.publish_status = delayed_publish  # type: ignore[method-assign]
    sw.SwarmHost._report_round = checked_round  # type: ignore[method-assign]
    bs.status_after_plans = checked_query  # this branch's run_one
    demo._query_status = lambda t, sid, round_s, timeout_s: checked_query(t, sid, round_s, 0, timeout_s)  # an older one's
    with tempfile.TemporaryDirectory(prefix="probe-share-") as tmp:
        out = bs.run_one(bs.RunSpec(a.agents, 2, a.episode_s, a.grid_cells, 10.0, 30, 1, 2, str(Path(tmp) / "bank")), False)
    print(json.dumps(out["on_latest_after_training"]))


if __name__ == "__main__":
    main()
