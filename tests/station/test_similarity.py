"""A new activity line starts from the most similar learned line (section 3.2.2), not the default."""

from __future__ import annotations

from pathlib import Path

import torch

from ground_station.phase2.bank import SEED_ALGORITHM, PolicyBank
from ground_station.phase2.export import export_actor_onnx
from ground_station.phase2.nets import Actor, Critic
from ground_station.phase2.ppo import make_optimizer
from ground_station.phase2.similarity import EXPERIENCE_FILE, ExperienceBook, LineExperience, PolicyMatcher, ActivityProfile
from shared.action import N_ACTIONS
from shared.activities import Activity, ActivityType
from shared.groups import Group
from shared.observation import OBS_DIM

EDGE, HOT = ActivityType.FIGHT_EDGE, ActivityType.FIGHT_HOTSPOT


def _store(bank: PolicyBank, g: Group, a: ActivityType, seed: int, algorithm: str) -> int:
    torch.manual_seed(seed)
    actor, critic = Actor(OBS_DIM, N_ACTIONS), Critic(OBS_DIM)
    onnx = export_actor_onnx(actor, OBS_DIM)
    parent = bank.latest(g, a).manifest.version if bank.latest(g, a) is not None else 0
    m = bank.add(g, a, actor, critic, make_optimizer(actor, critic), onnx, parent, algorithm, -1 if algorithm == SEED_ALGORITHM else 3, 1.0)
    return m.version


def _seeded_bank(root: Path) -> PolicyBank:
    bank = PolicyBank(root)
    for g in Group:
        for a in ActivityType:
            _store(bank, g, a, 0, SEED_ALGORITHM)
    return bank


def _act(i: int, a: ActivityType, radius: float) -> Activity:
    return Activity(id=f"{a.key}{i}", type=a, target_east_m=0.0, target_north_m=0.0, radius_m=radius,
                    complexity=1.0, min_group=Group.SMALL)


def _experience(bank: PolicyBank, lines: dict[tuple[Group, ActivityType], float]) -> ExperienceBook:
    book = ExperienceBook(bank.root / EXPERIENCE_FILE)
    for (g, a), radius in lines.items():
        book.lines[f"{g.key}/{a.key}"] = LineExperience(10, list(ActivityProfile.of(_act(0, a, radius)).vector()))
    return book


def test_a_new_line_adopts_the_nearest_learned_line_and_only_once(tmp_path: Path) -> None:
    bank = _seeded_bank(tmp_path)
    learned = _store(bank, Group.MEDIUM, HOT, 7, "ppo")
    _store(bank, Group.SMALL, EDGE, 8, "ppo")
    bank.promote(Group.MEDIUM, HOT, learned, "test")
    matcher = PolicyMatcher(bank, _experience(bank, {(Group.MEDIUM, HOT): 40.0, (Group.SMALL, EDGE): 40.0}))
    # Large drones get hotspots: same type as medium/hotspot, the nearer group of the two sources.
    adopted = matcher.after_round({"l1": [_act(1, HOT, 40.0)], "l2": [_act(2, HOT, 45.0)]},
                                  {"l1": Group.LARGE, "l2": Group.LARGE})
    assert [(m.group, m.activity_type) for m in adopted] == [(Group.LARGE, HOT)]
    served = bank.served(Group.LARGE, HOT)
    assert served.manifest.version == adopted[0].version == 2
    assert served.onnx == bank.get(Group.MEDIUM, HOT, learned).onnx
    lineage = bank.lineage(served)
    assert lineage["adopted_from"] == "medium/hotspot" and lineage["adopted_version"] == learned
    assert lineage["parent_version"] == 1  # the line's own default it replaced
    # Once adopted the line is not new any more: no second copy next round.
    assert matcher.after_round({"l1": [_act(1, HOT, 40.0)]}, {"l1": Group.LARGE}) == []
    # Lines that learned themselves are never overwritten.
    assert matcher.after_round({"m1": [_act(1, HOT, 40.0)]}, {"m1": Group.MEDIUM}) == []
    assert bank.served(Group.MEDIUM, HOT).manifest.version == learned


def test_the_activity_profile_decides_between_sources(tmp_path: Path) -> None:
    # medium/edge is new; small/edge learned on narrow edges, large/edge on wide ones.
    for radius, expected in ((30.0, "small/edge"), (400.0, "large/edge")):
        bank = _seeded_bank(tmp_path / str(radius))
        for g, seed in ((Group.SMALL, 3), (Group.LARGE, 4)):
            bank.promote(g, EDGE, _store(bank, g, EDGE, seed, "ppo"), "test")
        matcher = PolicyMatcher(bank, _experience(bank, {(Group.SMALL, EDGE): 30.0, (Group.LARGE, EDGE): 400.0}))
        adopted = matcher.after_round({"m1": [_act(1, EDGE, radius)]}, {"m1": Group.MEDIUM})
        assert len(adopted) == 1
        assert bank.lineage(bank.served(Group.MEDIUM, EDGE))["adopted_from"] == expected, radius


def test_without_any_learned_line_the_default_stays_and_experience_is_kept(tmp_path: Path) -> None:
    bank = _seeded_bank(tmp_path)
    matcher = PolicyMatcher(bank)
    assert matcher.after_round({"s1": [_act(1, EDGE, 50.0)], "s2": []}, {"s1": Group.SMALL, "s2": Group.SMALL}) == []
    assert bank.served(Group.SMALL, EDGE).manifest.version == 1
    # What was flown is remembered across a restart (the experience file in the bank).
    again = ExperienceBook(tmp_path / EXPERIENCE_FILE)
    assert again.lines["small/edge"].activities == 1
    assert "small/hotspot" not in again.lines


def test_a_corrupt_experience_file_starts_empty(tmp_path: Path) -> None:
    (tmp_path / EXPERIENCE_FILE).write_text('{"huge/edge": {"activities": 3, "mean": [1]}}')
    assert ExperienceBook(tmp_path / EXPERIENCE_FILE).lines == {}


def test_a_line_rolled_back_to_its_default_is_an_operator_decision_not_new(tmp_path: Path) -> None:
    bank = _seeded_bank(tmp_path)
    bank.promote(Group.MEDIUM, HOT, _store(bank, Group.MEDIUM, HOT, 7, "ppo"), "test")
    bank.rollback(Group.SMALL, HOT, to_version=1)
    matcher = PolicyMatcher(bank, _experience(bank, {(Group.MEDIUM, HOT): 40.0}))
    assert matcher.after_round({"s1": [_act(1, HOT, 40.0)]}, {"s1": Group.SMALL}) == []


def test_a_line_flown_before_anything_learned_is_adopted_by_adopt_flown_without_counting_it_twice(tmp_path: Path) -> None:
    """What the station calls when an episode is trained: the lines its fleet flies (their last
    assignments, planned while nothing had learned) start from the learned line now, before the
    next plan; the experience of that plan was recorded once, by `after_round`."""
    bank = _seeded_bank(tmp_path)
    matcher = PolicyMatcher(bank)
    flown = {"l1": [_act(1, HOT, 40.0)], "l2": [], "s1": [_act(2, EDGE, 40.0)]}
    groups = {"l1": Group.LARGE, "l2": Group.LARGE, "s1": Group.SMALL}
    assert matcher.after_round(flown, groups) == []  # nothing learned yet: the seeds fly
    assert matcher.adopt_flown(flown, groups) == []  # still nothing learned
    before = {k: (e.activities, list(e.mean)) for k, e in matcher.book.lines.items()}
    bank.promote(Group.MEDIUM, HOT, _store(bank, Group.MEDIUM, HOT, 7, "ppo"), "test")  # an episode trained
    adopted = matcher.adopt_flown(flown, groups)
    assert sorted((m.group, m.activity_type) for m in adopted) == [(Group.SMALL, EDGE), (Group.LARGE, HOT)]
    assert bank.lineage(bank.served(Group.LARGE, HOT))["adopted_from"] == "medium/hotspot"
    assert {k: (e.activities, list(e.mean)) for k, e in matcher.book.lines.items()} == before
    assert ExperienceBook(tmp_path / EXPERIENCE_FILE).lines.keys() == before.keys()  # saved with the adoption
    # adopted once: the next plan of the same activities adopts nothing again
    assert matcher.after_round(flown, groups) == [] and matcher.adopt_flown(flown, groups) == []
