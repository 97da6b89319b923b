"""The adaptation metrics' major change (`firefleet.shift.Shift`) and the adaptation iterations
measured against the fires' growth without drones (`firefleet.adaptation`)."""

from __future__ import annotations

import pytest

from firefleet.adaptation import NoDroneYardstick, adaptation_iterations, no_drone_growth
from firefleet.evaluate import held_out_set
from firefleet.shift import NO_SHIFT, Shift
from firefleet.train import load_train_config
from shared.errors import ConfigError
from sim.scenario import ScenarioConfig


def test_a_shift_turns_strengthens_and_dries_the_scenario_and_keeps_the_rest() -> None:
    cfg = ScenarioConfig(seed=7, wind_speed_mps=3.0, wind_to_deg=300.0, base_moisture=0.08, hotspots=30)
    out = Shift(90.0, 2.0, -0.03).apply(cfg)
    assert out.wind_to_deg == pytest.approx(30.0)  # wraps past north
    assert out.wind_speed_mps == pytest.approx(6.0)
    assert out.base_moisture == pytest.approx(0.05)
    assert (out.seed, out.hotspots, out.grid_cells, out.fire_units) == (7, 30, cfg.grid_cells, cfg.fire_units)
    assert NO_SHIFT.apply(cfg) is cfg and Shift(360.0).is_identity
    # moisture stays in the range the fuel map is drawn in, whatever the delta
    assert Shift(0.0, 1.0, -0.5).apply(cfg).base_moisture == pytest.approx(0.02)
    assert Shift(90.0, 2.0, -0.03).describe() == "the wind turned by 90°, its speed ×2, fuel moisture −0.03"


@pytest.mark.parametrize("kwargs", [{"wind_speed_factor": 0.0}, {"wind_speed_factor": -1.0}, {"moisture_delta": 1.0}])
def test_a_shift_refuses_values_that_make_no_world(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        Shift(**kwargs)


@pytest.mark.parametrize("key, value", [("wind_shift_speed_factor", 0.0), ("moisture_shift", -1.5)])
def test_a_train_config_with_an_impossible_shift_is_a_config_error(key: str, value: float) -> None:
    with pytest.raises(ConfigError, match=key):
        load_train_config(None, {key: value})


def test_the_train_configs_shift_is_what_its_fields_say() -> None:
    cfg = load_train_config(None, {"shift_at": 1, "wind_shift_deg": 45.0, "wind_shift_speed_factor": 1.5, "moisture_shift": -0.02})
    assert cfg.shift() == Shift(45.0, 1.5, -0.02)


def test_evaluation_flies_the_shifted_world_and_a_stronger_drier_wind_grows_the_fire_more() -> None:
    fires = held_out_set(["small"], [10], 1)
    calm = no_drone_growth(fires, 60, 240.0)
    assert no_drone_growth(fires, 60, 240.0, NO_SHIFT) == calm  # deterministic for its seed
    harder = no_drone_growth(fires, 60, 240.0, Shift(90.0, 2.0, -0.03))
    assert calm > 0 and harder > 1.3 * calm


def test_the_yardstick_flies_each_world_once_and_tells_shifted_from_calm() -> None:
    flown: list[Shift] = []

    def counting(vset, grid_cells, cap_s, shift=NO_SHIFT):
        flown.append(shift)
        return no_drone_growth(vset, grid_cells, cap_s, shift)

    fires = held_out_set(["small"], [10], 1)
    ys = NoDroneYardstick(counting)
    calm = ys.growth(fires, 60, 240.0)
    harder = ys.growth(fires, 60, 240.0, Shift(90.0, 2.0, -0.03))
    assert ys.growth(fires, 60, 240, NO_SHIFT) == calm and ys.growth(fires, 60, 240.0, Shift(90.0, 2.0, -0.03)) == harder
    assert flown == [NO_SHIFT, Shift(90.0, 2.0, -0.03)]  # the repeats came from memory
    assert harder > calm
    ys.growth(held_out_set(["small"], [10], 2), 60, 240.0)  # other fires: flown again
    assert len(flown) == 3


def test_adaptation_iterations_count_cycles_until_the_relative_growth_is_back() -> None:
    # absolute growth doubles after a harder shift and never returns to 0.2 km²; relative to the
    # no-drone growth (0.4 before, 1.0 after) the fleet is back at 0.5 on the third cycle
    pre_rel = 0.2 / 0.4
    post = [(1, 0.8 / 1.0), (2, 0.6 / 1.0), (3, 0.5 / 1.0), (4, 0.45 / 1.0)]
    assert adaptation_iterations(pre_rel, post) == 3
    assert adaptation_iterations(0.2, [(i, g * 1.0) for i, g in post]) is None
    assert adaptation_iterations(pre_rel, []) is None
