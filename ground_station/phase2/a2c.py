"""Advantage actor-critic for the shared-learning update (the paper's Algorithm 4, A.3.5).

Reads top to bottom in the order it runs: the config, the importance-ratio helper, the
weighted merge of the segments, then `a2c_update`: learning rate for this version ->
values -> GAE per segment -> the merged batch with per-transition loss weights ->
importance-corrected actor-critic epochs -> metrics.

Algorithm 4 corrects the drones' off-policy experience with the importance ratio
rho = pi(a|o) / pi_behaviour(a|o) in the actor loss -rho * A * log pi(a|o). The drones ran
the exported actor of some version, possibly older than the one being trained (a version
can be published while they fly), and the policy also moves during the update's own
gradient steps; rho uses the log-probability the drone recorded for its action, so it
corrects both. See `truncated_importance_ratio` for why rho is detached and truncated.

The advantage is GAE(lambda) on the critic V (Algorithm 4's one-step TD error is lambda = 0;
its n-step advantage lies between). The critic's targets, the TD(lambda) returns of the
recorded rewards, are not importance-corrected: Algorithm 4 corrects only the actor, and
for batches one or two versions old the bias is small (V-trace targets would correct it).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ground_station.phase2.nets import Actor, Critic
from ground_station.phase2.ppo import Segment
from ground_station.phase2.returns import actor_critic_step, compute_gae, minibatches


@dataclass(frozen=True)
class A2CConfig:
    gamma: float = 0.99
    """Discount factor (the paper: moving away from 0.99 hurt every algorithm)."""
    gae_lambda: float = 0.95
    """Lambda of generalised advantage estimation; 1.0 gives Monte-Carlo advantages, 0.0
    the one-step TD error r + gamma V(o') - V(o) of Algorithm 4's actor loss."""
    rho_clip: float = 1.0
    """Truncation level c of the importance ratio: rho = min(pi / pi_behaviour, c).
    1.0 is V-trace's rho-bar (never up-weights a transition); ACER uses up to 10."""
    update_epochs: int = 1
    """Passes over the merged batch per update (A2C: 1-2; more needs PPO's clip)."""
    minibatch_size: int = 256
    """Transitions per gradient step (a smaller batch is one minibatch)."""
    learning_rate: float = 3e-4
    """Adam step size of the first update (version index 0). The paper: higher initial
    learning rates degraded A2C (it relies on stable value estimates)."""
    lr_decay: float = 0.05
    """Continuously decreasing learning rate over policy versions: lr_k = lr / (1 + lr_decay * k)."""
    ent_coef: float = 0.01
    """Weight of the entropy bonus (Algorithm's alpha * H(pi))."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip, applied to the actor and the critic separately (as in PPO)."""
    norm_adv: bool = True
    """Divide the advantages by their weighted standard deviation over the merged batch.
    Scale only, the mean is kept: the critic is already the baseline, and re-centring a
    Best-N batch (only the best segments) would push half of its best actions down."""
    seed: int = 0
    """Seed of the minibatch shuffling; combined with the version index, so an update is reproducible."""

    def __post_init__(self) -> None:
        if self.rho_clip <= 0:
            raise ValueError(f"rho_clip must be positive, got {self.rho_clip}")
        if self.update_epochs < 1 or self.minibatch_size < 1:
            raise ValueError(f"update_epochs and minibatch_size must be >= 1, got {self.update_epochs}, {self.minibatch_size}")

    def lr_at(self, version_index: int) -> float:
        return self.learning_rate / (1.0 + self.lr_decay * max(0, version_index))


def truncated_importance_ratio(logp_new: torch.Tensor, logp_behaviour: torch.Tensor, rho_clip: float) -> torch.Tensor:
    """rho = min(pi_new(a|o) / pi_behaviour(a|o), rho_clip), detached from the graph.

    Detached: rho is a per-transition weight on the score-function gradient
    -rho * A * grad log pi, i.e. the importance-sampled policy gradient E_behaviour[rho A
    grad log pi] = E_pi[A grad log pi]. Differentiating through rho as well would make the
    loss -A * rho * log pi, whose gradient is not the policy gradient.

    Truncated (ACER, Wang et al. 2017; V-trace, Espeholt et al. 2018): the ratio is unbounded
    when the behaviour policy gave the action a small probability, e.g. a drone that flew an
    older version which the current one has moved far from. One such transition would
    dominate the batch and its variance the update. min(rho, c) bounds every weight by c at
    the cost of a bias towards the behaviour policy on those transitions; c = 1 never
    up-weights, so on-policy data (rho = 1) is unchanged and stale actions the current
    policy dislikes are down-weighted.
    """
    if rho_clip <= 0:
        raise ValueError(f"rho_clip must be positive, got {rho_clip}")
    return torch.exp(logp_new.detach() - logp_behaviour).clamp(max=rho_clip)


def weighted_segments(segments: Sequence[Segment], weights: Sequence[float]) -> list[tuple[Segment, float]]:
    """The (segment, weight) pairs that carry data: weight > 0 and at least one step.

    Checks the lengths, that every weight is finite and >= 0, and each used segment's shapes.
    Raises ValueError if nothing is left. Shared by every weighted update (A2C, DQN).
    """
    if len(segments) != len(weights):
        raise ValueError(f"{len(segments)} segments but {len(weights)} weights")
    w = [float(x) for x in weights]
    if not all(np.isfinite(x) and x >= 0 for x in w):
        raise ValueError(f"merge weights must be finite and >= 0, got {w}")
    used = [(seg, x) for seg, x in zip(segments, w) if x > 0 and seg.steps > 0]
    if not used:
        raise ValueError("no transitions to learn from (all segments empty or weight 0)")
    for seg, _ in used:
        if seg.obs.shape[0] != seg.steps + 1 or seg.logp.shape != seg.actions.shape or seg.rewards.shape != seg.actions.shape:
            raise ValueError(f"segment shapes obs {seg.obs.shape} actions {seg.actions.shape} logp {seg.logp.shape} rewards {seg.rewards.shape}")
    return used


def _wmean(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return (w * x).sum() / w.sum()


def a2c_update(
    actor: Actor,
    critic: Critic,
    optimizer: torch.optim.Optimizer,
    segments: Sequence[Segment],
    weights: Sequence[float],
    cfg: A2CConfig,
    version_index: int,
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, float]:
    """One shared-learning update of (actor, critic) on merged segments, in place.

    `weights[i]` >= 0 weights every transition of segment i in the losses (0 drops it); only
    relative weights matter. `version_index` k sets the learning rate lr / (1 + lr_decay * k)
    and the shuffle. `should_stop` (the update's time budget, budget.Deadline.expired) is
    asked before every minibatch after the first; True ends the epochs (data/deadline_stop).
    Returns CleanRL-style metrics.
    """
    used = weighted_segments(segments, weights)
    device = next(actor.parameters()).device

    # 1. Learning rate for this version: continuously decreasing across versions.
    lr = cfg.lr_at(version_index)
    for group in optimizer.param_groups:
        group["lr"] = lr

    # 2. Values and GAE, per segment (each segment bootstraps from its own last observation
    # unless it ended the episode).
    with torch.no_grad():
        all_obs = torch.as_tensor(np.concatenate([seg.obs for seg, _ in used]), dtype=torch.float32, device=device)
        all_v = critic(all_obs).cpu().numpy()
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "actions", "logp", "adv", "ret", "val", "w")}
    start = 0
    for seg, w in used:
        v = all_v[start : start + seg.steps + 1]
        start += seg.steps + 1
        adv, ret = compute_gae(seg.rewards, v[:-1], v[-1], seg.terminated, cfg.gamma, cfg.gae_lambda)
        parts["obs"].append(seg.obs[:-1])
        parts["actions"].append(seg.actions)
        parts["logp"].append(seg.logp)
        parts["adv"].append(adv)
        parts["ret"].append(ret)
        parts["val"].append(v[:-1])
        parts["w"].append(np.full(seg.steps, w, dtype=np.float64))

    def cat(key: str, dtype: torch.dtype) -> torch.Tensor:
        return torch.as_tensor(np.concatenate(parts[key]), dtype=dtype, device=device)

    # 3. The merged batch. The merge weight is a per-transition loss weight, scaled to mean 1
    # over the batch: a minibatch's loss mean(w * l) is then an unbiased estimate of the
    # batch's weighted mean sum(w l) / sum(w) (exactly it for a single full batch), and a
    # minibatch of heavily weighted segments takes a proportionally larger step.
    b_obs = cat("obs", torch.float32)
    b_actions = cat("actions", torch.int64)
    b_logp = cat("logp", torch.float32)  # behaviour log-probabilities, recorded by the drones
    b_ret = cat("ret", torch.float32)
    b_val = cat("val", torch.float32)
    w64 = np.concatenate(parts["w"])
    b_w = torch.as_tensor(w64 / w64.mean(), dtype=torch.float32, device=device)
    b_adv = cat("adv", torch.float32)
    if cfg.norm_adv and b_adv.numel() > 1:
        std = _wmean((b_adv - _wmean(b_adv, b_w)) ** 2, b_w).sqrt()
        b_adv = b_adv / (std + 1e-8)
    batch_size = int(b_obs.shape[0])

    # 4. Importance-corrected actor-critic epochs (Algorithm 4, lines 2-11).
    rng = np.random.default_rng([cfg.seed, version_index])
    sums = {"pg": 0.0, "v": 0.0, "ent": 0.0, "kl": 0.0, "rho": 0.0, "rho_clipfrac": 0.0}
    n_mb = 0
    epochs_run = 0
    out_of_time = False
    actor.train()
    critic.train()
    for _epoch in range(cfg.update_epochs):
        if out_of_time:
            break
        epochs_run += 1
        for mb_np in minibatches(batch_size, cfg.minibatch_size, rng):
            if n_mb > 0 and should_stop is not None and should_stop():
                out_of_time = True
                break
            mb = torch.as_tensor(mb_np, device=device)
            mb_w = b_w[mb]
            dist = torch.distributions.Categorical(logits=actor(b_obs[mb]))
            newlogp = dist.log_prob(b_actions[mb])
            rho = truncated_importance_ratio(newlogp, b_logp[mb], cfg.rho_clip)
            with torch.no_grad():
                logratio = newlogp - b_logp[mb]
                # http://joschu.net/blog/kl-approx.html ("k3"), with the untruncated ratio.
                approx_kl = (mb_w * ((logratio.exp() - 1) - logratio)).mean()
                rho_clipfrac = (mb_w * (logratio > float(np.log(cfg.rho_clip))).float()).mean()

            pg_loss = (mb_w * (-rho * b_adv[mb] * newlogp)).mean()
            entropy = (mb_w * dist.entropy()).mean()
            v_loss = 0.5 * (mb_w * (critic(b_obs[mb]) - b_ret[mb]) ** 2).mean()

            loss = pg_loss - cfg.ent_coef * entropy + cfg.vf_coef * v_loss
            actor_critic_step(optimizer, loss, actor, critic, cfg.max_grad_norm)

            sums["pg"] += pg_loss.item()
            sums["v"] += v_loss.item()
            sums["ent"] += entropy.item()
            sums["kl"] += approx_kl.item()
            sums["rho"] += (mb_w * rho).mean().item()
            sums["rho_clipfrac"] += rho_clipfrac.item()
            n_mb += 1
    actor.eval()
    critic.eval()

    # 5. Metrics (means over all minibatches; the explained variance uses the values before
    # the update, weighted like the losses).
    wv = b_w.cpu().numpy().astype(np.float64)
    y_true = b_ret.cpu().numpy().astype(np.float64)
    resid = y_true - b_val.cpu().numpy().astype(np.float64)
    var_y = float(np.average((y_true - np.average(y_true, weights=wv)) ** 2, weights=wv))
    var_r = float(np.average((resid - np.average(resid, weights=wv)) ** 2, weights=wv))
    explained_var = float("nan") if var_y == 0 else 1.0 - var_r / var_y
    return {
        "losses/policy_loss": sums["pg"] / n_mb,
        "losses/value_loss": sums["v"] / n_mb,
        "losses/entropy": sums["ent"] / n_mb,
        "losses/approx_kl": sums["kl"] / n_mb,
        "losses/rho_mean": sums["rho"] / n_mb,
        "losses/rho_clipfrac": sums["rho_clipfrac"] / n_mb,
        "losses/explained_variance": explained_var,
        "charts/learning_rate": lr,
        "data/transitions": float(batch_size),
        "data/segments": float(len(used)),
        "data/epochs": float(epochs_run),
        "data/minibatches": float(n_mb),
        "data/deadline_stop": float(out_of_time),
    }
