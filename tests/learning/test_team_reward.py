"""The activity-level team reward: the activity's fire on the fused map, not the drone's view."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from firefleet.team_reward import TeamReward
from ground_station.phase1.fusion import FireMap


def _runtime(targets: list[tuple[float, float]], acts: list[str | None]) -> SimpleNamespace:
    n = len(targets)
    return SimpleNamespace(n=n, target_en=np.array(targets, float), activity_radius=np.full(n, 60.0),
                           activity_id=list(acts), has_activity=np.array([a is not None for a in acts]))


def test_everyone_on_a_shrinking_activity_is_rewarded_wherever_they_fly() -> None:
    fmap = FireMap(0.0, 0.0, 30.0, (40, 40))
    fmap.intensity[10:14, 10:14] = 0.8  # the fire of activity "a" around (360, 360) m
    fmap.intensity[30:33, 30:33] = 0.8  # the fire of activity "b" around (945, 945) m
    team = TeamReward(fmap)
    rt = _runtime([(360.0, 360.0), (360.0, 360.0), (945.0, 945.0), (0.0, 0.0)], ["a", "a", "b", None])
    assert not team(rt, None, None).any()  # the first step has nothing to compare with
    fmap.intensity[10:12, 10:14] = 0.0  # half of a's fire is put out; b grows
    fmap.intensity[29:34, 29:34] = np.maximum(fmap.intensity[29:34, 29:34], 0.6)
    r = team(rt, None, None)
    assert r[0] > 0 and r[0] == r[1]  # positions are no input at all: fleeing changes nothing
    assert r[2] < 0  # b's fire grew
    assert r[3] == 0  # no activity, no reward
    # A new activity starts from zero: no credit for a change it was not there for.
    rt.activity_id[0] = "c"
    assert team(rt, None, None)[0] == 0
