"""ParallelEnv factories for BenchMARL: the fire world (`sim.env`) and mpe2 `simple_spread`,
each with the per-agent critic input a MAPPO critic reads beside the actor's observation.

Every agent's observation becomes a Dict {"obs": the actor's observation, "critic": the
critic's extra features}. torchrl's PettingZooWrapper turns it into the nested keys
(group, "observation", "obs") and (group, "observation", "critic"); `firefleet.marl.task`
gives the actor only "obs", `firefleet.marl.mappo`'s critic both (Yu et al. 2022's
agent-specific global state: the agent's own features next to the world's). `state()`
stays the global state a QMIX mixer conditions on.

- fire world: critic = the agent's row of `sim.env`'s critic state (sim.critic_state,
  88 floats: threat around the drone and its target, refill distance, crowding, fire total).
- simple_spread: critic = the env's state (the concatenated observations of all agents,
  Yu et al.'s MPE global state).

No torch here: the factories are plain PettingZoo.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv


class CriticFeatures(ParallelEnv):
    """Wraps a ParallelEnv with `state()`: observations become {"obs", "critic"} dicts.

    `rows=True`: agent i's critic features are `state()` split into equal rows, row i (the
    fire world's agent-specific states); `rows=False`: every agent gets the whole state."""

    def __init__(self, env: ParallelEnv, rows: bool) -> None:
        self.env = env
        self.rows = rows
        self.possible_agents = list(env.possible_agents)
        self.agents: list[str] = []
        self.metadata = dict(getattr(env, "metadata", {}))
        self.render_mode = None
        n, state_dim = len(self.possible_agents), int(env.state_space.shape[0])
        if rows and state_dim % n:
            raise ValueError(f"state of {state_dim} floats does not split into {n} agent rows")
        self._critic_dim = state_dim // n if rows else state_dim
        crit = spaces.Box(-np.inf, np.inf, (self._critic_dim,), np.float32)
        self.observation_spaces = {a: spaces.Dict({"obs": env.observation_space(a), "critic": crit}) for a in self.possible_agents}
        self._state: np.ndarray | None = None
        """The state read after the last reset or step (mpe2 rebuilds it from every agent's observation)."""
        self.action_spaces = {a: env.action_space(a) for a in self.possible_agents}
        self.state_space = env.state_space

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def _wrap(self, obs: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        if not obs:
            self._state = None
            return {}
        state = self._state = np.asarray(self.env.state(), np.float32)
        out = {}
        for i, a in enumerate(self.possible_agents):
            if a not in obs:
                continue
            crit = state[i * self._critic_dim:(i + 1) * self._critic_dim] if self.rows else state
            out[a] = {"obs": np.asarray(obs[a], np.float32), "critic": crit}
        return out

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        self.agents = list(self.env.agents)
        return self._wrap(obs), infos

    def step(self, actions: dict[str, Any]):
        # The state after the step must be read before the episode's end clears the env.
        obs, rew, term, trunc, infos = self.env.step(actions)
        wrapped = self._wrap(obs)
        self.agents = list(self.env.agents)
        return wrapped, rew, term, trunc, infos

    def state(self) -> np.ndarray:
        return self._state if self._state is not None else np.asarray(self.env.state(), np.float32)

    def render(self) -> None:
        return None

    def close(self) -> None:
        self.env.close()


def firefleet(**kwargs: Any) -> CriticFeatures:
    """`sim.env.parallel_env(**kwargs)` with each agent's critic-state row as its critic input.

    The fire world's infos carry `action_mask` (only hover while an agent is inactive), which
    torchrl turns into the masked categorical the actors sample from."""
    from sim.env import parallel_env

    kwargs = {**kwargs, "state": True}
    return CriticFeatures(parallel_env(**kwargs), rows=True)


def firefleet_scenario(**kwargs: Any) -> CriticFeatures:
    """`firefleet.marl.scenario_env.scenario_env(**kwargs)` (the fire world on a given scenario,
    e.g. the scalability tiles) with each agent's critic-state row, as `firefleet`."""
    from firefleet.marl.scenario_env import scenario_env

    kwargs = {**kwargs, "state": True}
    return CriticFeatures(scenario_env(**kwargs), rows=True)


def simple_spread(**kwargs: Any) -> CriticFeatures:
    """mpe2 `simple_spread_v3.parallel_env(**kwargs)` (discrete actions), critic = global state."""
    from mpe2 import simple_spread_v3

    kwargs = {"continuous_actions": False, **kwargs}
    return CriticFeatures(simple_spread_v3.parallel_env(**kwargs), rows=False)


FACTORIES = {"firefleet": "firefleet.marl.envs:firefleet", "simple_spread": "firefleet.marl.envs:simple_spread",
             "firefleet_scenario": "firefleet.marl.envs:firefleet_scenario"}
"""Env name -> the `module:callable` string BenchMARL's task builds it from."""


def make(factory: str, **kwargs: Any) -> ParallelEnv:
    """Build a ParallelEnv from a `module:callable` string."""
    import importlib

    module, _, name = factory.partition(":")
    if not module or not name:
        raise ValueError(f"env factory must be 'module:callable', got {factory!r}")
    return getattr(importlib.import_module(module), name)(**kwargs)
