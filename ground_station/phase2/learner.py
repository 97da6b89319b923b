"""updateSharedLearning (the paper's Alg. 2/4 with PPO): merge a group's trajectories and
refine the shared policy for one (group, activity type).

    validate batches -> segments -> budget (newest `max_transitions`) -> merge
    (Best/Hybrid/Weighted-N) -> load latest version -> PPO update (within `max_seconds`)
    -> export ONNX + verify against torch -> store as the next version

A bad batch (wrong dtype or shape, action out of range, non-finite numbers, another
group's data) is skipped and counted by a stable reason code; it never aborts the update
of the others.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from ground_station.phase2.bank import PolicyBank, PolicyNotFound, bank_key, restore
from ground_station.phase2.budget import Deadline, ShouldStop, UpdateBudget, trim_oldest
from ground_station.phase2.export import export_actor_onnx, verify_onnx
from ground_station.phase2.merge import MergeStrategy, merge
from ground_station.phase2.nets import Actor, Critic
from ground_station.phase2.ppo import PPOConfig, Segment, make_optimizer, ppo_update
from ground_station.phase2.returns import ValueNorm, scale_rewards
from ground_station.phase2.a2c import A2CConfig, a2c_update
from ground_station.phase2.dqn import DQNConfig, dqn_update
from shared.action import N_ACTIONS
from shared.activities import ActivityType
from shared.codec import unpack_array
from shared.errors import BadMessage
from shared.groups import Group
from shared.messages import PolicyManifest, TrajectoryBatch
from shared.critic_state import STATE_DIM
from shared.observation import LAYOUT, OBS_DIM

WATER = LAYOUT.slices["water"].start

log = logging.getLogger(__name__)

ALGORITHM = "ppo"

# Stable reason codes for skipped batches (counted in UpdateResult.skipped).
WRONG_GROUP = "wrong_group"
WRONG_ACTIVITY = "wrong_activity"
BAD_SHAPE = "bad_shape"
EMPTY = "empty"
ACTION_RANGE = "action_range"
NON_FINITE = "non_finite"
BAD_LOGP = "bad_logp"
NO_STATE = "no_state"
"""The line has a centralised critic (PPOConfig.critic_state) and the batch carries no critic state."""
# bad_array comes from shared.codec (wrong dtype, ndim or byte count).

# Why an update produced no new version (UpdateResult.reason).
NO_VALID_BATCHES = "no_valid_batches"
NON_FINITE_UPDATE = "non_finite_update"
ALREADY_TRAINED = "already_trained"
"""`update` found the bank's newest version already trained on this episode (a station killed
after storing it and before acknowledging the episode, then fed the re-sent trajectories):
that version is returned, no second update is made on the same data."""


@dataclass
class UpdateResult:
    group: Group
    activity: ActivityType
    manifest: PolicyManifest | None
    """The new version, or None when nothing was stored (see `reason`)."""
    stats: dict[str, float] = field(default_factory=dict)
    """ppo_update's metrics plus merge/* (docs/metrics.md)."""
    used_batches: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    """reason code -> batches skipped for it."""
    dropped_transitions: int = 0
    """Valid transitions left out to keep within the budget's `max_transitions` (the oldest)."""
    reason: str = ""

    @property
    def skipped_total(self) -> int:
        return sum(self.skipped.values())


class _Skip(Exception):
    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def segment_from_batch(batch: TrajectoryBatch) -> Segment:
    """Unpack and check one batch; raises _Skip(reason) if it is unusable."""
    try:
        obs = unpack_array(batch.obs, "float32", 2)
        actions = unpack_array(batch.actions, "int64", 1)
        logp = unpack_array(batch.logp, "float32", 1)
        rewards = unpack_array(batch.rewards, "float32", 1)
    except BadMessage as e:
        raise _Skip(e.reason, e.detail) from None
    t = actions.shape[0]
    if t == 0:
        raise _Skip(EMPTY)
    if obs.shape != (t + 1, OBS_DIM) or logp.shape != (t,) or rewards.shape != (t,):
        raise _Skip(BAD_SHAPE, f"obs {obs.shape} actions {actions.shape} logp {logp.shape} rewards {rewards.shape}")
    if actions.min() < 0 or actions.max() >= N_ACTIONS:
        raise _Skip(ACTION_RANGE, f"[{actions.min()}, {actions.max()}]")
    if not (np.isfinite(obs).all() and np.isfinite(rewards).all() and np.isfinite(logp).all()):
        raise _Skip(NON_FINITE)
    if logp.max() > 1e-4:  # a log-probability is <= 0 (small slack for float error)
        raise _Skip(BAD_LOGP, f"max {logp.max()}")
    state = None
    if batch.state is not None:
        try:
            state = unpack_array(batch.state, "float32", 2)
        except BadMessage as e:
            raise _Skip(e.reason, e.detail) from None
        if state.shape != (t + 1, STATE_DIM):
            raise _Skip(BAD_SHAPE, f"state {state.shape} for obs {obs.shape}")
        if not np.isfinite(state).all():
            raise _Skip(NON_FINITE, "state")
        state = state.copy()
    # A segment that ends with an empty tank ends that tank's work: the drone stops acting,
    # flies home and refills, and nothing it records later follows from this state. Treat
    # it as terminal instead of bootstrapping from a value of a state no segment starts in.
    empty_tank = bool(obs[-1, WATER] <= 0.0)
    # frombuffer arrays are read-only views of the message; copy so the segment owns its data.
    return Segment(obs.copy(), actions.copy(), logp.copy(), rewards.copy(), bool(batch.terminated) or empty_tank,
                   agent_id=batch.agent_id, state=state)


def agent_merge_weights(segments: Sequence[Segment], strategy: MergeStrategy, n: int | None) -> tuple[list[float], dict[str, float]]:
    """Per-segment loss weights from ranking the reporting *agents* (paper A.3.7).

    An agent's score is the mean per-step reward over all its segments of this (group,
    activity); the strategy picks and weights agents (N = a quarter of them by default),
    and every segment of a picked agent carries its agent's weight.
    """
    agents: dict[str, list[int]] = {}
    for i, seg in enumerate(segments):
        agents.setdefault(seg.agent_id, []).append(i)
    names = list(agents)
    scores = [float(sum(segments[i].rewards.sum() for i in agents[a]) / max(1, sum(segments[i].steps for i in agents[a])))
              for a in names]
    selection = merge(scores, strategy, n)
    weights = [0.0] * len(segments)
    for j, w in selection:
        for i in agents[names[j]]:
            weights[i] = float(w)
    chosen = [scores[j] for j, _ in selection]
    stats = {
        "merge/agents": float(len(names)),
        "merge/selected_agents": float(len(selection)),
        "merge/segments": float(len(segments)),
        "merge/selected_segments": float(sum(1 for w in weights if w > 0)),
        "merge/mean_score": float(np.mean(scores)),
        "merge/selected_mean_score": float(np.mean(chosen)) if chosen else 0.0,
    }
    return weights, stats


def match_critic(actor: Actor, critic: Critic, optimizer: torch.optim.Optimizer, centralised: bool
                 ) -> tuple[Critic, torch.optim.Optimizer, bool]:
    """The critic the configuration asks for: reads obs (+ critic state when `centralised`).

    A stored critic with the other input is replaced by a fresh one (and a new Adam whose
    actor half keeps its moments), so switching a line to or from a centralised critic never
    loses the actor. Returns (critic, optimizer, whether it was rebuilt)."""
    want = OBS_DIM + (STATE_DIM if centralised else 0)
    if critic.obs_dim == want:
        return critic, optimizer, False
    fresh = Critic(want, critic.hidden)
    new_opt = make_optimizer(actor, fresh)
    for p in actor.parameters():
        if p in optimizer.state:
            new_opt.state[p] = optimizer.state[p]
    return fresh, new_opt, True


ALGORITHMS = ("ppo", "a2c", "dqn")
"""Learners `SharedLearner` can run (ppo.py, a2c.py, dqn.py share one signature)."""


class SharedLearner:
    """Merges trajectories of homogeneous agents and stores refined policies in the bank."""

    def __init__(
        self,
        bank: PolicyBank,
        ppo_cfg: PPOConfig | None = None,
        merge_strategy: MergeStrategy | str = MergeStrategy.WEIGHTED,
        merge_n: int | None = None,
        algorithm: str = ALGORITHM,
        a2c_cfg: A2CConfig | None = None,
        dqn_cfg: DQNConfig | None = None,
        budget: UpdateBudget | None = None,
        once_per_episode: bool = False,
    ) -> None:
        if algorithm not in ALGORITHMS:
            raise ValueError(f"unknown learning algorithm {algorithm!r}; expected one of {list(ALGORITHMS)}")
        self.bank = bank
        self.algorithm = algorithm
        self.ppo_cfg = ppo_cfg or PPOConfig()
        self.a2c_cfg = a2c_cfg or A2CConfig()
        self.dqn_cfg = dqn_cfg or DQNConfig()
        self.merge_strategy = MergeStrategy.parse(merge_strategy) if isinstance(merge_strategy, str) else merge_strategy
        self.merge_n = merge_n
        self.budget = budget or UpdateBudget()
        self.once_per_episode = once_per_episode
        """The station's rule: an episode updates a policy at most once (see ALREADY_TRAINED);
        off for offline loops, which may refine one episode twice or restart their numbering."""
        # One update at a time: two concurrent updates of one policy would both start from
        # the same version and the second would silently discard the first.
        self._lock = threading.Lock()
        self._critic_replay: dict[str, deque[tuple[list[Segment], list[float]]]] = {}
        """Per line, the segments and weights of its last `critic_replay_updates` updates."""

    def _validate(self, group: Group, activity: ActivityType, batches: Sequence[TrajectoryBatch], key: str
                  ) -> tuple[list[Segment], list[int], list[tuple[float, int]], Counter[str]]:
        segments: list[Segment] = []
        ran_versions: list[int] = []
        order: list[tuple[float, int]] = []
        """(sent_s, part) of each segment's batch: its recording order, for the budget."""
        skipped: Counter[str] = Counter()
        for b in batches:
            try:
                if b.group != group:
                    raise _Skip(WRONG_GROUP, f"{b.group!r}")
                if b.activity_type != activity:
                    raise _Skip(WRONG_ACTIVITY, f"{b.activity_type!r}")
                seg = segment_from_batch(b)
                if self.algorithm == "ppo" and self.ppo_cfg.critic_state and seg.state is None:
                    raise _Skip(NO_STATE, "the centralised critic needs the simulator's critic state")
                segments.append(seg)
                ran_versions.append(int(b.policy_version))
                order.append((float(b.sent_s), int(b.part)))
            except _Skip as e:
                if skipped[e.reason] == 0:
                    log.warning("shared learning %s: skipping batch from %s (part %d): %s", key, b.agent_id, b.part, e)
                skipped[e.reason] += 1
        return segments, ran_versions, order, skipped

    def _start_entry(self, group: Group, activity: ActivityType, parent_version: int | None, ran_versions: list[int]):
        """The version to refine: the one asked for, else the newest the drones ran, else the latest."""
        for v in ([parent_version] if parent_version is not None else []) + sorted(set(ran_versions), reverse=True):
            entry = self.bank.get(group, activity, v)
            if entry is not None:
                return entry
        entry = self.bank.latest(group, activity)
        if entry is None:
            raise PolicyNotFound(f"no policy for {bank_key(group, activity)}; call PolicyBank.ensure_seeded first")
        return entry

    def update(
        self,
        group: Group,
        activity: ActivityType,
        batches: Sequence[TrajectoryBatch],
        episode: int,
        now_s: float,
        parent_version: int | None = None,
        should_stop: ShouldStop | None = None,
    ) -> UpdateResult:
        """Refine the (group, activity) policy from `batches`; stores and returns the next version.

        Starts from `parent_version` if given (the version the station serves), else from
        the newest version the batches were recorded under. Raises PolicyNotFound if the
        bank has no version to start from (seed it first).

        `self.budget` bounds the update: at most `max_transitions` (the newest are kept,
        `budget/dropped_transitions` counts the rest) and `max_seconds` of gradient steps,
        counted from here; `should_stop` (the caller's shutdown) also ends the steps early.
        Either way the steps done are stored as a valid version (`data/deadline_stop`).
        """
        key = bank_key(group, activity)
        with self._lock:
            # 0. At most once per (pair, episode), also across a station crash and restart.
            newest = self.bank.latest(group, activity) if self.once_per_episode else None
            if newest is not None and newest.manifest.trained_on_episode == episode >= 0:
                return UpdateResult(group, activity, newest.manifest, reason=ALREADY_TRAINED)
            deadline = Deadline(self.budget.max_seconds, also=should_stop)
            # 1. Validate and unpack; keep the newest transitions within the budget.
            segments, ran_versions, order, skipped = self._validate(group, activity, batches, key)
            segments, kept, dropped = trim_oldest(segments, order, self.budget.max_transitions)
            ran_versions = [ran_versions[i] for i in kept]
            result = UpdateResult(group, activity, None, used_batches=len(segments), skipped=dict(skipped),
                                  dropped_transitions=dropped)
            if dropped:
                log.info("shared learning %s: %d oldest transitions over the budget of %d left out",
                         key, dropped, self.budget.max_transitions)
            if not segments:
                result.reason = NO_VALID_BATCHES
                return result

            # 2. Merge: rank agents, weight their segments (loss weights, no duplication).
            weights, merge_stats = agent_merge_weights(segments, self.merge_strategy, self.merge_n)
            merge_stats["merge/skipped_batches"] = float(result.skipped_total)
            merge_stats["budget/dropped_transitions"] = float(dropped)

            # 3. Start from the version the drones flew. Batches recorded under an older
            # version are still usable: PPO's importance ratio pi_new(a|o) / pi_behaviour(a|o)
            # uses the log-probabilities the drone recorded; the clip bounds how far they pull.
            entry = self._start_entry(group, activity, parent_version, ran_versions)
            state = self.bank.load_state(entry)
            actor, critic, optimizer = restore(state)
            value_norm = ValueNorm.from_state(state.get("value_norm")) if self.ppo_cfg.value_norm else None
            critic_fitted = bool(state.get("critic_fitted", False))
            rebuilt = False
            if self.algorithm == "ppo":
                critic, optimizer, rebuilt = match_critic(actor, critic, optimizer, self.ppo_cfg.critic_state)
                if rebuilt:
                    log.info("shared learning %s: new %s critic for v%d (warmed up on this batch)", key,
                             "centralised" if self.ppo_cfg.critic_state else "local", entry.manifest.version)
                    value_norm = ValueNorm() if self.ppo_cfg.value_norm else None
                    critic_fitted = False

            # 4. The update; k = updates since the seed version sets the decayed lr.
            k = entry.manifest.version - 1
            extra: dict = {"critic_fitted": True}
            if self.algorithm == "ppo":
                replay = self._critic_replay.setdefault(key, deque(maxlen=max(1, self.ppo_cfg.critic_replay_updates)))
                if rebuilt:
                    replay.clear()  # recorded for the other critic input
                stats = ppo_update(actor, critic, optimizer, segments, weights, self.ppo_cfg,
                                   version_index=k, value_norm=value_norm, warmup_critic=not critic_fitted,
                                   should_stop=deadline.expired,
                                   replay=list(replay) if self.ppo_cfg.critic_replay_updates else [])
                if self.ppo_cfg.critic_replay_updates:
                    replay.append((list(segments), list(weights)))
            else:
                # A2C and DQN take rewards already scaled: the same scale and clip as PPO's.
                cfg = self.ppo_cfg
                scaled = [dataclasses.replace(sg, rewards=scale_rewards(sg.rewards, cfg.reward_scale, cfg.reward_clip).astype(np.float32))
                          for sg in segments]
                if self.algorithm == "a2c":
                    stats = a2c_update(actor, critic, optimizer, scaled, weights, self.a2c_cfg, k,
                                       should_stop=deadline.expired)
                    extra["critic_fitted"] = critic_fitted
                else:
                    stats, target = dqn_update(actor, critic, optimizer, scaled, weights, self.dqn_cfg, k,
                                               target_state=state.get("dqn_target"), should_stop=deadline.expired)
                    extra["dqn_target"] = target
                    extra["critic_fitted"] = critic_fitted
            # After the update: ppo_update moves the statistics in place, and the critic was
            # fitted to targets normalised by the moved ones. (Read before the update, every
            # version stored the seed's zero statistics, and the next update denormalised the
            # critic's outputs with them: values off by the return's mean and scale.)
            extra["value_norm"] = value_norm.state() if value_norm else None
            stats.update(merge_stats)
            if not all(torch.isfinite(p).all() for p in [*actor.parameters(), *critic.parameters()]):
                log.error("shared learning %s: update from v%d produced non-finite weights; not stored", key, entry.manifest.version)
                result.reason = NON_FINITE_UPDATE
                result.stats = stats
                return result

            # 5. Export, check ONNX Runtime against torch, store as the next version.
            onnx_bytes = export_actor_onnx(actor, actor.obs_dim)
            max_diff = verify_onnx(onnx_bytes, actor, actor.obs_dim)
            lineage = {
                "parent_version": entry.manifest.version,
                "ran_versions": sorted(set(ran_versions)),
                "algorithm": self.algorithm,
                "episodes": [episode],
                "merge": self.merge_strategy.value,
                "merge_n": self.merge_n,
                "agents": int(merge_stats["merge/agents"]),
                "selected_agents": int(merge_stats["merge/selected_agents"]),
                "transitions": int(stats["data/transitions"]),
            }
            manifest = self.bank.add(
                group, activity, actor, critic, optimizer, onnx_bytes,
                parent_version=entry.manifest.version,
                algorithm=self.algorithm,
                trained_on_episode=episode,
                created_s=now_s,
                extra_state=extra,
                lineage=lineage,
            )
            stats["export/max_abs_diff"] = max_diff
            result.manifest = manifest
            result.stats = stats
            log.info(
                "shared learning %s: v%d -> v%d from %d/%d agents (%s), approx_kl %.4f, EV %.2f",
                key, entry.manifest.version, manifest.version, int(merge_stats["merge/selected_agents"]),
                int(merge_stats["merge/agents"]), self.merge_strategy.value, stats["losses/approx_kl"],
                stats["losses/explained_variance"],
            )
            return result
