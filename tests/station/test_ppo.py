"""PPO learns, GAE matches a hand computation, and every metric key is documented."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from ground_station.phase2.nets import Actor, Critic
from ground_station.phase2.ppo import PPOConfig, Segment, make_optimizer, minibatch_size_for, ppo_update
from ground_station.phase2.returns import ValueNorm, compute_gae, minibatches
from ground_station.phase2.seed import sample_observations
from shared.action import N_ACTIONS, N_MOTIONS, motion_towards
from shared.observation import LAYOUT, OBS_DIM

S = LAYOUT.slices
METRICS_DOC = Path(__file__).resolve().parents[2] / "docs" / "metrics.md"

# --- GAE --------------------------------------------------------------------------------
# rewards [1, 0, 2], values [0.5, 0.4, 0.3], V(o_3) = 0.2, gamma 0.9, lambda 0.8:
#   delta_2 = 2 + 0.9*0.2 - 0.3 = 1.88       (terminated: 2 - 0.3 = 1.7)
#   delta_1 = 0 + 0.9*0.3 - 0.4 = -0.13
#   delta_0 = 1 + 0.9*0.4 - 0.5 = 0.86
#   A_2 = 1.88;  A_1 = -0.13 + 0.72*1.88 = 1.2236;  A_0 = 0.86 + 0.72*1.2236 = 1.740992
#   terminated: A_2 = 1.7;  A_1 = -0.13 + 0.72*1.7 = 1.094;  A_0 = 0.86 + 0.72*1.094 = 1.64768
REWARDS = [1.0, 0.0, 2.0]
VALUES = [0.5, 0.4, 0.3]


@pytest.mark.parametrize("as_torch", [False, True])
def test_gae_truncated_segment_bootstraps(as_torch: bool) -> None:
    wrap = torch.tensor if as_torch else np.array
    adv, ret = compute_gae(wrap(REWARDS), wrap(VALUES), 0.2, False, gamma=0.9, lam=0.8)
    assert isinstance(adv, torch.Tensor) == as_torch
    np.testing.assert_allclose(np.asarray(adv), [1.740992, 1.2236, 1.88], atol=1e-6)
    np.testing.assert_allclose(np.asarray(ret), [2.240992, 1.6236, 2.18], atol=1e-6)


def test_gae_terminated_segment_ignores_next_value() -> None:
    adv, ret = compute_gae(np.array(REWARDS), np.array(VALUES), 123.0, True, gamma=0.9, lam=0.8)
    np.testing.assert_allclose(adv, [1.64768, 1.094, 1.7], atol=1e-6)
    # lambda = gamma = 1: the advantage is the undiscounted return-to-go minus the value.
    adv1, ret1 = compute_gae(np.array(REWARDS), np.array(VALUES), 123.0, True, gamma=1.0, lam=1.0)
    np.testing.assert_allclose(ret1, [3.0, 2.0, 2.0], atol=1e-6)


def test_minibatches_cover_every_index_once() -> None:
    rng = np.random.default_rng(0)
    for n, bs in [(1000, 256), (1, 256), (300, 256), (500, 256), (512, 256)]:
        batches = list(minibatches(n, bs, rng))
        assert np.array_equal(np.sort(np.concatenate(batches)), np.arange(n))
        assert all(len(b) >= min(n, bs // 2) for b in batches)  # no tiny remainder batch


# --- learning on a contextual bandit ----------------------------------------------------
def correct_action(obs: np.ndarray) -> np.ndarray:
    """Fly towards the target; spray only with more than half a tank."""
    motion = motion_towards(obs[:, S["target_dir"]].astype(np.float64))
    return motion + N_MOTIONS * (obs[:, S["water"].start] > 0.5)


def expected_reward(actor: Actor, obs: np.ndarray) -> float:
    with torch.no_grad():
        p = torch.softmax(actor(torch.as_tensor(obs)), dim=1).numpy()
    return float(p[np.arange(len(obs)), correct_action(obs)].mean())


def collect(actor: Actor, rng: np.random.Generator, n: int) -> list[Segment]:
    """n one-step episodes under the current actor, as the drones would record them."""
    obs = sample_observations(n, rng)
    with torch.no_grad():
        dist = torch.distributions.Categorical(logits=actor(torch.as_tensor(obs)))
        act = dist.sample()
        logp = dist.log_prob(act).numpy().astype(np.float32)
    a = act.numpy()
    r = (a == correct_action(obs)).astype(np.float32)
    return [Segment(np.stack([obs[i], obs[i]]), a[i : i + 1], logp[i : i + 1], r[i : i + 1], True) for i in range(n)]


def test_ppo_update_raises_expected_reward() -> None:
    torch.manual_seed(0)
    actor, critic = Actor(OBS_DIM, N_ACTIONS), Critic(OBS_DIM)
    optimizer = make_optimizer(actor, critic)
    # A faster learning rate than the default so ten updates of 1024 steps show a clear trend.
    cfg = PPOConfig(learning_rate=1e-3, lr_decay=0.0)
    rng = np.random.default_rng(0)
    held_out = sample_observations(2000, np.random.default_rng(1))
    before = expected_reward(actor, held_out)
    assert before < 0.08  # near uniform over 18 actions
    value_norm = ValueNorm()  # the learner keeps one per policy, stored in the bank
    for k in range(10):
        segs = collect(actor, rng, 1024)
        stats = ppo_update(actor, critic, optimizer, segs, [1] * len(segs), cfg, k, value_norm=value_norm)
        assert np.isfinite(list(stats.values())).all()
    after = expected_reward(actor, held_out)
    assert after > 3 * before and after > 0.15, (before, after)


def test_max_minibatches_bounds_the_steps_of_a_large_batch_and_still_learns() -> None:
    # at or under max_minibatches x minibatch_size nothing changes; above it minibatches grow
    cfg = PPOConfig(max_minibatches=4, target_kl=None, learning_rate=1e-3, lr_decay=0.0)
    assert [minibatch_size_for(cfg, n) for n in (100, 1024, 1025, 5000)] == [256, 256, 257, 1250]
    assert minibatch_size_for(PPOConfig(), 5000) == 256
    with pytest.raises(ValueError, match="max_minibatches"):
        PPOConfig(max_minibatches=0)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    held_out = sample_observations(2000, np.random.default_rng(1))
    steps = {}
    for name, c in (("capped", cfg), ("uncapped", PPOConfig(target_kl=None, learning_rate=1e-3, lr_decay=0.0))):
        torch.manual_seed(0)
        actor, critic = Actor(OBS_DIM, N_ACTIONS), Critic(OBS_DIM)
        optimizer = make_optimizer(actor, critic)
        before = expected_reward(actor, held_out)
        value_norm = ValueNorm()  # one per policy, as the learner keeps it
        segs = collect(actor, rng, 5000)
        stats = ppo_update(actor, critic, optimizer, segs, [1] * len(segs), c, 0, value_norm=value_norm)
        steps[name] = stats["data/minibatches"]
        if name == "capped":
            assert stats["data/epochs"] == c.update_epochs and steps[name] == c.update_epochs * 4
            for k in range(1, 10):  # as many steps as the test above, of 4x larger minibatches: it learns
                segs = collect(actor, rng, 4096)
                ppo_update(actor, critic, optimizer, segs, [1] * len(segs), c, k, value_norm=value_norm)
            assert expected_reward(actor, held_out) > 3 * before
    assert steps["uncapped"] == 4 * len(list(minibatches(5000, 256, rng))) == 80, steps


def test_weights_select_rows_and_lr_decays() -> None:
    torch.manual_seed(1)
    actor, critic = Actor(OBS_DIM, N_ACTIONS), Critic(OBS_DIM)
    optimizer = make_optimizer(actor, critic)
    rng = np.random.default_rng(2)
    obs = sample_observations(11, rng)
    seg_a = Segment(obs[:6], np.arange(5, dtype=np.int64), np.full(5, -2.9, np.float32), np.ones(5, np.float32), False)
    seg_b = Segment(obs[6:], np.arange(4, dtype=np.int64), np.full(4, -2.9, np.float32), np.zeros(4, np.float32), True)
    cfg = PPOConfig(learning_rate=1e-3, lr_decay=0.5)
    stats = ppo_update(actor, critic, optimizer, [seg_a, seg_b], [3, 0], cfg, version_index=2)
    # Weights are loss weights: no row is duplicated; weight 0 leaves a segment out.
    assert stats["data/transitions"] == 5 and stats["data/segments"] == 1
    assert stats["charts/learning_rate"] == pytest.approx(1e-3 / (1 + 0.5 * 2))
    assert optimizer.param_groups[0]["lr"] == pytest.approx(5e-4)
    stats = ppo_update(actor, critic, optimizer, [seg_a, seg_b], [1, 2], cfg, version_index=0)
    assert stats["data/transitions"] == 9 and stats["charts/learning_rate"] == pytest.approx(1e-3)
    # target_kl = 0 stops as soon as the policy has moved: after the first epoch.
    stats = ppo_update(actor, critic, optimizer, [seg_a, seg_b], [1, 1], PPOConfig(target_kl=0.0), 0)
    assert stats["data/epochs"] == 1 and stats["data/early_stop"] == 1.0
    stats = ppo_update(actor, critic, optimizer, [seg_a, seg_b], [1, 1], PPOConfig(target_kl=None), 0)
    assert stats["data/epochs"] == PPOConfig().update_epochs and stats["data/early_stop"] == 0.0
    with pytest.raises(ValueError):
        ppo_update(actor, critic, optimizer, [seg_a], [0], cfg, 0)


def test_weight_w_equals_w_copies_of_the_segment() -> None:
    """The paper's weighting ("more weight causes a trajectory to be repeatedly used") as a
    loss weight: in one full-batch step, weight w equals w copies, and only ratios matter."""
    segs = collect(Actor(OBS_DIM, N_ACTIONS), np.random.default_rng(3), 40)
    cfg = PPOConfig(minibatch_size=4096, update_epochs=1, target_kl=None)

    def run(segments: list[Segment], weights: list[float]) -> list[torch.Tensor]:
        torch.manual_seed(8)
        actor, critic = Actor(OBS_DIM, N_ACTIONS), Critic(OBS_DIM)
        ppo_update(actor, critic, make_optimizer(actor, critic), segments, weights, cfg, 0, value_norm=ValueNorm())
        return [p.detach().clone() for p in [*actor.parameters(), *critic.parameters()]]

    def gap(x: list[torch.Tensor], y: list[torch.Tensor]) -> float:
        return max((a - b).abs().max().item() for a, b in zip(x, y))

    weighted = run(segs, [3.0] * 20 + [1.0] * 20)
    copied = run(segs[:20] * 3 + segs[20:], [1.0] * 80)
    scaled = run(segs, [6.0] * 20 + [2.0] * 20)
    uniform = run(segs, [1.0] * 40)
    assert gap(weighted, copied) < 1e-5 < gap(weighted, uniform)
    assert gap(weighted, scaled) < 1e-6


def test_same_seed_same_update() -> None:
    def run() -> list[torch.Tensor]:
        torch.manual_seed(5)
        actor, critic = Actor(OBS_DIM, N_ACTIONS), Critic(OBS_DIM)
        opt = make_optimizer(actor, critic)
        segs = collect(actor, np.random.default_rng(5), 600)
        ppo_update(actor, critic, opt, segs, [1] * len(segs), PPOConfig(), 0)
        return [p.detach().clone() for p in actor.parameters()]

    for a, b in zip(run(), run()):
        assert torch.equal(a, b)


def test_every_metric_key_is_documented() -> None:
    torch.manual_seed(0)
    actor, critic = Actor(OBS_DIM, N_ACTIONS), Critic(OBS_DIM)
    segs = collect(actor, np.random.default_rng(0), 64)
    stats = ppo_update(actor, critic, make_optimizer(actor, critic), segs, [1] * 64, PPOConfig(), 0)
    for key in ("losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/approx_kl",
                "losses/clipfrac", "charts/learning_rate", "data/transitions"):
        assert key in stats
    documented = set(re.findall(r"`([a-z_]+/[a-z_]+)`", METRICS_DOC.read_text()))
    assert set(stats) <= documented, set(stats) - documented


def test_critic_refit_fits_the_values_without_moving_the_policy() -> None:
    # A return the critic can learn from the observation alone: 1 with more than half a tank.
    segs = [Segment(s.obs, s.actions, s.logp, (s.obs[:1, S["water"].start] > 0.5).astype(np.float32), True)
            for s in collect(Actor(OBS_DIM, N_ACTIONS), np.random.default_rng(3), 512)]
    probe = torch.as_tensor(np.stack([s.obs[0] for s in segs]))
    target = np.array([s.rewards[0] for s in segs])

    def run(refit: int) -> tuple[Actor, Critic, ValueNorm, dict]:
        torch.manual_seed(0)
        actor, critic = Actor(OBS_DIM, N_ACTIONS), Critic(OBS_DIM)
        vn = ValueNorm()
        stats = ppo_update(actor, critic, make_optimizer(actor, critic), segs, [1] * len(segs),
                           PPOConfig(critic_refit_epochs=refit), 0, value_norm=vn)
        return actor, critic, vn, stats

    def value_error(critic: Critic, vn: ValueNorm) -> float:
        with torch.no_grad():
            v = vn.denormalize(critic(probe).numpy()) / PPOConfig().reward_scale
        return float(np.mean((v - target) ** 2))

    a0, c0, vn0, s0 = run(0)
    a1, c1, vn1, s1 = run(20)
    assert "losses/refit_explained_variance" in s1 and "losses/refit_explained_variance" not in s0
    assert value_error(c1, vn1) < 0.8 * value_error(c0, vn0)
    with torch.no_grad():  # the policy is the same: the refit touches only the critic
        assert torch.equal(a0(probe), a1(probe))
