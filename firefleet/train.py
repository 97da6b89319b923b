"""`firefleet train`: the two-phase training regime, in one process, from a TOML file.

Each iteration samples a fresh training fire (or, with mode = "continue", keeps fighting
the same one: the operations case), flies it with the newest policies (phase 1 plans every
report round exactly as the station does), merges each (group, activity)'s trajectories
and refines that policy (phase 2). Every `eval_every` iterations the newest snapshot is
evaluated on *validation* scenarios (held-out seeds that neither training nor the final
`firefleet eval` test set uses); its score is stored in the bank and the bank serves the
best-scoring snapshot, so selecting it does not bias the test set.

Writes OUT/config.toml (the resolved settings), OUT/bank, OUT/updates.csv (one row per
policy update), OUT/curve.csv + OUT/curve.png (validation growth over iterations) and
OUT/report.html (the curve, returns and versions per iteration, and the last iteration's time
series against the same fire without drones, with its fire map: firefleet/report/).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
import sys
import time
import tomllib
from collections import defaultdict
from pathlib import Path

import msgspec
import torch

from firefleet.evaluate import FIRE_SIZES_FU, HELD_OUT_SEED_BASE, Arm, EvalScenario, evaluate, mean_ci, paired_change, store_from_bank, training_scenario
from firefleet.shift import NO_SHIFT, Shift
from firefleet.world import StagedPolicies, World, WorldConfig, returns_by_policy
from ground_station.phase2.rollout import compare_rollout
from ground_station.phase1.assign import DISTRIBUTORS
from ground_station.phase2.bank import PolicyBank, parse_bank_key
from ground_station.phase2.learner import ALGORITHMS, SharedLearner
from ground_station.phase2.merge import MergeStrategy
from ground_station.phase2.a2c import A2CConfig
from ground_station.phase2.dqn import DQNConfig
from ground_station.phase2.ppo import PPOConfig
from ground_station.phase2.seed import seed_actor
from shared.errors import ConfigError
from shared.messages import TrajectoryBatch
from shared.reward import REGIONS

log = logging.getLogger(__name__)

VALIDATION_SEED_BASE = HELD_OUT_SEED_BASE + 500
"""Validation seeds (model selection during training) are disjoint from the test seeds."""


class TrainConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    iterations: int = 30
    agents: int = 300
    episode_s: float = 300.0
    """Simulated seconds flown per iteration."""
    mode: str = "fresh"
    """"fresh": a new training fire every iteration; "continue": one fire fought on (operations)."""
    train_sizes: list[str] = msgspec.field(default_factory=lambda: ["medium"])
    train_hotspots: list[int] = msgspec.field(default_factory=lambda: [10, 30])
    grid_cells: int = 200
    """Side of the fire grid in 30 m cells (training and validation fires)."""
    scenario_seed: int = 1
    """Training fires use seeds scenario_seed * 1000 + iteration (always below the held-out range)."""
    policy_seed: int = 0
    """Seed of the behaviour-cloned initial policies, separate from the scenarios."""
    seed_steps: int = 1500
    """Behaviour-cloning steps of the initial policies (ground_station/phase2/seed.py)."""
    learning: bool = True
    """False: fly and evaluate without updating (the frozen arm)."""
    algorithm: str = "ppo"
    merge: str = "weighted"
    merge_n: int | None = None
    distributor: str = "lsap"
    reward_region: str = "view"
    """The agents' reward: "view" (every cell seen at both steps) or "sprayed" (the cells the
    drone's water reached), both onboard (shared/reward.py); "team" (the activity's fire on the
    station's fused map, firefleet/team_reward.py); or "threat" (the fire threat the drone's own
    water removed, sim/threat_reward.py; simulator only, the one that learns: docs/results.md)."""
    greedy: bool = False
    """Train-time action selection; keep False (on-policy learning needs sampled actions)."""
    eval_every: int = 5
    eval_sizes: list[str] = msgspec.field(default_factory=lambda: ["medium"])
    eval_hotspots: list[int] = msgspec.field(default_factory=lambda: [10])
    eval_seeds: int = 3
    eval_cap_s: float = 900.0
    min_transitions: int = 32
    promotion: str = "validation"
    """How a trained version gets served: "validation" (the best validation score so far) or
    "staged" (it first flies on `rollout_share` of the fleet beside the incumbent and is
    promoted only if its live mean reward per step is not worse)."""
    rollout_share: float = 0.25
    shift_at: int = 0
    """After this many iterations every training and validation fire is shifted (`shift()`:
    the major change of the adaptation metrics, firefleet.shift); 0: never."""
    wind_shift_deg: float = 90.0
    """The shift turns the wind by this much..."""
    wind_shift_speed_factor: float = 1.0
    """...multiplies its speed by this..."""
    moisture_shift: float = 0.0
    """...and moves the fuel's ambient moisture by this (fraction of dry mass; negative = drier)."""
    ppo: dict = msgspec.field(default_factory=dict)
    """PPOConfig fields (ground_station/phase2/ppo.py); unknown names are errors. Its
    reward_scale and reward_clip apply to every algorithm."""
    a2c: dict = msgspec.field(default_factory=dict)
    """A2CConfig fields (ground_station/phase2/a2c.py)."""
    dqn: dict = msgspec.field(default_factory=dict)
    """DQNConfig fields (ground_station/phase2/dqn.py)."""

    def shift(self) -> Shift:
        return Shift(self.wind_shift_deg, self.wind_shift_speed_factor, self.moisture_shift)

    def ppo_config(self) -> PPOConfig:
        return _dataclass_from_table(PPOConfig, self.ppo, "ppo")

    def a2c_config(self) -> A2CConfig:
        return _dataclass_from_table(A2CConfig, self.a2c, "a2c")

    def dqn_config(self) -> DQNConfig:
        return _dataclass_from_table(DQNConfig, self.dqn, "dqn")

    def validate(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ConfigError(f"train config: {msg}")
        need(self.iterations >= 1, "`iterations` must be >= 1")
        need(self.agents >= 1, "`agents` must be >= 1")
        need(self.grid_cells >= 20, "`grid_cells` must be >= 20")
        need(self.seed_steps >= 1, "`seed_steps` must be >= 1")
        need(self.episode_s > 0, "`episode_s` must be > 0")
        need(self.eval_every >= 0, "`eval_every` must be >= 0 (0: never)")
        need(self.eval_seeds >= 1 and self.eval_cap_s > 0, "`eval_seeds` >= 1 and `eval_cap_s` > 0")
        need(self.mode in ("fresh", "continue"), f"`mode` must be 'fresh' or 'continue', got {self.mode!r}")
        need(self.algorithm in ALGORITHMS, f"`algorithm` must be one of {list(ALGORITHMS)}, got {self.algorithm!r}")
        need(self.distributor in DISTRIBUTORS, f"`distributor` must be one of {sorted(DISTRIBUTORS)}, got {self.distributor!r}")
        for s in self.train_sizes + self.eval_sizes:
            need(s in FIRE_SIZES_FU, f"unknown fire size {s!r}; expected one of {list(FIRE_SIZES_FU)}")
        need(bool(self.train_sizes and self.train_hotspots and self.eval_sizes and self.eval_hotspots), "size and hotspot lists must not be empty")
        need((self.scenario_seed + 1) * 1000 <= HELD_OUT_SEED_BASE, "`scenario_seed` too large: training seeds would reach the held-out range")
        try:
            MergeStrategy.parse(self.merge)
        except ValueError as e:
            raise ConfigError(f"train config: `merge`: {e}") from None
        need(self.merge_n is None or self.merge_n >= 1, "`merge_n` must be >= 1")
        need(self.promotion in ("validation", "staged"), f"`promotion` must be 'validation' or 'staged', got {self.promotion!r}")
        need(0.0 < self.rollout_share < 1.0, "`rollout_share` must be within (0, 1)")
        need(self.reward_region in (*REGIONS, "team", "threat"),
             f"`reward_region` must be one of {(*REGIONS, 'team', 'threat')}, got {self.reward_region!r}")
        need(0 <= self.shift_at <= self.iterations, "`shift_at` must be within 0..iterations")
        need(self.wind_shift_speed_factor > 0, "`wind_shift_speed_factor` must be > 0")
        need(-1.0 < self.moisture_shift < 1.0, "`moisture_shift` must be within (-1, 1)")
        need(not self.ppo_config().critic_state or self.algorithm == "ppo", "`ppo.critic_state` (centralised critic) is PPO's only")
        self.a2c_config()
        self.dqn_config()


def _dataclass_from_table(cls, table: dict, name: str):
    known = {f.name for f in dataclasses.fields(cls)}
    bad = sorted(set(table) - known)
    if bad:
        raise ConfigError(f"train config [{name}]: unknown key {bad[0]!r}; known: {sorted(known)}")
    try:
        return cls(**table)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"train config [{name}]: {e}") from None


def load_train_config(path: Path | None, overrides: dict | None = None) -> TrainConfig:
    raw: dict = {}
    if path is not None:
        try:
            raw = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise ConfigError(f"cannot read train config {path}: {e}") from None
    raw.update({k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        cfg = msgspec.convert(raw, TrainConfig)
    except msgspec.ValidationError as e:
        raise ConfigError(f"train config {path or '(defaults)'}: {e}") from None
    cfg.validate()
    return cfg


def to_toml(cfg: TrainConfig) -> str:
    lines = []
    for k, v in msgspec.structs.asdict(cfg).items():
        if k in ("ppo", "a2c", "dqn") or v is None:
            continue
        lines.append(f"{k} = {json.dumps(v)}")
    ppo = dataclasses.asdict(cfg.ppo_config())
    lines += ["", "[ppo]"] + [f"{k} = {json.dumps(v)}" for k, v in ppo.items() if v is not None]
    if cfg.algorithm == "a2c":
        lines += ["", "[a2c]"] + [f"{k} = {json.dumps(v)}" for k, v in dataclasses.asdict(cfg.a2c_config()).items()]
    if cfg.algorithm == "dqn":
        lines += ["", "[dqn]"] + [f"{k} = {json.dumps(v)}" for k, v in dataclasses.asdict(cfg.dqn_config()).items()]
    return "\n".join(lines) + "\n"


def validation_set(cfg: TrainConfig) -> list[EvalScenario]:
    return [EvalScenario(s, h, VALIDATION_SEED_BASE + i) for s in cfg.eval_sizes for h in cfg.eval_hotspots for i in range(cfg.eval_seeds)]


@dataclasses.dataclass
class TrainResult:
    curve: list[dict]
    updates: list[dict]
    bank_dir: Path
    served: dict[str, int]
    wall_s: float


def train(cfg: TrainConfig, out: Path, progress=None, argv: list[str] | None = None) -> TrainResult:
    """Run the regime; see the module docstring. Deterministic for (scenario_seed, policy_seed).
    `argv` (the command line, if any) goes into the report's header."""
    from firefleet.report.runs import TrainHistory

    started = time.time()
    hist = TrainHistory()
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(to_toml(cfg))
    wall0 = time.monotonic()
    bank = PolicyBank(out / "bank")
    bank.ensure_seeded(lambda: seed_actor(seed=cfg.policy_seed, steps=cfg.seed_steps), created_s=0.0)
    ppo_cfg = cfg.ppo_config()
    learner = SharedLearner(bank, ppo_cfg, cfg.merge, cfg.merge_n, algorithm=cfg.algorithm,
                            a2c_cfg=cfg.a2c_config(), dqn_cfg=cfg.dqn_config())
    say = progress or (lambda label, frac: None)
    newest: dict[str, int] = bank.versions()
    # Pin what is served now: without a pointer the bank would serve its newest version, and
    # a candidate must never become the incumbent just by being stored.
    for key, v in bank.served_versions().items():
        g, a = parse_bank_key(key)
        if not bank.is_pinned(g, a):
            bank.promote(g, a, v, "incumbent at the start of training")
    updates: list[dict] = []
    curve: list[dict] = []
    rollouts: list[dict] = []
    baseline: dict[bool, dict] = {}
    """Per-seed validation growth of the first snapshot validated (per world: before/after a shift)."""
    world: World | None = None
    vset = validation_set(cfg)

    def is_shifted(iteration: int) -> bool:
        return cfg.shift_at > 0 and iteration >= cfg.shift_at

    def validate(iteration: int, shifted: bool | None = None) -> None:
        snapshot = dict(newest)
        shifted = is_shifted(iteration) if shifted is None else shifted
        rows = evaluate([Arm("snapshot", "bank", str(bank.root))], vset, cfg.agents, cfg.eval_cap_s, grid_cells=cfg.grid_cells,
                        policies={"snapshot": store_from_bank(bank, versions=snapshot)}, shift=cfg.shift() if shifted else NO_SHIFT)
        growth = mean_ci(r.growth_km2 for r in rows)
        score = -growth.mean
        per_seed = {(r.scenario, r.seed): r.growth_km2 for r in rows}
        base = baseline.setdefault(shifted, per_seed)  # the first validation in this world
        change = paired_change(base, per_seed)
        for key, v in snapshot.items():
            if shifted != is_shifted(iteration):
                break  # the pre-change check at the shift scores nothing
            g, a = parse_bank_key(key)
            bank.record_eval(g, a, v, score, {"iteration": iteration, "metric": "-growth_km2 (validation)",
                                              "scenarios": [f"{s.name}/{s.seed}" for s in vset]})
            if cfg.promotion == "staged":
                continue  # served versions change only by their live returns
            if shifted and iteration == cfg.shift_at:
                # Scores of the old world do not rank policies for the new one: start over.
                bank.promote(g, a, v, f"world shifted ({cfg.shift().describe()}): re-baselined")
            else:
                bank.promote_if_better(g, a, v)
        curve.append({"iteration": iteration, "shifted": shifted, "growth_km2": growth.mean, "growth_lo": growth.lo, "growth_hi": growth.hi,
                      "change_pct": change.mean, "change_lo": change.lo, "change_hi": change.hi,
                      "containment_s": mean_ci(r.containment_s for r in rows).mean,
                      "water_l": mean_ci(r.water_l for r in rows).mean,
                      "fleet_return": mean_ci(r.returns.get("all", float("nan")) for r in rows).mean,
                      "versions": json.dumps(snapshot),
                      "served": json.dumps(bank.served_versions())})
        _write_rows(out / "curve.csv", curve)  # as it goes: an interrupted run keeps its curve
        log.info("validation after %d iterations: growth %.4f km2 [%.4f, %.4f]", iteration, growth.mean, growth.lo, growth.hi)

    def fleet_policies():
        if cfg.promotion != "staged":
            return store_from_bank(bank, versions=newest)
        return StagedPolicies(store_from_bank(bank), store_from_bank(bank, versions=newest), cfg.agents, cfg.rollout_share,
                              seed=cfg.scenario_seed)

    if cfg.eval_every:
        say("validating the seed policies", 0.0)
        validate(0)
    for it in range(cfg.iterations):
        seed = cfg.scenario_seed * 1000 + it
        if cfg.mode == "fresh" or world is None:
            size = cfg.train_sizes[it % len(cfg.train_sizes)]
            hot = cfg.train_hotspots[(it // len(cfg.train_sizes)) % len(cfg.train_hotspots)]
            sc = training_scenario(seed, size, hot, cfg.grid_cells)
            if is_shifted(it):
                sc = cfg.shift().apply(sc)
            world = World(sc, fleet_policies(),
                          WorldConfig(agents=cfg.agents, seed=seed, greedy=cfg.greedy, distributor=cfg.distributor,
                                      reward_region=cfg.reward_region, critic_state=ppo_cfg.critic_state))
        else:
            world.set_policies(fleet_policies())
        say(f"iteration {it + 1}/{cfg.iterations}: flying", it / cfg.iterations)
        res = world.run(cfg.episode_s, stop_when_contained=False)
        batches = world.end_episode(it)
        rets = returns_by_policy(batches)
        if cfg.promotion == "staged":
            served = bank.served_versions()
            for key, cand in newest.items():
                if cand == served[key]:
                    continue
                inc_r, cand_r, inc_n, cand_n = compare_rollout(batches, key, served[key], cand)
                g, a = parse_bank_key(key)
                if cand_n and inc_n and cand_r >= inc_r:
                    bank.promote(g, a, cand, f"staged rollout: live reward/step {cand_r:.3g} >= incumbent {inc_r:.3g}")
                else:
                    newest[key] = served[key]  # rejected: the next update starts from the incumbent
                rollouts.append({"iteration": it, "policy": key, "incumbent": served[key], "candidate": cand,
                                 "incumbent_reward": inc_r, "candidate_reward": cand_r, "incumbent_steps": inc_n,
                                 "candidate_steps": cand_n, "promoted": newest[key] == cand})
        if cfg.learning:
            say(f"iteration {it + 1}/{cfg.iterations}: learning", (it + 0.7) / cfg.iterations)
            by_key: dict[str, list[TrajectoryBatch]] = defaultdict(list)
            for b in batches:
                if b.actions.shape and b.actions.shape[0] > 0:
                    by_key[f"{b.group.key}/{b.activity_type.key}"].append(b)
            for key, bs in sorted(by_key.items()):
                if sum(b.actions.shape[0] for b in bs) < cfg.min_transitions:
                    continue
                g, a = parse_bank_key(key)
                parent = bank.served_versions()[key] if cfg.promotion == "staged" else newest[key]
                r = learner.update(g, a, bs, it, world.now_s, parent_version=parent)
                if r.manifest is None:
                    log.warning("iteration %d %s: no new version (%s)", it, key, r.reason)
                    continue
                newest[key] = r.manifest.version
                updates.append({"iteration": it, "policy": key, "version": r.manifest.version,
                                "train_return": rets.get(key, float("nan")),
                                **{k: v for k, v in r.stats.items() if isinstance(v, float)}})
        hist.returns.append(rets)
        hist.newest.append(dict(newest))
        hist.served.append(bank.served_versions())
        if it == cfg.iterations - 1:
            _keep_last_episode(hist, world, res, rets)
        log.info("iteration %d: burning %.3f fu, burnt %.3f km2, returns %s", it, res.burning_fu, res.burnt_km2, rets)
        if cfg.eval_every and (it + 1) == cfg.shift_at:
            say(f"iteration {it + 1}/{cfg.iterations}: validating before and after the wind shift", (it + 0.9) / cfg.iterations)
            validate(it + 1, shifted=False)
            validate(it + 1, shifted=True)
        elif cfg.eval_every and (it + 1) % cfg.eval_every == 0:
            say(f"iteration {it + 1}/{cfg.iterations}: validating", (it + 0.9) / cfg.iterations)
            validate(it + 1)
    if cfg.eval_every and cfg.iterations % cfg.eval_every != 0:
        validate(cfg.iterations)
    if not cfg.eval_every and cfg.promotion != "staged":  # nothing scored: serve the newest
        for key, v in newest.items():
            g, a = parse_bank_key(key)
            bank.promote(g, a, v, "newest (no validation)")
    _write_rows(out / "updates.csv", updates)
    _write_rows(out / "curve.csv", curve)
    if cfg.promotion == "staged":
        _write_rows(out / "rollouts.csv", rollouts)
    if curve:
        plot_curve(curve, out / "curve.png", f"{cfg.algorithm}, {cfg.merge}-N, reward {cfg.reward_region}, {cfg.agents} agents, "
                   f"{len(vset)} validation fires")
    from firefleet.report.html import RunInfo
    from firefleet.report.runs import train_report

    info = RunInfo.collect("train", argv, msgspec.structs.asdict(cfg), f"scenario {cfg.scenario_seed}, policy {cfg.policy_seed}",
                           started, time.time() - started)
    train_report(out / "report.html", info, curve, out / "curve.png" if curve else None, updates, hist)
    say("done", 1.0)
    return TrainResult(curve, updates, bank.root, bank.served_versions(), time.monotonic() - wall0)


def _keep_last_episode(hist, world: World, res, rets: dict[str, float]) -> None:
    """The last iteration's time series, its no-drone baseline and its final fire, for the report.

    The baseline is the world's scenario rebuilt and stepped alone up to the end of this
    iteration (with mode = "continue" that covers every iteration before it), sampled at the
    run's own times, then cut to this iteration's window."""
    from sim.timeline import FireSnapshot, no_drone_timeline

    tl = res.timeline
    tl.end_iteration(res.sim_s, rets)
    start = world.now_s - res.sim_s
    hist.last = tl
    hist.last_baseline = no_drone_timeline(world.sc.config, [start + t for t in tl.t_s]).window(start, world.now_s)
    hist.last_map = FireSnapshot.of(world.fire, world.now_s, world.vehicles.pos_en)


def _write_rows(path: Path, rows: list[dict]) -> None:
    if not rows:
        path.write_text("")
        return
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)


def plot_curve(curve: list[dict], path: Path, title: str) -> None:
    """Left: validation growth (mean, 95 % CI over seeds). Right: the paired change against
    the first validation, per seed, which is what a comparison of snapshots rests on."""
    import math

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.6), dpi=120)
    for shifted, style in ((False, "o-"), (True, "s--")):
        pts = [c for c in curve if bool(c.get("shifted", False)) == shifted]
        if not pts:
            continue
        label = "after the wind shift" if shifted else "newest policies"
        it = [c["iteration"] for c in pts]
        ax.plot(it, [c["growth_km2"] for c in pts], style, label=label)
        ax.fill_between(it, [c["growth_lo"] for c in pts], [c["growth_hi"] for c in pts], alpha=0.2)
        ch = [(c["iteration"], c["change_pct"], c["change_lo"], c["change_hi"]) for c in pts]
        bx.plot([x[0] for x in ch], [x[1] for x in ch], style, label=label)
        ok = [x for x in ch if math.isfinite(x[2])]
        if ok:
            bx.fill_between([x[0] for x in ok], [x[2] for x in ok], [x[3] for x in ok], alpha=0.2)
    ax.set_xlabel("training iteration")
    ax.set_ylabel("area burnt beyond the initial fire, km²")
    ax.set_title("validation growth (95 % CI over seeds)", fontsize=9)
    bx.axhline(0.0, color="grey", lw=0.8)
    bx.set_xlabel("training iteration")
    bx.set_ylabel("change vs the first validation, %")
    bx.set_title("paired change per seed (95 % CI); below 0 is better", fontsize=9)
    for a in (ax, bx):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
        a.xaxis.get_major_locator().set_params(integer=True)  # iterations are whole numbers
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=(
        "Train the fleet's policies with the two-phase loop in one process (deterministic for its seeds). "
        "Settings come from a TOML file (see experiments/configs/); flags override it."))
    p.add_argument("--config", type=Path, default=None, help="TOML settings (unknown keys are errors)")
    p.add_argument("--out", type=Path, default=Path("runs/train"), help="output directory (default runs/train)")
    p.add_argument("--iterations", type=int, default=None, help="override `iterations`")
    p.add_argument("--agents", type=int, default=None, help="override `agents`")
    p.add_argument("--merge", default=None, choices=[m.value for m in MergeStrategy], help="override `merge`")
    p.add_argument("--no-learning", action="store_true", help="fly without updating (the frozen arm)")
    p.add_argument("--policy-seed", type=int, default=None, help="override `policy_seed`")
    p.add_argument("--scenario-seed", type=int, default=None, help="override `scenario_seed`")
    p.add_argument("--no-progress", action="store_true", help="do not draw a progress bar")
    p.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    return p


def main(argv: list[str] | None = None, prog: str = "firefleet train") -> int:
    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    overrides = {"iterations": args.iterations, "agents": args.agents, "merge": args.merge,
                 "policy_seed": args.policy_seed, "scenario_seed": args.scenario_seed,
                 "learning": False if args.no_learning else None}
    try:
        cfg = load_train_config(args.config, overrides)
    except ConfigError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    from firefleet.demo import _Progress

    # One thread: the 2x128 networks gain nothing from more, and on a loaded 2-core machine
    # torch's thread pool contends with the simulator (measured ~10x slower forward passes).
    torch.set_num_threads(1)

    bar = _Progress(not args.no_progress)
    try:
        res = train(cfg, args.out, progress=bar, argv=sys.argv[1:] if argv is None else argv)
    finally:
        bar.close()
    print(json.dumps({"served": res.served, "wall_s": round(res.wall_s, 1), "curve": [
        {k: c[k] for k in ("iteration", "growth_km2", "growth_lo", "growth_hi")} for c in res.curve]}, indent=1))
    print(f"bank in {res.bank_dir}; curve in {args.out / 'curve.csv'} and {args.out / 'curve.png'}; "
          f"report in {args.out / 'report.html'}", file=sys.stderr)
    return 0
