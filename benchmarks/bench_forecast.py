"""The hotspot forecaster at planning time: one forecast for the station's map, and a whole
phase-1 cycle (decomposition + prediction + assignment + check) for N agents with and without it.

    python benchmarks/bench_forecast.py [--release DIR] [--agents 300,3000] [--repeats 7]
                                        [--out benchmarks/results/forecast.json]

The fire: the World's medium grid fire (1 fire unit, 10 hotspots, 3 m/s wind) stepped 150 s with
a frame every 30 s, on the station's default 160 x 160 map (4.8 km, 30 m cells) and placed in a
1024 x 1024 map (30.7 km: the forecaster runs on the fire's window, not the map). `--release`: a
`train-forecaster` release; without it an untrained network of the default size is exported
(the time does not depend on the weights). ONNX Runtime on 1 thread, as the station runs it.
Timings are medians of `--repeats` warm calls: `*_ms` wall time, `*_cpu_ms` the process CPU
time of the same calls (on a machine shared with other jobs wall time grows with the load, CPU
time much less; the load average before and after the run is in the JSON and printed).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from ground_station.phase1.assign import make_distributor  # noqa: E402
from ground_station.phase1.forecast import Forecaster  # noqa: E402
from ground_station.phase1.fusion import FireMap  # noqa: E402
from ground_station.phase1.planner import plan_round  # noqa: E402
from shared.groups import fleet_groups  # noqa: E402
from shared.messages import SensorReport, header  # noqa: E402


def untrained_release(tmp: Path) -> Path:
    import torch

    from ground_station.forecast.model import ExportWrapper, ForecastNet
    from ground_station.forecast.train import export_onnx
    import hashlib

    torch.manual_seed(0)
    graph = export_onnx(ExportWrapper(ForecastNet(6)), 6)
    vdir = tmp / "v00001"
    vdir.mkdir(parents=True)
    (vdir / "forecaster.onnx").write_bytes(graph)
    from shared.forecast import CHANNELS, INPUT_NAME, MANIFEST_KIND, NORMALISATION, OUTPUT_NAMES

    (vdir / "manifest.json").write_text(json.dumps({
        "kind": MANIFEST_KIND, "version": 1, "architecture": "untrained", "file": "forecaster.onnx",
        "sha256": hashlib.sha256(graph).hexdigest(), "size_bytes": len(graph), "input_name": INPUT_NAME,
        "output_names": list(OUTPUT_NAMES), "channels": list(CHANNELS), "normalisation": NORMALISATION,
        "history_frames": 6, "frame_dt_s": 30.0, "horizon_s": 180.0, "hotspot_threshold": 0.6,
        "prob_threshold": 0.5, "cell_m": 30.0}))
    return tmp


def fire_frames(n_frames: int) -> list[np.ndarray]:
    from sim.scenario import ScenarioConfig, build_scenario

    fire = build_scenario(ScenarioConfig(seed=3, grid_cells=160, fire_units=1.0, hotspots=10)).fire
    out = []
    for k in range(n_frames):
        if k:
            for _ in range(30):
                fire.step(1.0)
        out.append(np.rint(np.clip(np.asarray(fire.intensity), 0, 1) * 255).astype(np.float32) / 255.0)
    return out


def reports(n: int, centre: float) -> dict[str, SensorReport]:
    rng = np.random.default_rng(n)
    pos = centre + rng.uniform(-2000.0, 2000.0, (n, 2))
    return {f"a{i:05d}": SensorReport(**header(f"a{i:05d}", 1, 0.0), agent_id=f"a{i:05d}", group=g, east_m=float(pos[i, 0]),
                                      north_m=float(pos[i, 1]), up_m=30.0, vel_east_mps=0.0, vel_north_mps=0.0,
                                      battery_pct=90.0, water_l=10.0, state="idle", activity_id=None, activity_type=None,
                                      policy_version=0, wind_speed_mps=3.0, wind_from_deg=225.0, temperature_c=30.0,
                                      humidity_pct=20.0)
            for i, g in enumerate(fleet_groups(n))}


def median_ms(fn, repeats: int) -> tuple[float, float]:
    """(median wall ms, median CPU ms) of `repeats` warm calls."""
    fn()  # warm
    ts, cs = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
        cs.append((time.process_time() - c) * 1e3)
    return statistics.median(ts), statistics.median(cs)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--release", type=Path)
    p.add_argument("--agents", default="300,3000")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "forecast.json")
    a = p.parse_args(argv)
    tmp = tempfile.TemporaryDirectory()
    release = a.release or untrained_release(Path(tmp.name))
    frames = fire_frames(6)
    res: dict = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}",
                 "release": str(a.release) if a.release else "untrained (default size)", "maps": {}}
    for side, offset in ((160, 0), (1024, 400)):
        fm = FireMap(0.0, 0.0, 30.0, (side, side))
        fc = Forecaster.load(release)
        for k, f in enumerate(frames):
            fm.intensity[:] = 0.0
            fm.intensity[offset:offset + 160, offset:offset + 160] = f
            fc.observe(fm, 30.0 * k, (2.1, 2.1), 20.0)
        now = 30.0 * (len(frames) - 1)
        f = fc.forecast(fm, now)
        assert f is not None
        rows = dict(zip(("forecast_ms", "forecast_cpu_ms"), median_ms(lambda: fc.forecast(fm, now), a.repeats)))
        centre = (offset + 80) * 30.0
        dist = make_distributor("lsap")
        for n in [int(x) for x in a.agents.split(",")]:
            reps = reports(n, centre)
            for mode, kw in (("threshold", {}), ("forecast", {"forecaster": fc})):
                wall, cpu = median_ms(lambda kw=kw: plan_round(fm, reps, {}, dist, now, **kw), a.repeats)
                rows[f"cycle_{mode}_{n}_ms"], rows[f"cycle_{mode}_{n}_cpu_ms"] = wall, cpu
        res["maps"][f"{side}x{side}"] = rows
        print(f"map {side}x{side}: " + ", ".join(f"{k} {v:.1f}" for k, v in rows.items()), flush=True)
    res["load_after"] = round(os.getloadavg()[0], 2)
    print(f"load average {res['machine'].rsplit(' ', 1)[-1]} before, {res['load_after']:.1f} after")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
