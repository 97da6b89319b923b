"""What the station knows about the ground under and around the fire: an optional layer.

The fused fire map (`fusion.FireMap`) only says what burns and how hard. The danger quotient
of an edge also needs what the fire runs into: fuel (it keeps going), water or rock (it
stops), settlements (values at risk). The station has no such layer of its own, so phase 1
takes one when a caller has it -- the in-process `World` passes the simulator's fuel and
burnable rasters; a real deployment would load a LANDFIRE-style fuel map and a map of
values at risk. Without one, `decompose` treats the ground ahead as unknown fuel with
nothing at risk, which is the cautious reading (the fire is assumed to keep burning).

Geometry is the `FireMap`'s: cell (0, 0) has its south-west corner at the origin; rows go
north, columns east. The terrain raster need not cover the same area as the fire map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Terrain:
    """Static rasters beside the fire map.

    `fuel` is the burnable fuel fraction 0..1: 0 where nothing burns (open water, rock,
    bare ground, roads), 1 for a full fuel load. `value` is the value at risk 0..1: 1 for a
    settlement or critical infrastructure, 0 for open country.
    """

    origin_east_m: float
    origin_north_m: float
    cell_m: float
    fuel: np.ndarray
    value: np.ndarray

    def __post_init__(self) -> None:
        fuel = np.asarray(self.fuel, dtype=np.float64)
        value = np.asarray(self.value, dtype=np.float64)
        if fuel.ndim != 2 or fuel.shape != value.shape or fuel.size == 0:
            raise ValueError(f"terrain fuel and value must be the same non-empty 2-D shape, got {fuel.shape} and {value.shape}")
        if not self.cell_m > 0:
            raise ValueError(f"terrain cell_m must be > 0, got {self.cell_m}")
        # frozen: store the validated float copies
        object.__setattr__(self, "fuel", np.clip(np.nan_to_num(fuel, nan=1.0), 0.0, 1.0))
        object.__setattr__(self, "value", np.clip(np.nan_to_num(value, nan=0.0), 0.0, 1.0))

    def sample(self, east, north) -> tuple[np.ndarray, np.ndarray]:
        """(fuel, value) at the points; outside the raster: fuel 1 (unknown: assume it burns),
        value 0 (nothing known to be at risk)."""
        east = np.asarray(east, dtype=np.float64)
        north = np.asarray(north, dtype=np.float64)
        cols = np.floor((east - self.origin_east_m) / self.cell_m).astype(np.int64)
        rows = np.floor((north - self.origin_north_m) / self.cell_m).astype(np.int64)
        inside = (rows >= 0) & (rows < self.fuel.shape[0]) & (cols >= 0) & (cols < self.fuel.shape[1])
        r, c = np.where(inside, rows, 0), np.where(inside, cols, 0)
        fuel = np.where(inside, self.fuel[r, c], 1.0)
        value = np.where(inside, self.value[r, c], 0.0)
        return fuel, value


__all__ = ["Terrain"]
