"""Generalised advantage estimation and minibatching, written once for every algorithm.

`compute_gae` works on one segment: one agent's contiguous experience under one policy
version (a `TrajectoryBatch`). Segments are independent, so there is no `dones` array
inside a segment; only its last step can end the episode (`terminated`). A segment that
was merely cut (the agent's upload period ended, the activity changed) bootstraps from
the value of the observation after its last action.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np
import torch

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)


def compute_gae(
    rewards: ArrayT,
    values: ArrayT,
    next_value: float | np.ndarray | torch.Tensor,
    terminated: bool,
    gamma: float = 0.99,
    lam: float = 0.95,
) -> tuple[ArrayT, ArrayT]:
    """(advantages[T], returns[T]) for one segment, in the type of `rewards`.

    rewards, values: [T]; next_value: V(o_T), the value of the observation after the
    last action, ignored when `terminated` (the episode ended, nothing follows).
    A_t = sum_l (gamma*lam)^l delta_{t+l}, delta_t = r_t + gamma V(o_{t+1}) - V(o_t);
    returns = A + V are the critic's targets (TD(lambda) returns).
    """
    as_torch = isinstance(rewards, torch.Tensor)
    # The recursion is sequential and segments are short; float64 numpy keeps it exact and
    # identical for both input types.
    r = _to_numpy(rewards)
    v = _to_numpy(values)
    if r.ndim != 1 or v.shape != r.shape:
        raise ValueError(f"rewards {r.shape} and values {v.shape} must both be [T]")
    nv = 0.0 if terminated else float(_to_numpy(next_value).reshape(-1)[0])
    t_len = r.shape[0]
    adv = np.zeros(t_len, dtype=np.float64)
    last = 0.0
    for t in range(t_len - 1, -1, -1):
        v_next = nv if t == t_len - 1 else v[t + 1]
        delta = r[t] + gamma * v_next - v[t]
        last = delta + gamma * lam * last
        adv[t] = last
    ret = adv + v
    if as_torch:
        dev = rewards.device
        return (
            torch.as_tensor(adv, dtype=torch.float32, device=dev),
            torch.as_tensor(ret, dtype=torch.float32, device=dev),
        )  # type: ignore[return-value]
    return adv.astype(np.float32), ret.astype(np.float32)  # type: ignore[return-value]


def _to_numpy(x: float | np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().to(torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def minibatches(n: int, batch_size: int, rng: np.random.Generator) -> Iterator[np.ndarray]:
    """Shuffled index arrays that cover range(n) exactly once.

    A remainder shorter than half a batch joins the last full batch instead of forming a
    tiny minibatch of its own (its gradient and its advantage statistics would be noise).
    """
    if batch_size <= 0:
        raise ValueError(f"batch_size must be positive, got {batch_size}")
    perm = rng.permutation(n)
    starts = list(range(0, n, batch_size))
    if len(starts) > 1 and n - starts[-1] < batch_size // 2:
        starts.pop()
    for i, start in enumerate(starts):
        stop = starts[i + 1] if i + 1 < len(starts) else n
        yield perm[start:stop]


class ValueNorm:
    """Running mean and variance of the value targets (MAPPO's value normalisation).

    The critic learns normalised targets (ret - mean) / std, and its outputs are mapped back
    before they enter GAE. Without it a return scale that drifts with the fire (tens in one
    episode, thousands in the next) leaves the critic chasing its targets: the first build
    measured an explained variance of 0.00-0.14 after 20 updates. Statistics merge batch by
    batch (Chan's parallel variance), travel with the policy in the bank, and are
    deterministic for the same data.
    """

    def __init__(self, mean: float = 0.0, var: float = 1.0, count: float = 0.0) -> None:
        self.mean, self.var, self.count = float(mean), float(var), float(count)

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if x.size == 0:
            return
        b_mean, b_var, b_n = float(x.mean()), float(x.var()), float(x.size)
        if self.count == 0:
            self.mean, self.var, self.count = b_mean, b_var, b_n
            return
        n = self.count + b_n
        delta = b_mean - self.mean
        m2 = self.var * self.count + b_var * b_n + delta * delta * self.count * b_n / n
        self.mean, self.var, self.count = self.mean + delta * b_n / n, m2 / n, n

    @property
    def std(self) -> float:
        return float(np.sqrt(max(self.var, 1e-8)))

    def normalize(self, x: ArrayT) -> ArrayT:
        return (x - self.mean) / self.std

    def denormalize(self, x: ArrayT) -> ArrayT:
        return x * self.std + self.mean

    def state(self) -> dict[str, float]:
        return {"mean": self.mean, "var": self.var, "count": self.count}

    @classmethod
    def from_state(cls, state: dict | None) -> "ValueNorm":
        return cls(**state) if state else cls()


@dataclass
class MergedBatch:
    """The merged transitions of one update, flattened, with per-row loss weights.

    `adv` and `ret` are in reward units after `scale_rewards`; `val` are the critic's
    values (denormalised) before the update; `weight` is the merge weight of each row's
    segment, scaled so that the rows' mean weight is 1.
    """

    obs: np.ndarray
    actions: np.ndarray
    logp: np.ndarray
    adv: np.ndarray
    ret: np.ndarray
    val: np.ndarray
    weight: np.ndarray
    segments: int
    cobs: np.ndarray | None = None
    """The critic's input rows: `obs` with the critic state appended (centralised critic), or
    None when the critic reads `obs` itself."""

    @property
    def critic_obs(self) -> np.ndarray:
        return self.obs if self.cobs is None else self.cobs

    @property
    def size(self) -> int:
        return int(self.actions.shape[0])


def scale_rewards(rewards: np.ndarray, scale: float, clip: float | None) -> np.ndarray:
    """rewards * scale, clipped to [-clip, clip]: the fire reward spans about -6000..+120 per
    step (the ratio floor against the 0.02 cap), which no network regresses well."""
    r = np.asarray(rewards, dtype=np.float64) * scale
    return np.clip(r, -clip, clip) if clip is not None else r


def build_batch(
    critic: torch.nn.Module,
    segments: Sequence["SegmentLike"],
    weights: Sequence[float],
    gamma: float,
    lam: float,
    reward_scale: float = 1.0,
    reward_clip: float | None = None,
    value_norm: ValueNorm | None = None,
    with_state: bool = False,
) -> MergedBatch:
    """Values (one critic call for everything), GAE per segment, flattened rows, row weights.

    Segments with weight 0 are left out. Each segment bootstraps from the value of its own
    last observation unless it `terminated`. `with_state`: the critic reads each row's
    observation with the segment's critic `state` appended (every used segment must have one).
    """
    if len(segments) != len(weights):
        raise ValueError(f"{len(segments)} segments but {len(weights)} weights")
    used = [(s, float(w)) for s, w in zip(segments, weights) if w > 0 and s.steps > 0]
    if not used:
        raise ValueError("no transitions to learn from (all segments empty or weight 0)")
    for s, _ in used:
        if s.obs.shape[0] != s.steps + 1 or s.logp.shape != s.actions.shape or s.rewards.shape != s.actions.shape:
            raise ValueError(f"segment shapes obs {s.obs.shape} actions {s.actions.shape} logp {s.logp.shape} rewards {s.rewards.shape}")
    inputs = [critic_input(s, with_state) for s, _ in used]
    device = next(critic.parameters()).device
    with torch.no_grad():
        all_obs = torch.as_tensor(np.concatenate(inputs), dtype=torch.float32, device=device)
        all_v = critic(all_obs).cpu().numpy().astype(np.float64)
    if value_norm is not None:
        all_v = value_norm.denormalize(all_v)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "cobs", "actions", "logp", "adv", "ret", "val", "weight")}
    start = 0
    for (s, w), cin in zip(used, inputs):
        v = all_v[start : start + s.steps + 1]
        start += s.steps + 1
        adv, ret = compute_gae(scale_rewards(s.rewards, reward_scale, reward_clip), v[:-1], v[-1], s.terminated, gamma, lam)
        parts["obs"].append(s.obs[:-1])
        parts["cobs"].append(cin[:-1])
        parts["actions"].append(s.actions)
        parts["logp"].append(s.logp)
        parts["adv"].append(adv)
        parts["ret"].append(ret)
        parts["val"].append(v[:-1].astype(np.float32))
        parts["weight"].append(np.full(s.steps, w, np.float32))
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    weight = cat["weight"] / cat["weight"].mean()
    return MergedBatch(cat["obs"].astype(np.float32), cat["actions"].astype(np.int64), cat["logp"].astype(np.float32),
                       cat["adv"], cat["ret"], cat["val"], weight.astype(np.float32), len(used),
                       cat["cobs"].astype(np.float32) if with_state else None)


def critic_input(segment: "SegmentLike", with_state: bool) -> np.ndarray:
    """The critic's input rows of one segment: obs, or obs with its critic state appended."""
    if not with_state:
        return segment.obs
    state = getattr(segment, "state", None)
    if state is None or state.shape[0] != segment.obs.shape[0]:
        raise ValueError(f"a centralised critic needs a critic state row per observation; segment has "
                         f"{None if state is None else state.shape} for obs {segment.obs.shape}")
    return np.concatenate([segment.obs, state], axis=1)


def actor_critic_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor, actor: torch.nn.Module,
                      critic: torch.nn.Module, max_grad_norm: float) -> None:
    """One gradient step on the joint loss. Separate networks, separate clips: a joint clip
    would let the value gradient shrink the policy's step."""
    optimizer.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(actor.parameters(), max_grad_norm)
    torch.nn.utils.clip_grad_norm_(critic.parameters(), max_grad_norm)
    optimizer.step()


def weighted_mean(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return (x * w).sum() / w.sum().clamp_min(1e-8)


class SegmentLike(Protocol):
    obs: np.ndarray
    actions: np.ndarray
    logp: np.ndarray
    rewards: np.ndarray
    terminated: bool

    @property
    def steps(self) -> int: ...
