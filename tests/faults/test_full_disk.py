"""A full disk under the policy bank (issue 8 item 9).

Two ways to fill it: a tiny tmpfs mounted under the bank when the test runs as root and
`mount` works (skipped otherwise, with the reason), and everywhere a bank whose writes fail
with ENOSPC at the OS-call boundary it uses (`open` in the bank module: every file goes
through `atomic_write`). Either way: the store raises one line naming the path and "no space
left on device", leaves no partial version that would be served, keeps every stored version
hash-valid, and the station keeps serving the old version and counts the failed update.
"""

from __future__ import annotations

import builtins
import errno
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Self

import msgspec
import pytest

import ground_station.phase2.bank as bank_mod
from ground_station.config import StationConfig
from ground_station.phase2.bank import MANIFEST_FILE, BankWriteError, PolicyBank
from ground_station.phase2.export import sha256_hex
from ground_station.station import Station
from shared import codec, keys
from shared.clock import ManualClock
from shared.messages import PolicyBlob, PolicyManifest, TrajectoryBatch
from shared.testing import example_messages
from tests.conftest import wait_until
from tests.faults.fuzzkit import FakeTransport

pytestmark = pytest.mark.timeout(300)


def _enospc_open(limit_bytes: int):
    """`open` whose files accept `limit_bytes` in all, then fail like a full disk."""
    budget = {"left": limit_bytes}
    real_open = builtins.open

    class Full:
        def __init__(self, f) -> None:
            self._f = f

        def write(self, data: bytes) -> int:
            if len(data) > budget["left"]:
                n = max(budget["left"], 0)
                self._f.write(data[:n])  # a short write, then the error: what a filling disk does
                budget["left"] = 0
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            budget["left"] -= len(data)
            return self._f.write(data)

        def __getattr__(self, name: str):
            return getattr(self._f, name)

        def __enter__(self) -> Self:
            return self

        def __exit__(self, *exc: object) -> None:
            self._f.close()

    def fake_open(path, mode="r", *a, **k):
        f = real_open(path, mode, *a, **k)
        return Full(f) if "w" in mode else f

    return fake_open


def _every_version_intact(root: Path) -> dict[str, list[int]]:
    """Every version directory that has a manifest must hash to it (what loading serves)."""
    out: dict[str, list[int]] = {}
    for man in sorted(root.glob("*/*/v*/" + MANIFEST_FILE)):
        m = msgspec.json.decode(man.read_bytes(), type=PolicyManifest)
        onnx = (man.parent / "policy.onnx").read_bytes()
        assert sha256_hex(onnx) == m.sha256 and len(onnx) == m.size_bytes, man
        out.setdefault(f"{m.group.key}/{m.activity_type.key}", []).append(m.version)
    return out


def _no_temporary_files(root: Path) -> None:
    assert not [p for p in root.rglob("*.tmp")], "a failed write leaves no temporary file behind"


def _station_with_an_episode(bank_dir: Path) -> tuple[Station, FakeTransport, TrajectoryBatch]:
    t = FakeTransport()
    station = Station(StationConfig(bank_dir=str(bank_dir), min_transitions=1, episode_timeout_s=0.0), t,  # type: ignore[arg-type]
                      ManualClock())
    traj = example_messages()["trajectory"]
    assert isinstance(traj, TrajectoryBatch)
    rep = example_messages()["report"]
    station.reports_in.push(keys.agent_report(traj.agent_id), codec.encode(rep))
    station.step()
    return station, t, traj


def _trained(station: Station, episode: int) -> None:
    """Step the station until the training worker has finished `episode` (bounded)."""
    assert wait_until(lambda: episode in station.stats.episodes_trained, 60.0, poll=station.step), \
        "the episode is done with, not retried for ever"


def _upload(station: Station, traj: TrajectoryBatch, episode: int) -> None:
    b = msgspec.structs.replace(traj, episode=episode)
    for part in range(3):
        station.traj_in.push(keys.agent_trajectory(b.agent_id, episode, part),
                             codec.encode(msgspec.structs.replace(b, part=part, final=part == 2)))


def _served_blob(station: Station, traj: TrajectoryBatch) -> PolicyBlob:
    replies = station._serve_policy(keys.policy_latest(traj.group, traj.activity_type), "")
    assert len(replies) == 1
    blob = codec.decode_ingress(replies[0][1], PolicyBlob)
    assert isinstance(blob, PolicyBlob)
    return blob


def test_enospc_while_storing_a_version(seeded_bank: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    station, _, traj = _station_with_an_episode(seeded_bank)
    before = _every_version_intact(seeded_bank)
    served = _served_blob(station, traj)
    assert served.manifest.version == 1
    # The disk fills after a few kB: the ONNX goes, the training state does not.
    monkeypatch.setattr(bank_mod, "open", _enospc_open(4096), raising=False)
    _upload(station, traj, 0)
    _trained(station, 0)
    assert 0 in station.stats.episodes_trained, "the episode is done with, not retried for ever"
    assert station.stats.updates_failed == 1 and station.drops.snapshot().get("episode/failed") == 1
    assert station.drops.snapshot().get("ledger/failed", 0) >= 1, "the episode ledger's refused write is counted"
    # the station goes on serving the previous version, byte for byte
    again = _served_blob(station, traj)
    assert again.manifest.version == 1 and again.onnx == served.onnx
    assert station.bank.served_versions() == {k: v[-1] for k, v in before.items()}
    assert _every_version_intact(seeded_bank) == before, "no new version with a manifest, old ones intact"
    _no_temporary_files(seeded_bank)

    # the error itself: one line, the path, "no space"
    bank = PolicyBank(seeded_bank)
    with pytest.raises(BankWriteError) as e:
        bank.promote(traj.group, traj.activity_type, 1, "operator")
    msg = str(e.value)
    assert "\n" not in msg and "no space left on device" in msg and str(seeded_bank) in msg, msg
    assert isinstance(e.value, OSError)

    # space is back: the next episode stores a new version, under a number never used before
    monkeypatch.undo()
    half = [p for p in (seeded_bank / traj.group.key / traj.activity_type.key).iterdir() if p.name == "v00002"]
    assert half and not (half[0] / MANIFEST_FILE).exists(), "the interrupted version stays, without a manifest"
    _upload(station, traj, 1)
    _trained(station, 1)
    assert station.bank.served(traj.group, traj.activity_type).manifest.version == 3
    assert _served_blob(station, traj).manifest.version == 3


@pytest.fixture
def tiny_tmpfs(tmp_path: Path, seeded_bank: Path) -> Iterator[Path]:
    """A tmpfs under tmp_path with room for the seeded bank and little more (root and a
    working `mount` only); the test fills the rest."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a real full disk needs root and mount(8) to mount a tiny tmpfs")
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    used = sum(-(-p.stat().st_size // 4096) * 4096 for p in seeded_bank.rglob("*") if p.is_file())
    size_kb = (2 * used) // 1024 + 512
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k,mode=0700", "tmpfs", str(mnt)],
                       capture_output=True, text=True, check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip() or r.returncode}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_a_real_full_tmpfs_under_the_bank(seeded_bank: Path, tiny_tmpfs: Path) -> None:
    bank_dir = tiny_tmpfs / "bank"
    shutil.copytree(seeded_bank, bank_dir)
    station, _, traj = _station_with_an_episode(bank_dir)
    before = _every_version_intact(bank_dir)
    served = _served_blob(station, traj)
    # fill what is left, so the next version cannot fit
    filler = tiny_tmpfs / "filler"
    with open(filler, "wb", buffering=0) as f:  # unbuffered: the error comes from write, not close
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError as e:
            assert e.errno == errno.ENOSPC
    _upload(station, traj, 0)
    _trained(station, 0)
    assert station.stats.updates_failed == 1 and station.drops.snapshot().get("episode/failed") == 1
    assert _served_blob(station, traj).onnx == served.onnx
    assert _every_version_intact(bank_dir) == before
    _no_temporary_files(bank_dir)
    with pytest.raises(BankWriteError, match="no space left on device"):
        PolicyBank(bank_dir).record_eval(traj.group, traj.activity_type, 1, 0.5)
    filler.unlink()
    _upload(station, traj, 1)
    _trained(station, 1)
    assert _served_blob(station, traj).manifest.version > 1
