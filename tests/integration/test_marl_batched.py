"""`firefleet.marl.batched.SyncedEpisodesEnv`: many mpe2 simple_spread copies as one torchrl env,
the same keys, specs and numbers as stepping each copy by hand, and a clear refusal of what it
cannot do (partial resets, action masks)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import needs_marl

pytestmark = [needs_marl, pytest.mark.timeout(300)]


def _spread():
    from firefleet.marl.envs import simple_spread

    return simple_spread(N=3, max_cycles=25, local_ratio=0.5)


def test_the_batched_env_matches_its_specs_and_each_copy_stepped_by_hand() -> None:
    import torch
    from torchrl.envs.utils import check_env_specs

    from firefleet.marl.batched import SyncedEpisodesEnv

    check_env_specs(SyncedEpisodesEnv(_spread, 4, seed=3))
    env = SyncedEpisodesEnv(_spread, 4, seed=3)
    ref = [_spread() for _ in range(4)]
    first = [r.reset(seed=3 + i)[0] for i, r in enumerate(ref)]  # copy i is seeded seed + i
    td = env.reset()
    for i in range(4):
        np.testing.assert_allclose(td["agents", "observation", "obs"][i, 1].numpy(), first[i]["agent_1"]["obs"])
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(60):  # past two episode ends (25 steps each)
        act = torch.as_tensor(rng.integers(0, 5, (4, 3)))
        td["agents", "action"] = act
        nxt = env.step(td)["next"]
        for i, r in enumerate(ref):
            obs, rew, term, trunc, _ = r.step({f"agent_{j}": int(act[i, j]) for j in range(3)})
            np.testing.assert_allclose(nxt["agents", "reward"][i, :, 0].numpy(), [rew[f"agent_{j}"] for j in range(3)], rtol=1e-6)
            np.testing.assert_allclose(nxt["agents", "observation", "critic"][i, 2].numpy(), obs["agent_2"]["critic"], rtol=1e-6)
            np.testing.assert_allclose(nxt["state"][i].numpy(), obs["agent_0"]["critic"], rtol=1e-6)  # simple_spread: critic = state
            assert bool(nxt["agents", "truncated"][i].all()) == all(trunc.values())
        if bool(nxt["done"].all()):
            resets += 1
            td = env.reset()
            for r in ref:
                r.reset()
        else:
            assert not bool(nxt["done"].any())
            td = nxt
    assert resets == 2


def test_a_reset_of_some_copies_only_is_refused() -> None:
    import torch
    from tensordict import TensorDict

    from firefleet.marl.batched import SyncedEpisodesEnv

    env = SyncedEpisodesEnv(_spread, 2, seed=0)
    env.reset()
    with pytest.raises(RuntimeError, match="some copies only"):
        env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, [2]))


def test_an_env_whose_agents_sit_out_is_refused() -> None:
    from firefleet.marl.batched import SyncedEpisodesEnv
    from firefleet.marl.envs import firefleet

    with pytest.raises(ValueError, match="action masks"):
        SyncedEpisodesEnv(lambda: firefleet(agents=3, size="small", hotspots=10, grid_cells=40, max_cycles=12), 2)


def test_the_serial_copies_benchmarl_collects_from_play_different_episodes() -> None:
    import torch
    from torchrl.envs import SerialEnv

    from firefleet.marl.bench import EnvSpec

    task = EnvSpec("simple_spread", {"N": 3, "max_cycles": 25, "local_ratio": 0.5}, 25).task()
    env = SerialEnv(4, task.get_env_fun(4, False, 0, "cpu"))  # what BenchMARL builds for an unbatched task
    for _ in range(2):  # the first episodes and the ones after a reset
        layouts = env.reset()["agents", "observation", "obs"][:, 0]
        assert len({tuple(torch.round(x, decimals=4).tolist()) for x in layouts}) == 4
    # copy 0 keeps the run's seed: a one-copy run (the fire world's) plays what it played before
    solo = task.get_env_fun(1, False, 0, "cpu")().reset()["agents", "observation", "obs"]
    again = EnvSpec("simple_spread", {"N": 3, "max_cycles": 25, "local_ratio": 0.5}, 25).task().get_env_fun(1, False, 0, "cpu")()
    torch.testing.assert_close(solo, again.reset()["agents", "observation", "obs"])
