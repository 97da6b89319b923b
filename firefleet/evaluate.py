"""Held-out evaluation of fleets: scenarios, arms, per-episode metrics, confidence intervals.

The held-out set is versioned (`EVAL_SET_VERSION`): fire sizes x hotspot counts x seeds,
all seeds >= HELD_OUT_SEED_BASE, which training never uses (`training_scenario` refuses
them). Every episode starts a fresh fire and the fleet at its staging points and runs
until no cell burns or the time cap. An arm is what flies:

    none              no drones (the fire alone)
    teacher           the scripted teacher (shared/heuristic.py) on every agent
    nearest           the non-learning baseline fleet: nearest-fire greedy with fixed spraying,
                      no phase 1, no policy (firefleet/baseline.py; the paper's firefighter
                      records stand-in). Not called "greedy": that is the suffix below
    bank:DIR[@V]      a policy bank, frozen: its served versions (or every policy at version V)
    ...:greedy        suffix: act on the most probable action instead of sampling
    ...+KEY=VALUE     suffix, repeatable: one phase-1 choice of the in-process world for this
                      arm (`ARM_OVERRIDES`: distributor=lsap|exact|astar|rules,
                      edges=contour|progression, hotspots=threshold|forecast: needs --forecaster), e.g. bank:runs/t/bank+distributor=astar+edges=progression;
                      the arm's name is the whole text. Not for none/nearest (they plan nothing)

Deterministic for a seed: the fire, the fleet and the action sampling are all seeded.
"""

from __future__ import annotations

import csv
import logging
import math
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy import stats as sstats

from edge_agent.policy.store import PolicyStore
from firefleet.baseline import NearestFireController
from firefleet.shift import NO_SHIFT, Shift
from firefleet.world import PolicySource, RunResult, TeacherPolicies, World, WorldConfig, returns_by_policy
from ground_station.phase1.assign import DISTRIBUTORS
from ground_station.phase1.decompose import EDGE_MODES
from ground_station.phase1.planner import HOTSPOT_MODES
from ground_station.phase2.bank import PolicyBank
from shared.activities import ActivityType
from shared.groups import Group
# The size classes, the held-out seed range and the training fire live beside the scenario
# generator (no torch), so the MARL environment (sim.env) builds the same training fires.
from sim.scenario import FIRE_SIZES_FU, HELD_OUT_SEED_BASE, ScenarioConfig, training_scenario

log = logging.getLogger(__name__)

EVAL_SET_VERSION = 1
HOTSPOT_COUNTS = (10, 30)


@dataclass(frozen=True)
class EvalScenario:
    size: str
    hotspots: int
    seed: int

    @property
    def name(self) -> str:
        return f"{self.size}-h{self.hotspots}"

    def config(self, grid_cells: int = 200) -> ScenarioConfig:
        return ScenarioConfig(seed=self.seed, fire_units=FIRE_SIZES_FU[self.size], hotspots=self.hotspots, grid_cells=grid_cells)


def held_out_set(sizes: Sequence[str] = tuple(FIRE_SIZES_FU), hotspots: Sequence[int] = HOTSPOT_COUNTS,
                 seeds: int = 10) -> list[EvalScenario]:
    """The versioned held-out scenarios: every size x hotspot count x `seeds` seeds."""
    for s in sizes:
        if s not in FIRE_SIZES_FU:
            raise ValueError(f"unknown fire size {s!r}; expected one of {list(FIRE_SIZES_FU)}")
    return [EvalScenario(s, h, HELD_OUT_SEED_BASE + i) for s in sizes for h in hotspots for i in range(seeds)]


# -- arms -------------------------------------------------------------------------------------
ARM_OVERRIDES: dict[str, tuple[str, ...]] = {
    "distributor": tuple(sorted(DISTRIBUTORS)),
    "edges": tuple(EDGE_MODES),
    "hotspots": tuple(HOTSPOT_MODES),
}
"""The phase-1 choices an arm may set on its world (`+KEY=VALUE`): WorldConfig field -> allowed
values. One line here makes a new selectable part (e.g. hotspots) an arm override, and the
`ablation` experiment ablates every key listed."""
_OVERRIDE_RE = re.compile(r"\+(" + "|".join(map(re.escape, ARM_OVERRIDES)) + r")=")


def parse_overrides(text: str) -> tuple[tuple[str, str], ...]:
    """"distributor=astar+edges=progression" -> (("distributor", "astar"), ("edges", "progression")), checked."""
    out: dict[str, str] = {}
    for part in text.split("+"):
        key, eq, value = part.partition("=")
        if not eq or key not in ARM_OVERRIDES:
            raise ValueError(f"arm override {part!r}: expected KEY=VALUE with KEY one of {list(ARM_OVERRIDES)}")
        if value not in ARM_OVERRIDES[key]:
            raise ValueError(f"arm override {part!r}: {key} must be one of {list(ARM_OVERRIDES[key])}")
        if key in out:
            raise ValueError(f"arm override {key!r} given twice")
        out[key] = value
    return tuple(sorted(out.items()))


@dataclass(frozen=True)
class Arm:
    name: str
    kind: str
    """"none" | "teacher" | "nearest" | "bank"."""
    bank_dir: str = ""
    version: int | None = None
    greedy: bool = False
    world: tuple[tuple[str, str], ...] = ()
    """WorldConfig overrides (key, value) of this arm, from `+KEY=VALUE` (`ARM_OVERRIDES`)."""

    @classmethod
    def parse(cls, text: str) -> "Arm":
        # The overrides start at the first "+KEY=" with a known KEY, so a bank directory may
        # hold a "+" elsewhere in its name.
        m = _OVERRIDE_RE.search(text)
        head, world = (text[: m.start()], parse_overrides(text[m.start() + 1:])) if m else (text, ())
        spec, greedy = (head[: -len(":greedy")], True) if head.endswith(":greedy") else (head, False)
        if spec in ("none", "teacher", "nearest"):
            if spec == "nearest" and greedy:
                raise ValueError(f"arm {text!r}: the nearest-fire baseline samples nothing; :greedy does not apply")
            if world and spec != "teacher":
                raise ValueError(f"arm {text!r}: {spec} plans nothing in phase 1; +{world[0][0]}=... does not apply")
            return cls(text, spec, greedy=greedy, world=world)
        if spec.startswith("bank:"):
            path, _, ver = spec[len("bank:"):].partition("@")
            if not path:
                raise ValueError(f"arm {text!r}: bank:DIR needs a directory")
            if ver and not ver.isdigit():
                raise ValueError(f"arm {text!r}: version after @ must be an integer")
            return cls(text, "bank", path, int(ver) if ver else None, greedy, world)
        raise ValueError(f"unknown arm {text!r}; expected none, teacher, nearest or bank:DIR[@VERSION], optionally with "
                         ":greedy, then +KEY=VALUE overrides")

    def with_world(self, name: str, **overrides: str) -> "Arm":
        """This arm under another name with these world overrides added (checked like +KEY=VALUE)."""
        merged = dict(self.world) | overrides
        return replace(self, name=name, world=parse_overrides("+".join(f"{k}={v}" for k, v in merged.items())) if merged else ())

    def world_config(self, **base) -> WorldConfig:
        """The WorldConfig this arm flies: `base` fields, then its overrides."""
        return WorldConfig(**(base | dict(self.world)))


def store_from_bank(bank: PolicyBank, version: int | None = None,
                    versions: dict[str, int] | None = None) -> PolicyStore:
    """A policy store holding, per (group, activity), `versions[key]`, else `version`, else the served one."""
    store = PolicyStore()
    for g in Group:
        for a in ActivityType:
            key = f"{g.key}/{a.key}"
            want = (versions or {}).get(key, version)
            entry = bank.served(g, a) if want is None else bank.get(g, a, want)
            if entry is None:
                raise FileNotFoundError(f"bank {bank.root} has no {key}" + (f" v{want}" if want is not None else ""))
            store.install(entry.manifest, entry.onnx, persist=False)
    return store


def policies_for(arm: Arm) -> PolicySource:
    if arm.kind in ("none", "teacher", "nearest"):
        return TeacherPolicies()  # the nearest-fire controller never asks it for a policy
    root = Path(arm.bank_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"arm {arm.name}: no policy bank at {root}")
    return store_from_bank(PolicyBank(root), arm.version)


# -- episodes ---------------------------------------------------------------------------------
@dataclass
class EpisodeMetrics:
    arm: str
    scenario: str
    seed: int
    agents: int
    contained: bool
    containment_s: float
    """First simulated second with no burning cell; the cap when it still burns."""
    burnt_km2: float
    """Area that burned at any time, the initial fire included."""
    growth_km2: float
    """Area that burned beyond the initial fire: what the fleet can change."""
    burning_end_fu: float
    water_l: float
    returns: dict[str, float] = field(default_factory=dict)
    """"group/activity" -> mean over agents of the reward collected on it."""
    wall_s: float = 0.0

    def row(self) -> dict:
        d = asdict(self)
        rets = d.pop("returns")
        d["return/all"] = rets.get("all", float("nan"))
        for g in Group:
            for a in ActivityType:
                d[f"return/{g.key}/{a.key}"] = rets.get(f"{g.key}/{a.key}", float("nan"))
        return d


EpisodeHook = Callable[["Arm", "EvalScenario", World, RunResult], None]
"""Called after each episode is flown, before its trajectories are collected (the report keeps
the time series and the final fire of some episodes this way)."""


def run_episode(arm: Arm, policies: PolicySource, sc: EvalScenario, agents: int, cap_s: float,
                grid_cells: int = 200, shift: Shift = NO_SHIFT, on_episode: EpisodeHook | None = None,
                forecaster_dir: str = "") -> EpisodeMetrics:
    n = 0 if arm.kind == "none" else agents
    cfg = shift.apply(sc.config(grid_cells))
    controller = NearestFireController() if arm.kind == "nearest" else None
    world = World(cfg, policies, arm.world_config(agents=n, greedy=arm.greedy, seed=sc.seed, forecaster_dir=forecaster_dir), controller=controller)
    initial_km2 = float(world.ever_burning.sum()) * world.fire.cell_area_m2 / 1e6
    res = world.run(cap_s, stop_when_contained=True)
    if on_episode is not None:
        on_episode(arm, sc, world, res)
    rets = returns_by_policy(world.end_episode(0))
    return EpisodeMetrics(
        arm=arm.name, scenario=sc.name, seed=sc.seed, agents=n, contained=res.contained_s is not None,
        containment_s=res.contained_s if res.contained_s is not None else cap_s,
        burnt_km2=res.burnt_km2, growth_km2=res.burnt_km2 - initial_km2, burning_end_fu=res.burning_fu,
        water_l=res.water_l, returns=rets, wall_s=res.wall_s,
    )


def evaluate(arms: Sequence[Arm], scenarios: Sequence[EvalScenario], agents: int, cap_s: float,
             progress: Callable[[str, float], None] | None = None, grid_cells: int = 200,
             policies: dict[str, PolicySource] | None = None, shift: Shift = NO_SHIFT,
             on_episode: EpisodeHook | None = None, forecaster_dir: str = "") -> list[EpisodeMetrics]:
    """Every arm on every scenario; `policies` overrides what an arm flies (by arm name);
    `forecaster_dir` is the forecaster release an arm with `+hotspots=forecast` flies."""
    out: list[EpisodeMetrics] = []
    total = len(arms) * len(scenarios)
    for i, arm in enumerate(arms):
        pol = (policies or {}).get(arm.name) or policies_for(arm)
        for j, sc in enumerate(scenarios):
            if progress is not None:
                progress(f"{arm.name} {sc.name} seed {sc.seed}", (i * len(scenarios) + j) / total)
            out.append(run_episode(arm, pol, sc, agents, cap_s, grid_cells, shift, on_episode, forecaster_dir))
    if progress is not None:
        progress("done", 1.0)
    return out


# -- statistics -------------------------------------------------------------------------------
@dataclass(frozen=True)
class MeanCI:
    mean: float
    lo: float
    hi: float
    n: int

    def fmt(self, digits: int = 3) -> str:
        if self.n < 2 or not math.isfinite(self.lo):
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}]"


def mean_ci(x: Iterable[float], level: float = 0.95) -> MeanCI:
    """Mean with a Student-t confidence interval over independent samples (seeds)."""
    a = np.asarray([v for v in x if math.isfinite(v)], dtype=np.float64)
    if a.size == 0:
        return MeanCI(float("nan"), float("nan"), float("nan"), 0)
    m = float(a.mean())
    if a.size < 2:
        return MeanCI(m, float("nan"), float("nan"), int(a.size))
    half = float(sstats.t.ppf(0.5 + level / 2, a.size - 1) * a.std(ddof=1) / math.sqrt(a.size))
    return MeanCI(m, m - half, m + half, int(a.size))


def paired_change(base: dict[tuple[str, int], float], other: dict[tuple[str, int], float]) -> MeanCI:
    """Relative change (other - base) / base in %, per scenario and seed, with a 95 % CI."""
    keys = sorted(set(base) & set(other))
    return mean_ci([100.0 * (other[k] - base[k]) / base[k] for k in keys if base[k] != 0])


METRICS = ("growth_km2", "burnt_km2", "containment_s", "water_l")


def write_csv(rows: Sequence[EpisodeMetrics], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    dicts = [r.row() for r in rows]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(dicts[0]))
        w.writeheader()
        w.writerows(dicts)


def markdown_table(rows: Sequence[EpisodeMetrics], baseline: str | None = None) -> str:
    """Means with 95 % CIs over seeds per arm (all scenarios pooled), plus the paired change
    in growth against `baseline` (same scenario and seed), and per-scenario growth."""
    arms = list(dict.fromkeys(r.arm for r in rows))
    scen = list(dict.fromkeys(r.scenario for r in rows))
    lines = ["| arm | area burnt beyond the initial fire, km² | burnt area, km² | containment, s | contained | water, L | growth vs "
             + (f"`{baseline}`" if baseline else "baseline") + ", % |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    by_arm = {a: [r for r in rows if r.arm == a] for a in arms}
    base = {(r.scenario, r.seed): r.growth_km2 for r in by_arm.get(baseline or "", [])}
    for a in arms:
        rs = by_arm[a]
        ch = paired_change(base, {(r.scenario, r.seed): r.growth_km2 for r in rs}) if base and a != baseline else None
        lines.append(f"| `{a}` | {mean_ci(r.growth_km2 for r in rs).fmt()} | {mean_ci(r.burnt_km2 for r in rs).fmt()} | "
                     f"{mean_ci(r.containment_s for r in rs).fmt(0)} | {sum(r.contained for r in rs)}/{len(rs)} | "
                     f"{mean_ci(r.water_l for r in rs).fmt(0)} | {ch.fmt(1) if ch else '—'} |")
    if len(scen) > 1:
        lines += ["", "Area burnt beyond the initial fire per scenario, km² (mean [95 % CI] over seeds):", "",
                  "| arm | " + " | ".join(scen) + " |", "| --- |" + " --- |" * len(scen)]
        for a in arms:
            cells = [mean_ci(r.growth_km2 for r in by_arm[a] if r.scenario == s).fmt() for s in scen]
            lines.append(f"| `{a}` | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
