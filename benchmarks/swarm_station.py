"""The station side of a `bench_swarm.py` run, on a thread of the benchmark's process or in a
process of its own (the shape `firefleet ground` + `firefleet swarm` is deployed in), with the
same figures either way.

In-process (`LocalStation`) the station shares the host's interpreter and so its GIL: the
benchmark then measures one process doing both jobs. `StationProcess` runs the identical
`Station` in a spawned process (Zenoh's Rust threads do not survive a fork) and hands the
figures back through a pipe when the run ends; while it runs, two shared counters (plans made,
episodes queued for training) stand in for reading the station's attributes.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import resource
import threading
import time
from typing import Any

LIVE_PERIOD_S = 0.01
"""How often the station process copies its live counters into shared memory."""


def cpu_s_since(ru0: tuple) -> float:
    """CPU seconds of this process and its ended children (a training process, once joined) since `ru0`."""
    return sum(_cpu(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)) - sum(ru0)


def cpu_mark() -> tuple[float, float]:
    return (_cpu(resource.RUSAGE_SELF), _cpu(resource.RUSAGE_CHILDREN))


def _cpu(who) -> float:
    ru = resource.getrusage(who)
    return ru.ru_utime + ru.ru_stime


def station_figures(station, transport, c0: tuple[int, int], ru0, cycle_max_ms: float) -> dict[str, Any]:
    """What a run's summary needs from the station, counted from the run's start (`c0`, `ru0`:
    `cpu_mark()`); call it after the station stopped (its training process then counts)."""
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    boxes = (("station/reports", station.reports_in), ("station/report_batches", station.report_batches_in),
             ("station/trajectories", station.traj_in), ("station/statuses", station.status_in),
             ("station/status_batches", station.status_batches_in))
    return {
        "puts": transport.counters.puts - c0[0], "received": transport.counters.received - c0[1],
        "assignments_sent": station.stats.assignments_sent,
        "planning_passes": station.planner.counters.planning_passes,
        "rounds_planned": station.planner.counters.rounds_planned,
        "late_reports": station.planner.counters.late_reports,
        "episodes_trained": len(station.stats.episodes_trained), "updates": len(station.stats.updates),
        "cycle_ms": {k: {m: round(v, 2) if isinstance(v, float) else v for m, v in d.items()}
                     for k, d in station.cycles.summary().items()},
        "status_cycle_max_ms": round(cycle_max_ms, 1),
        "drops": station.drops.snapshot(),
        "inboxes": {name: {"received": box.received, "dropped": box.dropped, "high_water": box.high_water,
                           "high_water_mb": round(box.high_water_bytes / 2**20, 2), "max_messages": box.max_messages}
                    for name, box in boxes},
        "cpu_s": cpu_s_since(ru0),
        "peak_rss_mb": ru1.ru_maxrss / 1024.0,
        "children_peak_rss_mb": (resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0) or None,
    }


def _watch_status(station) -> dict[str, float]:
    """Wrap `station.status` to keep the largest `cycle_max_ms` any status carried."""
    seen = {"v": 0.0}
    status = station.status

    def watched():
        st = status()
        seen["v"] = max(seen["v"], st.cycle_max_ms)
        return st

    station.status = watched  # type: ignore[method-assign]
    return seen


class LocalStation:
    """The station on a thread of this process."""

    where = "thread"

    def __init__(self, scfg, transport_cfg, signer) -> None:
        from ground_station.station import Station
        from shared.clock import WallClock
        from shared.transport import ZenohTransport

        self.t = ZenohTransport(transport_cfg).open()
        self.station = Station(scfg, self.t, WallClock(), signer=signer)
        self._stop = threading.Event()
        self._loop = threading.Thread(target=self.station.run, args=(self._stop,), name="station", daemon=True)
        self._loop.start()
        self._cycle_max = _watch_status(self.station)

    def begin(self) -> None:
        """The measured run starts now."""
        self.station.cycles.reset()
        self._c0 = (self.t.counters.puts, self.t.counters.received)
        self._ru0 = cpu_mark()

    def rounds_planned(self) -> int:
        return self.station.planner.counters.rounds_planned

    def train_depth(self) -> int:
        return len(self.station.trainer.in_flight)

    def fresh_reports(self, round_s: float) -> int | None:
        """How many of the station's latest reports per agent are of the round at `round_s`."""
        return sum(1 for r in list(self.station.fleet.values()) if abs(r.sent_s - round_s) < 1e-6)

    def finish(self) -> dict[str, Any]:
        """Stop the station; its figures. CPU and RSS are this whole process's (host included)."""
        self._stop.set()
        self._loop.join(30)
        out = station_figures(self.station, self.t, self._c0, self._ru0, self._cycle_max["v"])
        out["cpu_s"] = None  # counted once, by the caller, for the shared process
        out["peak_rss_mb"] = None
        out["children_peak_rss_mb"] = None
        return out

    def close(self) -> None:
        self.t.close()


def _station_main(conn, scfg, transport_cfg, key_path: str, live) -> None:
    """The station process: run the station until told to stop, then send its figures."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from ground_station.station import Station
    from shared.clock import WallClock
    from shared.signing import StationSigner
    from shared.transport import ZenohTransport

    t = ZenohTransport(transport_cfg).open()
    try:
        station = Station(scfg, t, WallClock(), signer=StationSigner.from_file(key_path))
        stop, done = threading.Event(), threading.Event()
        loop = threading.Thread(target=station.run, args=(stop,), name="station", daemon=True)
        loop.start()
        cycle_max = _watch_status(station)

        def copy_live() -> None:
            while not done.wait(LIVE_PERIOD_S):
                live[0] = station.planner.counters.rounds_planned
                live[1] = len(station.trainer.in_flight)

        threading.Thread(target=copy_live, name="live", daemon=True).start()
        conn.send("started")
        assert conn.recv() == "begin"
        station.cycles.reset()
        c0 = (t.counters.puts, t.counters.received)
        ru0 = cpu_mark()
        assert conn.recv() == "finish"
        stop.set()
        loop.join(30)
        done.set()
        conn.send(station_figures(station, t, c0, ru0, cycle_max["v"]))
    except BaseException as e:  # the parent raises it
        conn.send(RuntimeError(f"station process: {type(e).__name__}: {e}"))
        raise
    finally:
        t.close()


class StationProcess:
    """The same station in a spawned process of its own."""

    where = "process"

    def __init__(self, scfg, transport_cfg, signer, key_dir: str, start_timeout_s: float = 120.0) -> None:
        priv, _ = signer.write(key_dir)
        ctx = mp.get_context("spawn")
        self._live = ctx.Array("q", 2, lock=False)  # rounds planned, episodes queued for training
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_station_main, args=(child, scfg, transport_cfg, str(priv), self._live),
                                 name="bench-station")  # not daemonic: it may start a training process
        self._proc.start()
        if not self._conn.poll(start_timeout_s):
            raise RuntimeError(f"the station process did not start within {start_timeout_s:.0f} s")
        self._expect("started")

    def _expect(self, what: str):
        got = self._conn.recv()
        if isinstance(got, BaseException):
            raise got
        if what and got != what:
            raise RuntimeError(f"station process: expected {what!r}, got {got!r}")
        return got

    def begin(self) -> None:
        self._conn.send("begin")

    def rounds_planned(self) -> int:
        return int(self._live[0])

    def train_depth(self) -> int:
        return int(self._live[1])

    def fresh_reports(self, round_s: float) -> int | None:
        return None  # the station's fleet is in the other process

    def finish(self, timeout_s: float = 60.0) -> dict[str, Any]:
        self._conn.send("finish")
        deadline = time.monotonic() + timeout_s
        if not self._conn.poll(max(0.0, deadline - time.monotonic())):
            self._proc.kill()
            raise RuntimeError(f"the station process sent no figures within {timeout_s:.0f} s")
        return self._expect("")

    def close(self) -> None:
        self._proc.join(30)
        if self._proc.is_alive():
            self._proc.kill()
