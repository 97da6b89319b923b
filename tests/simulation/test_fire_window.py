"""The grid fire computes only about its burning cells and wet cells (sim/fire/model.py): the
result must be the full-raster update's, bit for bit, and the generator must end where the
full raster's draw leaves it, so every seeded figure stays the same."""

import copy

import numpy as np

from sim.fire import model as fm
from sim.scenario import ScenarioConfig, build_scenario


def full_raster_step(m: fm.FireModel, dt_s: float) -> None:
    """The update as it was before the window (every cell, every step)."""
    s, p = m.s, m.p
    burning = m.burning()
    dry = np.clip(1.0 - s.moisture / p.moisture_of_extinction, 0.0, 1.0)
    receptive = s.burnable & ~s.burnt & ~burning & (s.fuel > 0.05) & (dry > 0)
    if burning.any() and receptive.any():
        hazard = np.zeros(m.shape, dtype=np.float64)
        src = np.where(burning, s.intensity, 0.0)
        for dr, dc in fm._OFFSETS:
            dist = np.hypot(dr, dc)
            w = np.exp(p.wind_coupling_s_per_m * float((np.array([dc, dr]) / dist) @ m.wind_en_mps))
            hazard += fm._shift(src, dr, dc) * (w / dist)
        hazard *= p.spread_rate_per_s * s.fuel * dry
        prob = 1.0 - np.exp(-hazard * dt_s)
        ignite = receptive & (m.rng.random(m.shape) < prob)
        s.intensity[ignite] = fm.IGNITION_INTENSITY
        burning = burning | ignite
    peak = np.clip(s.fuel * 1.6, 0.0, 1.0) * dry
    grow = burning & (s.intensity < peak)
    s.intensity[grow] = np.minimum(peak[grow], s.intensity[grow] + p.growth_per_s * dt_s)
    s.fuel[burning] = np.maximum(0.0, s.fuel[burning] - p.burn_rate_per_s * s.intensity[burning] * dt_s)
    out = burning & (s.fuel <= 0.02)
    s.intensity[out] = 0.0
    s.burnt |= out
    evaporated = s.water_on_cell_l * min(1.0, p.drying_per_s * dt_s)
    s.water_on_cell_l -= evaporated
    s.moisture = np.maximum(m._ambient_moisture, s.moisture - evaporated / p.wetting_l_per_moisture)
    m.time_s += dt_s


def full_raster_water(m: fm.FireModel, pos_en_m: np.ndarray, liters: np.ndarray) -> float:
    _ = m._ambient_moisture
    rows, cols = m.cells_of(pos_en_m)
    ok = (liters > 0) & (rows >= 0) & (rows < m.shape[0]) & (cols >= 0) & (cols < m.shape[1])
    if not ok.any():
        return 0.0
    s, p = m.s, m.p
    water = np.zeros(m.shape, dtype=np.float64)
    np.add.at(water, (rows[ok], cols[ok]), liters[ok])
    hit = water > 0
    need = p.water_to_extinguish_l * np.maximum(s.fuel[hit], 0.2)
    s.intensity[hit] = np.maximum(0.0, s.intensity[hit] - water[hit] / need)
    s.intensity[hit & (s.intensity < fm.EXTINCT_INTENSITY)] = 0.0
    s.water_on_cell_l[hit] += water[hit]
    s.moisture[hit] += water[hit] / p.wetting_l_per_moisture
    m.water_applied_l += float(liters[ok].sum())
    return float(liters[ok].sum())


def test_windowed_fire_is_the_full_raster_update_bit_for_bit() -> None:
    fire = build_scenario(ScenarioConfig(seed=3, hotspots=10, fire_units=1.0, grid_cells=160)).fire
    fire.rng.bit_generator.random_raw()  # odd position in the stream, and a buffered 32-bit half
    fire.rng.integers(0, 2**31, dtype=np.int32)
    ref = copy.deepcopy(fire)
    rng = np.random.default_rng(7)
    start = fire.burning()
    ever = start.copy()
    for k in range(240):
        if k % 3 == 0:  # sprays on burning cells (the same drops, several on one cell), some off the map
            r, c = np.nonzero(fire.burning())
            pick = rng.integers(0, len(r), 40) if len(r) else np.zeros(0, int)
            pos = np.stack([(c[pick] + 0.5) * fire.cell_m, (r[pick] + 0.5) * fire.cell_m], 1)
            pos = np.concatenate([pos, pos[:5], [[-50.0, 10.0], [1e9, 1e9]]])
            lit = rng.uniform(0.0, 30.0, len(pos))
            assert fire.apply_water(pos, lit) == full_raster_water(ref, pos, lit)
        fire.step(1.0)
        full_raster_step(ref, 1.0)
        ever |= fire.burning()
        for name in ("intensity", "fuel", "moisture", "burnt", "water_on_cell_l"):
            assert np.array_equal(getattr(fire.s, name), getattr(ref.s, name)), (k, name)
    assert fire.rng.bit_generator.state == ref.rng.bit_generator.state
    assert fire.water_applied_l == ref.water_applied_l and fire.time_s == ref.time_s
    assert ever.sum() > start.sum()  # it spread (the draw mattered); the water then put it out
    assert fire.s.water_on_cell_l.any() and fire.s.moisture.max() > ref._ambient_moisture.max() - 1.0


def test_a_fire_that_burns_out_and_a_generator_without_advance() -> None:
    fire = build_scenario(ScenarioConfig(seed=5, hotspots=3, fire_units=0.2, grid_cells=64)).fire
    fire.rng = np.random.Generator(np.random.MT19937(11))  # no skipping: the full draw
    ref = copy.deepcopy(fire)
    fire.s.fuel[:] = np.minimum(fire.s.fuel, 0.04)  # nothing receptive: no draw at all
    ref.s.fuel[:] = fire.s.fuel
    for _ in range(60):
        fire.step(5.0)
        full_raster_step(ref, 5.0)
    for name in ("intensity", "fuel", "moisture", "burnt"):
        assert np.array_equal(getattr(fire.s, name), getattr(ref.s, name)), name
    assert np.array_equal(fire.rng.random(8), ref.rng.random(8))  # the same place in the stream
