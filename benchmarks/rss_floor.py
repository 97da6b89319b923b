"""The soaks' leak figure: how the floor of resident memory moves from one episode to the next.

Why the floor: a process builds memory up while an episode flies or trains and gives it back at
the episode's end (`shared.heap`), so its resident size is a sawtooth whose peaks follow the
workload (a bigger fire, a longer update). What a leak moves is the floor, the lowest resident
size within each interval between successive episode ends; it is what a garbage-collected runtime
calls the live heap after a full collection.
"""

from __future__ import annotations


def floors(samples: list[tuple[float, float]], marks: list[float]) -> list[float]:
    """Per interval [marks[i], marks[i+1]) (and the last mark onwards), the lowest resident MiB of
    `samples` ((time, MiB) pairs) in it; intervals without a sample are left out."""
    edges = sorted(marks) + [float("inf")]
    out = []
    for lo, hi in zip(edges, edges[1:]):
        inside = [mb for t, mb in samples if lo <= t < hi]
        if inside:
            out.append(min(inside))
    return out


def floor_growth_pct(samples: list[tuple[float, float]], marks: list[float]) -> float | None:
    """Growth in % from the first interval's floor to the last one's (None: fewer than two)."""
    f = floors(samples, marks)
    if len(f) < 2:
        return None
    return round(100 * (f[-1] - f[0]) / f[0], 2)
