"""Fire rollouts for the station's hotspot forecaster (issue 9 item 2).

`python -m sim.forecast_data --out DIR --train 24 --heldout 8 [--fire-model grid|rothermel]`
writes DIR/index.json and one `rollouts/NNNN.npz` per rollout; the station's trainer
(`ground_station.forecast.train`) reads them as files, because the station never imports the
simulator (as with the detector's data).

One rollout = one scenario stepped **without drones** (no water: a first version; the fused
map of a fleet that sees the whole fire), its weather drawn per rollout so that the wind and
humidity channels carry information. Two fire models:

* "grid" (default): `sim.scenario.build_scenario`, the stochastic grid fire every `World`
  evaluation and training run flies (sizes small/medium/large = 0.3/1.0/2.0 fire units, 10 or
  30 hotspot disks), wind 1-6 m/s towards any direction, fuel moisture 0.05-0.12; its cells
  grow to intensity ~1 once lit, so a "new hotspot cell" there is the front's advance. The
  station's humidity is what the World's sensors report (20 %). 1 s fire steps.
* "rothermel": the catalogue's `RothermelScenario` (synthetic landscape, gusty wind, grown
  ignition, shrub hotspot pockets), sizes small/medium, 20-ft wind 3-9 m/s, relative humidity
  10-40 %; 5 s fire steps. Its cells above the 0.6 hotspot threshold are few (the pockets'
  heads), and a medium fire takes ~30 s to build.

Every `frame_dt_s` the fire's normalised intensity is stored as the station fuses it from
camera patches (uint8, /255), with the wind (east, north) and humidity at that time; the
fuel layer is what the World gives the station as terrain (remaining fuel fraction where the
ground burns, at the rollout's start).

Seeds: training rollouts use scenario seeds 0..N-1, held-out ones HELDOUT_SEED_BASE + i, so no
held-out fire shares a landscape, ignition or hotspot layout with a training fire.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.fire.catalogue import FIRE_SIZES_UNITS, RothermelScenario
from sim.scenario import FIRE_SIZES_FU, ScenarioConfig, build_scenario

DATASET_FORMAT = "firefleet.fire-forecast"
DATASET_VERSION = 1
HELDOUT_SEED_BASE = 5000
FIRE_MODELS = ("grid", "rothermel")
SIZES = {"grid": ("small", "medium", "large"), "rothermel": ("small", "medium")}
FIRE_DT_S = {"grid": 1.0, "rothermel": 5.0}
"""Fire model step; the frames are every `frame_dt_s` (a multiple of it)."""
STATION_HUMIDITY_PCT = 20.0
"""What the World's environment sensors report (sim.sensors), for the grid fire."""


@dataclass(frozen=True)
class RolloutSpec:
    index: int
    split: str
    seed: int
    size: str
    hotspots: int
    wind_speed_mps: float
    wind_to_deg: float
    humidity_pct: float
    fire_model: str = "grid"
    fuel_moisture: float = 0.08


def rollout_specs(n_train: int, n_heldout: int, seed: int = 0, fire_model: str = "grid",
                  sizes: tuple[str, ...] | None = None) -> list[RolloutSpec]:
    """The rollouts, deterministic for `seed`: sizes and hotspot counts alternate, weather is drawn."""
    out: list[RolloutSpec] = []
    for split, n, base in (("train", n_train, 0), ("heldout", n_heldout, HELDOUT_SEED_BASE)):
        for i in range(n):
            s = base + i
            rng = np.random.default_rng([seed, s, 0xF0CA])
            sizes = sizes or SIZES[fire_model]
            size, hs = sizes[i % len(sizes)], (10, 30)[(i // len(sizes)) % 2]
            if fire_model == "grid":
                out.append(RolloutSpec(len(out), split, s, size, hs, float(rng.uniform(1.0, 6.0)),
                                       float(rng.uniform(0.0, 360.0)), STATION_HUMIDITY_PCT, fire_model,
                                       float(rng.uniform(0.05, 0.12))))
            else:
                out.append(RolloutSpec(len(out), split, s, size, hs, float(rng.uniform(3.0, 9.0)),
                                       float(rng.uniform(0.0, 360.0)), float(rng.uniform(10.0, 40.0)), fire_model))
    return out


def run_rollout(spec: RolloutSpec, grid_cells: int, duration_s: float, frame_dt_s: float) -> dict[str, np.ndarray]:
    if spec.fire_model == "grid":
        fire = build_scenario(ScenarioConfig(seed=spec.seed, grid_cells=grid_cells, fire_units=FIRE_SIZES_FU[spec.size],
                                             hotspots=spec.hotspots, wind_speed_mps=spec.wind_speed_mps,
                                             wind_to_deg=spec.wind_to_deg, base_moisture=spec.fuel_moisture)).fire
    else:
        fire = RothermelScenario(f"fc-{spec.split}-{spec.seed}", FIRE_SIZES_UNITS[spec.size], spec.hotspots, spec.seed,
                                 grid_cells=grid_cells, wind_speed_20ft_mps=spec.wind_speed_mps,
                                 wind_to_deg=spec.wind_to_deg, relative_humidity_pct=spec.humidity_pct).build()
    fuel = np.asarray(fire.fuel_fraction, dtype=np.float64) * np.asarray(fire.burnable, dtype=np.float64)
    dt = FIRE_DT_S[spec.fire_model]
    per_frame = max(1, int(round(frame_dt_s / dt)))
    n_frames = int(duration_s // frame_dt_s) + 1
    frames = np.empty((n_frames, grid_cells, grid_cells), np.uint8)
    wind = np.empty((n_frames, 2), np.float32)
    rh = np.empty(n_frames, np.float32)
    for k in range(n_frames):
        if k:
            for _ in range(per_frame):
                fire.step(dt)
        # what a camera patch carries: intensity quantised to uint8
        frames[k] = np.rint(np.clip(np.asarray(fire.intensity), 0.0, 1.0) * 255.0).astype(np.uint8)
        wind[k] = np.asarray(fire.wind_en_mps, dtype=np.float32)
        weather = getattr(fire, "weather", None)  # the grid fire has none: the sensors' constant
        rh[k] = float(weather.relative_humidity_pct(fire.time_s)) if weather is not None else spec.humidity_pct
    return {"frames": frames, "wind_en_mps": wind, "humidity_pct": rh,
            "fuel": np.rint(np.clip(fuel, 0, 1) * 255).astype(np.uint8)}


def write_dataset(out: Path, n_train: int, n_heldout: int, grid_cells: int = 128, duration_s: float = 720.0,
                  frame_dt_s: float = 30.0, seed: int = 0, progress: bool = True, fire_model: str = "grid",
                  sizes: tuple[str, ...] | None = None) -> dict:
    out = Path(out)
    (out / "rollouts").mkdir(parents=True, exist_ok=True)
    specs = rollout_specs(n_train, n_heldout, seed, fire_model, sizes)
    it = specs
    if progress:
        from tqdm import tqdm

        it = tqdm(specs, desc="fire rollouts", unit="rollout", dynamic_ncols=True)
    entries = []
    for spec in it:
        data = run_rollout(spec, grid_cells, duration_s, frame_dt_s)
        name = f"rollouts/{spec.index:04d}.npz"
        np.savez_compressed(out / name, **data)
        entries.append({"file": name, **spec.__dict__})
    index = {"format": DATASET_FORMAT, "version": DATASET_VERSION, "cell_m": 30.0, "grid_cells": grid_cells,
             "frame_dt_s": frame_dt_s, "duration_s": duration_s, "fire_model": fire_model,
             "fire_dt_s": FIRE_DT_S[fire_model],
             "drones": "none (no water; the fused map sees the whole fire)", "rollouts": entries}
    (out / "index.json").write_text(json.dumps(index, indent=1))
    return index


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.forecast_data", description=__doc__.split("\n\n")[0].strip("\""))
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--train", type=int, default=24, help="training rollouts (scenario seeds 0..N-1)")
    p.add_argument("--heldout", type=int, default=8, help=f"held-out rollouts (seeds {HELDOUT_SEED_BASE}+i)")
    p.add_argument("--grid-cells", type=int, default=128)
    p.add_argument("--duration-s", type=float, default=720.0)
    p.add_argument("--frame-dt-s", type=float, default=30.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fire-model", choices=FIRE_MODELS, default="grid")
    p.add_argument("--sizes", nargs="+", choices=("small", "medium", "large"),
                   help="fire sizes to cycle through (default: all the fire model has)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.train < 1 or a.heldout < 1 or a.grid_cells < 32 or a.frame_dt_s < FIRE_DT_S[a.fire_model] \
            or a.duration_s <= a.frame_dt_s:
        print(f"{p.prog}: need --train/--heldout >= 1, --grid-cells >= 32, --frame-dt-s >= {FIRE_DT_S[a.fire_model]}, "
              "--duration-s > --frame-dt-s", file=sys.stderr)
        return 2
    if a.sizes and not set(a.sizes) <= set(SIZES[a.fire_model]):
        print(f"{p.prog}: the {a.fire_model} fire has sizes {SIZES[a.fire_model]}", file=sys.stderr)
        return 2
    write_dataset(a.out, a.train, a.heldout, a.grid_cells, a.duration_s, a.frame_dt_s, a.seed, not a.no_progress,
                  a.fire_model, tuple(a.sizes) if a.sizes else None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
