"""DQN for the shared-learning update (the paper's DQN variant of updateSharedLearning, A.3.5).

Reads top to bottom in the order it runs: the config, the flattened replay of the merged
segments, then `dqn_update`: learning rate for this version -> target network -> replay
sampling weighted by the merge weights -> Double-DQN Huber steps with periodic target
updates -> metrics.

The drones only run one network, the exported `Actor` (2x128 -> 18 logits), and sample
their actions from softmax(logits). DQN therefore reads the actor's outputs as scaled
action values, logits = Q(o, a) / tau: the Q network *is* the actor, and the exported ONNX
policy is the Boltzmann (softmax) exploration policy softmax(Q / tau) over it, with no
change on board. The target network is a second copy of the actor (A.3.5: "a Q and target
networks with two layers of 128 nodes"); the caller stores its state between updates.

The critic is not used: DQN needs no state-value baseline, and fitting one only for the
metrics would move the critic's Adam state for nothing. It is accepted so every
shared-learning update has the same signature, and is left exactly as it was.

Replay is the merged experience of this update only (the transitions the group uploaded
for this round), not a buffer kept across rounds: the bank stores policies, not data.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ground_station.phase2.a2c import weighted_segments
from ground_station.phase2.nets import Actor, Critic
from ground_station.phase2.ppo import Segment


@dataclass(frozen=True)
class DQNConfig:
    gamma: float = 0.99
    """Discount factor (the paper: moving away from 0.99 hurt every algorithm)."""
    temperature: float = 0.1
    """tau of the Boltzmann policy: the actor's logits are Q / tau, so the drones act with
    softmax(Q / tau). Smaller is greedier. In reward units: two actions whose values differ
    by tau have probabilities in the ratio e : 1. It also scales Q = tau * logits, so changing
    it for an existing policy changes both its values and its exploration."""
    double_q: bool = True
    """Double DQN (van Hasselt et al. 2016): the online network picks argmax_a' Q(o', a'),
    the target network values it. Plain DQN's max over the target's own estimates is biased
    upwards, which a merged batch from few agents (small replay, many steps) makes worse."""
    gradient_steps: int = 250
    """Gradient steps per update, each on `batch_size` transitions sampled from the merged batch."""
    batch_size: int = 128
    """Transitions per gradient step."""
    target_update_every: int = 50
    """Gradient steps between target-network updates (counted within one update; must not
    exceed gradient_steps, or the target would never move)."""
    target_polyak: float = 1.0
    """Target update theta' <- polyak * theta + (1 - polyak) * theta'; 1.0 is a hard copy
    (CleanRL's `tau`, named apart from the temperature)."""
    huber_delta: float = 1.0
    """Huber loss threshold in reward units (quadratic below, linear above)."""
    learning_rate: float = 2.5e-4
    """Adam step size of the first update (version index 0)."""
    lr_decay: float = 0.05
    """Continuously decreasing learning rate over policy versions: lr_k = lr / (1 + lr_decay * k)."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip of the Q network (the actor)."""
    seed: int = 0
    """Seed of the replay sampling; combined with the version index, so an update is reproducible."""

    def __post_init__(self) -> None:
        if self.temperature <= 0:
            raise ValueError(f"temperature must be positive, got {self.temperature}")
        if not 1 <= self.target_update_every <= self.gradient_steps:
            raise ValueError(f"target_update_every must be in [1, gradient_steps={self.gradient_steps}], got {self.target_update_every}")
        if not 0 < self.target_polyak <= 1:
            raise ValueError(f"target_polyak must be in (0, 1], got {self.target_polyak}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")

    def lr_at(self, version_index: int) -> float:
        return self.learning_rate / (1.0 + self.lr_decay * max(0, version_index))


@dataclass
class Transitions:
    """The merged segments as one flat replay: row t is (obs, action, reward, next_obs, done)."""

    obs: np.ndarray  # float32[N, D]
    actions: np.ndarray  # int64[N]
    logp: np.ndarray  # float32[N], behaviour log-probabilities (metrics only)
    rewards: np.ndarray  # float32[N]
    next_obs: np.ndarray  # float32[N, D]
    dones: np.ndarray  # float32[N], 1 only on the last step of a terminated segment
    weights: np.ndarray  # float64[N], the segment's merge weight
    segments: int


def flatten(segments: Sequence[Segment], weights: Sequence[float]) -> Transitions:
    """Flat transitions of the segments with weight > 0.

    Within a segment o_{t+1} follows a_t. Only a terminated segment's last step has no
    successor (done = 1: the target is the reward alone); a segment that was merely cut
    bootstraps its last step from obs[T], the observation after its last action.
    """
    used = weighted_segments(segments, weights)
    dones = []
    for seg, _ in used:
        d = np.zeros(seg.steps, dtype=np.float32)
        d[-1] = float(seg.terminated)
        dones.append(d)
    return Transitions(
        obs=np.concatenate([seg.obs[:-1] for seg, _ in used]).astype(np.float32),
        actions=np.concatenate([seg.actions for seg, _ in used]).astype(np.int64),
        logp=np.concatenate([seg.logp for seg, _ in used]).astype(np.float32),
        rewards=np.concatenate([seg.rewards for seg, _ in used]).astype(np.float32),
        next_obs=np.concatenate([seg.obs[1:] for seg, _ in used]).astype(np.float32),
        dones=np.concatenate(dones),
        weights=np.concatenate([np.full(seg.steps, w, dtype=np.float64) for seg, w in used]),
        segments=len(used),
    )


def dqn_update(
    actor: Actor,
    critic: Critic,
    optimizer: torch.optim.Optimizer,
    segments: Sequence[Segment],
    weights: Sequence[float],
    cfg: DQNConfig,
    version_index: int,
    target_state: dict | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> tuple[dict[str, float], dict]:
    """One shared-learning DQN update of the actor (the Q network) on merged segments, in place.

    `weights[i]` >= 0 is segment i's merge weight: replay samples its transitions with
    probability proportional to it (0 drops it; only relative weights matter).
    `target_state` is the target network's state dict from the previous update (None: start
    from a copy of the actor). `critic` is accepted for the common signature and not used.
    `should_stop` (the update's time budget, budget.Deadline.expired) is asked before every
    gradient step after the first; True ends the replay there (data/deadline_stop).
    Returns (CleanRL-style metrics, the new target state dict).
    """
    del critic  # unused by DQN, see the module docstring
    data = flatten(segments, weights)
    device = next(actor.parameters()).device
    tau = cfg.temperature

    # 1. Learning rate for this version: continuously decreasing across versions.
    lr = cfg.lr_at(version_index)
    for group in optimizer.param_groups:
        group["lr"] = lr

    # 2. The target network: a frozen copy of the actor (Q / tau, like the actor).
    target = copy.deepcopy(actor)
    if target_state is not None:
        target.load_state_dict(target_state)
    target.requires_grad_(False)
    target.eval()

    def t(x: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
        return torch.as_tensor(x, dtype=dtype, device=device)

    b_obs, b_next = t(data.obs, torch.float32), t(data.next_obs, torch.float32)
    b_actions, b_rewards, b_dones = t(data.actions, torch.int64), t(data.rewards, torch.float32), t(data.dones, torch.float32)
    n = int(b_obs.shape[0])

    def td_target(idx: torch.Tensor) -> torch.Tensor:
        """y = r + gamma * (1 - done) * Q_target(o', a*), a* by the online net (Double DQN)
        or by the target itself (plain max)."""
        with torch.no_grad():
            q_next_target = tau * target(b_next[idx])
            if cfg.double_q:
                a_star = actor(b_next[idx]).argmax(dim=1, keepdim=True)
                q_next = q_next_target.gather(1, a_star).squeeze(1)
            else:
                q_next = q_next_target.max(dim=1).values
            return b_rewards[idx] + cfg.gamma * (1.0 - b_dones[idx]) * q_next

    # Explained variance of Q(o, a) for the TD targets, before any step (weighted like replay).
    with torch.no_grad():
        all_idx = torch.arange(n, device=device)
        q0 = (tau * actor(b_obs)).gather(1, b_actions[:, None]).squeeze(1).cpu().numpy().astype(np.float64)
        y0 = td_target(all_idx).cpu().numpy().astype(np.float64)
    p = data.weights / data.weights.sum()
    var_y = float(np.sum(p * (y0 - np.sum(p * y0)) ** 2))
    resid = y0 - q0
    explained_var = float("nan") if var_y == 0 else 1.0 - float(np.sum(p * (resid - np.sum(p * resid)) ** 2)) / var_y

    # 3. Replay: each step samples batch_size rows with probability proportional to the
    # merge weight (with replacement), so a weighted segment is replayed more often.
    rng = np.random.default_rng([cfg.seed, version_index])
    sums = {"td": 0.0, "q": 0.0}
    target_updates = 0
    steps_run = 0
    out_of_time = False
    actor.train()
    for step in range(cfg.gradient_steps):
        if steps_run > 0 and should_stop is not None and should_stop():
            out_of_time = True
            break
        steps_run += 1
        idx = t(rng.choice(n, size=cfg.batch_size, replace=True, p=p), torch.int64)
        y = td_target(idx)
        q = (tau * actor(b_obs[idx])).gather(1, b_actions[idx][:, None]).squeeze(1)
        td_loss = F.huber_loss(q, y, delta=cfg.huber_delta)

        optimizer.zero_grad()
        td_loss.backward()
        nn.utils.clip_grad_norm_(actor.parameters(), cfg.max_grad_norm)
        optimizer.step()
        sums["td"] += td_loss.item()
        sums["q"] += q.mean().item()

        # 4. Target network update every target_update_every steps (hard copy or Polyak).
        if (step + 1) % cfg.target_update_every == 0:
            with torch.no_grad():
                for tp, op in zip(target.parameters(), actor.parameters()):
                    tp.copy_(cfg.target_polyak * op + (1.0 - cfg.target_polyak) * tp)
            target_updates += 1
    actor.eval()

    # 5. Metrics. approx_kl and entropy describe the policy the drones will run next,
    # softmax(Q / tau), against the behaviour policy that recorded the batch.
    with torch.no_grad():
        dist = torch.distributions.Categorical(logits=actor(b_obs))
        logratio = dist.log_prob(b_actions) - t(data.logp, torch.float32)
        pw = t(p, torch.float32)
        approx_kl = float((pw * ((logratio.exp() - 1) - logratio)).sum())
        entropy = float((pw * dist.entropy()).sum())
    stats = {
        "losses/td_loss": sums["td"] / steps_run,
        "losses/q_values": sums["q"] / steps_run,
        "losses/explained_variance": explained_var,
        "losses/entropy": entropy,
        "losses/approx_kl": approx_kl,
        "charts/learning_rate": lr,
        "data/transitions": float(n),
        "data/segments": float(data.segments),
        "data/gradient_steps": float(steps_run),
        "data/target_updates": float(target_updates),
        "data/deadline_stop": float(out_of_time),
    }
    new_target_state = {k: v.detach().clone() for k, v in target.state_dict().items()}
    return stats, new_target_state
