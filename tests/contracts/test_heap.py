"""shared.heap: freed heap pages go back to the OS where the C library can (glibc)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from shared import heap


def _rss_mib() -> float:
    sizes = heap.resident_mib()
    assert sizes is not None, "no VmRSS in /proc/self/status"
    return sizes[0]


@pytest.mark.skipif(not sys.platform.startswith("linux") or heap._malloc_trim() is None,
                    reason="malloc_trim is glibc's (Linux); elsewhere release_free_heap does nothing")
def test_freed_blocks_inside_the_heap_are_returned() -> None:
    # 100 kB blocks sit below glibc's mmap threshold, so they come from the heap; keeping every
    # tenth pins the heap's top, so free() alone cannot shrink it: the pages stay resident.
    blocks = [b"\x01" * 100_000 for _ in range(1500)]
    kept = blocks[9::10]
    del blocks
    before = _rss_mib()
    assert heap.release_free_heap()
    after = _rss_mib()
    freed_mib = 1350 * 100_000 / 2**20
    assert before - after > 0.5 * freed_mib, f"RSS {before:.0f} -> {after:.0f} MiB; {freed_mib:.0f} MiB were freed"
    assert all(b[0] == 1 and len(b) == 100_000 for b in kept)  # what is live is untouched


def test_without_malloc_trim_it_does_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(heap, "_malloc_trim", lambda: None)
    assert heap.release_free_heap() is False


_MMAP_SCRIPT = r"""
import sys
from shared.heap import fix_mmap_threshold, resident_mib

big = bytearray(24 << 20)  # freeing a mapped 24 MiB block makes glibc raise its mmap threshold to it
del big
if sys.argv[1] == "fixed":
    assert fix_mmap_threshold(1 << 20)
blocks, pins = [], []
for _ in range(40):
    b = bytearray(2 << 20)
    b[::4096] = b"\x01" * len(b[::4096])  # resident
    blocks.append(b)
    pins.append(bytearray(64 << 10))  # a small live block after each: the heap's top stays pinned
before = resident_mib()[1]
del blocks, b
print(before - resident_mib()[1])
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or heap._malloc_trim() is None,
                    reason="mallopt's M_MMAP_THRESHOLD is glibc's")
def test_with_the_mmap_threshold_fixed_freed_large_blocks_leave_at_once() -> None:
    """Each in a fresh interpreter (the setting is process-wide): 80 MiB of 2 MiB blocks freed
    between live small ones. With glibc's raised threshold they stay resident until a trim; with
    the threshold fixed at 1 MiB each was its own mapping and goes back on free."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    freed = {}
    for mode in ("dynamic", "fixed"):
        p = subprocess.run([sys.executable, "-c", _MMAP_SCRIPT, mode], cwd=root, capture_output=True, text=True,
                           timeout=60, env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"})
        assert p.returncode == 0, p.stderr
        freed[mode] = float(p.stdout.strip())
    assert freed["fixed"] > 0.8 * 80, freed
    assert freed["dynamic"] < 0.5 * 80, freed  # the premise: without it the pages stay
