"""The report's charts, as matplotlib `Figure`s (no pyplot: no global state, so a report can
be drawn from any thread and never opens a window).

Every chart has axis labels with units and a legend; a policy line ("group/activity") keeps
one colour (its group) and one dash (its activity) in every chart of a report.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from matplotlib.figure import Figure

from sim.timeline import LINES, Timeline

_GROUP_COLOURS = {"small": "tab:blue", "medium": "tab:orange", "large": "tab:green"}
_ACTIVITY_DASH = {"edge": "-", "hotspot": "--"}
DPI = 100


def new_figure(width_in: float = 11.0, height_in: float = 3.4, ncols: int = 1) -> tuple[Figure, list]:
    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    axes = fig.subplots(1, ncols)
    return fig, list(axes) if ncols > 1 else [axes]


def line_style(key: str) -> dict:
    g, _, a = key.partition("/")
    if key == "all":
        return {"color": "black", "linestyle": ":", "linewidth": 2.0}
    return {"color": _GROUP_COLOURS.get(g, "grey"), "linestyle": _ACTIVITY_DASH.get(a, "-.")}


def _integer_y(ax, values: Sequence[float]) -> None:
    """Whole-number ticks with half a version of room, also when every line is on one version."""
    from matplotlib.ticker import MaxNLocator

    vals = [v for v in values if math.isfinite(v)]
    if vals:
        ax.set_ylim(min(vals) - 0.5, max(vals) + 0.5)
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))


def _minutes(ts: Sequence[float]) -> list[float]:
    return [t / 60.0 for t in ts]


def _iteration_marks(ax, tl: Timeline) -> None:
    """Dotted verticals where an iteration (episode) ended and the station trained, except the last."""
    for i, t in enumerate(tl.iteration_end_s[:-1]):
        ax.axvline(t / 60.0, color="grey", linestyle=":", linewidth=0.9,
                   label="iteration end (station trains)" if i == 0 else None)


def fire_over_time(tl: Timeline, baseline: Timeline | None, baseline_label: str = "no drones (same scenario and seed)") -> Figure:
    """Burning area and total intensity over simulated time, with drones and without."""
    fig, (ax, bx) = new_figure(ncols=2)
    t = _minutes(tl.t_s)
    ax.plot(t, tl.burning_fu, color="tab:red", label="with drones")
    bx.plot(t, tl.intensity, color="tab:red", label="with drones")
    if baseline is not None and len(baseline):
        tb = _minutes(baseline.t_s)
        ax.plot(tb, baseline.burning_fu, color="black", linestyle="--", label=baseline_label)
        bx.plot(tb, baseline.intensity, color="black", linestyle="--", label=baseline_label)
    for a in (ax, bx):
        _iteration_marks(a, tl)
        a.set_xlabel("simulated time, min")
        a.grid(alpha=0.3)
        a.legend(fontsize=8, loc="best")
        a.set_ylim(bottom=0)
    ax.set_ylabel("burning area, km² (fire units)")
    ax.set_title("fire area", fontsize=10)
    bx.set_ylabel("total intensity, Σ cells (0..1 each)")
    bx.set_title("fire intensity", fontsize=10)
    return fig


def water_over_time(tl: Timeline) -> Figure:
    fig, (ax,) = new_figure(height_in=3.0)
    ax.plot(_minutes(tl.t_s), tl.water_l, color="tab:blue", label="water sprayed (cumulative)")
    _iteration_marks(ax, tl)
    ax.set_xlabel("simulated time, min")
    ax.set_ylabel("water used, L")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"water used: {tl.water_l[-1] if tl.water_l else 0:.0f} L in total", fontsize=10)
    return fig


def returns_per_line(returns: Sequence[dict[str, float]], x: Sequence[int | str] | None = None,
                     xlabel: str = "iteration (episode)") -> Figure:
    """Mean return per agent on each (group, activity), one value per iteration. A few
    iterations are grouped bars (a line through one or two points says little); more, lines."""
    keys = [k for k in (*LINES, "all") if any(k in r for r in returns)]
    x = list(x) if x is not None else list(range(1, len(returns) + 1))
    fig, (ax,) = new_figure(height_in=3.4)
    if not keys:
        ax.text(0.5, 0.5, "no trajectories (no agent acted)", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        return fig
    if len(returns) <= 4:
        width = 0.8 / max(1, len(returns))
        for j, (it, r) in enumerate(zip(x, returns)):
            vals = [r.get(k, math.nan) for k in keys]
            pos = [i - 0.4 + width * (j + 0.5) for i in range(len(keys))]
            label = it if isinstance(it, str) else f"iteration {it}"
            ax.bar(pos, vals, width=width * 0.95, label=label, alpha=0.85)
        ax.set_xticks(range(len(keys)), keys, fontsize=8)
        ax.set_xlabel("policy line (group/activity); all = per agent over every line")
        ax.axhline(0.0, color="grey", linewidth=0.8)
    else:
        for k in keys:
            ax.plot(x, [r.get(k, math.nan) for r in returns], marker="." if len(x) < 40 else None, label=k, **line_style(k))
        ax.set_xlabel(xlabel)
        if all(isinstance(v, int) for v in x):
            ax.xaxis.get_major_locator().set_params(integer=True)
    ax.set_ylabel("return per agent (sum of rewards)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside: bars and lines fill the axes
    ax.set_title("returns per (group, activity)", fontsize=10)
    return fig


def versions_over_time(tl: Timeline) -> Figure:
    """The policy version the agents fly on each line, at each report round."""
    fig, (ax,) = new_figure(height_in=3.0)
    keys = [k for k in LINES if any(k in v for v in tl.versions)]
    t = _minutes(tl.t_s)
    if not keys:
        ax.text(0.5, 0.5, "no policies (no agents)", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        return fig
    for n, k in enumerate(keys):
        # a small vertical offset per line so that equal versions stay visible side by side
        ax.step(t, [v.get(k, math.nan) + 0.04 * (n - len(keys) / 2) for v in tl.versions], where="post", label=k,
                **line_style(k))
    _iteration_marks(ax, tl)
    ax.set_xlabel("simulated time, min")
    ax.set_ylabel("policy version flown")
    _integer_y(ax, [float(x) for v in tl.versions for x in v.values()])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside: the lines fill the top
    ax.set_title("policy versions over time (lines offset slightly to stay apart)", fontsize=10)
    return fig


def versions_over_iterations(iterations: Sequence[int], versions: Sequence[dict[str, int]],
                             served: Sequence[dict[str, int]] | None = None) -> Figure:
    """Per line: the newest version after each iteration (line) and the one the bank served (crosses)."""
    fig, (ax,) = new_figure(height_in=3.0)
    keys = [k for k in LINES if any(k in v for v in versions)]
    for n, k in enumerate(keys):
        off = 0.04 * (n - len(keys) / 2)
        ax.plot(iterations, [v.get(k, math.nan) + off for v in versions], marker="o", markersize=3,
                drawstyle="steps-post", label=k, **line_style(k))
        if served is not None:
            ax.plot(iterations, [v.get(k, math.nan) + off for v in served], marker="x", markersize=5, linestyle="none",
                    color=line_style(k)["color"])
    if served is not None:
        ax.plot([], [], marker="x", linestyle="none", color="black", label="served by the bank")
    ax.set_xlabel("training iteration")
    ax.set_ylabel("policy version")
    ax.xaxis.get_major_locator().set_params(integer=True)
    _integer_y(ax, [float(x) for v in [*versions, *(served or [])] for x in v.values()])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("policy versions over training (newest after each iteration; crosses: served)", fontsize=10)
    return fig


def assignment_changes(tl: Timeline) -> Figure:
    fig, (ax,) = new_figure(height_in=3.0)
    t = _minutes(tl.t_s)
    width = (t[1] - t[0]) * 0.8 if len(t) > 1 else 0.2
    ax.bar(t, tl.assignment_changes, width=width, color="tab:purple", label="agents whose activity changed")
    _iteration_marks(ax, tl)
    ax.set_xlabel("simulated time, min (one bar per report round)")
    ax.set_ylabel("agents reassigned")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(f"assignment changes: {sum(tl.assignment_changes)} in total "
                 "(the first round counts every agent assigned)", fontsize=10)
    return fig


def arm_bars(arms: Sequence[str], metrics: Sequence[tuple[str, str, Sequence]]) -> Figure:
    """One panel per metric: mean per arm with its 95 % CI over seeds as an error bar.
    `metrics`: (title, y label, [MeanCI per arm])."""
    fig, axes = new_figure(height_in=3.6, ncols=len(metrics))
    for ax, (title, ylabel, cis) in zip(axes, metrics):
        means = [c.mean for c in cis]
        err = [[max(0.0, c.mean - c.lo) if math.isfinite(c.lo) else 0.0 for c in cis],
               [max(0.0, c.hi - c.mean) if math.isfinite(c.hi) else 0.0 for c in cis]]
        ax.bar(range(len(arms)), means, yerr=err, capsize=4, color=[f"C{i}" for i in range(len(arms))],
               label="mean over seeds; whisker: 95 % CI")
        ax.set_xticks(range(len(arms)), arms, rotation=20, ha="right", fontsize=8)
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3, axis="y")
        # headroom above the tallest whisker, so the legend sits clear of the bars
        tops = [m + e for m, e in zip(means, err[1]) if math.isfinite(m)]
        lows = [min(0.0, m - e) for m, e in zip(means, err[0]) if math.isfinite(m)]
        if tops:
            top = max(max(tops), 0.0)
            bottom = min(lows)
            ax.set_ylim(bottom, top + 0.35 * (top - bottom or 1.0))
        ax.legend(fontsize=7, loc="upper center")
    return fig


def fire_area_per_arm(timelines: dict[str, Timeline], title: str) -> Figure:
    fig, (ax, bx) = new_figure(ncols=2)
    for i, (arm, tl) in enumerate(timelines.items()):
        style = {"color": "black", "linestyle": "--"} if arm == "none" else {"color": f"C{i}"}
        ax.plot(_minutes(tl.t_s), tl.burning_fu, label=arm + (" (no drones)" if arm == "none" else ""), **style)
        bx.plot(_minutes(tl.t_s), tl.water_l, label=arm, **style)
    ax.set_ylabel("burning area, km² (fire units)")
    bx.set_ylabel("water used, L")
    for a in (ax, bx):
        a.set_xlabel("simulated time, min")
        a.set_ylim(bottom=0)
        a.grid(alpha=0.3)
        a.legend(fontsize=8, loc="best")
    ax.set_title(f"fire area, {title}", fontsize=10)
    bx.set_title(f"water used, {title}", fontsize=10)
    return fig
