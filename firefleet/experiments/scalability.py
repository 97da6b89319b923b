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

Fleets are a registry (`FLEETS`): the two-phase fleet and the MARL baselines (issue 11 item 5:
BenchMARL MAPPO, MA-A2C, QMIX from `firefleet.marl`). A MARL fleet trains at each fleet size
(`ScaleFleet.prepare`, once per size, timed apart from the flights) on the same tiles, through
`sim.env`'s fire world on this scenario (`firefleet.marl.scenario_env`: the env the algorithms
comparison trains on, its scenario aside), for `--marl-frames` decision steps in episodes of
`--marl-episode` decision steps on training fire seeds, then flies the trained policy
(deterministic) on the held-out tiles for the run's steps through the same env, so the
columns are measured the same way. Where a fleet stops is measured, never assumed:
`ScaleFleet.stop_before` predicts the next size's training time from the seconds per frame
measured at the sizes trained so far (and QMIX's mixer memory from its parameter count,
counted on built mixers), and the table gives the numbers.
"""

from __future__ import annotations

import argparse
import csv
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
    fought_sampled_fu: float = float("nan")
    """A MARL fleet: the area put out by a second flight of the same policy with sampled actions."""


@dataclass
class Prepared:
    """What a fleet did before flying a size (a MARL fleet: its training there)."""

    frames: int = 0
    """Training env steps (decision steps of the whole fleet)."""
    return_before: float = float("nan")
    return_after: float = float("nan")
    """Mean per-agent return of one training-length episode before / after training."""
    peak_rss_gib: float = float("nan")
    """This process's peak resident memory after the training (the ladder climbs, so it is
    this size's peak unless an earlier fleet's was higher)."""


class FleetStops(Exception):
    """Raised by `ScaleFleet.prepare` when a size cannot be run here (e.g. an allocation this
    machine refused): the size and the larger ones are reported as not run, with the message."""


@dataclass(frozen=True)
class ScaleFleet:
    """A fleet the ladder flies: `fight(scenario, agents, steps, seed)`; `max_agents` is the
    largest fleet it runs at on this machine (None: no limit known) and `why_not` why.

    `prepare(agents)`, if given, runs once per size before its seeds (a MARL fleet trains
    there; the table times it apart); `stop_before(agents)`, if given, is asked before each
    size and returns why not to run it (measured on the sizes run so far) or None."""

    fight: Callable[[TiledScenario, int, int, int], ScaleResult]
    max_agents: int | None = None
    why_not: str = ""
    prepare: Callable[[int], Prepared] | None = None
    stop_before: Callable[[int], str | None] | None = None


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


MARL_ALGORITHMS = {"mappo": "mappo", "ma-a2c": "ma_a2c", "qmix": "qmix"}
"""Fleet name -> firefleet.marl.bench algorithm (configs/*.yaml)."""
SCENARIO = "firefleet.experiments.scalability:hotspot_tiles"
TRAIN_EVAL_SEED = HELD_OUT_SEED_BASE + 100
"""The one training-length episode scored before and after training (a held-out fire the
ladder does not fly: the flights use HELD_OUT_SEED_BASE + seed index)."""


@dataclass(frozen=True)
class MarlBudget:
    frames: int
    """Training env steps per fleet size (each one a decision of every agent)."""
    batch: int
    """Frames per update (MAPPO/MA-A2C: per PPO/A2C iteration; QMIX: collected per round)."""
    episode: int
    """Decision steps (5 s each) per training episode."""
    budget_s: float
    """A size is not trained when its training is predicted to take longer (wall, this machine)."""


def marl_budget(args: argparse.Namespace) -> MarlBudget:
    q = bool(getattr(args, "quick", False))
    b = MarlBudget(frames=args.marl_frames or (24 if q else 2400), batch=args.marl_batch or (12 if q else 240),
                   episode=args.marl_episode or (12 if q else 60), budget_s=args.marl_budget_s)
    if b.frames < b.batch or b.batch < b.episode or b.episode < 1 or b.budget_s <= 0:
        raise ValueError("MARL fleets need --marl-frames >= --marl-batch >= --marl-episode >= 1 and --marl-budget-s > 0")
    return b


def qmix_mixer_params(agents: int, state_per_agent: int, embed: int) -> int:
    """Parameters of torchrl's QMixer over a state of `state_per_agent * agents` floats: counted
    on mixers built at 1, 2 and 3 agents (a quadratic in the agents: the hypernetwork maps the
    state to `embed * agents` weights) and extended exactly, so a size too big to build is known."""
    from torchrl.modules import QMixer

    counts = [sum(p.numel() for p in QMixer((state_per_agent * k,), embed, k, "cpu").parameters()) for k in (1, 2, 3)]
    a = (counts[2] - 2 * counts[1] + counts[0]) / 2
    b = counts[1] - counts[0] - 3 * a
    c = counts[0] - a - b
    return int(round(a * agents**2 + b * agents + c))


def available_memory_bytes() -> int:
    """MemAvailable of /proc/meminfo (Linux), else the machine's memory."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    import os

    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


QMIX_COPIES = 5
"""float32 copies of the mixer QMIX trains: weights, target network, gradients, Adam's two moments."""


def qmix_limit(ladder: list[int], embed: int, memory: int) -> tuple[int | None, str]:
    """The largest size in `ladder` whose QMIX mixer (QMIX_COPIES float32 copies) fits in
    `memory` bytes, and why the next one does not."""
    from shared.critic_state import STATE_DIM

    fits = None
    for n in ladder:
        need = QMIX_COPIES * 4 * qmix_mixer_params(n, STATE_DIM, embed)
        if need > memory:
            return fits if fits is not None else 0, (
                f"QMIX's mixer at {n} agents has {need / QMIX_COPIES / 4:.3g} parameters (torchrl QMixer, state "
                f"{STATE_DIM}x{n} floats, embed {embed}; counted on built mixers, quadratic in the agents): "
                f"{QMIX_COPIES} float32 copies need {need / 2**30:.1f} GiB > {memory / 2**30:.1f} GiB available here")
        fits = n
    return None, ""


def marl_fleet(name: str, args: argparse.Namespace, ladder: list[int]) -> ScaleFleet:
    """A BenchMARL baseline trained at each fleet size on the tiles, then flown (module docstring)."""
    try:
        import benchmarl  # noqa: F401  (first: firefleet.marl.bench may be imported already)

        from firefleet.marl.bench import EnvSpec, Say, load_settings, policy_act, train_arm
    except ImportError as e:
        raise ValueError(f"the MARL fleets need BenchMARL ({e.name} missing): pip install torch==2.13.0 -e '.[marl]'") from e
    from firefleet.marl.scenario_env import ScenarioParallelEnv
    from sim.env import EnvConfig

    algorithm = MARL_ALGORITHMS[name]
    budget = marl_budget(args)
    out = Path(args.out) / "marl"
    trained: dict[int, object] = {}
    per_frame: list[tuple[int, float]] = []
    """(agents, measured training wall seconds per frame, evaluation excluded)."""

    def spec(n: int) -> EnvSpec:
        return EnvSpec("firefleet_scenario", {"scenario": SCENARIO, "scenario_kwargs": {"n_agents": n, "fu_per_agent": args.fu_per_agent},
                                              "agents": n, "max_cycles": budget.episode, "reward": "threat"}, budget.episode,
                       settings_as="firefleet")

    def prepare(n: int) -> Prepared:
        import resource

        try:
            r = train_arm(algorithm, spec(n), 0, budget.frames, [TRAIN_EVAL_SEED], budget.frames, out / f"{name}_{n}",
                          Say(f"scalability {name} {n} agents"), frames_per_batch=budget.batch)
        except (MemoryError, RuntimeError) as e:
            # torch's "can't allocate memory" (e.g. QMIX's replay buffer of 5 000 episodes of
            # the whole state): the machine refused it, nothing was filled
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            msg = msg.split("DefaultCPUAllocator: ")[-1]  # torch prefixes its C++ assertion
            if isinstance(e, MemoryError) or "allocate" in msg:
                where = ""
                if algorithm == "qmix":  # BenchMARL allocates the whole replay buffer at its first write
                    from shared.critic_state import STATE_DIM

                    episodes = int(load_settings("qmix")["experiment"]["buffer_episodes"])
                    size = episodes * budget.episode
                    where = (f" (QMIX's replay buffer holds {size} transitions, {episodes} episodes of {budget.episode} steps; "
                             f"the global state alone, {STATE_DIM}x{n} float32 per transition, is {size * STATE_DIM * n * 4 / 1e9:.1f} GB)")
                raise FleetStops(f"out of memory training {name} at {n} agents, measured: {msg[:160]}{where}") from e
            raise
        trained[n] = r
        per_frame.append((n, (r.wall_s - r.eval_s) / max(1, r.frames)))
        return Prepared(r.frames, r.curve[0][1], float(np.mean(r.final)), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20)

    def stop_before(n: int) -> str | None:
        xs, ys = [p[0] for p in per_frame], [p[1] for p in per_frame]
        if len(set(xs)) < 2:
            # the first two sizes always train: a cost per frame measured at one size says
            # nothing of its growth (the fixed cost dominates at 5 agents: MAPPO measured 0.0345
            # s per frame at 5 and 0.0599 at 25, where proportional extrapolation gives 0.17)
            return None
        slope, icpt = np.polyfit(xs, ys, 1)  # linear in the agents through the sizes measured
        pred, how = max(float(icpt + slope * n), ys[-1]), "linear fit in the agents"
        train = pred * budget.frames
        if train <= budget.budget_s:
            return None
        got = ", ".join(f"{y:.3g} at {x}" for x, y in per_frame)
        return (f"training {budget.frames} frames predicted {train:.0f} s > --marl-budget-s {budget.budget_s:.0f} "
                f"(measured s per training frame: {got} agents; {how})")

    def fly(sc: TiledScenario, agents: int, steps: int, seed: int, deterministic: bool):
        import torch

        r = trained[agents]
        torch.manual_seed(seed)
        act = policy_act(r.policy, r.agents, deterministic)
        cfg = EnvConfig(agents=agents, max_cycles=max(1, math.ceil(steps / 5.0)), decision_period_s=5.0, reward="threat",
                        state=False, id_prefix="sw1")
        env = ScenarioParallelEnv(cfg, lambda _seed: sc)
        obs, infos = env.reset(seed=seed)
        while env.agents:  # ends when no cell burns (as the two-phase run) or after the steps
            obs, _, _, _, infos = env.step(act({a: {"obs": o} for a, o in obs.items()}, infos))
        return env.world

    def fight(sc: TiledScenario, agents: int, steps: int, seed: int) -> ScaleResult:
        t0 = time.monotonic()
        world = fly(sc, agents, steps, seed, True)  # deterministic, as the algorithms comparison scores them
        wall = time.monotonic() - t0
        put_out, burning, burnt_out = fought(world.fire, world.ever_burning)
        # the same fire again, flown with sampled actions: a barely trained policy's mode can
        # send every drone the same way and spray nothing, its distribution does not
        again = fly(hotspot_tiles(agents, seed, args.fu_per_agent), agents, steps, seed, False)
        return ScaleResult(put_out, burning, burnt_out, float(world.fire.water_applied_l), wall,
                           fought(again.fire, again.ever_burning)[0])

    max_agents, why = None, ""
    if algorithm == "qmix":
        max_agents, why = qmix_limit(ladder, int(load_settings("qmix")["algorithm"]["mixing_embed_dim"]), available_memory_bytes())
    return ScaleFleet(fight, max_agents, why, prepare, stop_before)


FLEETS: dict[str, Callable[[argparse.Namespace, Path | None, list[int]], ScaleFleet]] = {
    "two-phase": lambda args, bank, ladder: two_phase_fleet(bank),
    **{name: (lambda args, bank, ladder, name=name: marl_fleet(name, args, ladder)) for name in MARL_ALGORITHMS},
}
"""Fleet name -> builder(args, the two-phase bank, the ladder); `--fleets` picks among the names."""


# -- the experiment -------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bank", type=Path, default=None, help="the two-phase fleet's policy bank (its served versions)")
    p.add_argument("--agents", nargs="+", type=int, default=None,
                   help=f"the ladder of fleet sizes (default {' '.join(map(str, FULL_LADDER))}; quick: {' '.join(map(str, QUICK_LADDER))})")
    p.add_argument("--steps", type=int, default=None, help="fire steps (1 s each) per run (default 2000; quick: 300)")
    p.add_argument("--fu-per-agent", type=float, default=0.01, help="hotspot size per agent, fire units of 1 km² (default 0.01)")
    p.add_argument("--fleets", nargs="+", default=["two-phase"], choices=list(FLEETS),
                   help="fleets to fly (default two-phase; mappo, ma-a2c, qmix need the `marl` extra)")
    p.add_argument("--marl-frames", type=int, default=None,
                   help="MARL fleets: training env steps per fleet size (default 2400, the algorithms comparison's; quick: 24)")
    p.add_argument("--marl-batch", type=int, default=None, help="MARL fleets: frames per update (default 240; quick: 12)")
    p.add_argument("--marl-episode", type=int, default=None,
                   help="MARL fleets: decision steps (5 s) per training episode (default 60; quick: 12)")
    p.add_argument("--marl-budget-s", type=float, default=600.0,
                   help="MARL fleets: skip a size whose training is predicted (from the s per frame measured at the "
                        "sizes trained so far) to take longer than this (default 600)")
    p.add_argument("--rows", nargs="+", type=Path, default=None, metavar="CSV",
                   help="fly nothing: rebuild the section from earlier runs' scalability.csv (a fleet's rows from the last "
                        "file that has it; each run's wall time and command from the scalability.md beside it); pass "
                        "those runs' --steps and --marl-* flags, which the text states")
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
    """The runs and fits; beside them the same up to the largest size every fleet ran, where a
    fleet stopped early (its points would otherwise sit on the axis)."""
    from matplotlib.figure import Figure

    ran = {fleet: [r for r in rows if r["fleet"] == fleet and r["status"] == "ran"] for fleet in fits}
    tops = [max(r["agents"] for r in pts) for pts in ran.values() if pts]
    zoom = min(tops) if tops and min(tops) < max(tops) else None
    fig = Figure(figsize=(11.0 if zoom else 6.5, 4.2))
    axes = [fig.add_subplot(1, 2 if zoom else 1, k + 1) for k in range(2 if zoom else 1)]
    for ax, limit in zip(axes, [None, zoom]):
        for k, (fleet, f) in enumerate(fits.items()):
            pts = [r for r in ran[fleet] if limit is None or r["agents"] <= limit]
            xs, ys = [r["agents"] for r in pts], [r["fought_fu"] for r in pts]
            ax.plot(xs, ys, "o", color=f"C{k}", label=f"{fleet} (runs)")
            if math.isfinite(f["slope"]) and xs:
                grid = np.linspace(0, max(xs), 50)
                ax.plot(grid, f["intercept"] + f["slope"] * grid, "-", color=f"C{k}",
                        label=f"{fleet} fit: {f['slope']:.4g} fu/agent, R² = {f['r2']:.3f}")
        ax.set_xlabel("agents (one hotspot each)")
        ax.set_ylabel("total area fought (put out), fire units")
        ax.set_title("Figure 8: area fought against fleet size" if limit is None else f"the same, up to {limit} agents",
                     fontsize=10)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / f"{NAME}.png"
    fig.savefig(path, dpi=100)
    return path


ROW_COLUMNS = {"seed": "", "fought_fu": "nan", "fought_per_agent_fu": "nan", "burning_end_fu": "nan", "burnt_out_fu": "nan",
               "water_l": "nan", "wall_s": "nan", "cpu_s": "nan", "train_frames": "0", "train_wall_s": "nan",
               "train_cpu_s": "nan", "return_before": "nan", "return_after": "nan", "fought_sampled_fu": "nan",
               "peak_rss_gib": "nan"}
"""The CSV's columns beside fleet, agents and status, with the value a run before it had them reads as."""


def load_rows(paths: list[Path]) -> tuple[list[dict], str]:
    """Rows of earlier runs' scalability.csv (a fleet's from the last file that has it) and a
    Markdown list of where they came from (each run's "Wall time ... Command" line)."""
    per_file: list[tuple[Path, list[dict]]] = []
    for path in paths:
        if not path.is_file():
            raise ValueError(f"--rows {path}: no such file")
        rows = []
        with open(path, newline="") as f:
            for k, r in enumerate(csv.DictReader(f), start=2):
                try:
                    d = {"fleet": r["fleet"], "agents": int(r["agents"]), "status": r["status"]}
                    for col, empty in ROW_COLUMNS.items():
                        v = r.get(col) or empty
                        d[col] = v if col == "seed" else int(float(v)) if col == "train_frames" else float(v)
                except (KeyError, TypeError, ValueError) as e:
                    raise ValueError(f"--rows {path} line {k}: not a scalability.csv row ({e})") from e
                rows.append(d)
        per_file.append((path, rows))
    source = {fleet: path for path, rows in per_file for fleet in dict.fromkeys(r["fleet"] for r in rows)}
    out = [r for path, rows in per_file for r in rows if source[r["fleet"]] == path]
    lines = []
    for path, _ in per_file:
        used = [f for f, p in source.items() if p == path]
        if not used:
            continue
        md = path.with_suffix(".md")
        line = next((ln for ln in md.read_text().splitlines() if ln.startswith("Wall time")), None) if md.is_file() else None
        lines.append(f"- {', '.join(f'`{f}`' for f in used)}: `{path}`: {line or '(no scalability.md beside it)'}")
    return out, "The rows come from these runs:\n\n" + "\n".join(lines) + "\n\n"


def rebuild(args: argparse.Namespace, out: Path) -> Section:
    t0 = time.monotonic()
    rows, provenance = load_rows(args.rows)
    if not rows:
        raise ValueError("--rows: no rows in those files")
    fleets = list(dict.fromkeys(r["fleet"] for r in rows))
    ladder = sorted({r["agents"] for r in rows})
    counts = [sum(1 for r in rows if (r["fleet"], r["agents"], r["status"]) == (f, n, "ran")) for f in fleets for n in ladder]
    note = f"the policy bank `{args.bank}` (its served versions)" if args.bank else "the bank in its run's command (below)"
    marl = [f for f in fleets if f in MARL_ALGORITHMS]
    return _section(args, out, rows, fleets, ladder, args.steps or 2000, max(counts) or 1, note,
                    marl_budget(args) if marl else None, time.monotonic() - t0, provenance)


def run(args: argparse.Namespace, out: Path) -> Section:
    from firefleet.experiments.containment import RECOMMENDED_TRAIN, Scale, seed_bank

    if args.rows:
        return rebuild(args, out)

    ladder = sorted(set(args.agents or (QUICK_LADDER if args.quick else FULL_LADDER)))
    steps = args.steps or (300 if args.quick else 2000)
    seeds = args.seeds or 1
    if ladder[0] < 1 or steps < 1 or seeds < 1:
        raise ValueError("--agents, --steps and --seeds must be >= 1")
    t0 = time.monotonic()
    bank, note = None, ""
    if "two-phase" in args.fleets:
        if args.bank is not None:
            if not args.bank.is_dir():
                raise ValueError(f"--bank {args.bank}: no policy bank there")
            bank, note = args.bank, f"the policy bank `{args.bank}` (its served versions)"
        elif args.quick:
            bank = seed_bank(out / "seed_train", Scale(["small"], [10], 1, 20, 60.0, 60))
            note = "a seed bank trained in seconds for --quick (policies distilled from the scripted teacher, no PPO update)"
        else:
            raise ValueError(f"the full run needs the two-phase fleet's bank: train it with `{RECOMMENDED_TRAIN}`, then pass --bank")
    marl = [f for f in args.fleets if f in MARL_ALGORITHMS]
    budget = marl_budget(args) if marl else None
    nan = float("nan")
    blank = {"seed": "", "fought_fu": nan, "fought_per_agent_fu": nan, "burning_end_fu": nan, "burnt_out_fu": nan,
             "water_l": nan, "wall_s": nan, "cpu_s": nan, "train_frames": 0, "train_wall_s": nan, "train_cpu_s": nan,
             "return_before": nan, "return_after": nan, "fought_sampled_fu": nan, "peak_rss_gib": nan}
    rows: list[dict] = []
    for name in args.fleets:
        fleet = FLEETS[name](args, bank, ladder)
        last: tuple[int, float] | None = None
        stopped = ""
        for n in ladder:
            base = {"fleet": name, "agents": n}
            if fleet.max_agents is not None and n > fleet.max_agents:
                rows.append({**base, **blank, "status": f"not run: {fleet.why_not}"})
                continue
            reason = fleet.stop_before(n) if fleet.stop_before else None
            if reason:
                rows.append({**base, **blank, "status": f"not run: {reason}"})
                continue
            predicted = last[1] * n / last[0] if last else 0.0
            if args.max_wall_s is not None and predicted > args.max_wall_s:
                rows.append({**base, **blank, "status": f"not run: predicted {predicted:.0f} s per seed > --max-wall-s {args.max_wall_s:.0f}",
                             "wall_s": predicted})
                continue
            if stopped:
                rows.append({**base, **blank, "status": f"not run: {stopped}"})
                continue
            prep, train_wall, train_cpu = Prepared(), 0.0, 0.0
            if fleet.prepare is not None:
                w0, c0 = time.monotonic(), time.process_time()
                try:
                    prep = fleet.prepare(n)
                except FleetStops as e:
                    print(f"scalability: {name} {n} agents: {e}", file=sys.stderr)
                    rows.append({**base, **blank, "status": f"not run: {e}"})
                    stopped = f"{name} stopped at {n} agents (the row above)"
                    continue
                train_wall, train_cpu = time.monotonic() - w0, time.process_time() - c0
                print(f"scalability: {name} {n} agents trained {prep.frames} frames in {train_wall:.0f} s", file=sys.stderr)
            for s in range(seeds):
                seed = HELD_OUT_SEED_BASE + s
                w0, c0 = time.monotonic(), time.process_time()
                r = fleet.fight(hotspot_tiles(n, seed, args.fu_per_agent), n, steps, seed)
                wall, cpu = time.monotonic() - w0, time.process_time() - c0
                print(f"scalability: {name} {n} agents seed {seed}: put out {r.fought_fu:.4f} fu in {wall:.0f} s", file=sys.stderr)
                rows.append({**base, "status": "ran", "seed": seed, "fought_fu": r.fought_fu, "fought_per_agent_fu": r.fought_fu / n,
                             "burning_end_fu": r.burning_end_fu, "burnt_out_fu": r.burnt_out_fu, "water_l": r.water_l, "wall_s": wall,
                             "cpu_s": cpu, "train_frames": prep.frames, "train_wall_s": train_wall, "train_cpu_s": train_cpu,
                             "return_before": prep.return_before, "return_after": prep.return_after,
                             "fought_sampled_fu": r.fought_sampled_fu, "peak_rss_gib": prep.peak_rss_gib})
                last = (n, wall)
    return _section(args, out, rows, list(args.fleets), ladder, steps, seeds, note, budget, time.monotonic() - t0)


def _section(args: argparse.Namespace, out: Path, rows: list[dict], fleets: list[str], ladder: list[int], steps: int,
             seeds: int, note: str, budget: MarlBudget | None, wall: float, provenance: str = "") -> Section:
    marl = [f for f in fleets if f in MARL_ALGORITHMS]
    fits = {name: fit([r["agents"] for r in rows if r["fleet"] == name and r["status"] == "ran"],
                      [r["fought_fu"] for r in rows if r["fleet"] == name and r["status"] == "ran"]) for name in fleets}
    # the MARL fleets' second flight (sampled actions) gets its own line, beside the fits the plot draws
    sampled = {f"{name} (sampled actions)": fit([r["agents"] for r in rows if r["fleet"] == name and r["status"] == "ran"],
                                                [r["fought_sampled_fu"] for r in rows if r["fleet"] == name and r["status"] == "ran"])
               for name in marl}
    fit_rows = [{"fleet": k, **v} for k, v in {**fits, **sampled}.items()]
    files = [write_rows(out / f"{NAME}.csv", rows), write_rows(out / f"{NAME}_fit.csv", fit_rows), plot(rows, fits, out)]
    lines = ["| fleet | agents | seeds | area fought, fu | per agent, fu | still burning at the end, fu | water, L | wall per run, s | "
             "CPU per run, s | trained first: frames, wall s, CPU s, peak RSS GiB | training-length return before → after | "
             "area fought with sampled actions, fu |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name in fleets:
        for n in ladder:
            rs = [r for r in rows if r["fleet"] == name and r["agents"] == n]
            ran = [r for r in rs if r["status"] == "ran"]
            if not rs:
                continue
            if not ran:
                lines.append(f"| {name} | {n} | — | {rs[0]['status']} | | | | | | | | |")
                continue
            mean = lambda k: sum(r[k] for r in ran) / len(ran)  # noqa: E731
            r0 = ran[0]
            trained = (f"{r0['train_frames']}, {r0['train_wall_s']:.0f}, {r0['train_cpu_s']:.0f}, {r0['peak_rss_gib']:.2f}"
                       if r0["train_frames"] else "—")
            rets = (f"{r0['return_before']:.3g} → {r0['return_after']:.3g}" if r0["train_frames"] else "—")
            lines.append(f"| {name} | {n} | {len(ran)} | {mean('fought_fu'):.4f} | {mean('fought_per_agent_fu'):.5f} | "
                         f"{mean('burning_end_fu'):.4f} | {mean('water_l'):.0f} | {mean('wall_s'):.1f} | {mean('cpu_s'):.1f} | "
                         f"{trained} | {rets} | {'—' if math.isnan(r0['fought_sampled_fu']) else format(mean('fought_sampled_fu'), '.4f')} |")
    fit_lines = [f"- `{k}`: slope {v['slope']:.4g} fu per agent (± {v['stderr']:.2g}), intercept {v['intercept']:.4g} fu, "
                 f"R² = {v['r2']:.4f} (scipy.stats.linregress over every run)" for k, v in {**fits, **sampled}.items()]
    who = []
    if "two-phase" in fleets:
        who.append(f"the two-phase fleet flies {note} through `firefleet.world.World` (phase 1 every report round)")
    if marl:
        assert budget is not None
        who.append(
            f"the MARL fleets ({', '.join(f'`{m}`' for m in marl)}: BenchMARL, `firefleet/marl/configs/*.yaml`, as in the "
            f"`algorithms` section) are trained at each size on these tiles, through `sim.env`'s fire world on this scenario "
            f"(`firefleet.marl.scenario_env`; the same observation, action, reward and phase-1 targets), for {budget.frames} "
            f"frames (decision steps of the whole fleet, 5 s each) in batches of {budget.batch}, episodes of {budget.episode} "
            f"decision steps on training fires, then fly the trained policy through the same env, deterministic (the mode; QMIX: "
            f"greedy) as the `algorithms` section scores them, and again with sampled actions (last column); a size is "
            f"not trained when its training is predicted to exceed {budget.budget_s:.0f} s from the seconds per frame measured "
            f"at the sizes trained before it. MAPPO's and MA-A2C's critic here is agent-specific (the agent's observation and "
            f"its 88-float critic row), so its input does not grow with the fleet; QMIX's mixer conditions on the whole state "
            f"(88 floats per agent) and its hypernetwork outputs 32 weights per agent, so it grows with the square of the fleet")
    md = (f"### Scalability (Figure 8): area fought against fleet size\n\n"
          f"Every agent gets a hotspot of {args.fu_per_agent:g} fire units (1 fu = 1 km²; the paper's fire unit has no "
          f"stated size) on its own tile of uniform fuel, staged beside it; {steps} steps of 1 s; {seeds} seed(s) per size; "
          f"mix 50:35:15; {'; '.join(who)}. "
          "Area fought = cells that burned and, at the end, neither burn nor burnt out (only water puts a cell out here). "
          "CPU per run is this process's CPU time: on a shared machine it is what an idle core would need; a MARL "
          "fleet's wall and CPU per run cover both its flights (deterministic and sampled), its training is timed apart. "
          "A run ends after the steps or when no cell burns."
          f"{' (--quick)' if args.quick else ''}\n\n" + "\n".join(lines) + "\n\n" + "\n".join(fit_lines) + "\n\n"
          "The paper (Figure 8) shows the two-phase fleet's area growing with the fleet to 3000 agents and the MARL "
          "baselines stopping near 25-30 agents; its slope is not printed. Where a fleet stops here, the row says why "
          "with the numbers measured in its run.\n"
          f"\n![scalability]({NAME}.png)\n\n" + (provenance or "") +
          f"{'This section: ' if provenance else ''}Wall time {wall:.0f} s on {machine_line()}. Command: `{args.command_line}`.\n")
    return Section(NAME, md, files)
