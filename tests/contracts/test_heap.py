"""shared.heap: freed heap pages go back to the OS where the C library can (glibc)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from shared import heap


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS in /proc/self/status")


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
