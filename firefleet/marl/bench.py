"""Train one BenchMARL arm (MAPPO, MA-A2C or QMIX) on one env for one seed, with evaluation
checkpoints on fixed episodes, from the per-algorithm YAML in `configs/`.

The evaluation is ours, not BenchMARL's: `evaluate_policy` flies the env (the same
`firefleet.marl.envs` factory) with deterministic actions (the policy's mode; QMIX: greedy)
on a fixed list of episode seeds, so every arm of the comparison, ours included, is scored by
the same loop (`firefleet.experiments.algorithms`).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from benchmarl.algorithms import QmixConfig
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.experiment.callback import Callback
from benchmarl.models.mlp import MlpConfig
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from firefleet.marl.envs import FACTORIES, make
from firefleet.marl.mappo import YuMappoConfig
from firefleet.marl.task import GROUP, ParallelEnvTask

CONFIG_DIR = Path(__file__).parent / "configs"
ALGORITHMS = ("mappo", "ma_a2c", "qmix")
ACTIVATIONS = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}

Act = Callable[[dict, dict], dict]
"""(observations, infos) of the live agents -> their actions."""


def load_settings(algorithm: str) -> dict:
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {list(ALGORITHMS)}, got {algorithm!r}")
    return yaml.safe_load((CONFIG_DIR / f"{algorithm}.yaml").read_text())


@dataclass
class EnvSpec:
    """Which env (a FACTORIES name), its kwargs, and its episode length."""

    name: str
    kwargs: dict[str, Any]
    max_steps: int
    settings_as: str | None = None
    """Which `envs` entry of configs/*.yaml sets its batch (None: `name`'s); the fire world on
    another scenario ("firefleet_scenario") takes the fire world's ("firefleet")."""
    batched: int = 0
    """0: BenchMARL collects from a SerialEnv of the YAML's `n_envs` torchrl wrappers; N > 0: from
    one `firefleet.marl.batched.SyncedEpisodesEnv` of N copies (fixed-length episodes only; ~5x
    faster on simple_spread)."""

    def task(self) -> ParallelEnvTask:
        return ParallelEnvTask(self.name, {"factory": FACTORIES[self.name], "kwargs": dict(self.kwargs), "max_steps": self.max_steps,
                                           "batched": self.batched > 0})


def experiment_config(settings: dict, env: EnvSpec, algorithm: str, total_frames: int, out: Path,
                      frames_per_batch: int | None = None) -> ExperimentConfig:
    """BenchMARL's ExperimentConfig from the YAML's `experiment` and `envs` tables.

    `frames_per_batch` overrides the YAML's batch (CI-sized runs only). Two QMIX settings are
    capped by the run's length, since the budgets here are far below the paper's: the epsilon
    annealing at half the run's frames, and the hard target update at a tenth of the run's
    optimiser steps (Rashid's 200 episodes would otherwise never update the target)."""
    cfg = ExperimentConfig.get_from_yaml()
    exp = dict(settings["experiment"])
    per_env = settings["envs"][env.settings_as or env.name]
    for key in ("minibatches", "buffer_episodes", "batch_episodes", "optimizer_steps_per_episode"):
        exp.pop(key, None)
    for k, v in exp.items():
        if not hasattr(cfg, k):
            raise ValueError(f"{algorithm}.yaml: unknown experiment setting {k!r}")
        setattr(cfg, k, v)
    s = settings["experiment"]
    if algorithm == "qmix":
        episodes = max(1, frames_per_batch // env.max_steps) if frames_per_batch else per_env["episodes_per_batch"]
        frames = episodes * env.max_steps
        cfg.off_policy_collected_frames_per_batch = frames
        cfg.off_policy_n_envs_per_worker = env.batched or per_env["n_envs"]
        cfg.off_policy_n_optimizer_steps = episodes * s["optimizer_steps_per_episode"]
        run_steps = max(1, total_frames // frames) * cfg.off_policy_n_optimizer_steps
        cfg.hard_target_update_frequency = int(max(1, min(s["hard_target_update_frequency"], run_steps // 10)))
        cfg.off_policy_train_batch_size = s["batch_episodes"] * env.max_steps
        cfg.off_policy_memory_size = s["buffer_episodes"] * env.max_steps
        cfg.off_policy_init_random_frames = 0
        cfg.exploration_anneal_frames = int(min(s["exploration_anneal_frames"], total_frames // 2))
    else:
        frames = frames_per_batch or per_env["frames_per_batch"]
        n_envs = env.batched or per_env["n_envs"]
        if frames % n_envs:
            # torchrl would round the batch up to whole env steps: what the table says must be what ran
            raise ValueError(f"{frames} frames per batch is not a multiple of the {n_envs} envs that collect them")
        cfg.on_policy_collected_frames_per_batch = frames
        cfg.on_policy_n_envs_per_worker = n_envs
        cfg.on_policy_minibatch_size = frames // s["minibatches"]
    cfg.max_n_frames = max(frames, (total_frames // frames) * frames)
    cfg.max_n_iters = None
    cfg.evaluation = False  # ours: evaluate_policy, via the callback
    cfg.render = False
    cfg.loggers = ["csv"]
    cfg.create_json = False
    cfg.checkpoint_interval = 0
    cfg.checkpoint_at_end = False
    cfg.save_folder = str(out)
    cfg.sampling_device = cfg.train_device = cfg.buffer_device = "cpu"
    return cfg


def algorithm_config(settings: dict, algorithm: str):
    a = dict(settings["algorithm"])
    return QmixConfig(**a) if algorithm == "qmix" else YuMappoConfig(**a)


def model_config(settings: dict) -> MlpConfig:
    m = settings["model"]
    return MlpConfig(num_cells=list(m["num_cells"]), layer_class=torch.nn.Linear, activation_class=ACTIVATIONS[m["activation"]])


# -- evaluation ----------------------------------------------------------------------------
def evaluate_act(env: EnvSpec, act: Act, seeds: Sequence[int]) -> list[float]:
    """Per episode seed: the mean over agents of each agent's undiscounted episode return."""
    out = []
    for s in seeds:
        e = make(FACTORIES[env.name], **env.kwargs)
        obs, infos = e.reset(seed=int(s))
        totals = dict.fromkeys(e.possible_agents, 0.0)
        while e.agents:
            obs, rew, term, trunc, infos = e.step(act(obs, infos))
            for a, r in rew.items():
                totals[a] += float(r)
        out.append(float(np.mean(list(totals.values()))))
        e.close()
    return out


def policy_act(policy, agents: Sequence[str], deterministic: bool = True) -> Act:
    """A BenchMARL/torchrl policy as an Act: deterministic (the mode / the greedy action), or
    sampled (`deterministic=False`: the policy's distribution; QMIX: epsilon-greedy at the
    collector's current epsilon), from torch's global generator."""
    exploration = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM

    def act(obs: dict, infos: dict) -> dict:
        n = len(agents)
        o = torch.as_tensor(np.stack([obs[a]["obs"] for a in agents]), dtype=torch.float32)
        group = {"observation": TensorDict({"obs": o}, [n])}
        if "action_mask" in infos.get(agents[0], {}):
            group["action_mask"] = torch.as_tensor(np.stack([infos[a]["action_mask"] for a in agents]), dtype=torch.bool)
        td = TensorDict({GROUP: TensorDict(group, [n])}, [])  # the actors read no global state
        with torch.no_grad(), set_exploration_type(exploration):
            out = policy(td)
        actions = out.get((GROUP, "action")).numpy()
        return {a: int(actions[i]) for i, a in enumerate(agents)}

    return act


@dataclass
class Say:
    """Progress lines with a prefix (a class, not a lambda: BenchMARL pickles its callbacks)."""

    prefix: str

    def __call__(self, msg: str) -> None:
        print(f"[{self.prefix}] {msg}", flush=True)


class _Checkpoints(Callback):
    """Evaluates the current policy every `every` frames (and at the end).

    Its curve, timers and the Adam states travel in BenchMARL's checkpoint (which keeps the
    losses, buffers and collector but not the optimisers): a resumed run goes on with the moments
    it had, not with fresh ones."""

    def __init__(self, env: EnvSpec, seeds: Sequence[int], every: int, total: int, progress: Callable[[str], None] | None) -> None:
        super().__init__()
        self.env, self.seeds, self.every, self.total = env, list(seeds), every, total
        self.progress = progress
        self.curve: list[tuple[int, float]] = []
        self.train_return: list[tuple[int, float]] = []
        self._next = every
        self._frames = 0
        self.eval_s = 0.0
        self.wall_before_s = 0.0
        """Wall time of the sessions before a resume."""
        self.resumed = False
        self._t0 = time.monotonic()

    def on_batch_collected(self, batch) -> None:
        self._frames += batch.numel()
        r = batch.get(("next", GROUP, "reward"))
        self.train_return.append((self._frames, float(r.mean())))

    def on_train_end(self, training_td, group: str) -> None:
        if self._frames >= self._next or self._frames >= self.total:
            t = time.monotonic()
            agents = self.experiment.group_map[GROUP]
            rets = evaluate_act(self.env, policy_act(self.experiment.policy, agents), self.seeds)
            self.curve.append((self._frames, float(np.mean(rets))))
            self.eval_s += time.monotonic() - t
            while self._next <= self._frames:
                self._next += self.every
            if self.progress:
                self.progress(f"{self._frames} frames: eval return {np.mean(rets):.3f}")

    def on_state_dict(self, state_dict: dict[str, Any]) -> None:
        opt = {g: {name: o.state_dict() for name, o in group.items()} for g, group in self.experiment.optimizers.items()}
        state_dict["firefleet"] = {"curve": [list(c) for c in self.curve], "train_return": [list(c) for c in self.train_return],
                                   "next": self._next, "frames": self._frames, "eval_s": self.eval_s,
                                   "wall_s": self.wall_before_s + time.monotonic() - self._t0, "optimizers": opt}

    def on_load_state_dict(self, state_dict: dict[str, Any]) -> None:
        mine = state_dict.get("firefleet")
        if mine is None:
            raise ValueError("the checkpoint was not written by firefleet.marl.bench (no curve, no optimiser state)")
        self.curve = [(int(f), float(v)) for f, v in mine["curve"]]
        self.train_return = [(int(f), float(v)) for f, v in mine["train_return"]]
        self._next, self._frames, self.eval_s = int(mine["next"]), int(mine["frames"]), float(mine["eval_s"])
        self.wall_before_s = float(mine["wall_s"])
        for g, group in mine["optimizers"].items():
            for name, sd in group.items():
                self.experiment.optimizers[g][name].load_state_dict(sd)
        self.resumed = True


@dataclass
class ArmResult:
    algorithm: str
    env: str
    seed: int
    frames: int
    curve: list[tuple[int, float]]
    """(frames trained, mean evaluation return over the evaluation seeds)."""
    train_reward: list[tuple[int, float]]
    """(frames, mean per-agent per-step reward of the batch collected)."""
    final: list[float] = field(default_factory=list)
    """Per evaluation seed, the return after the last iteration."""
    wall_s: float = 0.0
    eval_s: float = 0.0
    policy: Any = field(default=None, repr=False, compare=False)
    """The trained BenchMARL policy (`policy_act(policy, agents)` flies it)."""
    agents: list[str] = field(default_factory=list)
    """The group's agents, in the order the policy reads them."""


def latest_checkpoint(out: Path) -> Path | None:
    """The checkpoint with the most frames under `out` (BenchMARL writes `<run>/checkpoints/checkpoint_<frames>.pt`)."""
    found = sorted(out.glob("*/checkpoints/checkpoint_*.pt"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    return found[-1] if found else None


def train_arm(algorithm: str, env: EnvSpec, seed: int, total_frames: int, eval_seeds: Sequence[int], eval_every: int,
              out: Path, progress: Callable[[str], None] | None = None, frames_per_batch: int | None = None,
              checkpoint_every: int = 0, resume: bool = False) -> ArmResult:
    """Train `algorithm` on `env` for `total_frames` env steps (rounded down to whole batches).

    `checkpoint_every` > 0 writes a checkpoint every that many frames (rounded up to whole
    batches; the newest two kept); `resume` goes on from the newest checkpoint under `out`
    (with the same settings; `total_frames` may be larger than the first run's), so a run of
    many hours survives being stopped. A resumed run is not bit-identical to an unbroken one:
    the random generators restart from `seed`."""
    t0 = time.monotonic()
    settings = load_settings(algorithm)
    out.mkdir(parents=True, exist_ok=True)
    cfg = experiment_config(settings, env, algorithm, total_frames, out, frames_per_batch)
    if checkpoint_every > 0:
        batch = cfg.collected_frames_per_batch(algorithm != "qmix")
        cfg.checkpoint_interval = -(-checkpoint_every // batch) * batch
        cfg.keep_checkpoints_num = 2
        cfg.checkpoint_at_end = True  # the end state too, so a later `resume` to more frames loses no tail
        # An on-policy buffer holds only the batch the next iteration overwrites: 7.6 of the
        # 7.9 MB of a simple_spread checkpoint at the paper's batch. Without it a checkpoint is
        # ~0.2 MB, small enough to keep with the results and resume in a later sitting.
        cfg.exclude_buffer_from_checkpoint = algorithm != "qmix"
    restore = latest_checkpoint(out) if resume else None
    if resume and restore is None:
        raise ValueError(f"--resume: no checkpoint under {out} (a run writes them with checkpoint_every > 0)")
    cfg.restore_file = str(restore) if restore else None
    cb = _Checkpoints(env, eval_seeds, eval_every, cfg.max_n_frames, progress)
    torch.manual_seed(seed)
    exp = Experiment(task=env.task(), algorithm_config=algorithm_config(settings, algorithm), model_config=model_config(settings),
                     critic_model_config=model_config(settings), seed=seed, config=cfg, callbacks=[cb])
    agents = exp.group_map[GROUP]
    if cb.resumed:
        if progress:
            progress(f"resumed from {restore} at {cb._frames} frames")
    else:
        cb.curve.append((0, float(np.mean(evaluate_act(env, policy_act(exp.policy, agents), eval_seeds)))))
    exp.run()
    final = evaluate_act(env, policy_act(exp.policy, agents), eval_seeds)
    return ArmResult(algorithm, env.name, seed, cb._frames, cb.curve, cb.train_return, final,
                     cb.wall_before_s + time.monotonic() - t0, cb.eval_s, exp.policy, list(agents))


def random_returns(env: EnvSpec, seeds: Sequence[int], n_actions: int, rng_seed: int = 0) -> list[float]:
    """The same evaluation with uniformly random (mask-respecting) actions."""
    rng = np.random.default_rng(rng_seed)

    def act(obs: dict, infos: dict) -> dict:
        out = {}
        for a in obs:
            mask = infos.get(a, {}).get("action_mask")
            choices = np.flatnonzero(mask) if mask is not None else None
            out[a] = int(rng.choice(choices)) if choices is not None else int(rng.integers(0, n_actions))
        return out

    return evaluate_act(env, act, seeds)
