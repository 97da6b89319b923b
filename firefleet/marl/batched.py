"""Many copies of a PettingZoo ParallelEnv stepped in one loop, one TensorDict per step.

torchrl's `PettingZooWrapper` in a `SerialEnv` builds a TensorDict, encodes every agent's
observation through its spec and looks attributes up through `nn.Module.__getattr__` for each
copy at each step: on mpe2 `simple_spread` that is ~5x the env's own cost (profiled: 7.0 s of
8.4 s in the wrapper for 800 env steps), which makes the paper's 20M frames a day here. This
env keeps the same keys and specs as the wrapper (a wrapper instance gives them) and fills
numpy arrays for all copies, then one TensorDict.

Its limits, refused rather than approximated:
- every agent acts every step and all agents' episodes end together (no masks, no dead agents);
- all copies' episodes end at the same step (fixed-length episodes, as simple_spread's
  `max_cycles`), so a reset is always of every copy. The fire world ends episodes early
  (contained fires) and stays on the wrapper.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from pettingzoo import ParallelEnv
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite
from torchrl.envs import EnvBase, PettingZooWrapper
from torchrl.envs.utils import MarlGroupMapType

GROUP = "agents"


class SyncedEpisodesEnv(EnvBase):
    """`num_envs` copies of `make_env()`, batch_size [num_envs]; copy i is seeded `seed + i` on
    its first reset and continues its own generator after that."""

    def __init__(self, make_env: Callable[[], ParallelEnv], num_envs: int, seed: int | None = 0, device: str = "cpu") -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        proto = PettingZooWrapper(env=make_env(), categorical_actions=True, return_state=True,
                                  group_map=MarlGroupMapType.ALL_IN_ONE_GROUP, device=device)
        self.group_map = {GROUP: list(proto.group_map[GROUP])}
        obs_spec = proto.full_observation_spec[GROUP, "observation"]
        if "action_mask" in proto.full_observation_spec[GROUP].keys():
            raise ValueError("SyncedEpisodesEnv: the env gives action masks (agents that sit out); use PettingZooWrapper")
        self._obs_keys = list(obs_spec.keys()) if isinstance(obs_spec, Composite) else None
        self.full_observation_spec = proto.full_observation_spec.expand(num_envs, *proto.full_observation_spec.shape)
        self.full_action_spec = proto.full_action_spec.expand(num_envs, *proto.full_action_spec.shape)
        self.full_reward_spec = proto.full_reward_spec.expand(num_envs, *proto.full_reward_spec.shape)
        self.full_done_spec = proto.full_done_spec.expand(num_envs, *proto.full_done_spec.shape)
        proto.close()
        self._envs = [make_env() for _ in range(num_envs)]
        self._seed = seed
        self._seeded = False

    # -- torchrl's EnvBase -------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._seed, self._seeded = seed, False

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None and not bool(mask.all()):
            raise RuntimeError("SyncedEpisodesEnv: a reset of some copies only (episodes out of step)")
        firsts, states = [], []
        for i, env in enumerate(self._envs):
            seed = None if self._seeded or self._seed is None else int(self._seed) + i
            obs, _ = env.reset(seed=seed)
            firsts.append(obs)
            states.append(np.asarray(env.state(), np.float32))
        self._seeded = True
        n = len(self._envs)
        out = self._observations(firsts, states)
        for key in ("done", "terminated", "truncated"):
            out[key] = torch.zeros(n, 1, dtype=torch.bool)
            out[GROUP, key] = torch.zeros(n, len(self.group_map[GROUP]), 1, dtype=torch.bool)
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        agents = self.group_map[GROUP]
        actions = tensordict.get((GROUP, "action")).cpu().numpy()
        n, k = len(self._envs), len(agents)
        rew = np.zeros((n, k, 1), np.float32)
        term = np.zeros((n, k, 1), bool)
        trunc = np.zeros((n, k, 1), bool)
        obs_all, states = [], []
        for i, env in enumerate(self._envs):
            obs, r, te, tr, _ = env.step({a: int(actions[i, j]) for j, a in enumerate(agents)})
            states.append(np.asarray(env.state(), np.float32))  # before a reset replaces the world
            if len(obs) != k:
                raise RuntimeError(f"SyncedEpisodesEnv: {k - len(obs)} agents gave no observation (dead agents need the wrapper)")
            for j, a in enumerate(agents):
                rew[i, j, 0], term[i, j, 0], trunc[i, j, 0] = r[a], te[a], tr[a]
            obs_all.append(obs)
        done = term | trunc
        if done.any() and not done.all():
            raise RuntimeError("SyncedEpisodesEnv: episodes ended at different steps (agents or copies out of step)")
        out = self._observations(obs_all, states)
        out[GROUP, "reward"] = torch.from_numpy(rew)
        out[GROUP, "done"], out[GROUP, "terminated"], out[GROUP, "truncated"] = map(torch.from_numpy, (done, term, trunc))
        # the wrapper's root flags: all agents (here: any = all)
        out["done"], out["terminated"], out["truncated"] = (torch.from_numpy(x.all(axis=1)) for x in (done, term, trunc))
        return out

    # -- helpers -----------------------------------------------------------------------------
    def _observations(self, per_env: list[dict], states: list[np.ndarray]) -> TensorDict:
        agents = self.group_map[GROUP]
        n, k = len(per_env), len(agents)
        group = TensorDict({}, [n, k])
        if self._obs_keys is None:
            group["observation"] = torch.from_numpy(np.stack([[o[a] for a in agents] for o in per_env]).astype(np.float32))
        else:
            group["observation"] = TensorDict(
                {key: torch.from_numpy(np.stack([[o[a][key] for a in agents] for o in per_env]).astype(np.float32))
                 for key in self._obs_keys}, [n, k])
        return TensorDict({GROUP: group, "state": torch.from_numpy(np.stack(states))}, [n])

    def close(self, *, raise_if_closed: bool = True) -> None:
        for e in self._envs:
            e.close()
        super().close(raise_if_closed=raise_if_closed)
