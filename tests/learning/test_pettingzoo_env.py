"""sim.env: the fire world as a PettingZoo ParallelEnv passes PettingZoo's own conformance and
seed tests, is deterministic, steps exactly like World with the drones' teacher flying it, and
pays a drone that sprays a burning cell under the threat reward."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from firefleet.world import TeacherPolicies, World, WorldConfig
from shared.action import N_ACTIONS, N_MOTIONS
from shared.critic_state import STATE_DIM
from shared.heuristic import heuristic_actions
from shared.observation import LAYOUT, OBS_DIM, PATCH_CELLS
from sim.env import EnvConfig, FireFleetParallelEnv, parallel_env
from sim.fire.model import BURNING_THRESHOLD
from sim.scenario import training_scenario

SMALL = dict(grid_cells=100, max_cycles=8)
"""A 3 km raster and a few 5 s steps keep every test to seconds."""


def _teacher(env: FireFleetParallelEnv, obs: dict[str, np.ndarray]) -> dict[str, int]:
    """The scripted teacher's actions (what TeacherPolicies flies) for the live agents."""
    a = heuristic_actions(np.stack([obs[x] for x in env.agents]))
    return {x: int(a[i]) for i, x in enumerate(env.agents)}


def test_passes_pettingzoo_parallel_api_test() -> None:
    parallel_api_test(parallel_env(**SMALL), num_cycles=12)


def test_passes_pettingzoo_parallel_seed_test() -> None:
    parallel_seed_test(lambda: parallel_env(**SMALL), num_cycles=5)


def test_same_seed_and_actions_give_identical_episodes_and_another_seed_another_one() -> None:
    def episode(seed: int) -> tuple[list, list, list]:
        env = parallel_env(**SMALL)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(7)  # the same action sequence for every env
        o, r, s = [obs], [], [env.state()]
        while env.agents:
            # half teacher, half random: the drones reach the fire and some rewards are non-zero
            teach = _teacher(env, obs)
            acts = {a: (teach[a] if i % 2 else int(rng.integers(N_ACTIONS))) for i, a in enumerate(env.agents)}
            obs, rew, *_ = env.step(acts)
            o.append(obs), r.append(rew), s.append(env.state())
        return o, r, s

    o1, r1, s1 = episode(5)
    o2, r2, s2 = episode(5)
    assert len(o1) == SMALL["max_cycles"] + 1
    for a, b in zip(o1, o2):
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert r1 == r2
    assert all(np.array_equal(a, b) for a, b in zip(s1, s2))
    o3, _, _ = episode(6)
    assert not all(np.array_equal(o1[-1][k], o3[-1][k]) for k in o1[-1])


def test_a_step_is_a_world_step_with_the_teacher_flying() -> None:
    """The env adds nothing to the task: flown with the teacher's actions it leaves the fire and
    the fleet exactly where World(TeacherPolicies) does after the same simulated time."""
    env = parallel_env(**SMALL)
    obs, _ = env.reset(seed=3)
    steps = 6
    for _ in range(steps):
        obs, *_ = env.step(_teacher(env, obs))
    world = World(training_scenario(3, grid_cells=SMALL["grid_cells"]), TeacherPolicies(),
                  WorldConfig(agents=25, seed=3, id_prefix="sw1", reward_region="threat", critic_state=True))
    world.run(steps * 5.0, stop_when_contained=False)
    ours = env.unwrapped._world
    assert ours.ids == world.ids == env.possible_agents
    assert np.array_equal(ours.fire.intensity, world.fire.intensity)
    assert np.array_equal(ours.vehicles.pos_en, world.vehicles.pos_en)
    assert float(ours.fire.water_applied_l) == float(world.fire.water_applied_l) > 0.0
    assert ours.rounds == world.rounds + 1  # the env has also planned the round of the decision it now waits on


def test_spraying_a_burning_cell_earns_a_positive_threat_reward_and_hovering_dry_earns_nothing() -> None:
    fire = LAYOUT.slices["fire_patch"].start + (PATCH_CELLS * PATCH_CELLS) // 2  # the cell under the drone
    water = LAYOUT.slices["water"].start
    envs = [parallel_env(**{**SMALL, "max_cycles": 40}) for _ in range(2)]
    obs, infos = envs[0].reset(seed=11)
    envs[1].reset(seed=11)
    for _ in range(40):  # fly the teacher until some active drone with water is over fire
        over = [a for a in envs[0].agents if infos[a]["active"] and obs[a][fire] > 4 * BURNING_THRESHOLD and obs[a][water] > 0.2]
        if over:
            break
        acts = _teacher(envs[0], obs)
        obs, _, _, _, infos = envs[0].step(acts)
        envs[1].step(acts)
    assert over, "no drone reached the fire"
    drone = over[0]
    hover = {a: 0 for a in envs[0].agents}
    _, wet, *_ = envs[0].step({**hover, drone: N_MOTIONS})  # hover, spray on
    _, dry, *_ = envs[1].step(hover)  # the same world, hover, spray off
    assert wet[drone] > 0.0
    assert dry[drone] == 0.0


def test_state_matches_state_space_and_holds_each_agents_critic_state() -> None:
    env = parallel_env(**SMALL)
    obs, _ = env.reset(seed=2)
    for _ in range(3):
        obs, *_ = env.step(_teacher(env, obs))
    s = env.state()
    assert env.state_space.shape == s.shape == (25 * STATE_DIM,)
    assert s.dtype == np.float32 and env.state_space.contains(s)
    rows = s.reshape(25, STATE_DIM)
    world = env.unwrapped._world
    want = world.runtime.cfg.state_fn(world.runtime)  # sim.critic_state over the same fire and fleet
    assert np.array_equal(rows, want)
    assert rows[:, :49].max() > 0.0  # some drone has burning cells around it
    for a in env.possible_agents:
        assert env.observation_space(a).shape == (OBS_DIM,) and env.observation_space(a).contains(obs[a])
    with pytest.raises(NotImplementedError):
        parallel_env(**SMALL, state=False).state()


def test_25_agents_truncate_after_max_cycles_and_all_terminate_when_the_fire_is_out() -> None:
    env = parallel_env(grid_cells=100, max_cycles=5)
    assert len(env.possible_agents) == 25 and env.possible_agents[0] == "sw1-00000"
    obs, _ = env.reset(seed=1)
    for k in range(1, 6):
        assert env.agents == env.possible_agents
        obs, rew, term, trunc, info = env.step(_teacher(env, obs))
        assert set(rew) == set(term) == set(trunc) == set(info) == set(env.possible_agents)
        assert not any(term.values())
        assert all(trunc.values()) == (k == 5) and any(trunc.values()) == (k == 5)
    assert env.agents == []
    assert env.step({}) == ({}, {}, {}, {}, {})
    # A new episode; the fire put out under the fleet ends it for everyone, as terminated.
    obs, _ = env.reset()
    assert env.agents == env.possible_agents and env.fire_seed != 1  # a fresh training fire
    env.unwrapped._world.fire.s.intensity[:] = 0.0
    obs, rew, term, trunc, info = env.step(_teacher(env, obs))
    assert all(term.values()) and not any(trunc.values()) and env.agents == []


def test_inactive_agents_are_masked_and_their_actions_ignored() -> None:
    envs = [parallel_env(**{**SMALL, "max_cycles": 20}) for _ in range(2)]
    obs, infos = envs[0].reset(seed=4)
    envs[1].reset(seed=4)
    for _ in range(20):  # the teacher empties tanks: those drones fly home to refill
        idle = [a for a in envs[0].agents if not infos[a]["active"]]
        if idle:
            break
        acts = _teacher(envs[0], obs)
        obs, _, _, _, infos = envs[0].step(acts)
        envs[1].step(acts)
    assert idle, "no drone went inactive"
    active = [a for a in envs[0].agents if infos[a]["active"]]
    assert active and all(infos[a]["action_mask"].tolist() == [1] * N_ACTIONS for a in active)
    assert all(infos[a]["action_mask"].tolist() == [1] + [0] * (N_ACTIONS - 1) for a in idle)
    acts = _teacher(envs[0], obs)
    o1, r1, *_ = envs[0].step(acts)
    o2, r2, *_ = envs[1].step({**acts, **{a: N_ACTIONS - 1 for a in idle}})  # "north-west, spray": ignored
    assert r1 == r2 and all(np.array_equal(o1[a], o2[a]) for a in o1)
    assert np.array_equal(envs[0].state(), envs[1].state())
    with pytest.raises(KeyError, match=active[0]):
        envs[0].step({a: 0 for a in envs[0].agents if a != active[0]})  # an active agent without an action


def test_config_errors_name_the_field() -> None:
    for kw, word in [({"reward": "cheese"}, "reward"), ({"agents": 0}, "agents"), ({"seed": 10_000}, "seed"),
                     ({"size": "huge"}, "size"), ({"decision_period_s": 2.5}, "decision_period_s")]:
        with pytest.raises(ValueError, match=word):
            EnvConfig(**kw)
    with pytest.raises(TypeError):
        parallel_env(agent_count=3)
    with pytest.raises(ValueError):
        parallel_env(render_mode="human")


def test_the_env_needs_no_torch() -> None:
    """The env is for outside MARL libraries: importing and stepping it must not pull the
    ground station's torch (BenchMARL brings its own)."""
    probe = ("import sys; from sim.env import parallel_env; e = parallel_env(grid_cells=60, agents=3, max_cycles=2);"
             "e.reset(seed=0); e.step({a: 0 for a in e.agents}); assert 'torch' not in sys.modules, 'torch imported'")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
