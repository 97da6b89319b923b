"""Perception fusion: many drones' fire patches -> one georeferenced fire-intensity raster.

The map is the ground station's current belief of the task state Phi(W(t)) (paper 3.1):
decomposition (`decompose.py`) reads it to cut the fire into activities. Each cell keeps
the intensity of the newest observation that covered it and when that was, so a caller can
ignore what nobody has looked at for a while (`burning(max_age_s=...)`).

Geometry: cell (row 0, col 0) has its south-west corner at (`origin_east_m`,
`origin_north_m`); rows go north, columns east -- the same convention as `FirePatch`.
"""

from __future__ import annotations

import logging
import math
from collections import defaultdict
from collections.abc import Sequence
from operator import attrgetter

import numpy as np

from shared.codec import BAD_ARRAY, unpack_array
from shared.errors import BadMessage
from shared.messages import FirePatch

log = logging.getLogger(__name__)

# Two cell sizes closer than this (relative) are treated as equal; it keeps patches produced
# with a float cell size (e.g. 20.000000001 m) on the exact 1:1 path.
_SAME_CELL_RTOL = 1e-6
_INTENSITY = attrgetter("intensity")
_SHAPE = attrgetter("shape")
_DTYPE = attrgetter("dtype")
_DATA = attrgetter("data")
_ORIGIN_E = attrgetter("origin_east_m")
_ORIGIN_N = attrgetter("origin_north_m")
_CELL = attrgetter("cell_m")
_MANY_CELLS = 1 << 20
"""Most patch cells `ingest_many` places in one array pass (bounds its scratch memory)."""


class FireMap:
    """A raster of fused fire intensity (float32, 0..1) with per-cell observation times."""

    def __init__(self, origin_east_m: float, origin_north_m: float, cell_m: float, shape: tuple[int, int]) -> None:
        rows, cols = (int(shape[0]), int(shape[1]))
        if not (math.isfinite(cell_m) and cell_m > 0):
            raise ValueError(f"cell_m must be a positive finite number, got {cell_m!r}")
        if rows <= 0 or cols <= 0:
            raise ValueError(f"shape must be positive, got {shape!r}")
        if not (math.isfinite(origin_east_m) and math.isfinite(origin_north_m)):
            raise ValueError("origin must be finite")
        self.origin_east_m = float(origin_east_m)
        self.origin_north_m = float(origin_north_m)
        self.cell_m = float(cell_m)
        self.shape: tuple[int, int] = (rows, cols)
        self.intensity = np.zeros(self.shape, dtype=np.float32)
        self.last_seen_s = np.full(self.shape, -np.inf, dtype=np.float64)

    # ------------------------------------------------------------------ geometry
    @property
    def cell_area_m2(self) -> float:
        return self.cell_m * self.cell_m

    @property
    def cell_area_ha(self) -> float:
        return self.cell_area_m2 / 10_000.0

    def cell_centre(self, rows, cols) -> tuple[np.ndarray, np.ndarray]:
        """(east, north) of the centres of cells (rows, cols); scalars or arrays, broadcast."""
        rows = np.asarray(rows, dtype=np.float64)
        cols = np.asarray(cols, dtype=np.float64)
        east = self.origin_east_m + (cols + 0.5) * self.cell_m
        north = self.origin_north_m + (rows + 0.5) * self.cell_m
        return east, north

    def cell_of(self, east, north) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the cells containing the points; NOT clipped -- see `in_bounds`."""
        east = np.asarray(east, dtype=np.float64)
        north = np.asarray(north, dtype=np.float64)
        cols = np.floor((east - self.origin_east_m) / self.cell_m).astype(np.int64)
        rows = np.floor((north - self.origin_north_m) / self.cell_m).astype(np.int64)
        return rows, cols

    def in_bounds(self, rows, cols) -> np.ndarray:
        rows = np.asarray(rows)
        cols = np.asarray(cols)
        return (rows >= 0) & (rows < self.shape[0]) & (cols >= 0) & (cols < self.shape[1])

    # ------------------------------------------------------------------ state
    def burning(self, threshold: float = 0.05, max_age_s: float | None = None, now_s: float | None = None,
                window: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """Cells whose fused intensity is >= threshold (and, with `max_age_s`, seen recently);
        with `window` (r0, r1, c0, c1) only that block of the map (planning works on the
        fire's box: on a 1024 x 1024 map the whole-map rasters cost more than the plan)."""
        rs, cs = (slice(None), slice(None)) if window is None else (slice(window[0], window[1]), slice(window[2], window[3]))
        mask = self.intensity[rs, cs] >= np.float32(threshold)
        if max_age_s is not None:
            if now_s is None:
                raise ValueError("burning(max_age_s=...) needs now_s")
            # -inf last_seen (never observed) is never fresh, so it drops out here too.
            mask &= (now_s - self.last_seen_s[rs, cs]) <= max_age_s
        return mask

    def age_s(self, now_s: float) -> np.ndarray:
        """Seconds since each cell was last observed (inf where never)."""
        return now_s - self.last_seen_s

    # ------------------------------------------------------------------ fusion
    def ingest(self, patch: FirePatch, time_s: float) -> int:
        """Fuse one patch observed at `time_s`; returns the number of map cells it touched.

        Raises BadMessage(bad_array) for a malformed patch, so the station's ingress counts
        and drops it like any other bad payload.
        """
        block = self._block(patch, time_s)
        if block is None:
            return 0
        r0, c0, values = block
        r1, c1 = r0 + values.shape[0], c0 + values.shape[1]
        cur = self.intensity[r0:r1, c0:c1]
        seen = self.last_seen_s[r0:r1, c0:c1]
        newer = time_s > seen
        # Two observations stamped with the same time (two drones, one report round) are
        # both true: keep the hotter, because missing fire costs more than a false alarm.
        same = time_s == seen
        fused = np.where(newer, values, np.where(same, np.maximum(cur, values), cur))
        self.intensity[r0:r1, c0:c1] = fused
        self.last_seen_s[r0:r1, c0:c1] = np.where(newer | same, time_s, seen)
        touched = int(np.count_nonzero(newer | same))
        if touched < values.size:
            log.debug("patch at t=%.1f older than the map for %d of %d cells", time_s, values.size - touched, values.size)
        return touched

    def ingest_many(self, patches: Sequence[FirePatch], times: Sequence[float]) -> tuple[int, dict[int, BadMessage]]:
        """Fuse a whole report round at once (issue 10 item 2: 3000 patches in a few ms, where
        `ingest` costs tens of us of Python per patch). The result is the same as `ingest` of each
        patch in any order: a cell ends with the newest time that observed it and, among the
        observations of that time (its previous value too if it was seen then), the hottest.

        Returns (map cells updated, {index of a malformed patch: why}); malformed patches are
        left out and the rest fused. Patches on the map's own cell size (what a swarm sends) are
        placed with array operations, one raster shape at a time and at most `_MANY_CELLS`
        cells per pass (a hostile batch of big patches costs time, not memory); others (a
        drone's detector, coarser rasters) go through `ingest`'s per-patch resampling."""
        if len(patches) != len(times):
            raise ValueError("one time per patch")
        updated = np.zeros(self.intensity.size, dtype=bool)
        if not patches:
            return 0, {}
        uniform = self._uniform(patches, times)
        if uniform is not None:  # the swarm's round: one shape, the map's cell, all finite
            (h, w), geo, t = uniform
            self._merge_same_cell(list(patches), geo, t, h, w, updated)
            return int(np.count_nonzero(updated)), {}
        refused: dict[int, BadMessage] = {}
        by_shape: dict[tuple[int, int], list[int]] = defaultdict(list)
        general: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for i, (p, t) in enumerate(zip(patches, times)):
            a = p.intensity
            if (a.dtype == "uint8" and len(a.shape) == 2 and a.shape[0] > 0 and a.shape[1] > 0
                    and len(a.data) == a.shape[0] * a.shape[1] and math.isfinite(t)
                    and abs(p.cell_m - self.cell_m) <= self.cell_m * _SAME_CELL_RTOL
                    and math.isfinite(p.origin_east_m) and math.isfinite(p.origin_north_m)):
                by_shape[(a.shape[0], a.shape[1])].append(i)
                continue
            try:  # the general path: its checks say why a patch is malformed
                block = self._block(p, t)
            except BadMessage as e:
                refused[i] = e
                continue
            if block is not None:
                r0, c0, values = block
                rr, cc = np.mgrid[r0:r0 + values.shape[0], c0:c0 + values.shape[1]]
                general.append(((rr * self.shape[1] + cc).ravel(), values.ravel(), np.full(values.size, float(t))))
        if general:
            self._merge(*(np.concatenate(parts) for parts in zip(*general)), updated)
        for (h, w), idx in by_shape.items():
            part = [patches[i] for i in idx]
            self._merge_same_cell(part, self._geo(part), np.array([float(times[i]) for i in idx]), h, w, updated)
        return int(np.count_nonzero(updated)), refused

    @staticmethod
    def _geo(patches: Sequence[FirePatch]) -> np.ndarray:
        """float64[3, P]: origin east, origin north, cell of each patch (column by column: no
        per-patch tuples for the collector to chase)."""
        n = len(patches)
        return np.stack([np.fromiter(map(_attr, patches), np.float64, n)
                         for _attr in (_ORIGIN_E, _ORIGIN_N, _CELL)])

    def _uniform(self, patches: Sequence[FirePatch], times: Sequence[float]):
        """((h, w), geo, times) if every patch is a well-formed h x w uint8 raster on the map's cell
        size with finite geometry and time (one check per property over all patches), else None."""
        n = len(patches)
        arrs = list(map(_INTENSITY, patches))
        shapes = list(map(_SHAPE, arrs))
        first = shapes[0]
        if not (len(first) == 2 and first[0] > 0 and first[1] > 0 and shapes.count(first) == n
                and list(map(_DTYPE, arrs)).count("uint8") == n
                and list(map(len, map(_DATA, arrs))).count(first[0] * first[1]) == n):
            return None
        geo = self._geo(patches)
        t = np.asarray(times, dtype=np.float64)
        if not (np.isfinite(geo).all() and np.isfinite(t).all()
                and (np.abs(geo[2] - self.cell_m) <= self.cell_m * _SAME_CELL_RTOL).all()):
            return None
        return (int(first[0]), int(first[1])), geo, t

    def _merge_same_cell(self, patches: list[FirePatch], geo: np.ndarray, times: np.ndarray, h: int, w: int,
                         updated: np.ndarray) -> None:
        """Place and fuse same-cell patches of one shape, at most `_MANY_CELLS` cells per pass."""
        step = max(1, _MANY_CELLS // ((h + 1) * (w + 1)))
        for k in range(0, len(patches), step):
            sl = slice(k, k + step)
            self._merge(*self._place_same_cell(patches[sl], geo[:, sl], times[sl], h, w), updated)

    def _block(self, patch: FirePatch, time_s: float):
        """`ingest`'s checks and resampling of one patch: (r0, c0, values) or None (off the map)."""
        img = unpack_array(patch.intensity, dtype="uint8", ndim=2)
        pcell = float(patch.cell_m)
        pe0, pn0 = float(patch.origin_east_m), float(patch.origin_north_m)
        if not (math.isfinite(pcell) and pcell > 0 and math.isfinite(pe0) and math.isfinite(pn0)):
            raise BadMessage(BAD_ARRAY, f"fire patch geometry cell_m={pcell!r} origin=({pe0!r}, {pn0!r})")
        if not math.isfinite(time_s):
            raise BadMessage(BAD_ARRAY, f"fire patch time {time_s!r}")
        if img.size == 0:
            return None
        if pcell >= self.cell_m * (1.0 - _SAME_CELL_RTOL):
            return self._sample_coarser(img, pe0, pn0, pcell)
        return self._aggregate_finer(img, pe0, pn0, pcell)

    def _place_same_cell(self, patches: list[FirePatch], geo: np.ndarray, times: np.ndarray, h: int, w: int):
        """`_sample_coarser` for P patches of one shape on the map's cell size at once: (flat map
        index, value, time) of every map cell they cover (at most (h + 1) x (w + 1) each); the time
        is one float when all are equal. Same float expressions as the per-patch path, so the same
        cells and values."""
        cell = self.cell_m
        n = len(patches)
        imgs = np.frombuffer(b"".join(p.intensity.data for p in patches), dtype=np.uint8).reshape(n, h, w)
        pe0, pn0, pcell = geo[0], geo[1], geo[2]

        def axis(origin_map: float, origin_patch: np.ndarray, n_patch: int, n_map: int):
            lo = np.maximum(np.ceil((origin_patch - origin_map) / cell - 0.5), 0).astype(np.int64)
            hi = np.minimum(np.ceil((origin_patch + n_patch * pcell - origin_map) / cell - 0.5), n_map).astype(np.int64)
            k = int(max((hi - lo).max(), 0))
            idx = lo[:, None] + np.arange(k)[None, :]
            valid = idx < hi[:, None]
            centre = origin_map + (idx + 0.5) * cell
            src = np.clip(np.floor((centre - origin_patch[:, None]) / pcell[:, None]).astype(np.int64), 0, n_patch - 1)
            return idx, valid, src

        rows, rvalid, pr = axis(self.origin_north_m, pn0, h, self.shape[0])
        cols, cvalid, pc = axis(self.origin_east_m, pe0, w, self.shape[1])
        # Flat indices by broadcast sums (int32: the map and a pass of patches stay far below
        # 2**31 cells), cheaper than 3-D fancy indexing.
        flat = ((rows * self.shape[1]).astype(np.int32)[:, :, None] + cols.astype(np.int32)[:, None, :]).reshape(n, -1)
        t0 = float(times[0])
        one_time = bool((times == t0).all())
        if (rvalid.all() and cvalid.all() and pr.shape[1] == h and pc.shape[1] == w
                and (pr == np.arange(h)).all() and (pc == np.arange(w)).all()):
            # every patch inside the map and on its grid (what a swarm sends): cell for cell
            values = imgs.reshape(-1).astype(np.float32) / np.float32(255.0)
            return flat.reshape(-1), values, (t0 if one_time else np.repeat(times, h * w))
        src = ((np.arange(n, dtype=np.int32) * np.int32(h * w))[:, None, None] + (pr * w).astype(np.int32)[:, :, None]
               + pc.astype(np.int32)[:, None, :]).reshape(n, -1)
        mask = (rvalid[:, :, None] & cvalid[:, None, :]).reshape(n, -1)
        values = imgs.reshape(-1)[src[mask]].astype(np.float32) / np.float32(255.0)
        return flat[mask], values, (t0 if one_time else np.repeat(times, mask.sum(axis=1)))

    def _merge(self, flat: np.ndarray, values: np.ndarray, stamps: np.ndarray | float, updated: np.ndarray) -> None:
        """Fuse observations (flat cell index, value, time: per observation, or one for all),
        oldest time first: per time, the hottest value per cell, then `ingest`'s rule (newer
        replaces, same time keeps the hotter). Marks the cells it changed in `updated`."""
        if flat.size == 0:
            return
        inten = self.intensity.reshape(-1)
        seen_all = self.last_seen_s.reshape(-1)
        # The scratch spans only the flat range the observations touch (a swarm covers a part
        # of a 1024 x 1024 map), not the whole map.
        lo = int(flat.min())
        flat = flat - lo
        scratch = np.empty(int(flat.max()) + 1, dtype=np.float32)
        uniq = [float(stamps)] if isinstance(stamps, float) else np.unique(stamps)
        for t in uniq:
            sel = slice(None) if len(uniq) == 1 else stamps == t
            scratch.fill(-1.0)  # values are >= 0: -1 marks a cell nobody observed at t
            np.maximum.at(scratch, flat[sel], values[sel])
            local = np.flatnonzero(scratch >= 0.0)
            v = scratch[local]
            hit = local + lo
            seen = seen_all[hit]
            newer = t > seen
            if newer.all():  # a round newer than all the map knows of these cells: it replaces
                inten[hit] = v
                seen_all[hit] = t
                updated[hit] = True
                continue
            cur = inten[hit]
            same = t == seen
            inten[hit] = np.where(newer, v, np.where(same, np.maximum(cur, v), cur))
            seen_all[hit] = np.where(newer | same, t, seen)
            updated[hit[newer | same]] = True

    def _sample_coarser(self, img: np.ndarray, pe0: float, pn0: float, pcell: float):
        """Patch cells as large or larger than map cells: each map cell whose centre lies in
        the patch takes the patch cell containing that centre (nearest cell centre)."""
        prow_n, pcol_n = img.shape
        cell = self.cell_m

        def span(origin_map: float, origin_patch: float, n_patch: int, n_map: int) -> tuple[int, int]:
            # map index i has its centre at origin_map + (i + 0.5) * cell; keep those inside
            # [origin_patch, origin_patch + n_patch * pcell).
            lo = math.ceil((origin_patch - origin_map) / cell - 0.5)
            hi = math.ceil((origin_patch + n_patch * pcell - origin_map) / cell - 0.5)
            return max(lo, 0), min(hi, n_map)

        r0, r1 = span(self.origin_north_m, pn0, prow_n, self.shape[0])
        c0, c1 = span(self.origin_east_m, pe0, pcol_n, self.shape[1])
        if r0 >= r1 or c0 >= c1:
            return None
        east, north = self.cell_centre(np.arange(r0, r1), np.arange(c0, c1))
        pr = np.clip(np.floor((north - pn0) / pcell).astype(np.int64), 0, prow_n - 1)
        pc = np.clip(np.floor((east - pe0) / pcell).astype(np.int64), 0, pcol_n - 1)
        values = img[np.ix_(pr, pc)].astype(np.float32) / np.float32(255.0)
        return r0, c0, values

    def _aggregate_finer(self, img: np.ndarray, pe0: float, pn0: float, pcell: float):
        """Patch cells smaller than map cells: each patch cell goes to the map cell holding its
        centre; several patch cells in one map cell combine by max, so a small intense spot
        is not averaged away."""
        prow_n, pcol_n = img.shape
        pn = pn0 + (np.arange(prow_n) + 0.5) * pcell
        pe = pe0 + (np.arange(pcol_n) + 0.5) * pcell
        mr = np.floor((pn - self.origin_north_m) / self.cell_m).astype(np.int64)
        mc = np.floor((pe - self.origin_east_m) / self.cell_m).astype(np.int64)
        row_ok = (mr >= 0) & (mr < self.shape[0])
        col_ok = (mc >= 0) & (mc < self.shape[1])
        if not row_ok.any() or not col_ok.any():
            return None
        img = img[row_ok][:, col_ok]
        mr, mc = mr[row_ok], mc[col_ok]
        # Map indices are non-decreasing with steps of 0 or 1 (patch cells are smaller than
        # map cells), so each map row/col is one contiguous run: reduceat does the max.
        r_starts = np.flatnonzero(np.r_[True, mr[1:] != mr[:-1]])
        c_starts = np.flatnonzero(np.r_[True, mc[1:] != mc[:-1]])
        agg = np.maximum.reduceat(np.maximum.reduceat(img, r_starts, axis=0), c_starts, axis=1)
        values = agg.astype(np.float32) / np.float32(255.0)
        return int(mr[0]), int(mc[0]), values

    def __repr__(self) -> str:
        return (
            f"FireMap(origin=({self.origin_east_m}, {self.origin_north_m}), cell_m={self.cell_m}, "
            f"shape={self.shape}, burning={int(self.burning().sum())})"
        )
