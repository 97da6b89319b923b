"""One fire, many hosts (issue 10 item 4): a run split over several swarm hosts sharing the world's
fire through a router, against the same agents on one host, each as real processes.

    python benchmarks/bench_multi_host.py [--agents-per-host 150] [--hosts 2] [--episode-s 150]
                                          [--iterations 1] [--grid-cells 200] [--seed 1]
                                          [--fire-units 1] [--hotspots 10] [--training wait] [--assignments at_report]
                                          [--configs one_host multi_host] [--station-set KEY=VALUE ...]
                                          [--out benchmarks/results/multi_host.json]

What runs, each a `python -m firefleet` subprocess on 127.0.0.1: `firefleet router`; a bank is
seeded once by a first `firefleet ground`; then for each configuration a fresh `firefleet ground`
(client of the router, `plan_period_s = 0.1` as in the demo) on its own copy of that bank, and
- one host: `firefleet swarm --agents H*N` (its own fire);
- multi-host: `firefleet sim world --hosts H` and H × `firefleet swarm --world --agents N`.
Wall time is from the swarm processes' start to the last one's exit (connecting, flying, waiting
for the plans and for training included); `host_run_wall_s` is each host's own `SwarmHost.run`
(from connecting to the station to the end, so without process start and imports). Per run: wall s, simulated s per wall s, agent decisions
per wall s (agents × simulated s / 5 s decision period / wall), late rounds, assignments received,
the station's planning passes and host rounds planned, and for the world its digest rounds and
divergences; sampled beside the run every 0.5 s (`_Watch`): each process's peak RSS (Linux
`VmHWM`; `NAME/children`: the sum of its children's, e.g. the station's training process) and its
RSS growth from the first training's end to its last sample (`rss_growth`: `growth_pct`) and of its floor, the lowest
RSS between successive trainings (`floors_mb`, `floor_growth_pct`: `benchmarks/rss_floor.py`; the soak's figures with
`--iterations 12 --episode-s 300`; `NAME/anon`: the same of RssAnon, without shared libraries' code), and what
each process logged right after each episode's heap release (`rss_at_release`, `shared.heap`), the station's largest loop step (`cycle_max_ms` of its statuses) and, after each
training, the share of the fleet that flies the latest versions two plans later (the station's
`agents_on_latest_policy` over its `known_agents`). Prints and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rss_floor import at_release, floor_growth_pct, floors  # noqa: E402 -- beside this script

DECISION_PERIOD_S = 5.0


def _spawn(args: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "firefleet", *args], stdout=subprocess.PIPE,
                            stderr=log.open("w"), text=True, env=env, cwd=ROOT)


def _status(ep: str, until=lambda st: True, timeout_s: float = 30.0):
    """The station's status (queried through the router) once `until(status)` holds."""
    from shared import codec, keys
    from shared.messages import StationStatus
    from shared.transport import TransportConfig, ZenohTransport

    deadline = time.monotonic() + timeout_s
    with ZenohTransport(TransportConfig(mode="client", connect=[ep])) as t:
        while time.monotonic() < deadline:
            for _, payload in t.get(keys.station_status("gs1"), timeout_s=2.0):
                st = codec.decode_ingress(payload, StationStatus)
                if until(st):
                    return st
            time.sleep(0.5)
    raise TimeoutError(f"the station's status did not come within {timeout_s:.0f} s")


def _wait_seeded(ep: str, timeout_s: float) -> None:
    """Until the station's status lists every policy line (its seeding is done)."""
    _status(ep, lambda st: len(st.policy_versions) >= 6, timeout_s)


def _passes(ep: str, before) -> dict:
    st = _status(ep)
    return {"planning_passes": st.planning_passes - before.planning_passes,
            "rounds_planned": st.rounds_planned - before.rounds_planned}


def _finish(procs: list[tuple[str, subprocess.Popen]], timeout_s: float) -> dict[str, dict]:
    out = {}
    for name, p in procs:
        stdout, _ = p.communicate(timeout=timeout_s)
        if p.returncode != 0:
            raise RuntimeError(f"{name} exited {p.returncode} (see its log)")
        out[name] = json.loads(stdout[stdout.index("{"):])
    return out


def _station(tmp: Path, name: str, bank: Path, ep: str, grid_cells: int, extra: list[str] | None = None) -> subprocess.Popen:
    from shared.transport import free_tcp_port

    toml = tmp / f"{name}.toml"
    toml.write_text(f'bank_dir = "{bank}"\nplan_period_s = 0.1\nmap_size_m = {grid_cells * 30.0}\n' + "".join(f"{x}\n" for x in extra or []))
    return _spawn(["ground", "--config", str(toml), "--listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--connect", ep,
                   "--log-level", "INFO"], tmp / f"{name}.log")


def _status_mb(pid: int, field: str) -> float | None:
    """A size from /proc/PID/status (`VmHWM`: the peak resident set so far, `VmRSS`: now), MiB;
    None once the process is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _peak_rss_mb(pid: int) -> float | None:
    return _status_mb(pid, "VmHWM")


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _children_mb(pid: int, field: str) -> float | None:
    """The sum over the process's children (the station's training process with
    `train_process = true`; for peaks an upper bound of their joint peak); None without children."""
    sizes = [mb for mb in (_status_mb(k, field) for k in _children(pid)) if mb is not None]
    return sum(sizes) if sizes else None


class _Watch(threading.Thread):
    """Beside a run, every `period_s`: each process's peak RSS, and the station's status (queried
    through the router): its largest loop step (`cycle_max_ms`) and, after each training, the share
    of the fleet on the latest versions at the first status two plans later (the hosts' next round
    reports what they fly once they hold the new versions, and that round is then planned), or
    for a training at the very end (one last round follows it) at the last status (`at_end`)."""

    def __init__(self, ep: str, pids: dict[str, int], period_s: float = 0.5) -> None:
        super().__init__(daemon=True)
        self.ep, self.pids, self.period_s = ep, dict(pids), period_s
        self.peak_rss_mb: dict[str, float] = {}
        self.rss_mb: dict[str, list[tuple[float, float]]] = {}
        """Per process (and NAME/children; NAME/anon, NAME/children/anon: the anonymous part):
        (seconds since the watch began, resident MiB) samples."""
        self.first_trained_s: float | None = None
        """When a status first listed a trained episode: RSS growth is counted from there."""
        self.trained_at: list[float] = []
        """When a status first listed each further trained episode: the floors' intervals."""
        self.t0 = time.monotonic()
        self.cycle_max_ms = 0.0
        self.on_latest: list[dict] = []
        self._stop_ev = threading.Event()

    def add(self, name: str, pid: int) -> None:
        self.pids[name] = pid

    def _rss(self) -> None:
        now = round(time.monotonic() - self.t0, 2)
        for name, pid in list(self.pids.items()):
            # RssAnon apart: VmRSS also counts the shared libraries' code as it is first run
            # (libtorch is ~0.5 GB of it), pages that are neither allocated nor leaked.
            for key, peak, cur in ((name, _peak_rss_mb(pid), _status_mb(pid, "VmRSS")),
                                   (f"{name}/anon", None, _status_mb(pid, "RssAnon")),
                                   (f"{name}/children", _children_mb(pid, "VmHWM"), _children_mb(pid, "VmRSS")),
                                   (f"{name}/children/anon", None, _children_mb(pid, "RssAnon"))):
                if peak is not None:
                    self.peak_rss_mb[key] = round(max(peak, self.peak_rss_mb.get(key, 0.0)), 1)
                if cur is not None:
                    self.rss_mb.setdefault(key, []).append((now, round(cur, 1)))

    def growth(self) -> dict[str, dict]:
        """Per process: resident MiB at the first training's end and at its last sample, and the
        growth between them in % (the soak's figure, issue 10 item 7)."""
        out = {}
        for key, samples in self.rss_mb.items():
            after = [(t, mb) for t, mb in samples if self.first_trained_s is not None and t >= self.first_trained_s]
            if len(after) >= 2:
                first, last = after[0][1], after[-1][1]
                out[key] = {"from_mb": first, "to_mb": last, "growth_pct": round(100 * (last - first) / first, 2),
                            "floors_mb": floors(after, self.trained_at),
                            "floor_growth_pct": floor_growth_pct(after, self.trained_at)}
        return out

    def run(self) -> None:
        from shared import codec, keys
        from shared.messages import StationStatus
        from shared.transport import TransportConfig, ZenohTransport

        trained: set[int] | None = None
        waiting: list[tuple[int, int]] = []  # (episode, the plans made when its training was seen)
        def share(e: int, st: StationStatus, at_end: bool) -> dict:
            return {"episode": e, "on_latest": st.agents_on_latest_policy, "known": st.known_agents,
                    "share": round(st.agents_on_latest_policy / max(1, st.known_agents), 4), "at_end": at_end}

        last: StationStatus | None = None
        with ZenohTransport(TransportConfig(mode="client", connect=[self.ep])) as t:
            stopping = False
            while not stopping:
                stopping = self._stop_ev.wait(self.period_s)  # one more status after the stop
                self._rss()
                for _, payload in t.get(keys.station_status("gs1"), timeout_s=1.0):
                    st = last = codec.decode_ingress(payload, StationStatus)
                    self.cycle_max_ms = max(self.cycle_max_ms, st.cycle_max_ms)
                    now = set(st.episodes_trained)
                    if now and self.first_trained_s is None:
                        self.first_trained_s = time.monotonic() - self.t0
                    if now - (trained or set()):
                        self.trained_at.append(time.monotonic() - self.t0)
                    if trained is not None:
                        waiting += [(e, st.rounds_planned) for e in sorted(now - trained)]
                    trained = now
                    for e, r in [w for w in waiting if st.rounds_planned >= w[1] + 2]:
                        waiting.remove((e, r))
                        self.on_latest.append(share(e, st, False))
            # a training at the run's end is followed by one last round only: its status then
            self.on_latest += [share(e, last, True) for e, _ in waiting if last is not None]

    def stop(self) -> dict:
        self._stop_ev.set()
        self.join(10)
        self._rss()
        return {"peak_rss_mb": self.peak_rss_mb, "rss_growth": self.growth(),
                "first_trained_s": self.first_trained_s and round(self.first_trained_s, 2),
                "rss_samples": {k: v[:: max(1, len(v) // 100)] for k, v in self.rss_mb.items()},
                "station_cycle_max_ms": round(self.cycle_max_ms, 1), "on_latest_after_training": self.on_latest}


def _stop(*procs: subprocess.Popen) -> None:
    for p in procs:
        p.terminate()
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()


def run(args: argparse.Namespace, tmp: Path) -> dict:
    """Both configurations, each with a fresh station on its own copy of one seeded bank (a
    station that has just served one run plans the next one differently: see docs/benchmarks.md)."""
    import shutil

    from shared.transport import free_tcp_port

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    seeded = tmp / "bank-seeded"
    subprocess.run([sys.executable, "-m", "firefleet", "ground", "keygen", "--out", str(seeded / "keys")], check=True,
                   cwd=ROOT, capture_output=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    router = _spawn(["router", "--listen", ep], tmp / "router.log")
    deadline = time.monotonic() + 60.0
    while "router listening" not in (tmp / "router.log").read_text():
        if time.monotonic() > deadline or router.poll() is not None:
            raise RuntimeError("the router did not start: " + (tmp / "router.log").read_text()[-500:])
        time.sleep(0.1)
    scen = ["--seed", str(args.seed), "--grid-cells", str(args.grid_cells), "--iterations", str(args.iterations),
            "--episode-s", str(args.episode_s), "--fire-units", str(args.fire_units), "--hotspots", str(args.hotspots)]
    n, h = args.agents_per_host, args.hosts
    sim_s = args.episode_s * args.iterations
    result: dict = {}
    try:
        st = _station(tmp, "station-seed", seeded, ep, args.grid_cells)
        try:
            _wait_seeded(ep, 600.0)
        finally:
            _stop(st)
        for config in args.configs:
            bank = tmp / f"bank-{config}"
            shutil.copytree(seeded, bank)
            pub = str(bank / "keys" / "station.pub")
            swarm_common = ["--connect", ep, "--station-public-key", pub, "--station-timeout-s", "120",
                            "--training", args.training,
                            "--assignments", args.assignments]
            st = _station(tmp, f"station-{config}", bank, ep, args.grid_cells, args.station_set)
            try:
                before = _status(ep, lambda s: len(s.policy_versions) >= 6, 120.0)
                watch = _Watch(ep, {"station": st.pid})
                watch.start()
                t0 = time.monotonic()
                if config == "multi_host":
                    world = _spawn(["sim", "world", "--connect", ep, "--hosts", str(h), *scen], tmp / "world.log")
                    watch.add("world", world.pid)
                    hosts = [(f"host{i}", _spawn(["swarm", "--world", "--prefix", f"h{chr(97 + i)}", "--agents", str(n),
                                                  *swarm_common], tmp / f"host{i}.log")) for i in range(h)]
                    for name, p in hosts:
                        watch.add(name, p.pid)
                    got = _finish(hosts, 3600.0)
                    wall = time.monotonic() - t0
                    w = _finish([("world", world)], 120.0)["world"]
                    extra = {"hosts": h, "agents_per_host": n,
                             "world": {k: w[k] for k in ("steps", "digest_rounds", "divergences", "gone", "water_l",
                                                         "wall_seconds")}}
                else:
                    single = _spawn(["swarm", "--prefix", "s1", "--agents", str(n * h), *swarm_common, *scen],
                                    tmp / "single.log")
                    watch.add("single", single.pid)
                    got = _finish([("single", single)], 3600.0)
                    wall = time.monotonic() - t0
                    extra = {"hosts": 1}
                late_policies = sum(r.get("late_policies", 0) for r in got.values())
                result[config] = {
                    **extra, "agents": n * h, "wall_s": wall, "sim_s_per_wall_s": sim_s / wall,
                    "agent_decisions_per_s": n * h * sim_s / DECISION_PERIOD_S / wall,
                    "host_run_wall_s": [r["wall_seconds"] for r in got.values()],
                    "transitions": sum(r["transitions"] for r in got.values()),
                    "water_used_l": sum(r["water_used_l"] for r in got.values()),
                    "late_rounds": sum(r["late_rounds"] for r in got.values()),
                    "late_trainings": sum(r["late_trainings"] for r in got.values()),
                    "late_policies": late_policies,
                    "assignments_received": sum(r["assignments_received"] for r in got.values()),
                    **_passes(ep, before),
                    **watch.stop(),
                }
            finally:
                _stop(st)
            # each process's own figure after every episode's heap release (shared.heap)
            logs = [tmp / f"station-{config}.log", *sorted(tmp.glob("host*.log")), tmp / "single.log"]
            result[config]["rss_at_release"] = {who: v for log_path in logs if log_path.exists()
                                                for who, v in at_release(log_path.read_text(errors="replace")).items()}
    finally:
        _stop(router)
    return result


def main() -> int:
    from sim.swarm import ASSIGNMENT_MODES, TRAINING_MODES  # the one list of modes
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents-per-host", type=int, default=150)
    ap.add_argument("--hosts", type=int, default=2)
    ap.add_argument("--episode-s", type=float, default=150.0)
    ap.add_argument("--iterations", type=int, default=1)
    ap.add_argument("--grid-cells", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--fire-units", type=float, default=1.0, help="initial burning area, km^2 (default 1)")
    ap.add_argument("--hotspots", type=int, default=10)
    ap.add_argument("--training", choices=TRAINING_MODES, default="wait",
                    help="the swarm hosts' --training (sim.swarm: wait for each training, or fly on) (default wait)")
    ap.add_argument("--assignments", choices=ASSIGNMENT_MODES, default="at_report",
                    help="the swarm hosts' --assignments (sim.swarm: a round's plan flown from the report instant or "
                         "from the next decision) (default at_report)")
    ap.add_argument("--configs", nargs="+", choices=("one_host", "multi_host"), default=["one_host", "multi_host"],
                    help="which configurations to run (default both)")
    ap.add_argument("--station-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a TOML line added to the measured stations' config, e.g. update_max_minibatches=16 (repeatable)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "multi_host.json")
    ap.add_argument("--workdir", type=Path, default=None, help="keep the bank and every process's log here")
    args = ap.parse_args()
    if args.workdir is not None:
        args.workdir.mkdir(parents=True, exist_ok=True)
        res = run(args, args.workdir)
    else:
        with tempfile.TemporaryDirectory(prefix="bench-multi-host-") as d:
            res = run(args, Path(d))
    res["machine"] = {"platform": platform.platform(), "cpus": os.cpu_count(), "load_1min": os.getloadavg()[0]}
    res["args"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
