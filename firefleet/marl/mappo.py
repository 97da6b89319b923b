"""MAPPO as Yu et al. 2022 ("The Surprising Effectiveness of PPO in Cooperative Multi-Agent
Games"), on BenchMARL 1.5.2's Mappo: the pieces BenchMARL hard-codes or lacks.

- Value normalisation (Yu's ValueNorm, their §5.1 and Fig. 2): the critic predicts returns in
  units of a running, debiased mean/variance of the value targets (beta 0.99999, variance
  floored at 1e-2 as in the on-policy repository); GAE sees the de-normalised values.
- Advantage normalisation per batch (BenchMARL passes `normalize_advantage=False`).
- Huber value loss with delta = 10 on the normalised values (torchrl's "smooth_l1" is
  Huber with delta 1), with Yu's value clipping (0.2, on the normalised values) beside it.
- Agent-specific critic input (Yu's "AS" global state): one critic shared by all agents,
  fed the agent's observation and its critic features (firefleet.marl.envs), giving each
  agent its own value: the fire world pays each drone its own reward, so a single state
  value for the team (BenchMARL's default with a global state) would be the wrong target.

`clip_epsilon` huge and one pass over one minibatch turns the same machinery into MA-A2C
(the actor-critic without PPO's ratio clipping: with one pass, the ratio is 1 at the only
gradient step, so the objective's gradient is the advantage-weighted policy gradient).
"""

from __future__ import annotations

from dataclasses import dataclass, MISSING
from typing import Type

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.objectives import ClipPPOLoss, LossModule, ValueEstimators

from benchmarl.algorithms import Mappo, MappoConfig

NORMALIZED = "state_value_normalized"


class ValueNorm:
    """Yu et al.'s ValueNorm (onpolicy/utils/valuenorm.py): debiased EMA of mean and mean square."""

    def __init__(self, beta: float = 0.99999, epsilon: float = 1e-5, var_floor: float = 1e-2) -> None:
        self.beta, self.epsilon, self.var_floor = beta, epsilon, var_floor
        self.mean = torch.zeros(())
        self.mean_sq = torch.zeros(())
        self.debias = torch.zeros(())

    def stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.debias.clamp(min=self.epsilon)
        mean = self.mean / d
        var = (self.mean_sq / d - mean**2).clamp(min=self.var_floor)
        return mean, var

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.detach().float()
        self.mean = self.mean * self.beta + x.mean() * (1 - self.beta)
        self.mean_sq = self.mean_sq * self.beta + (x**2).mean() * (1 - self.beta)
        self.debias = self.debias * self.beta + (1 - self.beta)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        mean, var = self.stats()
        return (x - mean) / var.sqrt()

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        mean, var = self.stats()
        return x * var.sqrt() + mean


class _Denormalize(nn.Module):
    def __init__(self, norm: ValueNorm | None) -> None:
        super().__init__()
        self.norm = norm

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return v if self.norm is None else self.norm.denormalize(v)


def huber(x: torch.Tensor, delta: float) -> torch.Tensor:
    a = x.abs()
    return torch.where(a <= delta, 0.5 * x**2, delta * (a - 0.5 * delta))


class YuPPOLoss(ClipPPOLoss):
    """ClipPPOLoss whose value loss is Yu's: Huber(delta) on normalised values, value-clipped."""

    def __init__(self, *args, value_norm: ValueNorm | None, huber_delta: float, value_clip: float | None,
                 normalized_key, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._value_norm = value_norm
        self._huber_delta = huber_delta
        self._value_clip = value_clip
        self._normalized_key = normalized_key

    def loss_critic(self, tensordict: TensorDictBase):
        target = tensordict.get(self.tensor_keys.value_target)
        old = tensordict.get(self.tensor_keys.value)
        with self.critic_network_params.to_module(self.critic_network) if self.functional else _null():
            out = self.critic_network(tensordict)
        pred = out.get(self._normalized_key)
        norm = self._value_norm
        target_n = norm.normalize(target) if norm is not None else target
        loss = huber(target_n - pred, self._huber_delta)
        clip_fraction = None
        if self._value_clip:
            old_n = (norm.normalize(old) if norm is not None else old).detach()
            clipped = old_n + (pred - old_n).clamp(-self._value_clip, self._value_clip)
            loss = torch.maximum(loss, huber(target_n - clipped, self._huber_delta))
            with torch.no_grad():
                clip_fraction = ((pred - old_n).abs() > self._value_clip).float().mean()
        return self.critic_coeff * loss, clip_fraction, None


class _null:
    def __enter__(self):
        return None

    def __exit__(self, *a):
        return False


class YuMappo(Mappo):
    def __init__(self, value_norm: bool, normalize_advantage: bool, huber_delta: float, value_clip: float, **kwargs) -> None:
        super().__init__(**kwargs)
        self.use_value_norm = value_norm
        self.normalize_advantage = normalize_advantage
        self.huber_delta = huber_delta
        self.value_clip = value_clip
        self._norms: dict[str, ValueNorm | None] = {}

    def _norm(self, group: str) -> ValueNorm | None:
        if group not in self._norms:
            self._norms[group] = ValueNorm() if self.use_value_norm else None
        return self._norms[group]

    def _get_loss(self, group: str, policy_for_loss: TensorDictModule, continuous: bool) -> tuple[LossModule, bool]:
        loss_module = YuPPOLoss(
            actor=policy_for_loss, critic=self.get_critic(group), clip_epsilon=self.clip_epsilon,
            entropy_coeff=self.entropy_coef, critic_coeff=self.critic_coef, loss_critic_type="l2",
            normalize_advantage=self.normalize_advantage, value_norm=self._norm(group), huber_delta=self.huber_delta,
            value_clip=self.value_clip, normalized_key=(group, NORMALIZED))
        loss_module.set_keys(reward=(group, "reward"), action=(group, "action"), done=(group, "done"),
                             terminated=(group, "terminated"), advantage=(group, "advantage"),
                             value_target=(group, "value_target"), value=(group, "state_value"),
                             sample_log_prob=(group, "log_prob"))
        loss_module.make_value_estimator(ValueEstimators.GAE, gamma=self.experiment_config.gamma, lmbda=self.lmbda)
        return loss_module, False

    def get_critic(self, group: str) -> TensorDictModule:
        """One critic shared by the group's agents, per agent on (obs, critic features)."""
        n_agents = len(self.group_map[group])
        task = self.experiment.task
        spec = task.critic_observation_spec(self.experiment.test_env) if hasattr(task, "critic_observation_spec") else \
            Composite({group: self.observation_spec[group].clone()})
        out_spec = Composite({group: Composite({NORMALIZED: Unbounded(shape=(n_agents, 1))}, shape=(n_agents,))})
        net = self.critic_model_config.get_model(
            input_spec=Composite({group: spec[group].clone().to(self.device)}), output_spec=out_spec, n_agents=n_agents,
            centralised=False, input_has_agent_dim=True, agent_group=group, share_params=self.share_param_critic,
            device=self.device, action_spec=self.action_spec)
        denorm = TensorDictModule(_Denormalize(self._norm(group)), in_keys=[(group, NORMALIZED)], out_keys=[(group, "state_value")])
        return TensorDictSequential(net, denorm)

    def process_batch(self, group: str, batch: TensorDictBase) -> TensorDictBase:
        batch = super().process_batch(group, batch)  # GAE with the de-normalised values
        norm = self._norm(group)
        if norm is not None:
            norm.update(batch.get((group, "value_target")))
        return batch


@dataclass
class YuMappoConfig(MappoConfig):
    value_norm: bool = MISSING
    normalize_advantage: bool = MISSING
    huber_delta: float = MISSING
    value_clip: float = MISSING

    @staticmethod
    def associated_class() -> Type[YuMappo]:
        return YuMappo
