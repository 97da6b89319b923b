"""Hotspot identity across planning cycles (issue 9 item 3: "activities keep stable ids across
cycles so reassignment is deliberate").

The contour default names a hotspot after the cell of its weighted centroid ("h-ROW-COL"), so
its id changes whenever a growing or drifting hotspot's centroid crosses a cell, and a predicted
region ("p-ROW-COL") gets a new id the cycle it flares: the stickiness bonus (costs.py, keyed by
activity id) is then lost and drones are reassigned by accident. `HotspotTracker` keeps the ids:

  * This cycle's regions are matched to last cycle's by overlap (cells in common), largest
    overlap first; each old id goes to at most one region. A hotspot that splits keeps its id
    on the part with the most overlap, the other part gets a new id; of hotspots that merge, the
    one with the most overlap survives (the others' ids end).
  * A region with no overlap inherits an unclaimed id whose last centroid is within
    `track_radius_m` (a small hotspot that drifts by more than its own width in one cycle).
  * Current hotspots are matched before predicted ones, against all of last cycle's ids: a
    predicted region that really flares keeps its "p-N" id (so the drones sent ahead stay on
    it; `Activity.predicted` then says the hotspot was first found by the forecast).
  * New regions get fresh ids "h-N" (current) or "p-N" (predicted), N counting up per tracker.

Deterministic: ties break on the region's index (ndimage's raster order) and the old id's number.
"""

from __future__ import annotations

import math

import numpy as np

from shared.activities import PREDICTED_PREFIX

HOTSPOT_PREFIX = "h-"


def overlap(a: np.ndarray, a_origin: tuple[int, int], b: np.ndarray, b_origin: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The parts of two blocks of one map (first cells at `a_origin`, `b_origin`) that cover the
    same cells, as views (empty where they do not meet)."""
    r0, c0 = max(a_origin[0], b_origin[0]), max(a_origin[1], b_origin[1])
    r1 = max(r0, min(a_origin[0] + a.shape[0], b_origin[0] + b.shape[0]))
    c1 = max(c0, min(a_origin[1] + a.shape[1], b_origin[1] + b.shape[1]))
    return (a[r0 - a_origin[0]:r1 - a_origin[0], c0 - a_origin[1]:c1 - a_origin[1]],
            b[r0 - b_origin[0]:r1 - b_origin[0], c0 - b_origin[1]:c1 - b_origin[1]])


class HotspotTracker:
    """Hotspot ids across cycles; one per fire map (`EdgeTracker.hotspots` holds it)."""

    def __init__(self) -> None:
        self._label: np.ndarray | None = None  # last cycle: tracked number + 1 of every hotspot cell
        self._origin = (0, 0)  # (row, col) of _label's first cell: it covers the fire's box, not the map
        self._map_shape: tuple[int, int] | None = None
        self._ids: dict[int, str] = {}  # tracked number -> its id, last cycle
        self._centroid: dict[int, tuple[float, float]] = {}  # (row, col), last cycle
        self._next = 0
        self._new_label: np.ndarray | None = None
        self._new_origin = (0, 0)
        self._new_map_shape: tuple[int, int] | None = None
        self._new_ids: dict[int, str] = {}
        self._new_centroid: dict[int, tuple[float, float]] = {}
        self._claimed: set[int] = set()

    @property
    def ids(self) -> dict[int, str]:
        """The last committed cycle's ids by tracked number."""
        return dict(self._ids)

    def begin(self, shape: tuple[int, int], origin: tuple[int, int] = (0, 0), map_shape: tuple[int, int] | None = None) -> None:
        """Start a cycle whose label rasters are `shape`: the whole map, or a block of a map of
        `map_shape` whose first cell is `origin` (row, col). A map of a different shape than
        last cycle's: no history."""
        map_shape = tuple(map_shape) if map_shape is not None else tuple(shape)
        if self._label is not None and self._map_shape != map_shape:
            self._label = None
        self._new_label = np.zeros(shape, dtype=np.int32)
        self._new_origin, self._new_map_shape = (int(origin[0]), int(origin[1])), map_shape
        self._new_ids, self._new_centroid, self._claimed = {}, {}, set()

    def name(self, lab: np.ndarray, valid: np.ndarray, cen_r: np.ndarray, cen_c: np.ndarray, predicted: bool,
             radius_cells: float) -> list[str]:
        """Ids for regions 1..n of the label raster `lab` (ndimage.label's); regions with
        `valid[k]` False (too small) get "" and no id. Call between `begin` and `commit`."""
        if self._new_label is None:
            raise RuntimeError("HotspotTracker.name outside begin/commit")
        n = len(valid)
        num = np.full(n, -1, dtype=np.int64)
        if self._label is not None and n:
            new_part, old_part = overlap(lab, self._new_origin, self._label, self._origin)
            both = (new_part > 0) & (old_part > 0)
            if both.any():
                width = int(self._label.max()) + 1
                key = (new_part[both].astype(np.int64) - 1) * width + old_part[both]
                pairs, counts = np.unique(key, return_counts=True)  # sorted: ties break on (region, number)
                for i in np.argsort(-counts, kind="stable").tolist():
                    k, t = divmod(int(pairs[i]), width)
                    t -= 1
                    if valid[k] and num[k] < 0 and t not in self._claimed and t in self._ids:
                        num[k] = t
                        self._claimed.add(t)
        for k in range(n):
            if not valid[k] or num[k] >= 0:
                continue
            best, best_d = -1, radius_cells
            for t, (r, c) in sorted(self._centroid.items()):
                d = math.hypot(r - cen_r[k], c - cen_c[k])
                if t not in self._claimed and d <= best_d:
                    best, best_d = t, d
            if best < 0:
                best = self._next
                self._next += 1
                self._ids[best] = f"{PREDICTED_PREFIX if predicted else HOTSPOT_PREFIX}{best}"
            self._claimed.add(best)
            num[k] = best
        out: list[str] = []
        lut = np.zeros(n + 1, dtype=np.int32)
        for k in range(n):
            if valid[k]:
                t = int(num[k])
                self._new_ids[t] = self._ids[t]
                self._new_centroid[t] = (float(cen_r[k]), float(cen_c[k]))
                lut[k + 1] = t + 1
                out.append(self._ids[t])
            else:
                out.append("")
        mark = lut[lab]
        self._new_label = np.where(mark > 0, mark, self._new_label)
        return out

    def commit(self) -> None:
        """End the cycle: its regions are what the next cycle is matched against."""
        if self._new_label is None:
            return
        self._label, self._ids, self._centroid = self._new_label, self._new_ids, self._new_centroid
        self._origin, self._map_shape = self._new_origin, self._new_map_shape
        self._new_label = None


__all__ = ["HOTSPOT_PREFIX", "HotspotTracker", "overlap"]
