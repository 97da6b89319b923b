"""Ingest benchmark (issue 10 item 2): what the station's loop spends on one report round of N
agents, sent as N single reports or as one batch, and what a plan's assignments cost to sign
and verify, one per agent or one batch.

    python benchmarks/bench_ingest.py [--agents 3000] [--repeats 15] [--map-cells 160]
                                      [--out benchmarks/results/ingest.json] [--quick]

The reports are what a swarm host sends (`SensorReport` with an 11 x 11 uint8 fire patch on the
map's cell size, ~600 bytes each, one `sent_s`), on a `--map-cells`² fused map of 30 m cells
(160: the demo's 4.8 km). Figures are medians over `--repeats` runs of a fresh map each time,
in milliseconds (the map is made before each timed run):

- `singles_old`: the loop before batching (as in commit c9ec01f): `decode_ingress` and
  `FireMap.ingest` per report;
- `singles` / `batch`: `ground_station.ingest.ReportIngest.reports` as the station runs it now
  (decode, checks, fusion of every patch at once, presence and planner bookkeeping), on N
  single payloads or on one `ReportBatch`;
- `batch_decode_fuse`: the ≤ 50 ms target's part of it: `shared.batch.unpack_reports` (one
  decode + per-report checks) and `FireMap.ingest_many` (`*_cpu_ms`: the same in process CPU
  time, what the machine's other load does not inflate);
- `sign_singles` / `sign_batch`, `verify_singles` / `verify_batch`: the station's Ed25519
  signing of N assignments one by one against one `AssignmentBatch`, and an agent host's
  verification of them.
No Zenoh here (the put cost is `bench_presence.py`'s and docs/benchmarks.md's).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import msgspec  # noqa: E402
import numpy as np  # noqa: E402

from ground_station.ingest import ReportIngest  # noqa: E402
from ground_station.phase1.fusion import FireMap  # noqa: E402
from ground_station.phase1.periodic import PeriodicConfig, PeriodicPlanner  # noqa: E402
from ground_station.presence import HostPresence  # noqa: E402
from shared import batch, codec, keys  # noqa: E402
from shared.activities import Activity, ActivityType  # noqa: E402
from shared.clock import ManualClock  # noqa: E402
from shared.groups import Group, fleet_groups  # noqa: E402
from shared.ids import swarm_agent_id  # noqa: E402
from shared.messages import (  # noqa: E402
    Assignment, AssignmentBatch, FirePatch, ReportBatch, SensorReport, header)
from shared.signing import StationSigner, StationTrust  # noqa: E402

CELL_M = 30.0
HOST = "sw1"


def _reports(n: int, map_cells: int, rng: np.random.Generator) -> list[SensorReport]:
    extent = map_cells * CELL_M
    pos = rng.uniform(0.2 * extent, 0.8 * extent, size=(n, 2))
    groups = fleet_groups(n)
    out = []
    for i in range(n):
        aid = swarm_agent_id(HOST, i)
        c0 = np.floor(pos[i] / CELL_M) - 5  # the sensor's patch is aligned to the fire's cells
        img = rng.integers(0, 256, size=(11, 11), dtype=np.uint8) * (rng.random((11, 11)) < 0.2)
        out.append(SensorReport(
            **header(aid, 1, 15.0), agent_id=aid, group=groups[i], east_m=float(pos[i, 0]), north_m=float(pos[i, 1]),
            up_m=30.0, vel_east_mps=1.0, vel_north_mps=0.5, battery_pct=90.0, water_l=10.0, state="transit",
            activity_id="h-40-41", activity_type=ActivityType.FIGHT_HOTSPOT, policy_version=2, wind_speed_mps=3.0,
            wind_from_deg=225.0, temperature_c=30.0, humidity_pct=20.0,
            fire=FirePatch(origin_east_m=float(c0[0] * CELL_M), origin_north_m=float(c0[1] * CELL_M), cell_m=CELL_M,
                           intensity=codec.pack_array(img.astype(np.uint8))),
            host_id=HOST))
    return out


def _ingest(map_cells: int) -> ReportIngest:
    presence = HostPresence(60.0)
    presence.on_token(keys.host_alive(HOST), True)
    planner = PeriodicPlanner(PeriodicConfig(1.0, hold_s=3.0), members=lambda h: set(presence.members.get(h, ())))
    return ReportIngest(FireMap(0.0, 0.0, CELL_M, (map_cells, map_cells)), presence, planner, codec.DropCounter(),
                        ManualClock(0.5))


def _median_ms(fn, repeats: int, setup=None, cpu: list | None = None) -> float:
    """Median wall ms of `fn(setup())`; with `cpu`, the median process CPU ms is appended to it
    (on a loaded machine the wall time also holds the other processes' turns)."""
    times, cpus = [], []
    for _ in range(repeats):
        arg = setup() if setup is not None else None
        t0, c0 = time.perf_counter(), time.process_time()
        fn(arg)
        cpus.append(time.process_time() - c0)
        times.append(time.perf_counter() - t0)
    if cpu is not None:
        cpu.append(1000.0 * statistics.median(cpus))
    return 1000.0 * statistics.median(times)


def run(n: int, repeats: int, map_cells: int) -> dict:
    rng = np.random.default_rng(1)
    reps = _reports(n, map_cells, rng)
    singles = [(keys.agent_report(r.agent_id), codec.encode(r)) for r in reps]
    batch_payload = codec.encode(ReportBatch(**header(HOST, 1, 15.0), host_id=HOST, reports=reps))
    one = [(keys.host_reports(HOST), batch_payload)]

    def old_way(fm: FireMap) -> None:
        for key, payload in singles:
            rep = codec.decode_ingress(payload, SensorReport, sender_in_key=keys.chunk(key, keys.AGENT_ID_CHUNK))
            fm.ingest(rep.fire, rep.sent_s)

    def decode_fuse(fm: FireMap) -> None:
        got = batch.unpack_reports(batch_payload, HOST)
        fm.ingest_many([r.fire for r in got.accepted], [r.sent_s for r in got.accepted])

    fig = {"agents": n, "map_cells": map_cells, "report_bytes": len(singles[0][1]), "batch_bytes": len(batch_payload)}
    fig["singles_old_ms"] = _median_ms(old_way, repeats, lambda: FireMap(0.0, 0.0, CELL_M, (map_cells, map_cells)))
    fig["singles_ms"] = _median_ms(lambda ing: ing.reports(singles, []), repeats, lambda: _ingest(map_cells))
    cpu: list[float] = []
    fig["batch_ms"] = _median_ms(lambda ing: ing.reports([], one), repeats, lambda: _ingest(map_cells), cpu)
    fig["batch_decode_fuse_ms"] = _median_ms(decode_fuse, repeats, lambda: FireMap(0.0, 0.0, CELL_M, (map_cells, map_cells)),
                                             cpu=cpu)
    fig["batch_cpu_ms"], fig["batch_decode_fuse_cpu_ms"] = cpu
    ing = _ingest(map_cells)
    ing.reports([], one)
    assert ing.counters.reports == n and ing.drops.total == 0, ing.drops.snapshot()

    signer = StationSigner.generate()
    trust = StationTrust([signer.public_key])
    act = Activity(id="h-40-41", type=ActivityType.FIGHT_HOTSPOT, target_east_m=1215.0, target_north_m=1245.0,
                   radius_m=45.0, complexity=3.2, min_group=Group.MEDIUM, required_agents=2, points_en_m=[])
    asg = [Assignment(**header("gs1", i, 16.0), agent_id=r.agent_id, round_s=15.0, activities=[act]) for i, r in enumerate(reps)]
    sign_reps = max(3, repeats // 5)
    fig["sign_singles_ms"] = _median_ms(lambda _: [codec.encode(signer.sign(a)) for a in asg], sign_reps)
    make = lambda part: signer.sign(AssignmentBatch(**header("gs1", 1, 16.0), host_id=HOST, assignments=part))
    fig["sign_batch_ms"] = _median_ms(lambda _: batch.encode_chunks(asg, make, "assignment_batch"), repeats)
    signed = [codec.encode(signer.sign(a)) for a in asg]
    fig["verify_singles_ms"] = _median_ms(
        lambda _: [trust.verify(codec.decode_ingress(p, Assignment, agent_in_key=a.agent_id)) for p, a in zip(signed, asg)],
        sign_reps)
    payload = batch.encode_chunks(asg, make, "assignment_batch")[0]
    fig["assignment_batch_bytes"] = len(payload)
    fig["verify_batch_ms"] = _median_ms(lambda _: batch.unpack_assignments(payload, HOST, trust), repeats)
    return fig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--map-cells", type=int, default=160)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "ingest.json")
    ap.add_argument("--quick", action="store_true", help="300 agents, 3 repeats (CI)")
    a = ap.parse_args(argv)
    n, repeats = (300, 3) if a.quick else (a.agents, a.repeats)
    fig = run(n, repeats, a.map_cells)
    fig["machine"] = f"{platform.machine()}, {platform.python_version()}, msgspec {msgspec.__version__}, numpy {np.__version__}"
    for k, v in fig.items():
        print(f"{k:24s} {v:.2f}" if isinstance(v, float) else f"{k:24s} {v}")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(fig, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
