"""The station's hotspot forecaster at planning time: the fused map's recent history -> where
hotspots will be `horizon_s` from now (issue 9 items 2 and 3). ONNX Runtime only: no torch.

A release directory is what `firefleet ground train-forecaster --out DIR` writes (versions
v00001, ...; a version counts once its manifest exists and its graph hashes to the manifest's
sha256 with its size, like the detector's releases). `Forecaster.load(DIR)` takes the newest
valid one (or DIR itself if it is a version directory).

History: `observe` keeps a bounded ring of the map's frames (at most one per half frame
interval, `2 T + 2` of them) with the wind and humidity of their time. `forecast` picks, for
each of the model's T slots, the kept frame nearest to now - k x frame_dt_s, the last slot
being the map as it is now. Until the ring spans the model's history (T - 1 frame intervals,
less half an interval) there is no forecast (None): a forecast from a made-up history would
be a guess, and planning then is what it was without a forecaster.

The network runs on the smallest window of the map (multiples of 4 cells) holding every cell
burning now or at the oldest slot, with `margin_cells` (24) around it: a fire in a corner of a
1024 x 1024 map costs what the fire's size costs. The margin is wider than the network's
receptive field (21 cells), so on every cell of the fire's box the window gives exactly what
the whole map would (the window's zero border is out of its reach).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ground_station.phase1.fusion import FireMap
from ground_station.phase1.terrain import Terrain
from shared.errors import ConfigError
from shared.forecast import (
    CHANNELS,
    INPUT_NAME,
    MANIFEST_FIELDS,
    MANIFEST_FILE,
    MANIFEST_KIND,
    OUTPUT_NAMES,
    SPATIAL_MULTIPLE,
    VERSION_DIR,
    build_input,
)

log = logging.getLogger(__name__)


class ForecasterInvalid(ConfigError):
    """The forecaster release is missing, malformed or does not hash to its manifest."""

    default_message = "bad forecaster release"


@dataclass(frozen=True)
class Forecast:
    """A forecast on the whole map's grid (zeros outside the window the network ran on)."""

    time_s: float
    horizon_s: float
    prob: np.ndarray
    """float32 [rows, cols]: probability that the cell is a hotspot at time_s + horizon_s."""
    intensity: np.ndarray
    """float32 [rows, cols]: predicted intensity then."""
    prob_threshold: float
    window: tuple[int, int, int, int] | None = None
    """(r0, r1, c0, c1): the block the network ran on; prob and intensity are zero outside it
    (None: anywhere). Planning reads only this block."""

    @property
    def hotspot_mask(self) -> np.ndarray:
        return self.prob >= np.float32(self.prob_threshold)


def read_manifest(vdir: Path) -> tuple[dict, bytes]:
    """(manifest, graph bytes) of one version directory, verified; ForecasterInvalid says why not."""
    try:
        manifest = json.loads((vdir / MANIFEST_FILE).read_text())
    except (OSError, ValueError) as e:
        raise ForecasterInvalid(f"forecaster release {vdir}: cannot read {MANIFEST_FILE}: {e}") from None
    if not isinstance(manifest, dict) or manifest.get("kind") != MANIFEST_KIND:
        raise ForecasterInvalid(f"forecaster release {vdir}: not a {MANIFEST_KIND} manifest")
    missing = [k for k in MANIFEST_FIELDS if k not in manifest]
    if missing:
        raise ForecasterInvalid(f"forecaster release {vdir}: manifest lacks {missing}")
    if list(manifest["channels"]) != list(CHANNELS) or manifest["input_name"] != INPUT_NAME \
            or list(manifest["output_names"]) != list(OUTPUT_NAMES):
        raise ForecasterInvalid(f"forecaster release {vdir}: input/output contract differs from this station's "
                                f"(channels {manifest['channels']})")
    try:
        graph = (vdir / Path(str(manifest["file"])).name).read_bytes()
    except OSError as e:
        raise ForecasterInvalid(f"forecaster release {vdir}: {e}") from None
    if len(graph) != manifest["size_bytes"] or hashlib.sha256(graph).hexdigest() != manifest["sha256"]:
        raise ForecasterInvalid(f"forecaster release {vdir}: graph does not match the manifest's size/sha256")
    return manifest, graph


def latest_version_dir(root: Path) -> Path:
    """`root` if it is a version directory, else its newest version that verifies."""
    root = Path(root)
    if (root / MANIFEST_FILE).is_file():
        return root
    try:
        found = sorted(((int(m.group(1)), p) for p in root.iterdir() if (m := VERSION_DIR.match(p.name))), reverse=True)
    except OSError as e:
        raise ForecasterInvalid(f"forecaster_dir {root}: {e}") from None
    for _, p in found:
        try:
            read_manifest(p)
            return p
        except ForecasterInvalid as e:
            log.warning("forecaster version skipped: %s", e)
    raise ForecasterInvalid(f"forecaster_dir {root}: no valid version (train one with `firefleet ground train-forecaster`)")


class Forecaster:
    """ORT session + the bounded history of the map; one per fire map."""

    def __init__(self, manifest: dict, graph: bytes, threads: int = 1, margin_cells: int = 24) -> None:
        import onnxruntime as ort

        self.manifest = manifest
        self.history = int(manifest["history_frames"])
        self.frame_dt_s = float(manifest["frame_dt_s"])
        self.horizon_s = float(manifest["horizon_s"])
        self.prob_threshold = float(manifest["prob_threshold"])
        self.burning_threshold = float(manifest.get("burning_threshold", 0.05))
        self.margin_cells = int(margin_cells)
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.session = ort.InferenceSession(graph, so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime's own exception types are not exported
            raise ForecasterInvalid(f"onnxruntime cannot load the forecaster: {e}") from None
        self._ring: deque[tuple[float, np.ndarray, np.ndarray, float]] = deque(maxlen=2 * self.history + 2)

    @classmethod
    def load(cls, release_dir: str | Path, threads: int = 1, cell_m: float | None = None) -> "Forecaster":
        """The newest valid release under `release_dir`; with `cell_m`, refused unless it was trained
        on maps of that cell size (the network's spread speeds are in cells per frame)."""
        vdir = latest_version_dir(Path(release_dir))
        manifest, graph = read_manifest(vdir)
        if cell_m is not None and abs(float(manifest["cell_m"]) - float(cell_m)) > 1e-6 * float(cell_m):
            raise ForecasterInvalid(f"forecaster release {vdir} was trained on {manifest['cell_m']} m cells, "
                                    f"the map has {cell_m} m cells")
        return cls(manifest, graph, threads=threads)

    # ------------------------------------------------------------------ history
    def observe(self, firemap: FireMap, now_s: float, wind_en_mps, humidity_pct: float) -> None:
        """Remember the map as it is at `now_s` (kept if half a frame interval after the last kept one)."""
        wind = np.asarray(wind_en_mps, dtype=np.float32).reshape(2)
        if not np.all(np.isfinite(wind)):
            wind = np.zeros(2, np.float32)
        rh = float(humidity_pct) if np.isfinite(humidity_pct) else 20.0
        if self._ring and now_s - self._ring[-1][0] < 0.5 * self.frame_dt_s:
            return
        if self._ring and now_s < self._ring[-1][0]:
            log.warning("forecaster: map time went back (%.1f after %.1f): history cleared", now_s, self._ring[-1][0])
            self._ring.clear()
        self._ring.append((float(now_s), firemap.intensity.copy(), wind, rh))

    def ready(self, now_s: float) -> bool:
        return bool(self._ring) and now_s - self._ring[0][0] >= (self.history - 1.5) * self.frame_dt_s

    def _slots(self, now_s: float) -> list[int]:
        times = np.array([r[0] for r in self._ring])
        want = now_s - self.frame_dt_s * np.arange(self.history - 1, -1, -1)
        return [int(np.argmin(np.abs(times - t))) for t in want]

    # ------------------------------------------------------------------ forecast
    def _window(self, frames: list[np.ndarray], shape: tuple[int, int]) -> tuple[int, int, int, int]:
        # the box of the cells burning in any of `frames`, by row/column reductions: no stacked
        # copies and no index arrays of whole maps
        hot = [f >= self.burning_threshold for f in frames]
        rows = np.flatnonzero(np.logical_or.reduce([h.any(axis=1) for h in hot]))
        cols = np.flatnonzero(np.logical_or.reduce([h[rows[0]:rows[-1] + 1].any(axis=0) for h in hot]))
        m, k = self.margin_cells, SPATIAL_MULTIPLE
        # The origin on a multiple of 4 cells: the encoder's strides then fall on the same cells as
        # on the whole map (a window shifted by 2 cells gave forecasts up to 0.19 apart). The size
        # is rounded up to a multiple of 4; past the map's end the window is zero padding.
        r0, r1 = max(0, int(rows[0]) - m) // k * k, min(shape[0], int(rows[-1]) + 1 + m)
        c0, c1 = max(0, int(cols[0]) - m) // k * k, min(shape[1], int(cols[-1]) + 1 + m)
        h, w = -(-(r1 - r0) // k) * k, -(-(c1 - c0) // k) * k
        return r0, r0 + h, c0, c0 + w

    def forecast(self, firemap: FireMap, now_s: float, terrain: Terrain | None = None) -> Forecast | None:
        """The forecast from the kept history (observe the current map first); None before the
        history spans the model's, or when nothing burns."""
        if not self.ready(now_s):
            return None
        slots = self._slots(now_s)
        current = firemap.intensity
        if not (current >= self.burning_threshold).any():
            return None
        r0, r1, c0, c1 = self._window([self._ring[slots[0]][1], current], firemap.shape)
        h, w = r1 - r0, c1 - c0
        # only the window is copied: a 1024 x 1024 map's T frames are 24 MB
        win = np.zeros((len(slots), h, w), np.float32)
        for j, i in enumerate(slots):
            part = (current if j == len(slots) - 1 else self._ring[i][1])[r0:r1, c0:c1]
            win[j, : part.shape[0], : part.shape[1]] = part
        fuel = None
        if terrain is not None:
            east, north = firemap.cell_centre(np.arange(r0, r0 + h)[:, None], np.arange(c0, c0 + w)[None, :])
            fuel = terrain.sample(east, north)[0]
        x = build_input(win, np.stack([self._ring[i][2] for i in slots]), np.array([self._ring[i][3] for i in slots]), fuel)
        prob_w, inten_w = self.session.run(list(OUTPUT_NAMES), {INPUT_NAME: x[None]})
        prob = np.zeros(firemap.shape, np.float32)
        inten = np.zeros(firemap.shape, np.float32)
        ph, pw = part.shape
        prob[r0 : r0 + ph, c0 : c0 + pw] = prob_w[0, :ph, :pw]
        inten[r0 : r0 + ph, c0 : c0 + pw] = inten_w[0, :ph, :pw]
        return Forecast(float(now_s), self.horizon_s, prob, inten, self.prob_threshold, (r0, r0 + ph, c0, c0 + pw))


__all__ = ["Forecast", "Forecaster", "ForecasterInvalid", "latest_version_dir", "read_manifest"]
