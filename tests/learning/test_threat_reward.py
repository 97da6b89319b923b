"""The per-drone difference reward credits the fire threat a drone's own water removed."""

from __future__ import annotations

import numpy as np

from sim.threat_reward import ThreatReward
from sim.fire.model import FireModel, FireState

CELL = 10.0


def _fire(wind=(5.0, 0.0)) -> FireModel:
    """A 9 x 9 raster: a burning column at col 4; west of it burnt out, east of it fresh fuel."""
    n = 9
    inten = np.zeros((n, n))
    inten[:, 4] = 0.8
    burnt = np.zeros((n, n), bool)
    burnt[:, :4] = True
    st = FireState(intensity=inten, fuel=np.where(burnt, 0.0, 1.0), moisture=np.full((n, n), 0.05),
                   burnable=np.ones((n, n), bool), burnt=burnt)
    return FireModel(st, CELL, wind, np.random.default_rng(0))


def _pos(row: int, col: int) -> np.ndarray:
    return np.array([[(col + 0.5) * CELL, (row + 0.5) * CELL]])


def _spray(fire: FireModel, credit: ThreatReward, pos: np.ndarray, liters: np.ndarray) -> None:
    credit.before_water(pos, liters)
    fire.apply_water(pos, liters)
    credit.after_water()


def test_water_on_the_head_of_the_fire_earns_more_than_on_its_back() -> None:
    # Wind blows east, towards the fuel: the burning column is the head. Blowing west, the
    # same cells back onto burnt ground and only their flank neighbours can still ignite.
    head, back = _fire((5.0, 0.0)), _fire((-5.0, 0.0))
    got = []
    for fire in (head, back):
        credit = ThreatReward(fire, 1)
        _spray(fire, credit, _pos(4, 4), np.array([2.0]))
        got.append(float(credit(None, None, None)[0]))  # type: ignore[arg-type]
    assert got[0] > 1.5 * got[1] > 0.0


def test_no_fire_under_the_water_no_credit_and_the_credit_resets() -> None:
    fire = _fire()
    credit = ThreatReward(fire, 2)
    _spray(fire, credit, np.vstack([_pos(4, 6), _pos(4, 1)]), np.array([2.0, 2.0]))  # fuel, burnt
    assert credit(None, None, None).tolist() == [0.0, 0.0]  # type: ignore[arg-type]
    _spray(fire, credit, np.vstack([_pos(4, 4), _pos(4, 6)]), np.array([2.0, 0.0]))
    first = credit(None, None, None)  # type: ignore[arg-type]
    assert first[0] > 0.0 and first[1] == 0.0
    assert credit(None, None, None).tolist() == [0.0, 0.0]  # type: ignore[arg-type]


def test_drones_on_one_cell_share_its_credit_by_their_litres() -> None:
    alone, pair = _fire(), _fire()
    c1 = ThreatReward(alone, 1)
    _spray(alone, c1, _pos(2, 4), np.array([3.0]))
    c2 = ThreatReward(pair, 2)
    _spray(pair, c2, np.vstack([_pos(2, 4), _pos(2, 4)]), np.array([1.0, 2.0]))
    one, two = float(c1(None, None, None)[0]), c2(None, None, None)  # type: ignore[arg-type]
    assert np.isclose(two.sum(), one) and np.isclose(two[1], 2 * two[0])


def test_the_swarm_flags_choose_the_reward_and_refuse_it_on_a_fire_it_cannot_read() -> None:
    import argparse

    import pytest

    from shared.errors import ConfigError
    from sim.cli import add_pacing_args, add_scenario_args, swarm_config_from_args

    p = argparse.ArgumentParser()
    add_scenario_args(p)
    add_pacing_args(p)
    assert swarm_config_from_args(p.parse_args([])).reward == "onboard"
    assert swarm_config_from_args(p.parse_args([])).training == "wait"
    assert swarm_config_from_args(p.parse_args(["--training", "overlap"])).training == "overlap"
    assert swarm_config_from_args(p.parse_args(["--reward", "threat"])).reward == "threat"
    with pytest.raises(ConfigError, match="--fire-model grid"):
        swarm_config_from_args(p.parse_args(["--reward", "threat", "--fire-model", "rothermel"]))


def test_a_world_trained_on_threat_credits_the_drones_that_spray_fire() -> None:
    from firefleet.evaluate import training_scenario
    from firefleet.world import TeacherPolicies, World, WorldConfig
    from shared.codec import unpack_array

    w = World(training_scenario(7, "medium", 10, grid_cells=100), TeacherPolicies(), WorldConfig(agents=40, reward_region="threat"))
    w.run(240.0, stop_when_contained=False)
    rewards = [unpack_array(b.rewards, "float32", 1) for b in w.end_episode(0) if b.actions.shape[0]]
    flat = np.concatenate(rewards)
    assert flat.min() >= 0.0 and (flat > 0).any()
