"""A BenchMARL task over any `firefleet.marl.envs` factory (the fire world, mpe2 simple_spread).

BenchMARL 1.5.2's own PettingZoo tasks fail with pettingzoo 1.27 (torchrl imports
`pettingzoo.mpe`, which moved to mpe2) and know no custom env, so this TaskClass builds
torchrl's `PettingZooWrapper` around the factory itself. The factory is a `"module:callable"`
string in the task config: BenchMARL pickles the task, and a callable does not pickle.

Keys the algorithms see (one group, "agents", all agents in it):
- actor input: (agents, observation, obs)
- MAPPO critic input (firefleet.marl.mappo): (agents, observation) = obs + critic features
- QMIX mixer state: "state" (the env's `state()`)
- (agents, action_mask) where the env's infos give one (the fire world's inactive drones)
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Callable

from benchmarl.environments.common import TaskClass
from torchrl.data import Composite
from torchrl.envs import EnvBase, PettingZooWrapper
from torchrl.envs.utils import MarlGroupMapType

from firefleet.marl.batched import SyncedEpisodesEnv
from firefleet.marl.envs import make

GROUP = "agents"


class ParallelEnvTask(TaskClass):
    """config: {"factory": "module:callable", "kwargs": {...}, "max_steps": int, "batched": bool (optional)}.

    batched: the copies BenchMARL collects from are one `SyncedEpisodesEnv` (one TensorDict per
    step for all of them) instead of a SerialEnv of wrappers: for fixed-length episodes only."""

    def __init__(self, name: str, config: dict) -> None:
        for key in ("factory", "kwargs", "max_steps"):
            if key not in config:
                raise ValueError(f"task {name}: config needs {key!r}, got {sorted(config)}")
        super().__init__(name=name, config=config)

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device) -> Callable[[], EnvBase]:
        cfg = copy.deepcopy(self.config)
        if cfg.get("batched"):
            return lambda: SyncedEpisodesEnv(lambda: make(cfg["factory"], **cfg["kwargs"]), num_envs, seed, device)

        built = itertools.count()

        def build() -> EnvBase:
            # BenchMARL's SerialEnv calls this once per copy; the same seed in each made every
            # copy play the same episodes (8 identical simple_spread layouts per batch), so copy k
            # gets seed + k (the first, and a one-copy run, keep `seed`)
            k = next(built)
            env = PettingZooWrapper(env=make(cfg["factory"], **cfg["kwargs"]), categorical_actions=True, return_state=True,
                                    group_map=MarlGroupMapType.ALL_IN_ONE_GROUP, device=device,
                                    seed=None if seed is None else seed + k)
            return env

        return build

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return int(self.config["max_steps"])

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    def observation_spec(self, env: EnvBase) -> Composite:
        """The actor's input: only (agents, observation, obs), never the critic features."""
        spec = env.full_observation_spec_unbatched.clone()
        out = Composite(device=spec.device)
        for group in self.group_map(env):
            inner = spec[group, "observation"]
            out[group] = Composite({"observation": Composite({"obs": inner["obs"]}, shape=inner.shape)}, shape=spec[group].shape)
        return out

    def critic_observation_spec(self, env: EnvBase) -> Composite:
        """The MAPPO critic's per-agent input: the whole (agents, observation) = obs + critic."""
        spec = env.full_observation_spec_unbatched.clone()
        return Composite({g: Composite({"observation": spec[g, "observation"]}, shape=spec[g].shape) for g in self.group_map(env)})

    def state_spec(self, env: EnvBase) -> Composite | None:
        spec = env.full_observation_spec_unbatched
        if "state" in spec.keys():
            return Composite({"state": spec["state"].clone()})
        return None

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        spec = env.full_observation_spec_unbatched.clone()
        out = Composite()
        for group in self.group_map(env):
            if "action_mask" in spec[group].keys():
                out[group] = Composite({"action_mask": spec[group, "action_mask"]}, shape=spec[group].shape)
        return None if out.is_empty() else out

    def info_spec(self, env: EnvBase) -> Composite | None:
        spec = env.full_observation_spec_unbatched.clone()
        out = Composite()
        for group in self.group_map(env):
            if "info" in spec[group].keys():
                out[group] = Composite({"info": spec[group, "info"]}, shape=spec[group].shape)
        return None if out.is_empty() else out

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    @staticmethod
    def env_name() -> str:
        return "firefleet_marl"
