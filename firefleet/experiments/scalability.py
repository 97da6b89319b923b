"""Scalability (the paper's Figure 8, appendix A.3.6): every agent is given a hotspot of its
own and the fleet fights for a fixed number of steps; the total area fought (put out) is
measured for a ladder of fleet sizes, and a line is fitted (slope, R²).

The scenario (`hotspot_tiles`): N square tiles of bare uniform fuel, one round hotspot at the
centre of each (intensity 0.9 on full fuel, like the catalogue's hotspot disks), agent i staged
at a corner of tile i; wind as the catalogue's (3 m/s). The two-phase fleet flies it through
`firefleet.world.World` exactly as in evaluation: phase 1 (fusion, decomposition, the
distributor) plans every report round, the bank's policies act. A step is one fire tick
(1 simulated second), so 2 000 steps are 2 000 s.

"Area fought" = the area of cells that burned at some time and, at the end, neither burn nor
burnt out: in this fire model only water puts a cell out (docs/fire-model.md), so it is the
area the fleet extinguished. The paper's fire unit has no stated size; ours is 1 km², so one
literal fire unit per agent is a 1 km² fire for a drone that carries 10-100 L (40 L put out
one 30 m cell): `--fu-per-agent` (default 0.01, a hotspot disk of about 11 cells) sets it, and
the section says which was flown.

Fleets are a registry (`FLEETS`): the two-phase fleet here; the MARL baselines (issue 11 item 5,
BenchMARL on sim.env) register theirs with the largest fleet they run at, and the table stops
each at that size with the reason it gives.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firefleet.experiments.output import Section, machine_line, write_rows
from shared.groups import Group
from shared.units import FIRE_UNIT_M2
from sim.fire.model import FireModel, FireState
from sim.scenario import HELD_OUT_SEED_BASE, Scenario, ScenarioConfig

NAME = "scalability"
FULL_LADDER = [5, 25, 100, 300, 1000, 3000]
QUICK_LADDER = [5, 10, 20]


# -- the scenario -------------------------------------------------------------------------------
class TiledScenario(Scenario):
    """A `Scenario` whose agent i starts beside its own tile's hotspot."""

    tiles_per_side: int = 1
    tile_cells: int = 1

    def staging(self, groups: list[Group]) -> np.ndarray:
        n = len(groups)
        i = np.arange(n)
        r, c = i // self.tiles_per_side, i % self.tiles_per_side
        cell = self.config.cell_m
        # a quarter tile south-west of the hotspot: near it, not on it
        north = (r * self.tile_cells + 0.25 * self.tile_cells) * cell
        east = (c * self.tile_cells + 0.25 * self.tile_cells) * cell
        return np.stack([east, north], axis=1)


def hotspot_tiles(n_agents: int, seed: int, fu_per_agent: float = 0.01, cell_m: float = 30.0,
                  wind_speed_mps: float = 3.0, wind_to_deg: float = 45.0) -> TiledScenario:
    """N tiles, one hotspot of `fu_per_agent` fire units in each (see the module docstring)."""
    if n_agents < 1 or fu_per_agent <= 0:
        raise ValueError("scalability: agents must be >= 1 and --fu-per-agent > 0")
    rng = np.random.default_rng(seed)
    radius = math.sqrt(fu_per_agent * FIRE_UNIT_M2 / cell_m**2 / math.pi)
    tile = max(12, int(math.ceil(6 * radius)))  # room for the fire to grow before tiles meet
    k = int(math.ceil(math.sqrt(n_agents)))
    n = k * tile
    fuel = np.clip(0.75 + rng.normal(0, 0.03, (n, n)), 0.45, 1.0)
    moisture = np.clip(0.08 + rng.normal(0, 0.01, (n, n)), 0.02, 0.6)
    intensity = np.zeros((n, n))
    yy, xx = np.mgrid[0:tile, 0:tile].astype(np.float64)
    centre = (tile - 1) / 2.0
    disk = (yy - centre) ** 2 + (xx - centre) ** 2 <= max(radius, 0.75) ** 2
    for i in range(n_agents):
        r0, c0 = (i // k) * tile, (i % k) * tile
        intensity[r0:r0 + tile, c0:c0 + tile][disk] = 0.9
        fuel[r0:r0 + tile, c0:c0 + tile][disk] = 1.0
    state = FireState(intensity=intensity, fuel=fuel, moisture=moisture, burnable=np.ones((n, n), bool),
                      burnt=np.zeros((n, n), bool))
    to = math.radians(wind_to_deg)
    model = FireModel(state, cell_m, (wind_speed_mps * math.sin(to), wind_speed_mps * math.cos(to)),
                      rng=np.random.default_rng(seed + 1))
    cfg = ScenarioConfig(seed=seed, grid_cells=n, cell_m=cell_m, fire_units=n_agents * fu_per_agent, hotspots=n_agents,
                         wind_speed_mps=wind_speed_mps, wind_to_deg=wind_to_deg)
    sc = TiledScenario(cfg, model, np.array([n * cell_m / 2, n * cell_m / 2]), n * cell_m / 2)
    sc.tiles_per_side, sc.tile_cells = k, tile
    return sc


# -- fleets -----------------------------------------------------------------------------------------
@dataclass
class ScaleResult:
    fought_fu: float
    """Area put out (burned at some time, neither burning nor burnt out at the end), fire units."""
    burning_end_fu: float
    burnt_out_fu: float
    water_l: float
    wall_s: float


@dataclass(frozen=True)
class ScaleFleet:
    """A fleet the ladder flies: `fight(scenario, agents, steps, seed)`; `max_agents` is the
    largest fleet it runs at on this machine (None: no limit known) and `why_not` why."""

    fight: Callable[[TiledScenario, int, int, int], ScaleResult]
    max_agents: int | None = None
    why_not: str = ""


def fought(world_fire: FireModel, ever_burning: np.ndarray) -> tuple[float, float, float]:
    """(put out, still burning, burnt out) in fire units."""
    cell = world_fire.cell_area_m2 / FIRE_UNIT_M2
    burning = world_fire.burning()
    out = ever_burning & ~burning & ~world_fire.burnt
    return float(out.sum()) * cell, float(burning.sum()) * cell, float((ever_burning & world_fire.burnt).sum()) * cell


def two_phase_fleet(bank: Path) -> ScaleFleet:
    from firefleet.evaluate import Arm, policies_for
    from firefleet.world import World, WorldConfig

    policies = policies_for(Arm("two-phase", "bank", str(bank)))

    def fight(sc: TiledScenario, agents: int, steps: int, seed: int) -> ScaleResult:
        world = World(sc, policies, WorldConfig(agents=agents, seed=seed))
        res = world.run(steps * world.cfg.fire_dt_s, stop_when_contained=True)
        put_out, burning, burnt_out = fought(world.fire, world.ever_burning)
        return ScaleResult(put_out, burning, burnt_out, res.water_l, res.wall_s)

    return ScaleFleet(fight)


FLEETS: dict[str, Callable[[argparse.Namespace, Path], ScaleFleet]] = {
    "two-phase": lambda args, bank: two_phase_fleet(bank),
}
"""Fleet name -> builder. The MARL baselines (issue 11 item 5) add e.g. "mappo" here with their
`max_agents` and `why_not`; `--fleets` picks among the names."""


# -- the experiment -------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bank", type=Path, default=None, help="the two-phase fleet's policy bank (its served versions)")
    p.add_argument("--agents", nargs="+", type=int, default=None,
                   help=f"the ladder of fleet sizes (default {' '.join(map(str, FULL_LADDER))}; quick: {' '.join(map(str, QUICK_LADDER))})")
    p.add_argument("--steps", type=int, default=None, help="fire steps (1 s each) per run (default 2000; quick: 300)")
    p.add_argument("--fu-per-agent", type=float, default=0.01, help="hotspot size per agent, fire units of 1 km² (default 0.01)")
    p.add_argument("--fleets", nargs="+", default=["two-phase"], choices=list(FLEETS), help="fleets to fly (default two-phase)")
    p.add_argument("--max-wall-s", type=float, default=None,
                   help="skip a fleet size whose run is predicted (linearly from the last one) to take longer; the table gives the prediction")


def fit(xs: list[float], ys: list[float]) -> dict:
    from scipy import stats as sstats

    if len(set(xs)) < 2:
        return {"slope": float("nan"), "intercept": float("nan"), "r2": float("nan"), "p": float("nan"), "stderr": float("nan")}
    r = sstats.linregress(xs, ys)
    return {"slope": float(r.slope), "intercept": float(r.intercept), "r2": float(r.rvalue) ** 2, "p": float(r.pvalue),
            "stderr": float(r.stderr)}


def plot(rows: list[dict], fits: dict[str, dict], out: Path) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    for k, (fleet, f) in enumerate(fits.items()):
        pts = [r for r in rows if r["fleet"] == fleet and r["status"] == "ran"]
        xs, ys = [r["agents"] for r in pts], [r["fought_fu"] for r in pts]
        ax.plot(xs, ys, "o", color=f"C{k}", label=f"{fleet} (runs)")
        if math.isfinite(f["slope"]):
            grid = np.linspace(0, max(xs), 50)
            ax.plot(grid, f["intercept"] + f["slope"] * grid, "-", color=f"C{k}",
                    label=f"{fleet} fit: {f['slope']:.4g} fu/agent, R² = {f['r2']:.3f}")
    ax.set_xlabel("agents (one hotspot each)")
    ax.set_ylabel("total area fought (put out), fire units")
    ax.set_title("Figure 8: area fought against fleet size", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / f"{NAME}.png"
    fig.savefig(path, dpi=100)
    return path


def run(args: argparse.Namespace, out: Path) -> Section:
    from firefleet.experiments.containment import RECOMMENDED_TRAIN, Scale, seed_bank

    ladder = sorted(set(args.agents or (QUICK_LADDER if args.quick else FULL_LADDER)))
    steps = args.steps or (300 if args.quick else 2000)
    seeds = args.seeds or 1
    if ladder[0] < 1 or steps < 1 or seeds < 1:
        raise ValueError("--agents, --steps and --seeds must be >= 1")
    t0 = time.monotonic()
    if args.bank is not None:
        if not args.bank.is_dir():
            raise ValueError(f"--bank {args.bank}: no policy bank there")
        bank, note = args.bank, f"the policy bank `{args.bank}` (its served versions)"
    elif args.quick:
        bank = seed_bank(out / "seed_train", Scale(["small"], [10], 1, 20, 60.0, 60))
        note = "a seed bank trained in seconds for --quick (policies distilled from the scripted teacher, no PPO update)"
    else:
        raise ValueError(f"the full run needs the two-phase fleet's bank: train it with `{RECOMMENDED_TRAIN}`, then pass --bank")
    rows: list[dict] = []
    for name in args.fleets:
        fleet = FLEETS[name](args, bank)
        last: tuple[int, float] | None = None
        for n in ladder:
            base = {"fleet": name, "agents": n}
            if fleet.max_agents is not None and n > fleet.max_agents:
                rows.append({**base, "status": f"not run: {fleet.why_not}", "seed": "", "fought_fu": float("nan"),
                             "fought_per_agent_fu": float("nan"), "burning_end_fu": float("nan"), "burnt_out_fu": float("nan"),
                             "water_l": float("nan"), "wall_s": float("nan"), "cpu_s": float("nan")})
                continue
            predicted = last[1] * n / last[0] if last else 0.0
            if args.max_wall_s is not None and predicted > args.max_wall_s:
                rows.append({**base, "status": f"not run: predicted {predicted:.0f} s per seed > --max-wall-s {args.max_wall_s:.0f}",
                             "seed": "", "fought_fu": float("nan"), "fought_per_agent_fu": float("nan"),
                             "burning_end_fu": float("nan"), "burnt_out_fu": float("nan"), "water_l": float("nan"),
                             "wall_s": predicted, "cpu_s": float("nan")})
                continue
            for s in range(seeds):
                seed = HELD_OUT_SEED_BASE + s
                w0, c0 = time.monotonic(), time.process_time()
                r = fleet.fight(hotspot_tiles(n, seed, args.fu_per_agent), n, steps, seed)
                wall, cpu = time.monotonic() - w0, time.process_time() - c0
                print(f"scalability: {name} {n} agents seed {seed}: put out {r.fought_fu:.4f} fu in {wall:.0f} s", file=sys.stderr)
                rows.append({**base, "status": "ran", "seed": seed, "fought_fu": r.fought_fu, "fought_per_agent_fu": r.fought_fu / n,
                             "burning_end_fu": r.burning_end_fu, "burnt_out_fu": r.burnt_out_fu, "water_l": r.water_l, "wall_s": wall, "cpu_s": cpu})
                last = (n, wall)
    wall = time.monotonic() - t0
    fits = {name: fit([r["agents"] for r in rows if r["fleet"] == name and r["status"] == "ran"],
                      [r["fought_fu"] for r in rows if r["fleet"] == name and r["status"] == "ran"]) for name in args.fleets}
    fit_rows = [{"fleet": k, **v} for k, v in fits.items()]
    files = [write_rows(out / f"{NAME}.csv", rows), write_rows(out / f"{NAME}_fit.csv", fit_rows), plot(rows, fits, out)]
    lines = ["| fleet | agents | seeds | area fought, fu | per agent, fu | still burning at the end, fu | water, L | wall per run, s | CPU per run, s |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name in args.fleets:
        for n in ladder:
            rs = [r for r in rows if r["fleet"] == name and r["agents"] == n]
            ran = [r for r in rs if r["status"] == "ran"]
            if not ran:
                lines.append(f"| {name} | {n} | — | {rs[0]['status']} | | | | | |")
                continue
            mean = lambda k: sum(r[k] for r in ran) / len(ran)  # noqa: E731
            lines.append(f"| {name} | {n} | {len(ran)} | {mean('fought_fu'):.4f} | {mean('fought_per_agent_fu'):.5f} | "
                         f"{mean('burning_end_fu'):.4f} | {mean('water_l'):.0f} | {mean('wall_s'):.1f} | {mean('cpu_s'):.1f} |")
    fit_lines = [f"- `{k}`: slope {v['slope']:.4g} fu per agent (± {v['stderr']:.2g}), intercept {v['intercept']:.4g} fu, "
                 f"R² = {v['r2']:.4f} (scipy.stats.linregress over every run)" for k, v in fits.items()]
    md = (f"### Scalability (Figure 8): area fought against fleet size\n\n"
          f"Every agent gets a hotspot of {args.fu_per_agent:g} fire units (1 fu = 1 km²; the paper's fire unit has no "
          f"stated size) on its own tile of uniform fuel, staged beside it; {steps} steps of 1 s; {seeds} seed(s) per size; "
          f"mix 50:35:15; the two-phase fleet flies {note} through `firefleet.world.World` (phase 1 every report round). "
          "Area fought = cells that burned and, at the end, neither burn nor burnt out (only water puts a cell out here). "
          "CPU per run is this process's CPU time: on a shared machine it is what an idle core would need."
          f"{' (--quick)' if args.quick else ''}\n\n" + "\n".join(lines) + "\n\n" + "\n".join(fit_lines) + "\n\n"
          "The paper (Figure 8) shows the two-phase fleet's area growing with the fleet to 3000 agents and the MARL "
          "baselines stopping near 25-30 agents; its slope is not printed. The MARL baselines' rows come from issue 11 "
          "item 5 (`FLEETS` in firefleet/experiments/scalability.py).\n"
          f"\n![scalability]({NAME}.png)\n\nWall time {wall:.0f} s on {machine_line()}. Command: `{args.command_line}`.\n")
    return Section(NAME, md, files)
