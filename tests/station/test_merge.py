"""Best-N, Hybrid-N and Weighted-N select and weight segments as the paper describes."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ground_station.phase2.merge import MergeStrategy, best_n, default_n, hybrid_n, merge, weighted_n

# Ranked best to worst: 2 (0.9), 6 (0.8), 4 (0.7), 0 (0.5), 7 (0.4), 3 (0.3), 5 (0.2), 1 (0.1).
SCORES = [0.5, 0.1, 0.9, 0.3, 0.7, 0.2, 0.8, 0.4]


def test_default_n_is_a_quarter_rounded_half_up_at_least_one() -> None:
    assert [default_n(k) for k in (1, 2, 3, 4, 6, 8, 10, 12, 14, 16, 100)] == [1, 1, 1, 1, 2, 2, 3, 3, 4, 4, 25]


def test_best_uses_the_n_best_once() -> None:
    assert merge(SCORES, MergeStrategy.BEST) == [(2, 1), (6, 1)]  # N = 8 / 4 = 2


def test_hybrid_adds_the_n_worst() -> None:
    assert merge(SCORES, MergeStrategy.HYBRID) == [(2, 1), (6, 1), (1, 1), (5, 1)]


def test_weighted_repeats_by_rank_from_both_ends() -> None:
    assert merge(SCORES, MergeStrategy.WEIGHTED) == [(2, 2), (6, 1), (1, 2), (5, 1)]
    assert merge(SCORES, "weighted", n=3) == [(2, 3), (6, 2), (4, 1), (1, 3), (5, 2), (3, 1)]


def test_explicit_n_and_string_names() -> None:
    assert merge(SCORES, "best", n=3) == [(2, 1), (6, 1), (4, 1)]
    assert merge(SCORES, "hybrid", n=1) == [(2, 1), (1, 1)]
    assert [m.value for m in MergeStrategy] == ["best", "hybrid", "weighted"]
    with pytest.raises(ValueError):
        merge(SCORES, "median")
    with pytest.raises(ValueError):
        merge(SCORES, MergeStrategy.BEST, n=0)


def test_fewer_than_two_segments_use_all_once() -> None:
    for strategy in MergeStrategy:
        assert merge([], strategy) == []
        assert merge([-3.0], strategy, n=5) == [(0, 1)]


def test_oversized_n_never_uses_a_segment_twice() -> None:
    sel = hybrid_n(SCORES, 6)  # 6 best, then only the 2 remaining as worst
    idx = [i for i, _ in sel]
    assert len(idx) == len(set(idx)) == 8
    assert weighted_n([1.0, 2.0, 3.0], 5) == [(2, 3), (1, 2), (0, 1)]
    assert best_n([1.0, 2.0], 9) == [(1, 1), (0, 1)]


def test_ties_are_broken_by_index() -> None:
    assert merge([1.0, 1.0, 1.0, 1.0], "hybrid") == [(0, 1), (3, 1)]


def test_non_finite_score_is_rejected() -> None:
    with pytest.raises(ValueError):
        merge([0.1, math.nan, 0.3], "best")


@settings(max_examples=200, deadline=None)
@given(
    scores=st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=2, max_size=60),
    strategy=st.sampled_from(list(MergeStrategy)),
    n=st.one_of(st.none(), st.integers(1, 40)),
)
def test_selection_properties(scores: list[float], strategy: MergeStrategy, n: int | None) -> None:
    sel = merge(scores, strategy, n)
    n_eff = min(default_n(len(scores)) if n is None else n, len(scores))
    idx = [i for i, _ in sel]
    assert len(idx) == len(set(idx))
    best = idx[:n_eff]
    assert len(best) == n_eff
    # The best side holds the n highest scores.
    assert sorted((scores[i] for i in best), reverse=True) == sorted(scores, reverse=True)[:n_eff]
    worst = idx[n_eff:]
    if strategy is MergeStrategy.BEST:
        assert worst == [] and all(w == 1 for _, w in sel)
    else:
        assert len(worst) == min(n_eff, len(scores) - n_eff)
        assert all(scores[w] <= scores[b] for w in worst for b in best)
    if strategy is MergeStrategy.WEIGHTED:
        weights = [w for _, w in sel]
        assert weights[:n_eff] == list(range(n_eff, 0, -1))
        assert weights[n_eff:] == list(range(n_eff, n_eff - len(worst), -1))
    elif strategy is MergeStrategy.HYBRID:
        assert all(w == 1 for _, w in sel)


def test_agents_are_ranked_and_their_segments_share_the_weight() -> None:
    """N = a quarter of the reporting *agents*; an agent's score is its mean per-step reward."""
    import numpy as np

    from ground_station.phase2.learner import agent_merge_weights
    from ground_station.phase2.ppo import Segment

    def seg(agent: str, rewards: list[float]) -> Segment:
        t = len(rewards)
        return Segment(np.zeros((t + 1, 2), np.float32), np.zeros(t, np.int64), np.zeros(t, np.float32),
                       np.array(rewards, np.float32), False, agent_id=agent)

    # 8 agents; agent k scores k per step. Agent 7 has two segments, one short and bad, whose
    # mean alone would rank it low: the agent's mean over both (6.9) still ranks it first.
    segs = [seg(f"a{k}", [float(k)] * 4) for k in range(7)] + [seg("a7", [8.0] * 9), seg("a7", [-1.0])]
    weights, stats = agent_merge_weights(segs, MergeStrategy.BEST, None)
    assert stats["merge/agents"] == 8 and stats["merge/selected_agents"] == 2  # N = 8 / 4
    assert weights == [0, 0, 0, 0, 0, 0, 1, 1, 1]  # a6 and both segments of a7
    weights, _ = agent_merge_weights(segs, MergeStrategy.WEIGHTED, None)
    assert weights == [2, 1, 0, 0, 0, 0, 1, 2, 2]  # best (a7) and worst (a0) weigh N = 2
    weights, _ = agent_merge_weights(segs, MergeStrategy.HYBRID, 3)
    assert sum(w > 0 for w in weights) == 7 and set(weights) <= {0, 1}
