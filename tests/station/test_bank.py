"""The policy bank keeps versions across restarts and serves the last good one after a crash."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import msgspec
import onnxruntime as ort
import pytest
import torch

from ground_station.phase2 import bank as bank_mod
from ground_station.phase2.bank import PolicyBank, atomic_write, restore
from ground_station.phase2.export import export_actor_onnx, sha256_hex
from ground_station.phase2.nets import Actor, Critic
from ground_station.phase2.ppo import make_optimizer
from shared.action import N_ACTIONS
from shared.activities import ActivityType
from shared.groups import Group
from shared.messages import PolicyManifest
from shared.observation import OBS_DIM
from shared.version import ACTION_LAYOUT_VERSION, OBS_LAYOUT_VERSION

G, A = Group.MEDIUM, ActivityType.FIGHT_HOTSPOT


def _policy(seed: int) -> tuple[Actor, Critic, torch.optim.Optimizer, bytes]:
    torch.manual_seed(seed)
    actor, critic = Actor(OBS_DIM, N_ACTIONS), Critic(OBS_DIM)
    return actor, critic, make_optimizer(actor, critic), export_actor_onnx(actor, OBS_DIM)


def _add(bank: PolicyBank, seed: int, parent: int) -> PolicyManifest:
    actor, critic, opt, onnx = _policy(seed)
    return bank.add(G, A, actor, critic, opt, onnx, parent, "ppo", 7, 100.0 + seed)


def _tmp_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.endswith(".tmp")]


def test_versions_survive_a_restart(tmp_path: Path) -> None:
    bank = PolicyBank(tmp_path)
    assert bank.latest(G, A) is None and bank.versions() == {}
    m1 = _add(bank, 1, 0)
    m2 = _add(bank, 2, 1)
    assert (m1.version, m2.version, m2.parent_version) == (1, 2, 1)
    assert (tmp_path / "medium" / "hotspot" / "v00002" / "manifest.json").is_file()

    reopened = PolicyBank(tmp_path)
    entry = reopened.latest(G, A)
    assert entry is not None and entry.manifest == m2
    assert reopened.versions() == {"medium/hotspot": 2}
    m = entry.manifest
    assert (m.obs_layout_version, m.action_layout_version, m.obs_dim, m.n_actions) == (
        OBS_LAYOUT_VERSION, ACTION_LAYOUT_VERSION, OBS_DIM, N_ACTIONS)
    assert (m.input_name, m.output_name, m.algorithm, m.trained_on_episode, m.created_s) == ("obs", "logits", "ppo", 7, 102.0)
    assert m.sha256 == sha256_hex(entry.onnx) and m.size_bytes == len(entry.onnx)
    ort.InferenceSession(entry.onnx, providers=["CPUExecutionProvider"])
    # The training state round-trips: same weights as the actor that was stored.
    actor, critic, opt = restore(reopened.load_state(entry))
    want, _, _, _ = _policy(2)
    for p, q in zip(actor.parameters(), want.parameters()):
        assert torch.equal(p, q)
    assert reopened.get(G, A, 1).manifest == m1
    assert reopened.get(G, A, 9) is None
    assert _tmp_files(tmp_path) == []


def test_interrupted_and_corrupted_versions_are_skipped_not_deleted(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    bank = PolicyBank(tmp_path)
    _add(bank, 1, 0)
    _add(bank, 2, 1)
    m3 = _add(bank, 3, 2)
    d = tmp_path / "medium" / "hotspot"
    # A crash before the commit point: v00004 has its files but no manifest.
    (d / "v00004").mkdir()
    (d / "v00004" / "policy.onnx").write_bytes(b"half written")
    caplog.set_level(logging.WARNING, logger=bank_mod.__name__)
    reopened = PolicyBank(tmp_path)
    assert reopened.latest(G, A).manifest == m3
    assert "no manifest" in caplog.text

    # v3's ONNX is corrupted on disk: its hash no longer matches, v2 is served.
    onnx3 = d / "v00003" / "policy.onnx"
    data = bytearray(onnx3.read_bytes())
    data[len(data) // 2] ^= 0xFF
    onnx3.write_bytes(bytes(data))
    caplog.clear()
    reopened = PolicyBank(tmp_path)
    entry = reopened.latest(G, A)
    assert entry.manifest.version == 2
    assert reopened.get(G, A, 3) is None
    assert "sha256" in caplog.text
    # An unreadable manifest is skipped as well.
    (d / "v00002" / "manifest.json").write_bytes(b"{not json")
    assert PolicyBank(tmp_path).latest(G, A).manifest.version == 1
    assert PolicyBank(tmp_path).versions() == {"medium/hotspot": 1}

    # Nothing was deleted, and the next version does not reuse a skipped number.
    assert sorted(p.name for p in d.iterdir()) == ["v00001", "v00002", "v00003", "v00004"]
    m5 = _add(reopened, 5, 1)
    assert m5.version == 5 and reopened.latest(G, A).manifest == m5


def test_atomic_write_leaves_old_file_and_no_tmp_on_failure(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "manifest.json"
    atomic_write(target, b"old")
    assert target.read_bytes() == b"old"

    def boom(src: object, dst: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        atomic_write(target, b"new")
    monkeypatch.undo()
    assert target.read_bytes() == b"old"
    assert _tmp_files(tmp_path) == []


def test_manifest_is_written_last(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    order: list[str] = []
    real = bank_mod.atomic_write

    def spy(path: Path, data: bytes) -> None:
        order.append(path.name)
        real(path, data)

    monkeypatch.setattr(bank_mod, "atomic_write", spy)
    _add(PolicyBank(tmp_path), 1, 0)
    assert order[-1] == "manifest.json" and set(order) == {"policy.onnx", "state.pt", "lineage.json", "manifest.json"}
    raw = (tmp_path / "medium" / "hotspot" / "v00001" / "manifest.json").read_bytes()
    assert msgspec.json.decode(raw, type=PolicyManifest).version == 1


def test_ensure_seeded_trains_once_and_gives_each_pair_its_own_copy(tmp_path: Path) -> None:
    calls = []

    def seed_fn() -> Actor:
        calls.append(1)
        torch.manual_seed(0)
        return Actor(OBS_DIM, N_ACTIONS)

    bank = PolicyBank(tmp_path)
    created = bank.ensure_seeded(seed_fn, created_s=5.0)
    assert len(calls) == 1 and len(created) == 6
    assert bank.versions() == {f"{g.key}/{a.key}": 1 for g in Group for a in ActivityType}
    entries = [bank.latest(g, a) for g in Group for a in ActivityType]
    assert all(e.manifest.algorithm == "bc" and e.manifest.parent_version == 0 for e in entries)
    assert len({e.manifest.sha256 for e in entries}) == 1  # one training, the same actor
    states = [bank.load_state(e) for e in entries]
    assert all(torch.equal(s["actor"]["net.0.weight"], states[0]["actor"]["net.0.weight"]) for s in states)
    # Separate files: a restart with everything present trains nothing.
    assert len({e.path for e in entries}) == 6
    assert PolicyBank(tmp_path).ensure_seeded(seed_fn, created_s=6.0) == {}
    assert len(calls) == 1
    # A pair whose only version is corrupt is seeded again, with the next number.
    (tmp_path / "large" / "edge" / "v00001" / "manifest.json").unlink()
    again = PolicyBank(tmp_path).ensure_seeded(seed_fn, created_s=7.0)
    assert list(again) == ["large/edge"] and again["large/edge"].version == 2
    assert _tmp_files(tmp_path) == []


def test_add_rejects_a_layout_the_manifest_would_misstate(tmp_path: Path) -> None:
    actor, critic = Actor(OBS_DIM + 1, N_ACTIONS), Critic(OBS_DIM + 1)
    with pytest.raises(ValueError):
        PolicyBank(tmp_path).add(G, A, actor, critic, make_optimizer(actor, critic), b"x", 0, "ppo", 0, 0.0)


def test_bank_serves_the_best_scored_version_never_a_worse_one(tmp_path: Path) -> None:
    bank = PolicyBank(tmp_path)
    for seed in range(4):
        _add(bank, seed, parent=seed)  # v1..v4
    assert bank.served(G, A).manifest.version == 4  # nothing scored yet: the newest
    bank.record_eval(G, A, 2, score=-0.30)
    assert bank.served(G, A).manifest.version == 2  # scored beats unscored newer ones
    assert bank.promote_if_better(G, A, 2)
    bank.record_eval(G, A, 3, score=-0.35)  # worse than the incumbent
    assert not bank.promote_if_better(G, A, 3)
    assert bank.served(G, A).manifest.version == 2
    bank.record_eval(G, A, 4, score=-0.25)
    assert bank.promote_if_better(G, A, 4) and bank.served(G, A).manifest.version == 4
    # the choice survives a restart, and the status reports it
    assert PolicyBank(tmp_path).served(G, A).manifest.version == 4
    assert PolicyBank(tmp_path).served_versions()[f"{G.key}/{A.key}"] == 4
    with pytest.raises(ValueError, match="no held-out score"):
        bank.promote_if_better(G, A, 1)


def test_rollback_republishes_the_previously_served_policy_as_a_newer_version(tmp_path: Path) -> None:
    bank = PolicyBank(tmp_path)
    for seed in range(3):
        _add(bank, seed, parent=seed)
    bank.promote(G, A, 1, "operator")
    bank.promote(G, A, 3, "operator")
    v = bank.rollback(G, A)
    # Versions only grow (agents refuse older ones): v1's policy comes back as v4.
    assert v == 4 and bank.served(G, A).manifest.version == 4
    assert bank.get(G, A, 4).onnx == bank.get(G, A, 1).onnx and bank.lineage(bank.get(G, A, 4))["rollback_of"] == 1
    assert bank.get(G, A, 4).manifest.sha256 == bank.get(G, A, 1).manifest.sha256
    assert bank.rollback(G, A) == 5 and bank.get(G, A, 5).onnx == bank.get(G, A, 3).onnx  # and back again
    assert bank.rollback(G, A, to_version=2) == 6 and bank.get(G, A, 6).onnx == bank.get(G, A, 2).onnx
    with pytest.raises(bank_mod.PolicyNotFound):
        bank.rollback(G, A, to_version=99)
    # A served version whose files were damaged is not served: the best or newest good one is.
    (bank.get(G, A, 6).path / "policy.onnx").write_bytes(b"tampered")
    assert bank.served(G, A).manifest.version == 5
