"""Handing freed heap memory back to the operating system at a long-running process's quiet points.

Why: glibc's malloc keeps the pages of freed memory mapped for reuse, and returns them only from
the top of the heap. A station, its training process and a swarm host each build large transient
buffers once per episode (3000 agents' trajectory uploads, a job's batches, the PPO minibatches),
free them, and build the next episode's a little differently sized, so resident memory ratchets up
to the largest transient peak seen so far instead of following what is live. In the one-hour soak
at 3000 agents (issue 10 item 7, `docs/benchmarks.md` "Soak") that ratchet was 9-15 % per process
while tracemalloc showed the Python heap flat. `malloc_trim(0)` (glibc >= 2.8 releases free pages
inside the heap as well, with madvise) once per episode brings each process back to its live set.

The station needs one more step (`fix_mmap_threshold`): glibc raises its mmap threshold to the size
of each large block freed (up to 32 MiB), after which an episode's big buffers (a 1.8 MiB report
batch, a 20-30 MiB pickled job for the training process) come from the thread arenas, where live
small blocks pin their pages: the trim cannot return those. With the threshold fixed at 1 MiB
every such buffer is its own mapping, unmapped when freed. Measured (docs/benchmarks.md, "Soak"):
the station's retained memory over a burning hour +9.5-10.8 % with the trim alone, +1.4 % with
both. Not for processes that allocate large arrays at a high rate (a swarm host's fire grid, the
trainer's tensors): mapping and faulting in every one of them costs throughput there.

Elsewhere (musl, macOS, Windows) there is no `malloc_trim`/`mallopt` and both do nothing.
"""

from __future__ import annotations

import ctypes
import functools
import logging

log = logging.getLogger(__name__)


@functools.cache
def _libc() -> ctypes.CDLL | None:
    """The process's C library (loaded once), or None where ctypes cannot open it."""
    try:
        return ctypes.CDLL(None)
    except (OSError, TypeError):
        return None


@functools.cache
def _malloc_trim():
    """The C library's malloc_trim, or None where it has none."""
    trim = getattr(_libc(), "malloc_trim", None)
    if trim is None:
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


_M_MMAP_THRESHOLD = -3
"""glibc's <malloc.h> parameter number."""


def fix_mmap_threshold(nbytes: int) -> bool:
    """Serve every allocation of `nbytes` or more by its own mmap from now on, and stop glibc's
    dynamic raising of that threshold (module docstring); process-wide, so call it once, early,
    in a process that is one service. True if the C library took it."""
    mallopt = getattr(_libc(), "mallopt", None)
    if mallopt is None:
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return mallopt(_M_MMAP_THRESHOLD, int(nbytes)) == 1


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
