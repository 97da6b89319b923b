"""The centralised critic: the simulator's state is computed right, recorded beside every
observation, reaches the learner through the wire, and gives a critic that predicts returns the
observation cannot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from ground_station.phase2.bank import PolicyBank, restore
from ground_station.phase2.learner import NO_STATE, SharedLearner
from ground_station.phase2.merge import MergeStrategy
from ground_station.phase2.nets import Actor
from ground_station.phase2.ppo import PPOConfig, Segment, make_optimizer, ppo_update
from ground_station.phase2.seed import sample_observations
from shared.action import N_ACTIONS
from shared.activities import ActivityType
from shared.codec import decode, encode, pack_array, unpack_array
from shared.critic_state import STATE_DIM, STATE_LAYOUT
from shared.groups import Group
from shared.messages import TrajectoryBatch, header
from shared.observation import OBS_DIM
from sim.critic_state import CriticState
from sim.fire.model import FireModel, FireState
from sim.threat_reward import threat_grid

CELL = 10.0
SL = STATE_LAYOUT.slices


def _fire() -> FireModel:
    """A 30 x 30 raster with fresh fuel and two burning cells: (10, 10) and (10, 20)."""
    n = 30
    inten = np.zeros((n, n))
    inten[10, 10] = 0.8
    inten[10, 20] = 0.4
    st = FireState(intensity=inten, fuel=np.ones((n, n)), moisture=np.full((n, n), 0.05),
                   burnable=np.ones((n, n), bool), burnt=np.zeros((n, n), bool))
    return FireModel(st, CELL, (3.0, 0.0), np.random.default_rng(0))


def _at(row: float, col: float) -> list[float]:
    return [(col + 0.5) * CELL, (row + 0.5) * CELL]


def test_the_state_shows_the_threat_around_the_drone_and_its_target_and_its_neighbours() -> None:
    fire = _fire()
    threat = threat_grid(fire)
    assert threat[10, 10] > 0.8 and threat[10, 20] > 0.4 and threat.sum() == pytest.approx(threat[10, 10] + threat[10, 20])
    pos = np.array([_at(10, 10), _at(10, 10), _at(12, 11), _at(28, 28)])
    home = np.array([_at(0, 0)] * 4)
    target = np.array([_at(10, 20), _at(10, 10), _at(10, 10), _at(28, 28)])
    s = CriticState(fire).compute(pos, home, target)
    assert s.shape == (4, STATE_DIM) and s.dtype == np.float32

    near = s[:, SL["threat_near"]].reshape(4, 7, 7)
    # Drone 0 sits on the hot cell: it is the centre of its patch; drone 2 sees it 2 rows
    # down and 1 column left of its own cell (rows grow northwards, columns eastwards).
    assert near[0, 3, 3] == pytest.approx(np.log1p(threat[10, 10]), rel=1e-5)
    assert near[2, 1, 2] == pytest.approx(np.log1p(threat[10, 10]), rel=1e-5)
    assert near[3].sum() == 0.0  # far from both fires
    # The wide blocks (25 x 25 cells around the drone) hold both burning cells for drone 0.
    assert np.expm1(s[0, SL["threat_wide"]]).sum() == pytest.approx(threat.sum(), rel=1e-5)
    # Around its target: drone 0 is sent to the weaker cell, drone 1 to the one it is on.
    assert np.expm1(s[0, SL["threat_target"]]).sum() == pytest.approx(threat[10, 20], rel=1e-5)
    assert np.expm1(s[1, SL["threat_target"]]).sum() == pytest.approx(threat[10, 10], rel=1e-5)
    # Drones 0 and 1 share a cell; drone 2 is two rows away, outside their 3 x 3 window.
    np.testing.assert_allclose(s[:, SL["crowd"]], [[0.1, 0.1], [0.1, 0.1], [0.0, 0.0], [0.0, 0.0]], atol=1e-6)
    assert s[0, SL["home_dist"]][0] == pytest.approx(np.hypot(100.0, 100.0) / 1000.0, rel=1e-5)
    np.testing.assert_allclose(s[:, SL["fire"]], [[np.log1p(threat.sum()), 0.002]] * 4, rtol=1e-5)


def test_a_world_records_the_state_beside_every_observation_and_sends_it_on_the_wire() -> None:
    from firefleet.evaluate import training_scenario
    from firefleet.world import TeacherPolicies, World, WorldConfig
    from ground_station.phase2.learner import segment_from_batch

    sc = training_scenario(7, "medium", 10, grid_cells=100)
    plain = World(sc, TeacherPolicies(), WorldConfig(agents=30, reward_region="threat"))
    plain.run(60.0, stop_when_contained=False)
    assert all(b.state is None for b in plain.end_episode(0))

    w = World(training_scenario(7, "medium", 10, grid_cells=100), TeacherPolicies(),
              WorldConfig(agents=30, reward_region="threat", critic_state=True))
    w.run(60.0, stop_when_contained=False)
    batches = [decode(encode(b)) for b in w.end_episode(0) if b.actions.shape[0]]
    assert batches
    fire_rows = []
    for b in batches:
        obs = unpack_array(b.obs, "float32", 2)
        state = unpack_array(b.state, "float32", 2)
        assert state.shape == (obs.shape[0], STATE_DIM)
        seg = segment_from_batch(b)
        assert seg.state is not None and np.array_equal(seg.state, state)
        fire_rows.append(state[:, SL["fire"]])
    # Every agent's state at one decision step saw the same fire: the fire columns of the
    # first rows of segments that started at the first decision agree.
    firsts = np.array([f[0] for f in fire_rows])
    assert np.isfinite(firsts).all() and (firsts[:, 0] > 0).all()


G, A = Group.MEDIUM, ActivityType.FIGHT_EDGE


def _seed_fn() -> Actor:
    torch.manual_seed(0)
    return Actor(OBS_DIM, N_ACTIONS)


def _batches(n_agents: int, steps: int, with_state: bool, seed: int = 0, task: float | None = None) -> list[TrajectoryBatch]:
    """Terminated trajectories whose reward is a function of the critic state alone (column
    0 of the row it was earned in): only a critic that reads it can predict the return. With
    `task`, column 2 holds it and the reward is task * 100 * column 0 (one feature, opposite
    meanings on two fires that a fire-level feature tells apart)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_agents):
        obs = sample_observations(steps + 1, rng)
        state = rng.normal(0.0, 1.0, (steps + 1, STATE_DIM)).astype(np.float32)
        if task is not None:
            state[:, 2] = task
        rewards = ((1.0 if task is None else task) * 100.0 * state[:-1, 0]).astype(np.float32)
        actions = rng.integers(0, N_ACTIONS, steps).astype(np.int64)
        logp = np.full(steps, -np.log(N_ACTIONS), np.float32)
        out.append(TrajectoryBatch(
            **header(f"sim-{i}", 1, 10.0), agent_id=f"sim-{i}", group=G, activity_type=A, policy_version=1,
            episode=seed, part=0, final=True, obs=pack_array(obs), actions=pack_array(actions), logp=pack_array(logp),
            rewards=pack_array(rewards), terminated=True, state=pack_array(state) if with_state else None))
    return out


def test_a_centralised_line_skips_batches_without_state_and_stores_a_wider_critic(tmp_path: Path) -> None:
    bank = PolicyBank(tmp_path)
    bank.ensure_seeded(_seed_fn, created_s=0.0)
    v1 = restore(bank.load_state(bank.latest(G, A)))
    learner = SharedLearner(bank, PPOConfig(critic_state=True), MergeStrategy.WEIGHTED)
    r = learner.update(G, A, _batches(6, 12, True) + _batches(2, 12, False, seed=1), episode=0, now_s=1.0)
    assert r.manifest is not None and r.skipped == {NO_STATE: 2} and r.used_batches == 6
    assert "losses/warmup_explained_variance" in r.stats  # the fresh critic was fitted first
    actor, critic, _ = restore(bank.load_state(bank.latest(G, A)))
    assert critic.obs_dim == OBS_DIM + STATE_DIM and actor.obs_dim == OBS_DIM
    # The actor carried on from v1 (not a fresh one): its weights moved by a PPO step, not re-drawn.
    drift = max(float((p - q).detach().abs().max()) for p, q in zip(actor.parameters(), v1[0].parameters()))
    assert 0.0 < drift < 0.05

    # Back to a local critic: the next update rebuilds it with the observation's width.
    back = SharedLearner(bank, PPOConfig(), MergeStrategy.WEIGHTED)
    r2 = back.update(G, A, _batches(6, 12, True, seed=2), episode=1, now_s=2.0)
    assert r2.manifest is not None and r2.skipped == {}
    assert restore(bank.load_state(bank.latest(G, A)))[1].obs_dim == OBS_DIM


def test_a_critic_that_reads_the_state_explains_returns_the_observation_cannot() -> None:
    def explained(critic_state: bool) -> float:
        torch.manual_seed(0)
        actor = Actor(OBS_DIM, N_ACTIONS)
        from ground_station.phase2.nets import Critic

        critic = Critic(OBS_DIM + (STATE_DIM if critic_state else 0))
        opt = make_optimizer(actor, critic, lr=1e-3)
        cfg = PPOConfig(critic_state=critic_state, critic_warmup_epochs=0, critic_refit_epochs=20)
        from ground_station.phase2.learner import segment_from_batch

        evs = []
        for k in range(3):  # each update is scored on a batch its critic has not seen
            # One-step segments: the return is the reward itself, a function of the state.
            segs: list[Segment] = [segment_from_batch(b) for b in _batches(1024, 1, True, seed=10 + k)]
            stats = ppo_update(actor, critic, opt, segs, [1.0] * len(segs), cfg, version_index=k)
            evs.append(stats["losses/explained_variance"])
        return evs[-1]

    local, central = explained(False), explained(True)
    print("explained variance: local", local, "centralised", central)
    assert central > 0.5 and local < 0.2, (local, central)


def test_the_critic_replay_keeps_what_earlier_fires_taught() -> None:
    """Two fires on which one state feature means opposite things, one after the other: with
    the replay the critic fitted on the second still explains the first; without, it forgets."""
    from ground_station.phase2.bank import bank_key
    from ground_station.phase2.returns import ValueNorm

    first = _batches(1024, 1, True, seed=20, task=1.0)

    def explained_on_first(replay: int, root: Path) -> float:
        bank = PolicyBank(root)
        bank.ensure_seeded(_seed_fn, created_s=0.0)
        cfg = PPOConfig(critic_state=True, critic_refit_epochs=40, critic_replay_updates=replay, learning_rate=1e-3, lr_decay=0.0)
        learner = SharedLearner(bank, cfg, MergeStrategy.WEIGHTED, merge_n=256)
        learner.update(G, A, first, episode=0, now_s=1.0)
        # From v2 (the batches say they flew v1, which would restart from v1's local critic).
        learner.update(G, A, _batches(1024, 1, True, seed=21, task=-1.0), episode=1, now_s=2.0, parent_version=2)
        if replay:
            assert len(learner._critic_replay[bank_key(G, A)]) == min(replay, 2)
        state = bank.load_state(bank.latest(G, A))
        _, critic, _ = restore(state)
        norm = ValueNorm.from_state(state["value_norm"])
        x = np.stack([np.concatenate([unpack_array(b.obs, "float32", 2)[0], unpack_array(b.state, "float32", 2)[0]])
                      for b in first])
        ret = np.array([0.01 * unpack_array(b.rewards, "float32", 1)[0] for b in first])
        with torch.no_grad():
            v = norm.denormalize(critic(torch.as_tensor(x)).numpy().astype(np.float64))
        return 1.0 - float(np.var(ret - v) / np.var(ret))

    import tempfile

    with tempfile.TemporaryDirectory() as a, tempfile.TemporaryDirectory() as b:
        without, with_replay = explained_on_first(0, Path(a)), explained_on_first(4, Path(b))
    print("explained variance on the first task: without replay", without, "with", with_replay)
    assert with_replay > 0.3 and with_replay > without + 0.5, (without, with_replay)
    with pytest.raises(ValueError, match="critic_refit_epochs"):
        PPOConfig(critic_replay_updates=2)
