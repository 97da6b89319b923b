"""A2C and DQN shared-learning updates: they learn the tiny grid task, merge weights act as
per-transition loss weights, updates are reproducible, and A2C's importance ratio corrects
(and truncates) for the behaviour policy the drones recorded."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import pytest
import torch

from ground_station.phase2.a2c import A2CConfig, a2c_update, truncated_importance_ratio
from ground_station.phase2.dqn import DQNConfig, dqn_update, flatten
from ground_station.phase2.nets import Actor, Critic
from ground_station.phase2.ppo import Segment, make_optimizer
from tests.station.tiny_env import N_ACTIONS, OBS_DIM, collect, mean_return


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """A 2x128 MLP on batches of tens of rows: intra-op threads only add overhead (and
    collapse under a loaded machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def fresh(seed: int) -> tuple[Actor, Critic, torch.optim.Optimizer]:
    torch.manual_seed(seed)
    actor, critic = Actor(OBS_DIM, N_ACTIONS), Critic(OBS_DIM)
    return actor, critic, make_optimizer(actor, critic)


def params(*nets: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for net in nets for p in net.parameters()]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


# Settings for the tiny task: a faster learning rate and smaller batches than the station's
# defaults (which are sized for thousands of transitions per update), so a handful of
# collect -> update rounds of a few hundred transitions shows a clear trend.
A2C_TINY = A2CConfig(learning_rate=1e-3, lr_decay=0.0, minibatch_size=64, update_epochs=2)
DQN_TINY = DQNConfig(learning_rate=1e-3, lr_decay=0.0, temperature=0.05, gradient_steps=100, batch_size=64, target_update_every=25)


def a2c_run(actor: Actor, critic: Critic, opt: torch.optim.Optimizer, segs: list[Segment], w: list[float], cfg: A2CConfig = A2C_TINY, k: int = 0) -> dict[str, float]:
    return a2c_update(actor, critic, opt, segs, w, cfg, k)


def dqn_run(actor: Actor, critic: Critic, opt: torch.optim.Optimizer, segs: list[Segment], w: list[float], cfg: DQNConfig = DQN_TINY, k: int = 0) -> dict[str, float]:
    return dqn_update(actor, critic, opt, segs, w, cfg, k)[0]


UPDATES: dict[str, Callable[..., dict[str, float]]] = {"a2c": a2c_run, "dqn": dqn_run}


# --- learning --------------------------------------------------------------------------
def test_a2c_improves_the_tiny_task() -> None:
    actor, critic, opt = fresh(0)
    rng = np.random.default_rng(0)
    before = mean_return(actor, 400, np.random.default_rng(100))
    for k in range(10):
        # Segments cut at 8 steps: most bootstrap from their next observation.
        segs = collect(actor, 32, rng, segment_len=8)
        stats = a2c_update(actor, critic, opt, segs, [1.0] * len(segs), A2C_TINY, k)
        assert np.isfinite(list(stats.values())).all(), stats
    after = mean_return(actor, 400, np.random.default_rng(101))
    assert before < -0.3 and after > 0.4 and after > before + 0.8, (before, after)


def test_dqn_improves_the_tiny_task() -> None:
    actor, critic, opt = fresh(0)
    critic_before = params(critic)
    rng = np.random.default_rng(0)
    before = mean_return(actor, 400, np.random.default_rng(100))
    target = None
    for k in range(15):
        segs = collect(actor, 48, rng, segment_len=8)
        stats, target = dqn_update(actor, critic, opt, segs, [1.0] * len(segs), DQN_TINY, k, target)
        assert np.isfinite(list(stats.values())).all(), stats
    # Sampled from softmax(logits) = softmax(Q / tau), as the drones act.
    after = mean_return(actor, 400, np.random.default_rng(101))
    assert before < -0.3 and after > 0.4 and after > before + 0.8, (before, after)
    assert same(critic_before, params(critic))  # DQN leaves the critic alone


# --- merge weights ---------------------------------------------------------------------
@pytest.mark.parametrize("algo", sorted(UPDATES))
def test_zero_weight_segment_has_no_effect(algo: str) -> None:
    segs = collect(fresh(1)[0], 12, np.random.default_rng(1), segment_len=6)
    extra = collect(fresh(2)[0], 1, np.random.default_rng(2))[0]
    update = UPDATES[algo]

    def run(s: list[Segment], w: list[float]) -> tuple[list[torch.Tensor], dict[str, float]]:
        actor, critic, opt = fresh(3)
        stats = update(actor, critic, opt, s, w, k=1)
        return params(actor, critic), stats

    base, base_stats = run(segs, [1.0] * len(segs))
    zero, zero_stats = run(segs + [extra], [1.0] * len(segs) + [0.0])
    some, _ = run(segs + [extra], [1.0] * len(segs) + [0.5])
    assert same(base, zero) and base_stats == zero_stats
    assert not same(base, some)  # the same segment with a positive weight does count


@pytest.mark.parametrize("algo", sorted(UPDATES))
def test_only_relative_weights_matter(algo: str) -> None:
    segs = collect(fresh(4)[0], 12, np.random.default_rng(4), segment_len=6)
    w = list(np.random.default_rng(5).uniform(0.5, 3.0, len(segs)))
    update = UPDATES[algo]

    def run(weights: list[float]) -> list[torch.Tensor]:
        actor, critic, opt = fresh(6)
        update(actor, critic, opt, segs, weights)
        return params(actor, critic)

    base = run(w)
    assert same(base, run([4.0 * x for x in w]))
    assert not same(base, run([1.0] * len(segs)))


def test_a2c_weight_is_a_per_transition_loss_weight() -> None:
    """One full-batch step: weight 2 on a segment equals using it twice."""
    segs = collect(fresh(7)[0], 6, np.random.default_rng(7))
    cfg = A2CConfig(minibatch_size=10_000, update_epochs=1)

    def run(s: list[Segment], w: list[float]) -> list[torch.Tensor]:
        actor, critic, opt = fresh(8)
        stats = a2c_update(actor, critic, opt, s, w, cfg, 0)
        assert stats["data/minibatches"] == 1
        return params(actor, critic)

    weighted = run(segs, [2.0] + [1.0] * 5)
    copied = run(segs + segs[:1], [1.0] * 7)
    plain = run(segs, [1.0] * 6)
    diff = max((a - b).abs().max().item() for a, b in zip(weighted, copied))
    moved = max((a - b).abs().max().item() for a, b in zip(weighted, plain))
    assert diff < 1e-6 < moved, (diff, moved)


def test_dqn_weights_set_the_replay_frequency() -> None:
    """Two terminal transitions of the same (o, a) with rewards 1 and 0: Q(o, a) goes to the
    weighted mean of the rewards, 0.75 for weights [3, 1] and 0.25 for [1, 3]."""
    obs = np.zeros((2, OBS_DIM), np.float32)
    one = Segment(obs, np.array([2]), np.array([-1.386], np.float32), np.array([1.0], np.float32), True)
    nil = Segment(obs, np.array([2]), np.array([-1.386], np.float32), np.array([0.0], np.float32), True)
    cfg = DQNConfig(learning_rate=3e-3, temperature=0.05, gradient_steps=200, batch_size=256, target_update_every=200)
    for w, expected in (([3.0, 1.0], 0.75), ([1.0, 3.0], 0.25)):
        actor, critic, opt = fresh(9)
        dqn_update(actor, critic, opt, [one, nil], w, cfg, 0)
        with torch.no_grad():
            q = cfg.temperature * actor(torch.as_tensor(obs[:1]))[0, 2].item()
        assert q == pytest.approx(expected, abs=0.06), (w, q)


@pytest.mark.parametrize("algo", sorted(UPDATES))
def test_bad_weights_are_rejected(algo: str) -> None:
    segs = collect(fresh(10)[0], 2, np.random.default_rng(10))
    actor, critic, opt = fresh(10)
    update = UPDATES[algo]
    for w in ([0.0, 0.0], [1.0], [1.0, -1.0], [1.0, float("nan")]):
        with pytest.raises(ValueError):
            update(actor, critic, opt, segs, w)


# --- determinism -----------------------------------------------------------------------
@pytest.mark.parametrize("algo", sorted(UPDATES))
def test_same_seed_same_update(algo: str) -> None:
    segs = collect(fresh(11)[0], 24, np.random.default_rng(11), segment_len=8)
    update = UPDATES[algo]
    cfg = A2C_TINY if algo == "a2c" else DQN_TINY

    def run(seed: int) -> list[torch.Tensor]:
        actor, critic, opt = fresh(12)
        stats = update(actor, critic, opt, segs, [1.0] * len(segs), type(cfg)(**{**cfg.__dict__, "seed": seed}), 3)
        if algo == "a2c":
            assert stats["data/minibatches"] > 2  # the shuffle matters
        return params(actor, critic)

    first = run(0)
    assert same(first, run(0))
    assert not same(first, run(1))  # the seed drives the shuffle / replay sampling


# --- A2C's importance ratio ------------------------------------------------------------
def test_truncated_importance_ratio() -> None:
    logp_new = torch.log(torch.tensor([0.5, 0.5, 0.5, 0.1])).requires_grad_(True)
    logp_beh = torch.log(torch.tensor([0.5, 0.9, 0.05, 0.01]))
    rho = truncated_importance_ratio(logp_new, logp_beh, rho_clip=2.0)
    # on-policy 1; behaviour more confident: down-weighted 0.5/0.9; less: 10 -> 2; 10 -> 2.
    np.testing.assert_allclose(rho.numpy(), [1.0, 0.5 / 0.9, 2.0, 2.0], rtol=1e-6)
    assert not rho.requires_grad  # a weight on grad log pi, not part of the graph
    np.testing.assert_allclose(truncated_importance_ratio(logp_new, logp_beh, 1.0).numpy(), [1.0, 0.5 / 0.9, 1.0, 1.0], rtol=1e-6)
    with pytest.raises(ValueError):
        A2CConfig(rho_clip=0.0)


def test_a2c_importance_ratio_reweights_stale_actions() -> None:
    """Two equally rewarded actions at one observation; action 0 was recorded on-policy,
    action 1 under a behaviour policy that gave it a different probability. One plain SGD
    step (gradients add linearly, unlike Adam's per-parameter normalisation) favours
    whichever action carries the larger truncated ratio."""
    actor = fresh(13)[0]
    o2 = np.zeros((2, OBS_DIM), np.float32)
    obs = torch.as_tensor(o2)  # two rows, as the update's minibatch: bitwise the same logits
    with torch.no_grad():
        # As the update computes it, so the on-policy ratio is exactly 1.
        dist = torch.distributions.Categorical(logits=actor(obs))
        logp_now = dist.log_prob(torch.arange(2)).numpy()

    def seg(action: int, logp: float) -> Segment:
        return Segment(o2, np.array([action]), np.array([logp], np.float32), np.array([1.0], np.float32), True)

    def preference(logp_1: float, rho_clip: float) -> tuple[float, list[torch.Tensor]]:
        """log pi(1|o) - log pi(0|o) after the step, and the parameters."""
        a, c, _ = fresh(13)
        sgd = torch.optim.SGD([*a.parameters(), *c.parameters()], lr=0.5)
        cfg = A2CConfig(learning_rate=0.5, lr_decay=0.0, norm_adv=False, ent_coef=0.0, max_grad_norm=1e9, rho_clip=rho_clip)
        a2c_update(a, c, sgd, [seg(0, float(logp_now[0])), seg(1, logp_1)], [1.0, 1.0], cfg, 0)
        with torch.no_grad():
            lp = torch.log_softmax(a(obs), dim=1)[0]
        return float(lp[1] - lp[0]), params(a)

    start = float(logp_now[1] - logp_now[0])
    on_policy, p_on = preference(float(logp_now[1]), rho_clip=2.0)
    confident, _ = preference(float(logp_now[1]) + np.log(3.0), rho_clip=2.0)  # rho = 1/3
    unlikely, _ = preference(float(logp_now[1]) - np.log(10.0), rho_clip=2.0)  # rho = 10 -> 2
    unlikely_c1, p_c1 = preference(float(logp_now[1]) - np.log(10.0), rho_clip=1.0)  # 10 -> 1
    assert abs(on_policy - start) < 0.02  # equal weights: the two actions stay level
    assert confident < start - 0.05  # action 1 down-weighted: action 0 gains more
    assert unlikely > start + 0.05  # action 1 up-weighted, but only by the truncation 2
    assert unlikely < start + 3 * (start - confident)  # bounded: far less than rho = 10 would give
    assert same(p_on, p_c1) and unlikely_c1 == on_policy  # rho_clip 1: truncated to exactly on-policy


# --- DQN specifics ---------------------------------------------------------------------
def test_dqn_bootstraps_only_cut_segments() -> None:
    rng = np.random.default_rng(14)
    obs = rng.normal(size=(7, OBS_DIM)).astype(np.float32)
    ended = Segment(obs[:3], np.array([0, 1]), np.zeros(2, np.float32), np.array([0.0, 1.0], np.float32), True)
    dropped = Segment(obs[:2], np.array([1]), np.zeros(1, np.float32), np.ones(1, np.float32), True)
    cut = Segment(obs[3:], np.array([2, 3, 0]), np.zeros(3, np.float32), np.zeros(3, np.float32), False)
    data = flatten([ended, dropped, cut], [1.0, 0.0, 2.0])
    # The terminated segment's last step has no successor; the cut one's bootstraps from obs[T].
    np.testing.assert_array_equal(data.dones, [0, 1, 0, 0, 0])
    np.testing.assert_array_equal(data.obs, np.concatenate([obs[0:2], obs[3:6]]))
    np.testing.assert_array_equal(data.next_obs, np.concatenate([obs[1:3], obs[4:7]]))
    np.testing.assert_array_equal(data.actions, [0, 1, 2, 3, 0])
    np.testing.assert_array_equal(data.weights, [1, 1, 2, 2, 2])
    assert data.segments == 2


def test_dqn_target_network_state() -> None:
    segs = collect(fresh(15)[0], 8, np.random.default_rng(15))
    cfg = DQNConfig(gradient_steps=30, target_update_every=20, batch_size=32)
    actor, critic, opt = fresh(16)
    start = {k: v.clone() for k, v in actor.state_dict().items()}
    stats, target = dqn_update(actor, critic, opt, segs, [1.0] * len(segs), cfg, 0)
    # Initialised from the actor, hard-copied once at step 20, then the actor moved on.
    assert stats["data/target_updates"] == 1
    assert set(target) == set(start)
    assert not all(torch.equal(target[k], start[k]) for k in start)
    assert not all(torch.equal(target[k], v) for k, v in actor.state_dict().items())

    # The target passed in is the one used: a different target gives a different update.
    def run(target_state: dict | None) -> list[torch.Tensor]:
        a, c, o = fresh(16)
        dqn_update(a, c, o, segs, [1.0] * len(segs), cfg, 0, target_state)
        return params(a)

    assert same(run(None), run(start))
    assert not same(run(None), run(target))

    with pytest.raises(ValueError):
        DQNConfig(gradient_steps=10, target_update_every=20)


@pytest.mark.parametrize("algo", sorted(UPDATES))
def test_learning_rate_decays_with_the_version(algo: str) -> None:
    segs = collect(fresh(17)[0], 4, np.random.default_rng(17))
    actor, critic, opt = fresh(17)
    cfg = A2CConfig(learning_rate=1e-3, lr_decay=0.5) if algo == "a2c" else DQNConfig(learning_rate=1e-3, lr_decay=0.5, gradient_steps=5, target_update_every=5)
    stats = UPDATES[algo](actor, critic, opt, segs, [1.0, 1.0, 0.0, 1.0], cfg, 2)
    assert stats["charts/learning_rate"] == pytest.approx(5e-4)
    assert opt.param_groups[0]["lr"] == pytest.approx(5e-4)
    assert stats["data/segments"] == 3
    assert stats["data/transitions"] == sum(s.steps for i, s in enumerate(segs) if i != 2)
    for key in ("losses/approx_kl", "losses/explained_variance", "losses/entropy"):
        assert key in stats
