"""updateSharedLearning end to end: trajectory messages in, a new verified ONNX version out."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import msgspec
import numpy as np
import onnxruntime as ort
import pytest
import torch

from ground_station.phase2.bank import PolicyBank, PolicyNotFound
from ground_station.phase2.learner import SharedLearner
from ground_station.phase2.merge import MergeStrategy
from ground_station.phase2.nets import Actor
from ground_station.phase2.ppo import PPOConfig
from ground_station.phase2.seed import sample_observations
from shared.action import N_ACTIONS
from shared.activities import ActivityType
from shared.codec import decode, encode, pack_array
from shared.groups import Group
from shared.messages import Array, TrajectoryBatch, header
from shared.observation import OBS_DIM

G, A = Group.SMALL, ActivityType.FIGHT_EDGE
METRICS_DOC = Path(__file__).resolve().parents[2] / "docs" / "metrics.md"


def _seed_fn() -> Actor:
    torch.manual_seed(0)  # a random actor: cloning is covered by test_seed and costs seconds
    return Actor(OBS_DIM, N_ACTIONS)


@pytest.fixture
def bank(tmp_path: Path) -> PolicyBank:
    b = PolicyBank(tmp_path)
    b.ensure_seeded(_seed_fn, created_s=0.0)
    return b


def _batches(bank: PolicyBank, n_agents: int = 8, steps: int = 24, seed: int = 0) -> list[TrajectoryBatch]:
    """Segments recorded the way a drone records them: the bank's ONNX acting, then the wire."""
    entry = bank.latest(G, A)
    sess = ort.InferenceSession(entry.onnx, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_agents):
        obs = sample_observations(steps + 1, rng)
        logits = sess.run(["logits"], {"obs": obs[:-1]})[0].astype(np.float64)
        logp_all = logits - np.log(np.exp(logits - logits.max(1, keepdims=True)).sum(1, keepdims=True)) - logits.max(1, keepdims=True)
        actions = np.array([rng.choice(N_ACTIONS, p=np.exp(row)) for row in logp_all], dtype=np.int64)
        logp = logp_all[np.arange(steps), actions].astype(np.float32)
        rewards = rng.normal(i, 1.0, steps).astype(np.float32)  # agent i scores about i
        msg = TrajectoryBatch(
            **header(f"drone-{i}", 1, 10.0), agent_id=f"drone-{i}", group=G, activity_type=A,
            policy_version=entry.manifest.version, episode=3, part=0, final=True,
            obs=pack_array(obs), actions=pack_array(actions), logp=pack_array(logp),
            rewards=pack_array(rewards), terminated=bool(i % 2),
        )
        out.append(decode(encode(msg)))  # through the codec, as the station receives it
    return out


def _bad(batch: TrajectoryBatch, **changes: object) -> TrajectoryBatch:
    return msgspec.structs.replace(batch, **changes)


def test_update_stores_version_two_that_onnxruntime_runs(bank: PolicyBank) -> None:
    batches = _batches(bank)
    good = batches[0]
    malformed = [
        _bad(good, obs=pack_array(np.zeros((25, OBS_DIM), np.float64))),  # wrong dtype
        _bad(good, actions=pack_array(np.full(24, N_ACTIONS, np.int64))),  # action out of range
        _bad(good, rewards=pack_array(np.zeros(23, np.float32))),  # length mismatch
        _bad(good, logp=Array("float32", [24], b"\x00" * 7)),  # truncated bytes
        _bad(good, group=Group.LARGE),  # another group's experience
    ]
    learner = SharedLearner(bank, PPOConfig(), MergeStrategy.WEIGHTED)
    v1 = bank.latest(G, A)
    result = learner.update(G, A, batches + malformed, episode=3, now_s=42.0)

    assert result.skipped == {"bad_array": 2, "action_range": 1, "bad_shape": 1, "wrong_group": 1}
    assert result.skipped_total == 5 and result.used_batches == 8
    m = result.manifest
    assert m is not None and (m.version, m.parent_version, m.algorithm, m.trained_on_episode, m.created_s) == (2, 1, "ppo", 3, 42.0)
    latest = bank.latest(G, A)
    assert latest.manifest == m and PolicyBank(bank.root).latest(G, A).manifest == m

    sess = ort.InferenceSession(latest.onnx, providers=["CPUExecutionProvider"])
    obs = sample_observations(3000, np.random.default_rng(9))
    new_logits = sess.run(["logits"], {"obs": obs})[0]
    old_logits = ort.InferenceSession(v1.onnx, providers=["CPUExecutionProvider"]).run(["logits"], {"obs": obs})[0]
    assert new_logits.shape == (3000, N_ACTIONS) and np.isfinite(new_logits).all()
    assert not np.allclose(new_logits, old_logits)  # the update changed the policy

    s = result.stats
    # N = 8 / 4 = 2: Weighted-N keeps the 2 best and the 2 worst agents, weights 2, 1, 2, 1.
    assert (s["merge/segments"], s["merge/selected_agents"], s["merge/skipped_batches"]) == (8, 4, 5)
    assert s["data/transitions"] == 24 * 4  # weights are loss weights: each kept segment once
    assert s["merge/mean_score"] == pytest.approx(3.5, abs=0.3)
    assert np.isfinite([v for k, v in s.items() if k != "losses/explained_variance"]).all()
    documented = set(re.findall(r"`([a-z_]+/[a-z_]+)`", METRICS_DOC.read_text()))
    assert set(s) <= documented, set(s) - documented


def test_stale_batches_refine_the_version_that_ran_unless_told_otherwise(bank: PolicyBank) -> None:
    batches = _batches(bank)  # recorded under v1
    learner = SharedLearner(bank, PPOConfig(), "hybrid")
    assert learner.update(G, A, batches[:4], episode=1, now_s=1.0).manifest.version == 2
    # The other half arrives after v2 was stored: by default it refines what the drones ran (v1)...
    result = learner.update(G, A, batches[4:], episode=1, now_s=2.0)
    assert result.manifest.version == 3 and result.manifest.parent_version == 1
    assert result.stats["charts/learning_rate"] == pytest.approx(PPOConfig().learning_rate)  # k = 0
    # ...and the station, which serves v2, asks for v2: off-policy data, corrected by the ratio.
    result = learner.update(G, A, batches[4:], episode=1, now_s=3.0, parent_version=2)
    assert result.manifest.version == 4 and result.manifest.parent_version == 2
    assert result.stats["charts/learning_rate"] < PPOConfig().learning_rate  # k = 1
    lineage = bank.lineage(bank.get(G, A, 4))
    assert (lineage["parent_version"], lineage["ran_versions"], lineage["algorithm"], lineage["merge"], lineage["episodes"]) == (2, [1], "ppo", "hybrid", [1])


def test_all_bad_batches_store_nothing(bank: PolicyBank) -> None:
    good = _batches(bank, n_agents=1)[0]
    result = SharedLearner(bank, PPOConfig(), "best").update(
        G, A, [_bad(good, activity_type=ActivityType.FIGHT_HOTSPOT), _bad(good, obs=pack_array(np.full((25, OBS_DIM), np.nan, np.float32)))],
        episode=0, now_s=0.0,
    )
    assert result.manifest is None and result.reason == "no_valid_batches"
    assert result.skipped == {"wrong_activity": 1, "non_finite": 1}
    assert bank.versions()[f"{G.key}/{A.key}"] == 1


def test_same_inputs_same_update(tmp_path: Path) -> None:
    hashes = []
    for name in ("a", "b"):
        bank = PolicyBank(tmp_path / name)
        bank.ensure_seeded(_seed_fn, created_s=0.0)
        hashes.append(SharedLearner(bank, PPOConfig(), "weighted").update(G, A, _batches(bank), 0, 0.0).manifest.sha256)
    assert hashes[0] == hashes[1]


def test_unseeded_bank_is_a_typed_error(tmp_path: Path) -> None:
    seeded = PolicyBank(tmp_path / "seeded")
    seeded.ensure_seeded(_seed_fn, created_s=0.0)
    batches = _batches(seeded, n_agents=2)
    with pytest.raises(PolicyNotFound):
        SharedLearner(PolicyBank(tmp_path / "empty"), PPOConfig(), "best").update(G, A, batches, 0, 0.0)


def test_config_is_documented_dataclass() -> None:
    fields = {f.name for f in dataclasses.fields(PPOConfig)}
    assert {"clip_coef", "gamma", "gae_lambda", "update_epochs", "minibatch_size", "learning_rate",
            "lr_decay", "ent_coef", "vf_coef", "max_grad_norm", "norm_adv", "target_kl"} <= fields
    cfg = PPOConfig()
    assert (cfg.clip_coef, cfg.gamma, cfg.gae_lambda, cfg.update_epochs, cfg.minibatch_size) == (0.1, 0.99, 0.95, 4, 256)
    assert cfg.lr_at(0) == cfg.learning_rate > cfg.lr_at(1) > cfg.lr_at(10)


@pytest.mark.parametrize("algorithm", ["a2c", "dqn"])
def test_every_algorithm_stores_a_verified_version_with_its_lineage(bank: PolicyBank, algorithm: str) -> None:
    learner = SharedLearner(bank, PPOConfig(), "weighted", algorithm=algorithm)
    result = learner.update(G, A, _batches(bank), episode=2, now_s=5.0)
    m = result.manifest
    assert m is not None and m.version == 2 and m.algorithm == algorithm
    assert bank.lineage(bank.get(G, A, 2))["algorithm"] == algorithm
    state = bank.load_state(bank.get(G, A, 2))
    assert ("dqn_target" in state) == (algorithm == "dqn")
    # A DQN version continues from its stored target network.
    again = learner.update(G, A, _batches(bank, seed=1), episode=3, now_s=6.0, parent_version=2)
    assert again.manifest is not None and again.manifest.parent_version == 2


def test_unknown_algorithm_is_refused(bank: PolicyBank) -> None:
    with pytest.raises(ValueError, match="unknown learning algorithm"):
        SharedLearner(bank, algorithm="sarsa")


def test_the_stored_critic_predicts_returns_in_reward_units_at_the_next_update(bank: PolicyBank) -> None:
    """The value normalisation's statistics are stored as the update left them: the next
    update denormalises the critic's outputs with the statistics its targets were made with."""
    from ground_station.phase2.bank import restore
    from ground_station.phase2.returns import ValueNorm
    from shared.observation import LAYOUT

    water = LAYOUT.slices["water"].start
    rng = np.random.default_rng(4)
    batches = []
    for i in range(512):  # one-step, terminated: the return is the reward, 300 + 200 * water
        obs = sample_observations(2, rng)
        rewards = (300.0 + 200.0 * obs[:1, water]).astype(np.float32)
        batches.append(TrajectoryBatch(
            **header(f"d-{i}", 1, 1.0), agent_id=f"d-{i}", group=G, activity_type=A, policy_version=1, episode=0,
            part=0, final=True, obs=pack_array(obs), actions=pack_array(np.zeros(1, np.int64)),
            logp=pack_array(np.full(1, -np.log(N_ACTIONS), np.float32)), rewards=pack_array(rewards), terminated=True))
    learner = SharedLearner(bank, PPOConfig(critic_warmup_epochs=30), MergeStrategy.WEIGHTED, merge_n=128)
    r = learner.update(G, A, batches, episode=0, now_s=1.0)
    assert r.manifest is not None
    state = bank.load_state(bank.latest(G, A))
    norm = ValueNorm.from_state(state["value_norm"])
    assert norm.count == r.stats["data/transitions"]
    _, critic, _ = restore(state)
    obs = np.stack([unpack(b.obs)[0] for b in batches])
    with torch.no_grad():
        values = norm.denormalize(critic(torch.as_tensor(obs)).numpy().astype(np.float64))
    returns = 0.01 * (300.0 + 200.0 * obs[:, water])  # PPOConfig.reward_scale
    assert abs(values.mean() - returns.mean()) < 0.2 * returns.std()
    assert np.corrcoef(values, returns)[0, 1] > 0.8
    # ... and the next update scores that critic on fresh data from the same task.
    r2 = learner.update(G, A, batches, episode=1, now_s=2.0)
    assert r2.stats["losses/explained_variance"] > 0.5


def unpack(a: Array) -> np.ndarray:
    from shared.codec import unpack_array

    return unpack_array(a, "float32", 2)
