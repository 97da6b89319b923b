"""The fire world as a PettingZoo ParallelEnv, for outside MARL libraries (BenchMARL/torchrl,
XuanCe, ...): the very task the two-phase fleet faces, with a learner choosing the actions.

    from sim.env import parallel_env
    env = parallel_env(agents=25, seed=0)          # keyword args: EnvConfig's fields
    obs, infos = env.reset(seed=0)
    obs, rewards, terminations, truncations, infos = env.step({a: 0 for a in env.agents})

Nothing here is a second copy of the fire, the vehicles, the observation or the reward: the
env drives `firefleet.world.World` (simulated fleet + the drones' `AgentRuntime` + the
station's phase-1 `plan_round` every report round + the training rewards) one decision step
at a time. `World.next_decision` stops each deciding tick between the runtime's two halves
(`AgentRuntime.prepare` / `act`); the env hands the observations out, and the runtime's policy
store is `_GivenActions`, whose runners return the actions the learner gave. So a step of this
env is a step of `World.run`, and a learner's actions go through the same decoding, refill
cycle and failsafe as a policy's.

- Agents: the swarm's ids (`sw1-00000`, ...), all of them live until the episode ends.
- Observation: `shared.observation` (OBS_DIM float32), phase 1's activity target included.
- Action: `shared.action` (Discrete(18): 9 motions x spray).
- Reward: per agent, the world's reward of the step the action opened (`reward`: "threat",
  sim.threat_reward, by default; "view"/"sprayed": the onboard reward; "team": the fused-map
  activity reward).
- Inactive agents: an agent with no activity, refilling (flying home, landing, refilling) or
  held by a failsafe still gets an observation and a reward, but its action is ignored (the
  runtime flies it): `infos[agent]["active"]` is False and `infos[agent]["action_mask"]`
  allows only 0 (hover), so masked learners see the one effective choice.
- Episode: terminated for every agent when no cell burns any more; truncated after
  `max_cycles` decision steps.
- `state()`: the centralised critic's agent-specific states (sim.critic_state, the one the
  fleet's own MAPPO-style critic learns from), concatenated in `possible_agents` order:
  float32[agents * STATE_DIM]; agent i's row is `state()[i * STATE_DIM:(i + 1) * STATE_DIM]`.
- Seeding: `reset(seed=s)` flies training fire `s` (sim.scenario.training_scenario, never a
  held-out seed); each later `reset()` draws a fresh training fire from a generator seeded
  by `s` (or the same fire again with `fixed_fire=True`).

sim never imports ground_station; this module alone reaches phase 1 through firefleet.world,
the in-process loop (tests/architecture keeps that the only such path).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from edge_agent.runtime import DecisionStep
from firefleet.world import World, WorldConfig
from shared.action import N_ACTIONS
from shared.activities import ActivityType
from shared.critic_state import STATE_DIM
from shared.groups import Group
from shared.ids import swarm_agent_id
from shared.observation import LAYOUT, OBS_DIM
from sim.scenario import FIRE_SIZES_FU, HELD_OUT_SEED_BASE, training_scenario

ENV_NAME = "firefleet_v0"
"""Bumped when what a learner sees or earns changes (PettingZoo's versioned names)."""
REWARDS = ("threat", "view", "sprayed", "team")


@dataclass(frozen=True)
class EnvConfig:
    agents: int = 25
    """Drones (the fleet mix 50:35:15 of shared.groups); 25 is the algorithm comparison's size."""
    size: str = "medium"
    """Initial fire size class (sim.scenario.FIRE_SIZES_FU)."""
    hotspots: int = 10
    grid_cells: int = 200
    """Fire raster side, cells of 30 m (the training fires' 200; smaller is faster)."""
    seed: int = 0
    """The first reset's training fire when reset() gets no seed (must be < HELD_OUT_SEED_BASE)."""
    reward: str = "threat"
    """"threat" (sim.threat_reward) | "view" | "sprayed" (shared.reward onboard) | "team"."""
    max_cycles: int = 60
    """Decision steps per episode before truncation (60 x 5 s = training's 300 s episode)."""
    decision_period_s: float = 5.0
    """Simulated seconds between decisions (a whole number of 1 s fire ticks)."""
    fixed_fire: bool = False
    """Every reset() without a seed flies the same fire again instead of a fresh one."""
    state: bool = True
    """Compute the critic state for `state()` each step (off: `state()` raises)."""
    id_prefix: str = "sw1"

    def __post_init__(self) -> None:
        if self.agents < 1:
            raise ValueError(f"env agents must be >= 1, got {self.agents}")
        if self.size not in FIRE_SIZES_FU:
            raise ValueError(f"env size must be one of {list(FIRE_SIZES_FU)}, got {self.size!r}")
        if self.reward not in REWARDS:
            raise ValueError(f"env reward must be one of {list(REWARDS)}, got {self.reward!r}")
        if self.max_cycles < 1:
            raise ValueError(f"env max_cycles must be >= 1, got {self.max_cycles}")
        if self.decision_period_s < 1.0 or self.decision_period_s != round(self.decision_period_s):
            raise ValueError(f"env decision_period_s must be a whole number of seconds >= 1, got {self.decision_period_s}")
        if not 0 <= self.seed < HELD_OUT_SEED_BASE:
            raise ValueError(f"env seed must be in [0, {HELD_OUT_SEED_BASE}) (held-out fires are never trained on), got {self.seed}")


@dataclass(frozen=True)
class _Manifest:
    version: int = 0


class _GivenRunner:
    """A policy runner that returns the actions it was built with, for the rows it is asked."""

    manifest = _Manifest()

    def __init__(self, actions: np.ndarray) -> None:
        self.actions = actions

    def sample(self, obs: np.ndarray, rng: np.random.Generator, greedy: bool = False) -> tuple[np.ndarray, np.ndarray]:
        return self.actions, np.zeros(len(self.actions), np.float32)


class _GivenActions:
    """The runtime's policy store: every line flies the actions the env's caller gave.

    `runners_for` is the runtime's hook for stores that split a line's agents themselves
    (firefleet.world.StagedPolicies); here it hands each batch its own agents' actions."""

    def __init__(self, n_agents: int) -> None:
        self.actions = np.zeros(n_agents, np.int64)

    def runner(self, group: Group, activity: ActivityType) -> _GivenRunner:
        return _GivenRunner(self.actions)

    def version(self, group: Group, activity: ActivityType) -> int:
        return 0

    def runners_for(self, group: Group, activity: ActivityType, idx: np.ndarray) -> list[tuple[np.ndarray, object]]:
        return [(idx, _GivenRunner(self.actions[idx]))]


def _observation_bounds() -> tuple[np.ndarray, np.ndarray]:
    """Per-feature bounds of shared.observation; velocity and wind are left open (a gust or a
    vehicle settling may exceed the nominal scale, and an observation must never fall outside)."""
    low, high = np.zeros(OBS_DIM, np.float32), np.ones(OBS_DIM, np.float32)
    s = LAYOUT.slices
    low[s["target_dir"]] = -1.0
    high[s["target_dist"]] = 3.0
    for name in ("velocity", "wind"):
        low[s[name]], high[s[name]] = -np.inf, np.inf
    return low, high


class FireFleetParallelEnv(ParallelEnv):
    metadata = {"name": ENV_NAME, "render_modes": [], "is_parallelizable": True}

    def __init__(self, config: EnvConfig = EnvConfig(), render_mode: str | None = None) -> None:
        if render_mode is not None:
            raise ValueError(f"render_mode must be None (no rendering), got {render_mode!r}")
        self.config = config
        self.render_mode = render_mode
        self.max_cycles = config.max_cycles
        """Public so a caller (pettingzoo.test.parallel_api_test does) may change it between episodes."""
        # The ids World gives its agents (swarm_agent_id), fixed for the env's life.
        self.possible_agents: list[str] = [swarm_agent_id(config.id_prefix, i) for i in range(config.agents)]
        self.agents: list[str] = []
        low, high = _observation_bounds()
        self.observation_spaces = {a: spaces.Box(low, high, (OBS_DIM,), np.float32) for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        self.state_space = (spaces.Box(0.0, np.inf, (config.agents * STATE_DIM,), np.float32)
                            if config.state else None)
        self._rng = np.random.default_rng(config.seed)
        self._next_fire_seed = config.seed
        self._world: World | None = None
        self._source = _GivenActions(config.agents)
        self._pending: DecisionStep | None = None
        self._cycles = 0
        self.fire_seed: int | None = None
        """The training fire of the current episode."""

    def _world_config(self, fire_seed: int) -> WorldConfig:
        c = self.config
        return WorldConfig(agents=c.agents, decision_period_s=c.decision_period_s, seed=fire_seed, id_prefix=c.id_prefix,
                           reward_region=c.reward, critic_state=c.state)

    # -- spaces (the same objects every call, so seeding a space sticks) ---------------------
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    # -- episode -------------------------------------------------------------------------------
    def _scenario_for(self, fire_seed: int):
        """The episode's fire: a training fire of the configured size (a subclass flies others,
        e.g. firefleet.marl.scenario_env's tiles)."""
        c = self.config
        return training_scenario(fire_seed, c.size, c.hotspots, c.grid_cells)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._next_fire_seed = int(seed)
        fire_seed = self._next_fire_seed
        self._next_fire_seed = fire_seed if self.config.fixed_fire else int(self._rng.integers(0, HELD_OUT_SEED_BASE))
        self._source = _GivenActions(self.config.agents)
        self._world = World(self._scenario_for(fire_seed), self._source, self._world_config(fire_seed))
        self.fire_seed = fire_seed
        self._cycles = 0
        self.agents = list(self.possible_agents)
        # The first decision: phase 1's first round has run, so every observation has its target.
        self._pending = self._world.next_decision()
        return self._observations(self._pending), self._infos(self._pending)

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            return {}, {}, {}, {}, {}
        assert self._world is not None and self._pending is not None
        pending = self._pending
        given = np.zeros(len(self.possible_agents), np.int64)
        for i, agent in enumerate(self.possible_agents):
            if agent in actions:
                a = int(actions[agent])
                if not 0 <= a < N_ACTIONS:
                    raise ValueError(f"action of {agent} must be in [0, {N_ACTIONS}), got {a}")
                given[i] = a
            elif pending.acting[i]:
                raise KeyError(f"no action for {agent}, which is flying its activity this step")
        self._source.actions[:] = given
        self._world.act(pending)
        self._pending = nxt = self._world.next_decision()
        self._cycles += 1
        terminated = self._world.contained_s is not None
        truncated = not terminated and self._cycles >= self.max_cycles
        obs, infos = self._observations(nxt), self._infos(nxt)
        rewards = {a: float(nxt.rewards[i]) for i, a in enumerate(self.possible_agents)}
        terminations = dict.fromkeys(self.possible_agents, terminated)
        truncations = dict.fromkeys(self.possible_agents, truncated)
        if terminated or truncated:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        if self.state_space is None:
            raise NotImplementedError("built with state=False: no critic state is computed")
        if self._pending is None or self._pending.state is None:
            raise RuntimeError("state() before reset()")
        return self._pending.state.reshape(-1).astype(np.float32, copy=True)

    def render(self) -> None:
        return None

    def close(self) -> None:
        self._world = None
        self._pending = None

    # -- helpers -------------------------------------------------------------------------------
    def _observations(self, step: DecisionStep) -> dict[str, np.ndarray]:
        return {a: step.obs[i] for i, a in enumerate(self.possible_agents)}

    def _infos(self, step: DecisionStep) -> dict[str, dict]:
        only_hover = np.zeros(N_ACTIONS, np.int8)
        only_hover[0] = 1
        every = np.ones(N_ACTIONS, np.int8)
        return {a: {"active": bool(step.acting[i]), "action_mask": (every if step.acting[i] else only_hover).copy()}
                for i, a in enumerate(self.possible_agents)}


def parallel_env(render_mode: str | None = None, **kwargs: Any) -> FireFleetParallelEnv:
    """The fire world as a `pettingzoo.ParallelEnv`; keyword arguments are `EnvConfig`'s fields."""
    return FireFleetParallelEnv(EnvConfig(**kwargs), render_mode=render_mode)


__all__ = ["parallel_env", "FireFleetParallelEnv", "EnvConfig", "ENV_NAME", "REWARDS"]
