"""`sim.env`'s fire world on a scenario the caller builds (the scalability experiment's
one-hotspot-per-agent tiles), for BenchMARL to train on and for flying the trained policy.

`sim.env.FireFleetParallelEnv` always flies `sim.scenario.training_scenario` fires; this
subclass changes only which scenario `reset` builds, so the observation, action, reward,
masks, termination and `state()` are sim.env's own (the very env the algorithms comparison
trains on). The scenario is a `"module:callable"` string plus keyword arguments (BenchMARL
pickles the task, and a callable does not pickle), called as `callable(**kwargs, seed=s)`
for the episode's fire seed `s`; `ScenarioParallelEnv` also takes a plain callable, for a
flight on one given scenario.

No torch here.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

import numpy as np

from firefleet.world import World
from sim.env import EnvConfig, FireFleetParallelEnv, _GivenActions
from sim.scenario import HELD_OUT_SEED_BASE, Scenario

ScenarioFn = Callable[[int], Scenario]
"""fire seed -> the episode's scenario."""


def scenario_from(spec: str, kwargs: dict[str, Any]) -> ScenarioFn:
    """`"module:callable"` + kwargs -> fire seed -> `callable(**kwargs, seed=seed)`."""
    module, _, name = spec.partition(":")
    if not module or not name:
        raise ValueError(f"scenario must be 'module:callable', got {spec!r}")
    fn = getattr(importlib.import_module(module), name)
    return lambda seed: fn(**kwargs, seed=int(seed))


class ScenarioParallelEnv(FireFleetParallelEnv):
    """The fire world whose episodes fly `scenario(fire_seed)` instead of a training fire."""

    def __init__(self, config: EnvConfig, scenario: ScenarioFn) -> None:
        super().__init__(config)
        self._scenario = scenario

    @property
    def world(self) -> World | None:
        """The current episode's world (kept after the episode ends, for its ground truth)."""
        return self._world

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        # FireFleetParallelEnv.reset line for line, the scenario aside (sim.env has no hook for it).
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._next_fire_seed = int(seed)
        fire_seed = self._next_fire_seed
        self._next_fire_seed = fire_seed if self.config.fixed_fire else int(self._rng.integers(0, HELD_OUT_SEED_BASE))
        self._source = _GivenActions(self.config.agents)
        self._world = World(self._scenario(fire_seed), self._source, self._world_config(fire_seed))
        self.fire_seed = fire_seed
        self._cycles = 0
        self.agents = list(self.possible_agents)
        self._pending = self._world.next_decision()
        return self._observations(self._pending), self._infos(self._pending)


def scenario_env(scenario: str, scenario_kwargs: dict[str, Any], **kwargs: Any) -> ScenarioParallelEnv:
    """`ScenarioParallelEnv` from a `"module:callable"` scenario; other kwargs are EnvConfig's."""
    return ScenarioParallelEnv(EnvConfig(**kwargs), scenario_from(scenario, dict(scenario_kwargs)))
