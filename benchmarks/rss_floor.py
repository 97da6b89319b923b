"""The soaks' leak figure: how the floor of resident memory moves from one episode to the next.

Why the floor: a process builds memory up while an episode flies or trains and gives it back at
the episode's end (`shared.heap`), so its resident size is a sawtooth whose peaks follow the
workload (a bigger fire, a longer update). What a leak moves is the floor, the lowest resident
size within each interval between successive episode ends; it is what a garbage-collected runtime
calls the live heap after a full collection.
"""

from __future__ import annotations

import re

from shared.heap import RELEASED_LOG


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


_RELEASED = re.compile(re.escape(RELEASED_LOG).replace(re.escape("%s"), r"(?P<who>[^:]+)")
                       .replace(re.escape("%.1f"), r"([0-9.]+)", 1).replace(re.escape("%.1f"), r"([0-9.]+)", 1))


def at_release(log_text: str) -> dict[str, dict]:
    """Per process in a log (`who` of `shared.heap.release_free_heap`): the resident and the
    anonymous MiB it logged right after each episode's release, and the growth in % from the
    first to the last. A floor without sampling noise: each process measures itself at the
    same point of every episode (the sampled floors miss a trough that lasts < 0.5 s)."""
    series: dict[str, list[tuple[float, float]]] = {}
    for m in _RELEASED.finditer(log_text):
        series.setdefault(m.group("who").strip(), []).append((float(m.group(2)), float(m.group(3))))
    out = {}
    for who, xs in series.items():
        rss, anon = [x[0] for x in xs], [x[1] for x in xs]
        out[who] = {"rss_mb": rss, "anon_mb": anon,
                    "growth_pct": round(100 * (rss[-1] - rss[0]) / rss[0], 2) if len(xs) > 1 else None,
                    "anon_growth_pct": round(100 * (anon[-1] - anon[0]) / anon[0], 2) if len(xs) > 1 else None}
    return out
