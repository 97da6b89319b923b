"""Staged rollout: a new version flies on a share of the fleet first, beside the incumbent, and
is promoted only if its live returns are not worse.

The cohort is chosen per round among the agents assigned to the line, as exactly
round(share x agents) of them, ranked by a hash of (agent id, line, candidate version): the
same agents stay in the cohort from round to round (their hash does not change), and a new
candidate draws a new cohort. The decision compares the mean reward per step of the
candidate's and the incumbent's transitions in one episode's uploads (each transition is
recorded under the version that chose it), once both have `min_steps`; without enough data
the candidate keeps flying for up to `max_episodes` episodes, then it is rejected.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

from shared.codec import unpack_array
from shared.messages import TrajectoryBatch

PROMOTE = "promote"
REJECT = "reject"
WAIT = "wait"


@dataclass
class StagedCandidate:
    key: str
    """"group/activity" of the line."""
    incumbent: int
    candidate: int
    episodes: int = 0
    """Episodes already judged without a decision (too little data)."""


@dataclass(frozen=True)
class RolloutDecision:
    verdict: str
    """PROMOTE, REJECT or WAIT."""
    incumbent_mean: float
    candidate_mean: float
    incumbent_steps: int
    candidate_steps: int
    why: str


def cohort(agent_ids: list[str], key: str, candidate: int, share: float) -> set[str]:
    """The round(share x len) agents of `agent_ids` that fly the candidate."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"rollout share must be within [0, 1], got {share}")
    n = int(math.floor(share * len(agent_ids) + 0.5))

    def rank(aid: str) -> bytes:
        return hashlib.blake2b(f"{aid}|{key}|{candidate}".encode(), digest_size=8).digest()

    return set(sorted(agent_ids, key=rank)[:n])


def returns_by_version(batches: list[TrajectoryBatch], key: str, versions: tuple[int, ...]) -> dict[int, tuple[float, int]]:
    """version -> (sum of rewards, steps) over the batches of line `key` flown by that version."""
    out = {v: (0.0, 0) for v in versions}
    for b in batches:
        if f"{b.group.key}/{b.activity_type.key}" != key or b.policy_version not in out or b.actions.shape[0] == 0:
            continue
        r = unpack_array(b.rewards, "float32", 1)
        s, n = out[b.policy_version]
        out[b.policy_version] = (s + float(r.sum()), n + int(r.size))
    return out


def compare_rollout(batches: list[TrajectoryBatch], key: str, incumbent: int, candidate: int) -> tuple[float, float, int, int]:
    """(incumbent, candidate) mean reward per step on line `key`, and their step counts."""
    got = returns_by_version(batches, key, (incumbent, candidate))
    mean = {v: s / n if n else float("nan") for v, (s, n) in got.items()}
    return mean[incumbent], mean[candidate], got[incumbent][1], got[candidate][1]


def judge(staged: StagedCandidate, batches: list[TrajectoryBatch], min_steps: int, max_episodes: int) -> RolloutDecision:
    """Promote if the candidate's live mean reward per step is not below the incumbent's."""
    inc, cand, n_inc, n_cand = compare_rollout(batches, staged.key, staged.incumbent, staged.candidate)
    if n_inc >= min_steps and n_cand >= min_steps:
        if cand >= inc:
            return RolloutDecision(PROMOTE, inc, cand, n_inc, n_cand, f"live return {cand:.4g} >= incumbent {inc:.4g}")
        return RolloutDecision(REJECT, inc, cand, n_inc, n_cand, f"live return {cand:.4g} < incumbent {inc:.4g}")
    if staged.episodes + 1 >= max_episodes:
        return RolloutDecision(REJECT, inc, cand, n_inc, n_cand,
                               f"fewer than {min_steps} steps of each after {max_episodes} episode(s)")
    return RolloutDecision(WAIT, inc, cand, n_inc, n_cand, f"{n_cand} candidate / {n_inc} incumbent steps so far")
