"""Scenarios: a landscape, an initial fire of a given size in fire units, hotspots, and a
fleet placed at staging points around the incident. Deterministic for a seed."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.groups import Group, fleet_groups
from shared.units import FIRE_UNIT_M2
from sim.fire.model import FireModel, FireParams, FireState


@dataclass(frozen=True)
class ScenarioConfig:
    seed: int = 1
    grid_cells: int = 160
    cell_m: float = 30.0
    fire_units: float = 0.3
    """Initial burning area in fire units (1 unit = 1 km^2)."""
    hotspots: int = 10
    wind_speed_mps: float = 3.0
    wind_to_deg: float = 45.0
    """Direction the wind blows towards, degrees clockwise from north."""
    base_moisture: float = 0.08
    staging_ring_m: float = 250.0
    """Staging points sit this far outside the initial fire's radius."""
    fire_model: str = "grid"
    """"grid": the skeleton's stochastic grid fire (sim.fire.model); "rothermel": the
    physically based model (sim.fire.rothermel_model) built like the scenario catalogue."""

    def __post_init__(self) -> None:
        for name in ("grid_cells", "cell_m", "fire_units", "hotspots", "wind_speed_mps", "staging_ring_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"scenario {name} must be >= 0, got {getattr(self, name)}")
        if self.fire_model not in ("grid", "rothermel"):
            raise ValueError(f"scenario fire_model must be 'grid' or 'rothermel', got {self.fire_model!r}")
        if not 0 <= self.base_moisture < 1:
            raise ValueError(f"scenario base_moisture must be in [0, 1), got {self.base_moisture}")


HELD_OUT_SEED_BASE = 10_000
"""Evaluation seeds are HELD_OUT_SEED_BASE + i (firefleet.evaluate); training scenarios use seeds below it."""
FIRE_SIZES_FU = {"small": 0.3, "medium": 1.0, "large": 2.0}
"""Initial burning area per size class, fire units (the grid fire's catalogue)."""


def training_scenario(seed: int, size: str = "medium", hotspots: int = 10, grid_cells: int = 200) -> ScenarioConfig:
    """A training fire; refuses held-out seeds so no evaluation scenario is ever trained on."""
    if seed >= HELD_OUT_SEED_BASE:
        raise ValueError(f"training seed {seed} is in the held-out range (>= {HELD_OUT_SEED_BASE})")
    if size not in FIRE_SIZES_FU:
        raise ValueError(f"unknown fire size {size!r}; expected one of {list(FIRE_SIZES_FU)}")
    return ScenarioConfig(seed=seed, fire_units=FIRE_SIZES_FU[size], hotspots=hotspots, grid_cells=grid_cells)


@dataclass
class Scenario:
    config: ScenarioConfig
    fire: FireModel
    fire_centre_en_m: np.ndarray
    fire_radius_m: float

    @property
    def extent_m(self) -> float:
        return self.config.grid_cells * self.config.cell_m

    def staging(self, groups: list[Group]) -> np.ndarray:
        """Home/refill positions (N, 2): evenly around a ring outside the fire."""
        n = len(groups)
        if n == 0:
            return np.zeros((0, 2))
        ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        r = self.fire_radius_m + self.config.staging_ring_m
        pos = self.fire_centre_en_m[None, :] + r * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        return np.clip(pos, 0.0, self.extent_m - 1.0)


def build_scenario(cfg: ScenarioConfig, params: FireParams | None = None) -> Scenario:
    if cfg.fire_model == "rothermel":
        return _build_rothermel(cfg)
    rng = np.random.default_rng(cfg.seed)
    n = cfg.grid_cells
    # Fuel: smooth random field (sum of a few Gaussian bumps) in 0.5..1, with a lake and rocks.
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    fuel = np.full((n, n), 0.75)
    for _ in range(12):
        cy, cx = rng.uniform(0, n, 2)
        sig = rng.uniform(n / 12, n / 5)
        fuel += rng.uniform(-0.25, 0.25) * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * sig**2))
    fuel = np.clip(fuel, 0.45, 1.0)
    burnable = np.ones((n, n), dtype=bool)
    centre = np.array([n / 2, n / 2]) + rng.uniform(-n / 10, n / 10, 2)
    lake_c = rng.uniform(0, n, 2)
    if np.linalg.norm(lake_c - centre) > n / 4:
        burnable &= ((yy - lake_c[0]) ** 2 + (xx - lake_c[1]) ** 2) > (n / 14) ** 2
    moisture = np.clip(cfg.base_moisture + rng.normal(0, 0.01, (n, n)), 0.02, 0.6)
    intensity = np.zeros((n, n))
    # Initial fire: an irregular blob with the requested burning area.
    area_cells = cfg.fire_units * FIRE_UNIT_M2 / (cfg.cell_m**2)
    radius_cells = float(np.sqrt(max(area_cells, 1.0) / np.pi))
    ang = np.arctan2(yy - centre[0], xx - centre[1])
    wobble = 1.0 + 0.15 * np.sin(3 * ang + rng.uniform(0, 6.3)) + 0.1 * np.sin(5 * ang + rng.uniform(0, 6.3))
    dist = np.hypot(yy - centre[0], xx - centre[1]) / wobble
    blob = (dist <= radius_cells) & burnable if cfg.fire_units > 0 else np.zeros((n, n), bool)
    intensity[blob] = 0.35 + 0.1 * rng.random(blob.sum())
    # Hotspots: strong disks inside the fire.
    inside = np.argwhere(blob)
    for _ in range(cfg.hotspots if len(inside) else 0):
        r0, c0 = inside[rng.integers(len(inside))]
        rad = rng.uniform(1.2, 2.6)
        disk = blob & (((yy - r0) ** 2 + (xx - c0) ** 2) <= rad**2)
        intensity[disk] = rng.uniform(0.85, 1.0)
        fuel[disk] = 1.0
    wind_to = np.deg2rad(cfg.wind_to_deg)
    wind_en = (cfg.wind_speed_mps * np.sin(wind_to), cfg.wind_speed_mps * np.cos(wind_to))
    state = FireState(
        intensity=intensity,
        fuel=fuel,
        moisture=moisture,
        burnable=burnable,
        burnt=np.zeros((n, n), dtype=bool),
    )
    model = FireModel(state, cfg.cell_m, wind_en, rng=np.random.default_rng(cfg.seed + 1), params=params)
    centre_en = np.array([(centre[1] + 0.5) * cfg.cell_m, (centre[0] + 0.5) * cfg.cell_m])
    return Scenario(cfg, model, centre_en, radius_cells * cfg.cell_m)


def fleet(n_agents: int) -> list[Group]:
    return fleet_groups(n_agents)


def _build_rothermel(cfg: ScenarioConfig) -> Scenario:
    """The catalogue's construction (synthetic landscape, gusty wind, grown ignition, shrub
    hotspots) at this scenario's size; the fire's reach sets the staging ring."""
    from sim.fire.catalogue import RothermelScenario

    spec = RothermelScenario(name=f"demo-{cfg.seed}", fire_units=max(cfg.fire_units, 0.01), hotspots=cfg.hotspots,
                             seed=cfg.seed, grid_cells=cfg.grid_cells, cell_m=cfg.cell_m,
                             wind_speed_20ft_mps=cfg.wind_speed_mps * 2.0, wind_to_deg=cfg.wind_to_deg)
    model = spec.build()
    reached = np.argwhere(np.isfinite(np.asarray(model.arrival_time_s)))
    centre_rc = reached.mean(axis=0) if len(reached) else np.array([cfg.grid_cells / 2] * 2)
    centre_en = model.origin_en_m + (centre_rc[::-1] + 0.5) * cfg.cell_m
    radius = float(np.sqrt(max(len(reached), 1) * cfg.cell_m**2 / np.pi))
    return Scenario(cfg, model, centre_en, radius)  # type: ignore[arg-type]
