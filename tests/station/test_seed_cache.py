"""Issue 12 item 6: a fresh bank is seeded from a verified cache of the seed actor, and
seeding stops when asked (ground_station.phase2.seed_cache, phase2.seeder). Real torch and
ONNX Runtime, small step counts."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
import torch

from ground_station.phase2.bank import PolicyBank
from ground_station.phase2.export import export_actor_onnx, sha256_hex
from ground_station.phase2.nets import Actor
from ground_station.phase2.seed import SeedingStopped, seed_actor
from ground_station.phase2.seed_cache import (
    ACTOR_FILE,
    HIT,
    META_FILE,
    ONNX_FILE,
    REPLACED,
    TRAINED,
    SeedCache,
    SeedCacheCorrupt,
    SeedSpec,
)
from ground_station.phase2.seeder import BankSeeder
from shared.activities import ActivityType
from shared.groups import Group
from shared.observation import OBS_DIM
from shared.action import N_ACTIONS

SPEC = SeedSpec(seed=3, steps=20)
LINES = {f"{g.key}/{a.key}" for g in Group for a in ActivityType}


class _Trainer:
    """The real behaviour cloning for SPEC, counting its runs."""

    def __init__(self, spec: SeedSpec = SPEC) -> None:
        self.spec, self.calls = spec, 0

    def __call__(self) -> Actor:
        self.calls += 1
        return seed_actor(seed=self.spec.seed, steps=self.spec.steps)


def _seed_bank(root: Path, cache: SeedCache, train: _Trainer, spec: SeedSpec = SPEC) -> tuple[PolicyBank, list[str]]:
    sources: list[str] = []

    def seed_fn():
        out = cache.get_or_train(spec, train)
        sources.append(out.source)
        return out.export

    bank = PolicyBank(root)
    assert set(bank.ensure_seeded(seed_fn, created_s=0.0)) == LINES
    return bank, sources


def _onnx_of(bank: PolicyBank) -> set[bytes]:
    return {bank.latest(g, a).onnx for g in Group for a in ActivityType}


def test_a_second_fresh_bank_is_seeded_from_the_cache_with_the_same_bytes(tmp_path: Path) -> None:
    cache, train = SeedCache(tmp_path / "cache"), _Trainer()
    first, src1 = _seed_bank(tmp_path / "bank1", cache, train)
    second, src2 = _seed_bank(tmp_path / "bank2", cache, train)
    assert src1 == [TRAINED] and src2 == [HIT] and train.calls == 1
    assert len(_onnx_of(first)) == 1 and _onnx_of(first) == _onnx_of(second)
    a = first.load_state(first.latest(Group.SMALL, ActivityType.FIGHT_EDGE))["actor"]
    b = second.load_state(second.latest(Group.LARGE, ActivityType.FIGHT_HOTSPOT))["actor"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    # The cached actor is the one training gives for that seed (training is deterministic).
    fresh = seed_actor(seed=SPEC.seed, steps=SPEC.steps).state_dict()
    assert all(torch.equal(a[k], fresh[k]) for k in fresh)
    # Another seed or step count is another entry: never served from this one.
    other = _Trainer(SeedSpec(seed=3, steps=21))
    _, src3 = _seed_bank(tmp_path / "bank3", cache, other, other.spec)
    assert src3 == [TRAINED] and other.calls == 1
    assert SPEC.key() != other.spec.key() and len(list((tmp_path / "cache").iterdir())) == 2


def _flip_onnx_byte(entry: Path) -> None:
    data = bytearray((entry / ONNX_FILE).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (entry / ONNX_FILE).write_bytes(bytes(data))


def _truncate_actor(entry: Path) -> None:
    (entry / ACTOR_FILE).write_bytes((entry / ACTOR_FILE).read_bytes()[:100])


def _garbage_meta(entry: Path) -> None:
    (entry / META_FILE).write_text("{not json")


def _other_actor_consistent_hashes(entry: Path) -> None:
    """Another network's ONNX with the meta rewritten to match: only the ONNX-vs-torch check sees it."""
    torch.manual_seed(99)
    onnx = export_actor_onnx(Actor(OBS_DIM, N_ACTIONS), OBS_DIM)
    (entry / ONNX_FILE).write_bytes(onnx)
    meta = json.loads((entry / META_FILE).read_text())
    meta["files"][ONNX_FILE] = {"sha256": sha256_hex(onnx), "size_bytes": len(onnx)}
    (entry / META_FILE).write_text(json.dumps(meta))


def _missing_meta(entry: Path) -> None:
    (entry / META_FILE).unlink()


@pytest.mark.parametrize("corrupt,names", [
    (_flip_onnx_byte, ONNX_FILE), (_truncate_actor, ACTOR_FILE), (_garbage_meta, "unreadable"),
    (_other_actor_consistent_hashes, ONNX_FILE), (_missing_meta, "unreadable"),
])
def test_a_corrupt_cache_entry_is_rejected_and_replaced(tmp_path: Path, caplog: pytest.LogCaptureFixture,
                                                        corrupt, names: str) -> None:
    cache, train = SeedCache(tmp_path / "cache"), _Trainer()
    good, _ = _seed_bank(tmp_path / "bank1", cache, train)
    entry = cache.entry(SPEC)
    corrupt(entry)
    with pytest.raises(SeedCacheCorrupt, match=names):
        cache.load(SPEC)
    with caplog.at_level(logging.WARNING, logger="ground_station.phase2.seed_cache"):
        out = cache.get_or_train(SPEC, train)
    assert out.source == REPLACED and names in out.rejected and train.calls == 2
    assert any("rejected" in r.getMessage() and str(entry) in r.getMessage() for r in caplog.records)
    # The replacement is whole and good again, and what a fresh training gives.
    assert cache.load(SPEC).onnx == out.export.onnx
    again, src = _seed_bank(tmp_path / "bank2", cache, train)
    assert src == [HIT] and _onnx_of(again) == _onnx_of(good) and train.calls == 2
    assert not [p for p in cache.root.iterdir() if p.name.startswith(".")]


def test_seeding_stops_when_asked_and_leaves_a_bank_that_seeds_later(tmp_path: Path) -> None:
    asked = []

    def stop_after_10() -> bool:
        asked.append(1)
        return len(asked) > 10

    with pytest.raises(SeedingStopped):
        seed_actor(seed=0, steps=1_000_000, should_stop=stop_after_10)
    assert len(asked) == 11  # asked before every step, stopped at the first True

    bank = PolicyBank(tmp_path / "bank")
    seeder = BankSeeder(bank, lambda should_stop: seed_actor(seed=0, steps=10_000_000, should_stop=should_stop),
                        created_s=0.0)
    seeder.start()
    assert seeder.running
    assert seeder.stop(timeout_s=30.0)
    res = seeder.collect()
    assert res is not None and res.stopped and res.error is None and res.manifests == {}
    assert seeder.collect() is None  # handed over once
    reopened = PolicyBank(tmp_path / "bank")
    assert reopened.versions() == {} and reopened.recover().incomplete == []
    assert set(reopened.ensure_seeded(lambda: seed_actor(seed=0, steps=5), created_s=1.0)) == LINES


def test_a_stop_between_lines_stores_only_whole_versions(tmp_path: Path) -> None:
    bank = PolicyBank(tmp_path)
    added = []
    real_add = bank.add

    def add(*args, **kwargs):
        added.append(1)
        return real_add(*args, **kwargs)

    bank.add = add  # type: ignore[method-assign]
    out = bank.ensure_seeded(lambda: seed_actor(seed=0, steps=5), created_s=0.0, should_stop=lambda: len(added) >= 2)
    assert len(out) == 2 and set(bank.versions()) == set(out)
    assert PolicyBank(tmp_path).recover().incomplete == []
    assert set(PolicyBank(tmp_path).ensure_seeded(lambda: seed_actor(seed=0, steps=5), created_s=1.0)) == LINES - set(out)
