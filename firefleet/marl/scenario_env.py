"""`sim.env`'s fire world on a scenario the caller builds (the scalability experiment's
one-hotspot-per-agent tiles), for BenchMARL to train on and for flying the trained policy.

`sim.env.FireFleetParallelEnv` always flies `sim.scenario.training_scenario` fires; this
subclass changes only which scenario `reset` builds (`_scenario_for`), so the observation, action, reward,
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


from firefleet.world import World
from sim.env import EnvConfig, FireFleetParallelEnv
from sim.scenario import Scenario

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

    def _scenario_for(self, fire_seed: int) -> Scenario:
        return self._scenario(fire_seed)


def scenario_env(scenario: str, scenario_kwargs: dict[str, Any], **kwargs: Any) -> ScenarioParallelEnv:
    """`ScenarioParallelEnv` from a `"module:callable"` scenario; other kwargs are EnvConfig's."""
    return ScenarioParallelEnv(EnvConfig(**kwargs), scenario_from(scenario, dict(scenario_kwargs)))
