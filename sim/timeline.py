"""What a run looked like over time: the simulator's ground truth sampled every report round.

The swarm host (`firefleet demo`) and the in-process world (`firefleet train`, `eval`) both
fill a `Timeline`; `firefleet.report` draws it. Sampling once per report round (15 s of
simulated time) is the loop's own cadence: assignments change only there, and the fire's
totals are a sum over the raster, cheap at that rate.

`no_drone_timeline` is the "against the no-drone run" baseline: the same scenario (same
config, same seed) rebuilt and stepped alone for the same ticks, i.e. exactly the fire that
`firefleet demo --agents 0` would have. The fire alone costs about 1 ms per simulated second
on a 160x160 grid (grid and Rothermel models alike), so every run can afford it.

No plotting here and no torch: this module is imported by the simulator.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from shared.activities import ActivityType
from shared.groups import Group
from shared.messages import TrajectoryBatch
from shared.units import m2_to_fire_units
from sim.scenario import ScenarioConfig, build_scenario

LINES = tuple(f"{g.key}/{a.key}" for g in Group for a in ActivityType)
"""Every (group, activity) policy line, as "group/activity"."""


@dataclass
class Timeline:
    """Per-report-round samples of one run, plus per-iteration (episode) returns."""

    t_s: list[float] = field(default_factory=list)
    """Simulated seconds since the run began."""
    burning_fu: list[float] = field(default_factory=list)
    """Burning area, fire units (1 unit = 1 km²)."""
    intensity: list[float] = field(default_factory=list)
    """Total fire intensity: the sum over cells of the normalised (0..1) intensity."""
    water_l: list[float] = field(default_factory=list)
    """Litres sprayed since the run began (cumulative)."""
    assignment_changes: list[int] = field(default_factory=list)
    """Agents whose activity differs from the previous sample (the first sample: assigned agents)."""
    versions: list[dict[str, int]] = field(default_factory=list)
    """Policy version the agents fly, per "group/activity", at each sample."""
    iteration_end_s: list[float] = field(default_factory=list)
    """Simulated second at which each iteration (episode) ended."""
    returns: list[dict[str, float]] = field(default_factory=list)
    """Per iteration: `returns_by_policy` of that episode's trajectories."""
    _last_activity: list[str | None] | None = field(default=None, repr=False)

    def sample(self, t_s: float, fire, water_l: float, activity_ids: Sequence[str | None] = (),
               versions: dict[str, int] | None = None) -> None:
        """One sample; `activity_ids` is the per-agent activity id (None: unassigned) now."""
        self.t_s.append(float(t_s))
        self.burning_fu.append(m2_to_fire_units(fire.burning_area_m2()))
        self.intensity.append(fire.total_intensity())
        self.water_l.append(float(water_l))
        ids = list(activity_ids)
        prev = self._last_activity
        if prev is None or len(prev) != len(ids):
            self.assignment_changes.append(sum(a is not None for a in ids))
        else:
            self.assignment_changes.append(sum(a != b for a, b in zip(ids, prev)))
        self._last_activity = ids
        self.versions.append(dict(versions or {}))

    def end_iteration(self, t_s: float, returns: dict[str, float]) -> None:
        self.iteration_end_s.append(float(t_s))
        self.returns.append(dict(returns))

    def __len__(self) -> int:
        return len(self.t_s)

    def window(self, start_s: float, end_s: float) -> "Timeline":
        """The samples within [start_s, end_s], times shifted to start at 0 (water re-based too)."""
        keep = [i for i, t in enumerate(self.t_s) if start_s - 1e-9 <= t <= end_s + 1e-9]
        w0 = self.water_l[keep[0]] if keep else 0.0
        out = Timeline(t_s=[self.t_s[i] - start_s for i in keep], burning_fu=[self.burning_fu[i] for i in keep],
                       intensity=[self.intensity[i] for i in keep], water_l=[self.water_l[i] - w0 for i in keep],
                       assignment_changes=[self.assignment_changes[i] for i in keep],
                       versions=[self.versions[i] for i in keep])
        for t, r in zip(self.iteration_end_s, self.returns):
            if start_s < t <= end_s + 1e-9:
                out.end_iteration(t - start_s, r)
        return out

    def as_dict(self) -> dict:
        d = asdict(self)
        d.pop("_last_activity")
        return d


@dataclass(frozen=True)
class FireSnapshot:
    """A copy of the fire raster and the drones at one moment, for the report's map."""

    t_s: float
    cell_m: float
    origin_en_m: tuple[float, float]
    intensity: np.ndarray
    burnt: np.ndarray
    burnable: np.ndarray
    fuel_fraction: np.ndarray
    drones_en_m: np.ndarray
    """(N, 2) east/north positions, m."""

    @classmethod
    def of(cls, fire, t_s: float, drones_en_m: np.ndarray | None = None) -> "FireSnapshot":
        return cls(t_s=float(t_s), cell_m=float(fire.cell_m),
                   origin_en_m=(float(fire.origin_en_m[0]), float(fire.origin_en_m[1])),
                   intensity=np.array(fire.intensity, dtype=np.float32),
                   burnt=np.array(fire.burnt, dtype=bool), burnable=np.array(fire.burnable, dtype=bool),
                   fuel_fraction=np.array(fire.fuel_fraction, dtype=np.float32),
                   drones_en_m=np.zeros((0, 2)) if drones_en_m is None else np.array(drones_en_m, dtype=np.float64))


def no_drone_timeline(cfg: ScenarioConfig, sample_at_s: Sequence[float], fire_dt_s: float = 1.0) -> Timeline:
    """The same scenario's fire with no drones, sampled at the given simulated seconds (a run's
    own `t_s`, so both curves share their x values). Rebuilt from `cfg`, so it is the fire of
    a run with no agents, tick for tick."""
    return step_alone(build_scenario(cfg).fire, sample_at_s, fire_dt_s)


def step_alone(fire, sample_at_s: Sequence[float], fire_dt_s: float = 1.0) -> Timeline:
    """Step `fire` from its current state (time 0) and sample it, before the tick of each
    requested time, as the hosts do (a sample at k·dt sees k steps)."""
    ticks = sorted({int(round(t / fire_dt_s)) for t in sample_at_s})
    tl = Timeline()
    k = 0
    for want in ticks:
        while k < want:
            fire.step(fire_dt_s)
            k += 1
        tl.sample(k * fire_dt_s, fire, 0.0)
    return tl


def returns_by_policy(batches: Iterable[TrajectoryBatch]) -> dict[str, float]:
    """"group/activity" -> mean over agents of the reward an agent collected on it this episode;
    "all" -> mean over agents that acted of everything they collected."""
    from shared.codec import unpack_array

    per_agent: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for b in batches:
        if not b.actions.shape or b.actions.shape[0] == 0:
            continue
        key = f"{b.group.key}/{b.activity_type.key}"
        per_agent[key][b.agent_id] += float(unpack_array(b.rewards, "float32", 1).sum())
    out = {k: float(np.mean(list(v.values()))) for k, v in sorted(per_agent.items())}
    totals: dict[str, float] = defaultdict(float)
    for v in per_agent.values():
        for agent, r in v.items():
            totals[agent] += r
    if totals:
        out["all"] = float(np.mean(list(totals.values())))
    return out


def versions_of(store) -> dict[str, int]:
    """The version a policy source flies on every line (the teacher: 0)."""
    return {f"{g.key}/{a.key}": int(store.version(g, a)) for g in Group for a in ActivityType}

