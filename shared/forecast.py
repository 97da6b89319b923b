"""The hotspot forecaster's contract, written once (issue 9 item 2): what its graph takes and
gives, and how the station's fire-map history becomes its input. numpy only: the trainer
(`ground_station.forecast.train`, torch) and the station's runtime (`ground_station.phase1.forecast`,
onnxruntime, no torch) both build their input with `build_input`.

Input "x": float32 [n, T, C, H, W] -- T frames, oldest first, `frame_dt_s` apart, the last one
"now"; channels in `CHANNELS` order, each scaled as `NORMALISATION` says:

    intensity   the fused map's intensity 0..1 (as fused: uint8 patches / 255)
    wind_e      20-ft wind towards east, m/s / 10 (the same value in every cell)
    wind_n      20-ft wind towards north, m/s / 10
    humidity    relative humidity % / 100
    fuel        the station's terrain fuel fraction 0..1 (1 where unknown: the cautious reading)

H and W must be multiples of `SPATIAL_MULTIPLE` (the encoder halves twice). Outputs, [n, H, W]:
"hotspot_prob" (probability the cell is a hotspot, intensity >= the decompose hotspot
threshold, `horizon_s` after the last frame) and "intensity" (the predicted intensity then).
"""

from __future__ import annotations

import numpy as np

from shared.version_dirs import VERSION_DIR  # noqa: F401  (one of this module's names)

MANIFEST_KIND = "hotspot-forecaster"
ARCHITECTURE = "conv-temporal-transformer-v1"
INPUT_NAME = "x"
OUTPUT_NAMES = ("hotspot_prob", "intensity")
CHANNELS = ("intensity", "wind_e", "wind_n", "humidity", "fuel")
NORMALISATION = {"intensity": 1.0, "wind_e": 0.1, "wind_n": 0.1, "humidity": 0.01, "fuel": 1.0}
"""Multiply the raw value (units in the module docstring) by this."""
SPATIAL_MULTIPLE = 4
ONNX_FILE = "forecaster.onnx"
MANIFEST_FILE = "manifest.json"
METRICS_FILE = "metrics.json"
STATE_FILE = "state.pt"
MANIFEST_FIELDS = ("kind", "version", "architecture", "file", "sha256", "size_bytes", "input_name", "output_names",
                   "channels", "normalisation", "history_frames", "frame_dt_s", "horizon_s", "hotspot_threshold",
                   "prob_threshold", "cell_m")


def build_input(frames: np.ndarray, wind_en_mps: np.ndarray, humidity_pct: np.ndarray, fuel: np.ndarray | None) -> np.ndarray:
    """float32 [T, C, H, W] from T intensity frames [T, H, W] (0..1), T winds [T, 2] (east, north,
    m/s), T humidities [T] (%) and a fuel raster [H, W] (0..1; None: unknown, 1 everywhere)."""
    frames = np.asarray(frames, dtype=np.float32)
    if frames.ndim != 3:
        raise ValueError(f"frames must be [T, H, W], got shape {frames.shape}")
    t, h, w = frames.shape
    wind = np.asarray(wind_en_mps, dtype=np.float32).reshape(t, 2)
    rh = np.asarray(humidity_pct, dtype=np.float32).reshape(t)
    x = np.empty((t, len(CHANNELS), h, w), np.float32)
    x[:, 0] = frames * NORMALISATION["intensity"]
    x[:, 1] = (wind[:, 0] * NORMALISATION["wind_e"])[:, None, None]
    x[:, 2] = (wind[:, 1] * NORMALISATION["wind_n"])[:, None, None]
    x[:, 3] = (rh * NORMALISATION["humidity"])[:, None, None]
    x[:, 4] = 1.0 if fuel is None else np.asarray(fuel, dtype=np.float32)[None] * NORMALISATION["fuel"]
    return x


__all__ = ["ARCHITECTURE", "CHANNELS", "INPUT_NAME", "MANIFEST_FIELDS", "MANIFEST_FILE", "MANIFEST_KIND", "METRICS_FILE",
           "NORMALISATION", "ONNX_FILE", "OUTPUT_NAMES", "SPATIAL_MULTIPLE", "STATE_FILE", "VERSION_DIR", "build_input"]
