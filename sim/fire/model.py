"""A first grid fire model: stochastic cellular spread driven by wind, fuel and moisture,
burn-out, and water suppression.

This is the walking skeleton's fire. Its interface (`step`, `apply_water`, the `intensity`
raster and the area/intensity totals) is what the swarm, the sensors and the experiments
use; the physically faithful Rothermel/elliptical model replaces the internals behind it.

Units: `intensity` is normalised 0..1 (1 = the hottest a cell burns), `fuel` is the
remaining fraction of the cell's burnable load, moisture is a fraction of dry mass.
Rows go north, columns east; cell (0, 0) has its south-west corner at the origin.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

IGNITION_INTENSITY = 0.3
EXTINCT_INTENSITY = 0.02
BURNING_THRESHOLD = 0.05

# 8-neighbour offsets (drow = north, dcol = east) and their unit directions.
_OFFSETS = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)]


@dataclass
class FireParams:
    """Tunable constants of the skeleton model (documented in docs/fire-model.md)."""

    spread_rate_per_s: float = 1.0 / 240.0
    """Ignition hazard of an orthogonal neighbour of a full-intensity cell, calm, dry fuel."""
    wind_coupling_s_per_m: float = 0.35
    """Hazard multiplier exp(c * wind * cos(angle)): head fire faster, backing fire slower."""
    growth_per_s: float = 1.0 / 120.0
    burn_rate_per_s: float = 1.0 / 900.0
    """Fuel fraction consumed per second at full intensity."""
    moisture_of_extinction: float = 0.30
    water_to_extinguish_l: float = 40.0
    """Litres that take a full-intensity cell of dry fuel to out (scaled by fuel load)."""
    wetting_l_per_moisture: float = 200.0
    """Litres on a cell that raise its fuel moisture by 1.0 (fraction)."""
    drying_per_s: float = 1.0 / 1800.0
    """Relative rate at which applied water evaporates."""


@dataclass
class FireState:
    intensity: np.ndarray
    fuel: np.ndarray
    moisture: np.ndarray
    burnable: np.ndarray
    burnt: np.ndarray
    water_on_cell_l: np.ndarray = field(default_factory=lambda: np.zeros(0))


class FireModel:
    """The fire on a raster. Deterministic for the seed of its generator."""

    def __init__(
        self,
        state: FireState,
        cell_m: float,
        wind_en_mps: tuple[float, float],
        rng: np.random.Generator,
        params: FireParams | None = None,
        origin_en_m: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        self.s = state
        if self.s.water_on_cell_l.shape != self.s.intensity.shape:
            self.s.water_on_cell_l = np.zeros_like(self.s.intensity)
        self.cell_m = float(cell_m)
        self.wind_en_mps = np.asarray(wind_en_mps, dtype=np.float64)
        self.rng = rng
        self.p = params or FireParams()
        self.origin_en_m = np.asarray(origin_en_m, dtype=np.float64)
        self.time_s = 0.0
        self.water_applied_l = 0.0

    # -- geometry ----------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return self.s.intensity.shape  # type: ignore[return-value]

    @property
    def cell_area_m2(self) -> float:
        return self.cell_m * self.cell_m

    def cells_of(self, pos_en_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) int arrays for (N, 2) positions; may fall outside the raster."""
        rel = (np.asarray(pos_en_m, dtype=np.float64) - self.origin_en_m) / self.cell_m
        return np.floor(rel[:, 1]).astype(np.int64), np.floor(rel[:, 0]).astype(np.int64)

    # -- observables -------------------------------------------------------------------------
    @property
    def intensity(self) -> np.ndarray:
        return self.s.intensity

    @property
    def burnt(self) -> np.ndarray:
        return self.s.burnt

    @property
    def burnable(self) -> np.ndarray:
        return self.s.burnable

    @property
    def fuel_fraction(self) -> np.ndarray:
        return self.s.fuel

    def burning(self) -> np.ndarray:
        return self.s.intensity > BURNING_THRESHOLD

    def burning_area_m2(self) -> float:
        return float(self.burning().sum()) * self.cell_area_m2

    def total_intensity(self) -> float:
        return float(self.s.intensity.sum())

    # -- dynamics ----------------------------------------------------------------------------
    def step(self, dt_s: float) -> None:
        """Advance `dt_s`. Only the window about the burning cells (one cell of margin: spread
        reaches the 8 neighbours) and the bounding box of wet cells are computed: elsewhere
        nothing can ignite, grow, burn out or dry, so the result is the full-raster update's,
        bit for bit, and the generator draws what the full raster's draw would
        (`_uniforms_rows`). On a 1024^2 raster that is ~100x less work for a 1 km^2 fire."""
        s, p = self.s, self.p
        H, W = self.shape
        burning_all = self.burning()
        live_rows = np.flatnonzero(burning_all.any(axis=1))
        if live_rows.size:
            live_cols = np.flatnonzero(burning_all.any(axis=0))
            r0, r1 = max(int(live_rows[0]) - 1, 0), min(int(live_rows[-1]) + 2, H)
            c0, c1 = max(int(live_cols[0]) - 1, 0), min(int(live_cols[-1]) + 2, W)
            win = (slice(r0, r1), slice(c0, c1))
            intensity, fuel = s.intensity[win], s.fuel[win]  # views: written through
            burning = burning_all[win]
            dry = np.clip(1.0 - s.moisture[win] / p.moisture_of_extinction, 0.0, 1.0)
            receptive = s.burnable[win] & ~s.burnt[win] & ~burning & (fuel > 0.05) & (dry > 0)
            if receptive.any() or self._receptive_anywhere(burning_all):
                hazard = np.zeros(intensity.shape, dtype=np.float64)
                src = np.where(burning, intensity, 0.0)
                wind = self.wind_en_mps
                for dr, dc in _OFFSETS:
                    dist = np.hypot(dr, dc)
                    direction = np.array([dc, dr]) / dist  # east, north of the spread
                    w = np.exp(p.wind_coupling_s_per_m * float(direction @ wind))
                    shifted = _shift(src, dr, dc)
                    hazard += shifted * (w / dist)
                hazard *= p.spread_rate_per_s * fuel * dry
                prob = 1.0 - np.exp(-hazard * dt_s)
                ignite = receptive & (self._uniform_rows(r0, r1)[:, c0:c1] < prob)
                intensity[ignite] = IGNITION_INTENSITY
                burning = burning | ignite
            # growth towards a peak set by fuel and dryness, then consumption and burn-out
            peak = np.clip(fuel * 1.6, 0.0, 1.0) * dry
            grow = burning & (intensity < peak)
            intensity[grow] = np.minimum(peak[grow], intensity[grow] + p.growth_per_s * dt_s)
            fuel[burning] = np.maximum(0.0, fuel[burning] - p.burn_rate_per_s * intensity[burning] * dt_s)
            out = burning & (fuel <= 0.02)
            intensity[out] = 0.0
            s.burnt[win] |= out
        # applied water evaporates and the fuel dries back towards its ambient moisture (a dry
        # cell's moisture is at its ambient already: only the wet box changes)
        ambient = self._ambient_moisture
        wet_rows = np.flatnonzero(s.water_on_cell_l.any(axis=1))
        if wet_rows.size:
            wet_cols = np.flatnonzero(s.water_on_cell_l.any(axis=0))
            box = (slice(int(wet_rows[0]), int(wet_rows[-1]) + 1), slice(int(wet_cols[0]), int(wet_cols[-1]) + 1))
            water = s.water_on_cell_l[box]
            evaporated = water * min(1.0, p.drying_per_s * dt_s)
            water -= evaporated
            s.moisture[box] = np.maximum(ambient[box], s.moisture[box] - evaporated / p.wetting_l_per_moisture)
        self.time_s += dt_s

    def _receptive_anywhere(self, burning: np.ndarray) -> bool:
        """Whether any cell of the raster could ignite (the full-raster test the draw hangs on)."""
        s, p = self.s, self.p
        dry = np.clip(1.0 - s.moisture / p.moisture_of_extinction, 0.0, 1.0)
        return bool((s.burnable & ~s.burnt & ~burning & (s.fuel > 0.05) & (dry > 0)).any())

    def _uniform_rows(self, r0: int, r1: int) -> np.ndarray:
        """Rows r0:r1 of `self.rng.random(self.shape)`, leaving the generator where that full
        draw leaves it. PCG64 (`default_rng`) draws one 64-bit output per double, row-major, so
        the rows before and after are skipped with `advance` (its buffered 32-bit half is kept,
        as a float draw keeps it); any other generator draws the full raster."""
        H, W = self.shape
        bg = self.rng.bit_generator
        if type(bg) is not np.random.PCG64:
            return self.rng.random(self.shape)[r0:r1]
        buffered = bg.state
        bg.advance(r0 * W)
        out = self.rng.random((r1 - r0, W))
        bg.advance((H - r1) * W)
        state = bg.state
        state["has_uint32"], state["uinteger"] = buffered["has_uint32"], buffered["uinteger"]
        bg.state = state
        return out

    @property
    def _ambient_moisture(self) -> np.ndarray:
        if not hasattr(self, "_ambient"):
            self._ambient = self.s.moisture.copy()
        return self._ambient

    def apply_water(self, pos_en_m: np.ndarray, liters: np.ndarray) -> float:
        """Drop `liters[i]` of water on the cell under each position; returns litres that hit the map."""
        _ = self._ambient_moisture  # remember the ambient moisture before the first wetting
        liters = np.asarray(liters, dtype=np.float64)
        rows, cols = self.cells_of(pos_en_m)
        ok = (liters > 0) & (rows >= 0) & (rows < self.shape[0]) & (cols >= 0) & (cols < self.shape[1])
        if not ok.any():
            return 0.0
        s, p = self.s, self.p
        # per hit cell, summed in drop order as a raster-wide np.add.at would (same bits), but
        # touching only the hit cells
        cells, inverse = np.unique(rows[ok] * self.shape[1] + cols[ok], return_inverse=True)
        water = np.zeros(cells.size, dtype=np.float64)
        np.add.at(water, inverse, liters[ok])
        hit = np.divmod(cells, self.shape[1])
        # Energy balance in spirit: a fuller, hotter cell needs more water for the same effect.
        need = p.water_to_extinguish_l * np.maximum(s.fuel[hit], 0.2)
        left = np.maximum(0.0, s.intensity[hit] - water / need)
        left[left < EXTINCT_INTENSITY] = 0.0
        s.intensity[hit] = left
        s.water_on_cell_l[hit] += water
        s.moisture[hit] += water / p.wetting_l_per_moisture
        total = float(liters[ok].sum())
        self.water_applied_l += total
        return total

    def snapshot(self) -> dict[str, np.ndarray]:
        return {k: getattr(self.s, k).copy() for k in ("intensity", "fuel", "moisture", "burnt")}


def _shift(a: np.ndarray, dr: int, dc: int) -> np.ndarray:
    """out[r, c] = a[r - dr, c - dc] with zeros shifted in (the source is dr, dc behind)."""
    out = np.zeros_like(a)
    rows, cols = a.shape
    rs_dst = slice(max(dr, 0), rows + min(dr, 0))
    rs_src = slice(max(-dr, 0), rows + min(-dr, 0))
    cs_dst = slice(max(dc, 0), cols + min(dc, 0))
    cs_src = slice(max(-dc, 0), cols + min(-dc, 0))
    out[rs_dst, cs_dst] = a[rs_src, cs_src]
    return out
