"""`report.html` of a demo, train or eval run: which charts each one gets, in which order.

Section titles are stable (tests and readers look for them): SECTION_* below.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from firefleet.report import plots
from firefleet.report.firemap import fire_map, format_sim_time
from firefleet.report.html import HtmlReport, RunInfo
from sim.timeline import FireSnapshot, Timeline

SECTION_SUMMARY = "Summary"
SECTION_FIRE = "Fire area and intensity over time"
SECTION_WATER = "Water used"
SECTION_RETURNS = "Returns per (group, activity)"
SECTION_VERSIONS = "Policy versions over time"
SECTION_ASSIGNMENTS = "Assignment changes"
SECTION_MAP = "Fire map"
SECTION_CURVE = "Learning curve"
SECTION_ARMS = "Metrics per arm"


def _ci(lo: float, hi: float) -> str:
    return f"[{lo:.4g}, {hi:.4g}]" if math.isfinite(lo) and math.isfinite(hi) else "— (one seed)"


def _change_pct(with_: float, without: float) -> float:
    return 100.0 * (with_ - without) / without if without else math.nan


def _episode_sections(rep: HtmlReport, tl: Timeline, baseline: Timeline | None, snap: FireSnapshot | None,
                      returns: Sequence[dict[str, float]] | None = None, returns_x: Sequence[int] | None = None,
                      what: str = "the run") -> None:
    """The time-series sections shared by the demo and the train report's last episode."""
    rep.section(SECTION_FIRE)
    rep.figure(plots.fire_over_time(tl, baseline),
               f"Burning area and total intensity of {what} at every 15 s report round; dashed: the same scenario "
               "(config and seed) stepped with no drones for the same ticks, as `--agents 0` would run it.")
    rep.section(SECTION_WATER)
    rep.figure(plots.water_over_time(tl), f"Litres sprayed by the fleet since the start of {what}.")
    rep.section(SECTION_RETURNS)
    rep.figure(plots.returns_per_line(returns if returns is not None else tl.returns, x=returns_x),
               "Mean over agents of the reward each collected on a (group, activity) line in an iteration, from the "
               "trajectories the agents uploaded; 'all' sums every line per agent.")
    rep.section(SECTION_VERSIONS)
    rep.figure(plots.versions_over_time(tl), "The version of each (group, activity) policy the agents hold, per report round.")
    rep.section(SECTION_ASSIGNMENTS)
    rep.figure(plots.assignment_changes(tl), "Agents whose activity differs from the previous report round (phase 1 re-planning).")
    rep.section(SECTION_MAP)
    if snap is not None:
        rep.figure(fire_map(snap, title=f"fire at the end of {what}"),
                   f"The fire at t = {format_sim_time(snap.t_s)} (simulated) with the drones' positions.")
    else:
        rep.paragraph("no fire map (nothing was flown)")


def demo_report(path: Path, info: RunInfo, summary: dict, tl: Timeline, baseline: Timeline | None,
                snap: FireSnapshot | None) -> Path:
    rep = HtmlReport(f"Firefleet demo: {summary['agents']} agents, {summary['iterations']} iterations", info)
    rep.section(SECTION_SUMMARY)
    end_none = baseline.burning_fu[-1] if baseline is not None and len(baseline) else math.nan
    rows: list[list] = [
        ["agents", summary["agents"]], ["iterations", summary["iterations"]],
        ["simulated time", format_sim_time(summary["sim_seconds"])],
        ["burning area at the start, km²", summary["fire_area_initial"]],
        ["burning area at the end, km²", tl.burning_fu[-1] if len(tl) else math.nan],
        ["burning area at the end without drones, km²", end_none],
        ["change against no drones, %", _change_pct(tl.burning_fu[-1], end_none) if len(tl) else math.nan],
        ["water used, L", summary["water_used_l"]],
        ["assignments sent (violations)", f"{summary['assignments']} ({summary['assignment_violations']})"],
        ["messages dropped", summary["messages_dropped"]],
        ["policy versions (station)", ", ".join(f"{k} v{v}" for k, v in sorted(summary["policy_versions"].items())) or "—"],
        ["agents on the latest policy", summary["agents_on_latest_policy"]],
        ["policy updates", len(summary.get("updates", []))],
    ]
    rep.table(["quantity", "value"], rows)
    _episode_sections(rep, tl, baseline, snap)
    return rep.write(path)


@dataclass
class TrainHistory:
    """What `firefleet train` keeps for its report, one entry per iteration."""

    returns: list[dict[str, float]] = field(default_factory=list)
    newest: list[dict[str, int]] = field(default_factory=list)
    served: list[dict[str, int]] = field(default_factory=list)
    last: Timeline | None = None
    last_baseline: Timeline | None = None
    last_map: FireSnapshot | None = None


def train_report(path: Path, info: RunInfo, curve: list[dict], curve_png: Path | None, updates: list[dict],
                 hist: TrainHistory) -> Path:
    rep = HtmlReport(f"Firefleet training: {len(hist.returns)} iterations", info)
    rep.section(SECTION_CURVE)
    if curve_png is not None and curve_png.is_file():
        rep.figure(curve_png.read_bytes(), "Validation growth (mean, 95 % CI over seeds) and the paired change against "
                                           "the first validation (OUT/curve.png, from OUT/curve.csv).")
    if curve:
        rep.table(["iteration", "growth, km²", "95 % CI", "change vs first, %", "water, L", "fleet return"],
                  [[c["iteration"], c["growth_km2"], _ci(c["growth_lo"], c["growth_hi"]), c["change_pct"],
                    c["water_l"], c["fleet_return"]] for c in curve])
    else:
        rep.paragraph("no validation (eval_every = 0)")
    rep.paragraph(f"{len(updates)} policy updates (OUT/updates.csv).")
    rep.section("Returns per (group, activity) over training")
    rep.figure(plots.returns_per_line(hist.returns, xlabel="training iteration"),
               "Mean return per agent on each line in each training iteration (training fires, sampled actions).")
    rep.section("Policy versions over training")
    rep.figure(plots.versions_over_iterations(list(range(1, len(hist.newest) + 1)), hist.newest, hist.served),
               "The newest version per line after each iteration, and the version the bank served then.")
    if hist.last is not None:
        rep.paragraph(f"The sections below are the last training iteration ({len(hist.returns)}).")
        _episode_sections(rep, hist.last, hist.last_baseline, hist.last_map, returns=hist.returns[-1:],
                          returns_x=[len(hist.returns)], what="the last training iteration")
    return rep.write(path)


def eval_report(path: Path, info: RunInfo, rows: Sequence, table_md: str, timelines: dict[str, Timeline],
                maps: dict[str, FireSnapshot], first_scenario: str) -> Path:
    from firefleet.evaluate import mean_ci

    arms = list(dict.fromkeys(r.arm for r in rows))
    rep = HtmlReport(f"Firefleet evaluation: {len(arms)} arms, {len(rows)} episodes", info)
    rep.section(SECTION_ARMS)
    rep.markdown_table(table_md)
    by_arm = {a: [r for r in rows if r.arm == a] for a in arms}
    metric = lambda name: [mean_ci(getattr(r, name) for r in by_arm[a]) for a in arms]  # noqa: E731
    rep.figure(plots.arm_bars(arms, [("area burnt beyond the initial fire", "growth, km²", metric("growth_km2")),
                                     ("containment time", "containment, s", metric("containment_s")),
                                     ("water used", "water, L", metric("water_l"))]),
               "Means over every scenario and seed of OUT/eval.csv; error bars: 95 % CI over seeds.")
    rep.section(SECTION_RETURNS)
    flying = [a for a in arms if a != "none"]  # the no-drone arm has no agents, so no returns
    rep.figure(plots.returns_per_line([_mean_returns(by_arm[a]) for a in flying] or [{}], x=flying or None, xlabel="arm"),
               "Mean return per agent on each line, averaged over every episode of the arm.")
    if timelines:
        rep.section(SECTION_FIRE)
        rep.figure(plots.fire_area_per_arm(timelines, first_scenario),
                   f"Every arm on the first held-out episode ({first_scenario}); 'none' is the no-drone run.")
        for arm, tl in timelines.items():
            if arm == "none":
                continue
            rep.subheading(f"{arm}: policy versions and assignment changes")
            rep.figure(plots.versions_over_time(tl), f"{arm} on {first_scenario}.")
            rep.figure(plots.assignment_changes(tl), f"{arm} on {first_scenario}.")
    if maps:
        rep.section(SECTION_MAP)
        for arm, snap in maps.items():
            rep.figure(fire_map(snap, title=f"{arm}, {first_scenario}"), f"The fire at the end of {arm}'s first episode.")
    return rep.write(path)


def _mean_returns(rows: Sequence) -> dict[str, float]:
    keys = {k for r in rows for k in r.returns}
    out = {}
    for k in keys:
        vals = [r.returns[k] for r in rows if k in r.returns and math.isfinite(r.returns[k])]
        if vals:
            out[k] = sum(vals) / len(vals)
    return out
