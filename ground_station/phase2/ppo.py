"""PPO for the shared-learning update (the paper's updateSharedLearning with PPO, A.2/A.3.5).

Reads top to bottom in the order it runs: the config, the segment record, then
`ppo_update`: learning rate for this version -> (critic warm-up) -> values and GAE per
segment -> the merged batch with per-row merge weights -> clipped PPO epochs with KL early
stopping -> metrics.

Unlike CleanRL, the experience was not collected here: drones ran the exported ONNX actor
and uploaded (obs, action, log-prob, reward) segments. The update therefore starts from
the log-probabilities the drones recorded, not from a fresh forward pass; see `ppo_update`.

What differs from the first build, and why (each measured in docs/results.md):
- rewards are scaled and clipped (`reward_scale`, `reward_clip`) and the critic learns
  normalised targets (`returns.ValueNorm`);
- a critic that has never been fitted is first regressed on the batch (`critic_warmup_epochs`),
  so the first policy step does not rest on an arbitrary value function;
- merge weights are loss weights, not repeated transitions (repeats x epochs saturated the clip);
- advantages are scaled once over the whole merged batch, not re-centred per minibatch
  (re-centring an all-best Best-N batch pushes half of the best actions down);
- epochs stop early once the approximate KL exceeds `target_kl`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ground_station.phase2.nets import Actor, Critic
from ground_station.phase2.returns import MergedBatch, ValueNorm, actor_critic_step, build_batch, minibatches, weighted_mean

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PPOConfig:
    clip_coef: float = 0.1
    """Surrogate clipping epsilon; the paper found 0.1 best (0.2-0.3 was too aggressive)."""
    gamma: float = 0.99
    """Discount factor (the paper: moving away from 0.99 hurt every algorithm)."""
    gae_lambda: float = 0.95
    """Lambda of generalised advantage estimation."""
    update_epochs: int = 4
    """Passes over the merged batch per update (fewer if `target_kl` stops them)."""
    minibatch_size: int = 256
    """Transitions per gradient step (a smaller batch is one minibatch)."""
    max_minibatches: int | None = None
    """Most gradient steps per epoch: a merged batch of more than `max_minibatches` x
    `minibatch_size` transitions is cut into that many larger minibatches (CleanRL's and
    MAPPO's fixed number of minibatches), so the cost of an update stops growing with the fleet
    (3000 drones record ~20 000 transitions per line and episode: 85 steps of 256 per epoch).
    None: every minibatch is `minibatch_size`. The station sets it (`update_max_minibatches`)."""
    learning_rate: float = 3e-4
    """Adam step size of the first update (version index 0)."""
    lr_decay: float = 0.05
    """Continuously decreasing learning rate over policy versions: lr_k = lr / (1 + lr_decay * k)."""
    ent_coef: float = 0.01
    """Weight of the entropy bonus."""
    vf_coef: float = 0.5
    """Weight of the value loss (on normalised targets when `value_norm`)."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip, applied to the actor and the critic separately."""
    norm_adv: bool = True
    """Divide advantages by their (weighted) standard deviation over the whole merged batch.
    Scale only: the mean is left in, so a batch of best segments keeps positive advantages."""
    target_kl: float | None = 0.02
    """Stop the epochs once a minibatch's approximate KL exceeds 1.5 x this; None = never."""
    reward_scale: float = 0.01
    """Rewards are multiplied by this before GAE (the per-step maximum becomes 1.2)."""
    reward_clip: float | None = 5.0
    """Scaled rewards are clipped to [-reward_clip, reward_clip]; None = no clip."""
    value_norm: bool = True
    """Critic learns normalised returns (returns.ValueNorm, stored with the policy)."""
    critic_warmup_epochs: int = 10
    """Value-only passes before the first policy update of a critic never fitted (the seed's)."""
    critic_refit_epochs: int = 0
    """Value-only passes after the policy epochs of every update (as PPG's auxiliary value
    phase, Cobbe et al. 2021): the policy epochs stop early on KL, which also stops the
    critic's learning; these let it fit the batch without moving the policy."""
    critic_replay_updates: int = 0
    """The refit passes also fit the segments of up to this many earlier updates of the line
    (held in the learner's memory, not in the bank), as PPG fits its value function on a
    buffer of recent rollouts: each fire differs, and a critic fitted to one fire alone
    carries poorly to the next. Needs `critic_refit_epochs` > 0."""
    critic_state: bool = False
    """Centralised critic (MAPPO's agent-specific global state, Yu et al. 2022): the critic reads
    the observation with the simulator's critic state appended (shared.critic_state); segments
    without one are skipped (`no_state`). The actor still reads the observation alone. A line
    whose stored critic has the other input gets a fresh critic, warmed up on the batch."""
    clip_vloss: bool = False
    """CleanRL's clipped value loss; off (the clip band is in normalised units anyway)."""
    adam_eps: float = 1e-5
    """Adam epsilon (CleanRL's value)."""
    seed: int = 0
    """Seed of the minibatch shuffling; combined with the version index, so an update is reproducible."""

    def __post_init__(self) -> None:
        if self.max_minibatches is not None and self.max_minibatches < 1:
            raise ValueError(f"max_minibatches must be >= 1 or None, got {self.max_minibatches}")
        if self.critic_replay_updates < 0 or self.critic_refit_epochs < 0 or self.critic_warmup_epochs < 0:
            raise ValueError("critic_replay_updates, critic_refit_epochs and critic_warmup_epochs must be >= 0")
        if self.critic_replay_updates and not self.critic_refit_epochs:
            raise ValueError("critic_replay_updates needs critic_refit_epochs > 0 (the replay is fitted in the refit passes)")

    def lr_at(self, version_index: int) -> float:
        return self.learning_rate / (1.0 + self.lr_decay * max(0, version_index))


@dataclass
class Segment:
    """One agent's contiguous experience under one policy version (one TrajectoryBatch).

    obs float32[T+1, D] (the last row follows the last action), actions int64[T],
    logp float32[T] (log-probability of each action under the policy that acted),
    rewards float32[T]; terminated: the episode ended after the last action.
    """

    obs: np.ndarray
    actions: np.ndarray
    logp: np.ndarray
    rewards: np.ndarray
    terminated: bool
    agent_id: str = ""
    """Who recorded it: merge strategies rank agents, not segments."""
    state: np.ndarray | None = None
    """float32[T+1, STATE_DIM]: the critic state beside each obs row (simulator hosts only)."""

    @property
    def steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def score(self) -> float:
        """Mean per-step reward: what the merge strategies rank by."""
        return float(np.mean(self.rewards)) if self.steps else 0.0


def make_optimizer(actor: Actor, critic: Critic, lr: float = PPOConfig.learning_rate, eps: float = PPOConfig.adam_eps) -> torch.optim.Adam:
    """The one Adam over both networks; its state travels with the policy in the bank."""
    return torch.optim.Adam([*actor.parameters(), *critic.parameters()], lr=lr, eps=eps)


def minibatch_size_for(cfg: PPOConfig, n: int) -> int:
    """Transitions per gradient step for a merged batch of `n`: `minibatch_size`, larger when
    `max_minibatches` of it would not cover the batch."""
    if cfg.max_minibatches is None:
        return cfg.minibatch_size
    return max(cfg.minibatch_size, -(-n // cfg.max_minibatches))


def fit_critic(critic: Critic, optimizer: torch.optim.Optimizer, segments: Sequence[Segment], weights: Sequence[float],
               cfg: PPOConfig, value_norm: ValueNorm | None, epochs: int, rng: np.random.Generator,
               should_stop: Callable[[], bool] | None = None) -> float:
    """Regress the critic alone on the segments' TD(lambda) returns, re-estimating them each
    pass (fitted value iteration). Returns the explained variance after the last pass.

    Only the critic's parameters get gradients; Adam's state for the actor is untouched.
    `should_stop` (the update's time budget, budget.Deadline) ends the passes early, after
    at least one minibatch."""
    device = next(critic.parameters()).device
    ev = float("nan")
    steps = 0
    for _ in range(epochs):
        if steps > 0 and should_stop is not None and should_stop():
            break
        b = build_batch(critic, segments, weights, cfg.gamma, cfg.gae_lambda, cfg.reward_scale, cfg.reward_clip, value_norm,
                        cfg.critic_state)
        if value_norm is not None and value_norm.count == 0:
            value_norm.update(b.ret)
        target = value_norm.normalize(b.ret) if value_norm is not None else b.ret
        t_obs = torch.as_tensor(b.critic_obs, device=device)
        t_ret = torch.as_tensor(target, dtype=torch.float32, device=device)
        t_w = torch.as_tensor(b.weight, device=device)
        critic.train()
        for mb_np in minibatches(b.size, minibatch_size_for(cfg, b.size), rng):
            if steps > 0 and should_stop is not None and should_stop():
                break
            steps += 1
            mb = torch.as_tensor(mb_np, device=device)
            v_loss = 0.5 * weighted_mean((critic(t_obs[mb]) - t_ret[mb]) ** 2, t_w[mb])
            optimizer.zero_grad()
            (cfg.vf_coef * v_loss).backward()
            nn.utils.clip_grad_norm_(critic.parameters(), cfg.max_grad_norm)
            optimizer.step()
        critic.eval()
        ev = explained_variance(b.val, b.ret)
    return ev


def explained_variance(pred: np.ndarray, true: np.ndarray) -> float:
    var_y = float(np.var(true))
    return float("nan") if var_y == 0 else 1.0 - float(np.var(true - pred)) / var_y


def ppo_update(
    actor: Actor,
    critic: Critic,
    optimizer: torch.optim.Optimizer,
    segments: Sequence[Segment],
    weights: Sequence[float],
    cfg: PPOConfig,
    version_index: int,
    value_norm: ValueNorm | None = None,
    warmup_critic: bool = False,
    should_stop: Callable[[], bool] | None = None,
    replay: Sequence[tuple[Sequence[Segment], Sequence[float]]] = (),
) -> dict[str, float]:
    """One shared-learning update of (actor, critic) on merged segments, in place.

    `weights[i]` is segment i's merge weight, used as a loss weight (0 drops it).
    `version_index` k sets the learning rate lr / (1 + lr_decay * k) and the shuffle.
    `value_norm` (updated in place) maps the critic's outputs to reward units; with
    `warmup_critic` the critic is first fitted alone for `cfg.critic_warmup_epochs`.
    `should_stop` (the update's time budget, budget.Deadline.expired) is asked before every
    minibatch after the first policy step; True ends the epochs there (data/deadline_stop).
    Returns CleanRL-style metrics (see docs/metrics.md).
    """
    device = next(actor.parameters()).device
    rng = np.random.default_rng([cfg.seed, version_index])

    # 1. Learning rate for this version: continuously decreasing across versions.
    lr = cfg.lr_at(version_index)
    for group in optimizer.param_groups:
        group["lr"] = lr

    # 2. A critic never fitted gets fitted first: every advantage rests on it.
    warm_ev = float("nan")
    # The warm-up initialises empty statistics with this batch's returns; counted once.
    counted = value_norm is not None and value_norm.count == 0 and warmup_critic and cfg.critic_warmup_epochs > 0
    if warmup_critic and cfg.critic_warmup_epochs > 0:
        warm_ev = fit_critic(critic, optimizer, segments, weights, cfg, value_norm, cfg.critic_warmup_epochs, rng, should_stop)

    # 3. Values, GAE per segment, the merged batch (merge weights as per-row loss weights).
    b: MergedBatch = build_batch(critic, segments, weights, cfg.gamma, cfg.gae_lambda, cfg.reward_scale, cfg.reward_clip, value_norm,
                                 cfg.critic_state)
    if value_norm is not None and not counted:
        value_norm.update(b.ret)
    adv = b.adv
    if cfg.norm_adv and b.size > 1:
        adv_std = float(np.sqrt(np.average((adv - np.average(adv, weights=b.weight)) ** 2, weights=b.weight)))
        adv = adv / (adv_std + 1e-8)
    target = value_norm.normalize(b.ret) if value_norm is not None else b.ret
    u_obs = torch.as_tensor(b.obs, device=device)
    u_cobs = u_obs if b.cobs is None else torch.as_tensor(b.cobs, device=device)
    u_actions = torch.as_tensor(b.actions, device=device)
    # The behaviour log-probabilities come from the drones. A segment recorded under an
    # older version than the one being trained is still valid: the importance ratio
    # pi_new / pi_behaviour corrects for the behaviour policy, and clipping bounds the step.
    u_logp = torch.as_tensor(b.logp, device=device)
    u_adv = torch.as_tensor(adv, dtype=torch.float32, device=device)
    u_ret = torch.as_tensor(target, dtype=torch.float32, device=device)
    u_val = torch.as_tensor(value_norm.normalize(b.val) if value_norm is not None else b.val, dtype=torch.float32, device=device)
    u_w = torch.as_tensor(b.weight, device=device)

    # 4. Clipped PPO epochs, stopped early when the policy has moved too far.
    sums: dict[str, float] = {"pg": 0.0, "v": 0.0, "ent": 0.0, "kl": 0.0, "old_kl": 0.0, "clipfrac": 0.0}
    n_mb = 0
    epochs_run = 0
    stopped = False
    out_of_time = False
    actor.train()
    critic.train()
    for _epoch in range(cfg.update_epochs):
        epochs_run += 1
        epoch_steps = 0
        for mb_np in minibatches(b.size, minibatch_size_for(cfg, b.size), rng):
            if n_mb > 0 and should_stop is not None and should_stop():
                out_of_time = True
                epochs_run -= int(epoch_steps == 0)
                break
            mb = torch.as_tensor(mb_np, device=device)
            w = u_w[mb]
            logits = actor(u_obs[mb])
            dist = torch.distributions.Categorical(logits=logits)
            newlogp = dist.log_prob(u_actions[mb])
            entropy = weighted_mean(dist.entropy(), w)
            logratio = newlogp - u_logp[mb]
            ratio = logratio.exp()
            with torch.no_grad():
                # http://joschu.net/blog/kl-approx.html
                old_approx_kl = weighted_mean(-logratio, w)
                approx_kl = weighted_mean((ratio - 1) - logratio, w)
                clipfrac = weighted_mean(((ratio - 1.0).abs() > cfg.clip_coef).float(), w)
            if cfg.target_kl is not None and approx_kl.item() > 1.5 * cfg.target_kl and n_mb > 0:
                stopped = True
                epochs_run -= int(epoch_steps == 0)  # count only epochs that stepped
                break

            mb_adv = u_adv[mb]
            pg_loss1 = -mb_adv * ratio
            pg_loss2 = -mb_adv * torch.clamp(ratio, 1 - cfg.clip_coef, 1 + cfg.clip_coef)
            pg_loss = weighted_mean(torch.max(pg_loss1, pg_loss2), w)

            newvalue = critic(u_cobs[mb])
            if cfg.clip_vloss:
                v_unclipped = (newvalue - u_ret[mb]) ** 2
                v_clipped = u_val[mb] + torch.clamp(newvalue - u_val[mb], -cfg.clip_coef, cfg.clip_coef)
                v_loss = 0.5 * weighted_mean(torch.max(v_unclipped, (v_clipped - u_ret[mb]) ** 2), w)
            else:
                v_loss = 0.5 * weighted_mean((newvalue - u_ret[mb]) ** 2, w)

            loss = pg_loss - cfg.ent_coef * entropy + cfg.vf_coef * v_loss
            actor_critic_step(optimizer, loss, actor, critic, cfg.max_grad_norm)

            sums["pg"] += pg_loss.item()
            sums["v"] += v_loss.item()
            sums["ent"] += entropy.item()
            sums["kl"] += approx_kl.item()
            sums["old_kl"] += old_approx_kl.item()
            sums["clipfrac"] += clipfrac.item()
            n_mb += 1
            epoch_steps += 1
        if out_of_time:
            log.debug("ppo: time budget spent in epoch %d after %d minibatches", epochs_run, n_mb)
            break
        if stopped:
            log.debug("ppo: early stop in epoch %d, approx_kl > %.4f", epochs_run, 1.5 * (cfg.target_kl or 0.0))
            break
    actor.eval()
    critic.eval()
    refit_ev = float("nan")
    if cfg.critic_refit_epochs > 0 and not out_of_time:
        # Earlier updates' segments join the value fit only: their actions came from older
        # policies, their returns are re-estimated with the current critic each pass.
        fit_segs = [*segments, *(sg for segs, _ in replay for sg in segs)]
        fit_w = [*weights, *(w for _, ws in replay for w in ws)]
        refit_ev = fit_critic(critic, optimizer, fit_segs, fit_w, cfg, value_norm, cfg.critic_refit_epochs, rng, should_stop)

    # 5. Metrics (means over the minibatches that stepped). Explained variance of the values
    # the advantages were computed with, against the returns they produced.
    n = max(n_mb, 1)
    stats = {
        "losses/policy_loss": sums["pg"] / n,
        "losses/value_loss": sums["v"] / n,
        "losses/entropy": sums["ent"] / n,
        "losses/approx_kl": sums["kl"] / n,
        "losses/old_approx_kl": sums["old_kl"] / n,
        "losses/clipfrac": sums["clipfrac"] / n,
        "losses/explained_variance": explained_variance(b.val, b.ret),
        "charts/learning_rate": lr,
        "charts/value_norm_std": value_norm.std if value_norm is not None else 1.0,
        "data/transitions": float(b.size),
        "data/segments": float(b.segments),
        "data/epochs": float(epochs_run),
        "data/minibatches": float(n_mb),
        "data/early_stop": float(stopped),
        "data/deadline_stop": float(out_of_time),
    }
    if warmup_critic and cfg.critic_warmup_epochs > 0:
        stats["losses/warmup_explained_variance"] = warm_ev
    if cfg.critic_refit_epochs > 0:
        stats["losses/refit_explained_variance"] = refit_ev
    return stats
