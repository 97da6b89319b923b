"""Handing freed heap memory back to the operating system at a long-running process's quiet points.

Why: glibc's malloc keeps the pages of freed memory mapped for reuse, and returns them only from
the top of the heap. A station, its training process and a swarm host each build large transient
buffers once per episode (3000 agents' trajectory uploads, a job's batches, the PPO minibatches),
free them, and build the next episode's a little differently sized, so resident memory ratchets up
to the largest transient peak seen so far instead of following what is live. In the one-hour soak
at 3000 agents (issue 10 item 7, `docs/benchmarks.md` "Soak") that ratchet was 9-15 % per process
while tracemalloc showed the Python heap flat. `malloc_trim(0)` (glibc >= 2.8 releases free pages
inside the heap as well, with madvise) once per episode brings each process back to its live set.

Elsewhere (musl, macOS, Windows) there is no `malloc_trim` and `release_free_heap` does nothing.
"""

from __future__ import annotations

import ctypes
import functools
import logging

log = logging.getLogger(__name__)


@functools.cache
def _malloc_trim():
    """The C library's malloc_trim, or None where it has none (loaded once per process)."""
    try:
        libc = ctypes.CDLL(None)
        trim = libc.malloc_trim
    except (OSError, AttributeError, TypeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


def resident_mib() -> tuple[float, float] | None:
    """(VmRSS, RssAnon) of this process in MiB from /proc/self/status: all resident pages, and
    the anonymous ones (heap, arenas, stacks: what a leak grows, without the shared libraries'
    code); None where there is no /proc."""
    sizes: dict[str, float] = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in ("VmRSS", "RssAnon"):
                    sizes[key] = int(value.split()[0]) / 1024.0
    except (OSError, ValueError):
        return None
    return (sizes["VmRSS"], sizes["RssAnon"]) if len(sizes) == 2 else None


RELEASED_LOG = "%s: free heap released; resident %.1f MiB (anonymous %.1f MiB)"
"""The INFO line `release_free_heap(who)` logs: the process's retained memory at its quiet point,
once per episode (the soak benchmarks read it from the logs)."""


def release_free_heap(who: str | None = None) -> bool:
    """Return the heap's free pages to the OS; True if the C library released any. Thread-safe
    (glibc locks each arena); costs milliseconds on a heap of hundreds of MiB, so call it once
    per episode, not per message. With `who`, logs what stays resident (`RELEASED_LOG`)."""
    trim = _malloc_trim()
    released = bool(trim(0)) if trim is not None else False
    if who is not None:
        sizes = resident_mib()
        if sizes is not None:
            log.info(RELEASED_LOG, who, *sizes)
    return released
