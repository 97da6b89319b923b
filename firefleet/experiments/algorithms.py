"""Algorithms (the paper's Figure 6): the two-phase fleet's PPO, A2C and DQN against MAPPO
(Yu et al. 2022), MA-A2C and QMIX (Rashid et al. 2018) on the PettingZoo fire world
(`sim.env`, 25 agents), evaluation return with 95 % CIs over training seeds; beside it the
validation of the MARL baselines on mpe2 `simple_spread` (3 agents).

Arms
- `mappo`, `ma_a2c`, `qmix`: BenchMARL 1.5.2 (the `marl` extra), set to the papers by
  `firefleet/marl/configs/*.yaml` and `firefleet.marl.mappo` (value normalisation etc.).
- `two-phase ppo|a2c|dqn`: `firefleet.train.train` (phase 1 plans every report round, phase 2's
  SharedLearner refines one policy per (group, activity) from the behaviour-cloned Π⁰), on the
  same fires (size, hotspots, grid, episode length, reward "threat") as the env, trained in
  chunks on one bank so the curve has checkpoints.
- `random`: uniformly random actions (mask-respecting), the floor.

Every arm is scored by the same loop (`firefleet.marl.bench.evaluate_act`): deterministic
actions on the env's training fires `EVAL_SEED_BASE + k` (the env refuses held-out seeds;
training draws its fires at random from [0, 10 000), so an overlap is possible but unlikely),
per episode the mean over agents of each agent's undiscounted return. A "step" is one
decision step of the whole fleet (5 simulated s), what BenchMARL calls a frame.

`--quick` (CI): tiny budgets on a 40-cell grid with 12-step episodes; it checks only that the
pipeline produces well-formed results. Without benchmarl installed the command exits 2
saying so (the MARL arms need the `marl` extra).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firefleet.evaluate import MeanCI, mean_ci
from firefleet.experiments.output import Section, write_rows

NAME = "algorithms"
MARL_ARMS = ("mappo", "ma_a2c", "qmix")
OUR_ARMS = ("ppo", "a2c", "dqn")
LABELS = {"mappo": "MAPPO (BenchMARL)", "ma_a2c": "MA-A2C (BenchMARL)", "qmix": "QMIX (BenchMARL)",
          "ppo": "two-phase PPO", "a2c": "two-phase A2C", "dqn": "two-phase DQN", "random": "random"}
EVAL_SEED_BASE = 9000
MPE_EVAL_SEED_BASE = 7000
PAPER_MPE_BATCH = 3200
"""Yu et al.'s MPE batch: 128 rollout threads x 25 steps (configs/mappo.yaml)."""
PAPER_ROLLOUT_THREADS = 128
"""The validation collects from this many simple_spread copies in lockstep (fewer where the batch needs it)."""
SAME_SEED_COPIES = "8 serial copies, one seed"
"""How validation rows written before the `collection` column were collected (before 83b80a2):
BenchMARL's SerialEnv of 8 wrappers, all seeded alike, so every batch held one layout 8 times."""
MPE_PUBLISHED = -7.5
"""Yu et al.'s MAPPO on simple_spread (about -120 on the on-policy repository's scale) on
mpe2's scale (R_mpe2 ~ (R_onpolicy + 75) / 6; ../shared/notes/marl-baselines.md section 4)."""
MPE_PUBLISHED_FRAMES = 20_000_000
"""Yu et al.'s MPE budget (num_env_steps of train_mpe_spread.sh)."""


@dataclass(frozen=True)
class Scale:
    agents: int
    size: str
    hotspots: int
    grid_cells: int
    max_cycles: int
    steps: int
    """Training budget per arm and seed, in fleet decision steps."""
    checkpoints: int
    """Evaluations along the way (beside the one before training)."""
    eval_fires: int
    seeds: int
    seed_steps: int
    """Behaviour-cloning steps of the two-phase fleet's Π⁰."""
    mpe_frames: int
    mpe_algorithms: tuple[str, ...]
    mpe_eval: int
    mpe_batch: int | None = None
    """None: the paper's batch (configs/*.yaml); CI-sized runs use a smaller one."""
    dqn: tuple = ()
    """DQNConfig overrides of the two-phase DQN arm (CI-sized runs only)."""
    fire_batch: int | None = None
    """None: the YAML's frames per update on the fire world; CI-sized runs use a smaller one."""

    def env_kwargs(self) -> dict:
        return {"agents": self.agents, "size": self.size, "hotspots": self.hotspots, "grid_cells": self.grid_cells,
                "max_cycles": self.max_cycles, "reward": "threat"}


FULL = Scale(agents=25, size="small", hotspots=10, grid_cells=60, max_cycles=30, steps=2400, checkpoints=3, eval_fires=3,
             seeds=2, seed_steps=1500, mpe_frames=32_000, mpe_algorithms=("mappo",), mpe_eval=10)
"""The comparison at the issue's low end (2 000 - 20 000 steps): 2 400 steps = 80 episodes of
30 decision steps (150 simulated s) on a small fire, 60-cell grid (fast: the machine is 2
shared cores). The mpe2 validation's 32 000 frames (10 of the paper's batches) are 0.16 % of its 20M."""
QUICK = Scale(agents=25, size="small", hotspots=10, grid_cells=40, max_cycles=12, steps=48, checkpoints=1, eval_fires=1,
              seeds=1, seed_steps=200, mpe_frames=100, mpe_algorithms=("mappo",), mpe_eval=1, mpe_batch=48,
              dqn=(("gradient_steps", 25), ("target_update_every", 25)), fire_batch=24)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--part", choices=("all", "validation", "comparison", "report"), default="all",
                   help="validation (mpe2 simple_spread), comparison (the fire world), both, or report (only rebuild the "
                        "section); the section is built from both parts' CSVs in OUT, so the parts can run separately")
    p.add_argument("--steps", type=int, default=None, help="training steps per arm and seed (default 2400; quick: 48)")
    p.add_argument("--arms", nargs="+", choices=(*MARL_ARMS, *OUR_ARMS), default=None, help="arms (default all six)")
    p.add_argument("--mpe-frames", type=int, default=None, help="validation frames (default 32000; quick: 100)")
    p.add_argument("--first-seed", type=int, default=0,
                   help="training seeds first-seed ... first-seed + seeds - 1 (another invocation's seeds in OUT are kept)")
    p.add_argument("--resume", action="store_true",
                   help="validation: go on from the newest checkpoint in OUT (written every 200 000 frames), e.g. "
                        "towards the paper's 20M frames across several sittings; with --mpe-frames at or below what the "
                        "checkpoint holds, its policy is evaluated and reported as it is (a snapshot of a running run)")
    p.add_argument("--mpe-batch", type=int, default=None,
                   help="validation frames per MAPPO update (default the paper's 3200; quick: 48; collected from gcd(batch, 128) copies in lockstep); a run with another "
                        "batch is kept beside the paper-batch one in OUT")


def _scale(args: argparse.Namespace) -> Scale:
    s = QUICK if args.quick else FULL
    if args.seeds is not None:
        s = dataclasses.replace(s, seeds=args.seeds)
    if args.steps is not None:
        s = dataclasses.replace(s, steps=args.steps)
    if args.mpe_frames is not None:
        s = dataclasses.replace(s, mpe_frames=args.mpe_frames)
    if args.mpe_batch is not None:
        s = dataclasses.replace(s, mpe_batch=args.mpe_batch)
    if s.mpe_batch is not None and s.mpe_batch < 25:
        raise ValueError("--mpe-batch must be >= 25 (one simple_spread episode)")
    if s.seeds < 1 or s.steps < s.max_cycles or s.mpe_frames < 1:
        raise ValueError(f"--seeds must be >= 1, --steps >= one episode ({s.max_cycles}), --mpe-frames >= 1")
    return s


def _need_benchmarl() -> None:
    try:
        import benchmarl  # noqa: F401
    except ImportError:
        raise ValueError("the MARL baselines need BenchMARL: pip install torch==2.13.0 -e '.[marl]' "
                         "(docs/results.md, algorithms)") from None


# -- the two-phase arms ----------------------------------------------------------------------
def _bank_act(bank_root: Path):
    """Act with the bank's served policies, per agent the (group, activity) line its
    observation's one-hots name; greedy (the policy's mode), like the MARL arms."""
    from firefleet.evaluate import store_from_bank
    from ground_station.phase2.bank import PolicyBank
    from shared.activities import ActivityType
    from shared.groups import Group
    from shared.observation import LAYOUT

    store = store_from_bank(PolicyBank(bank_root))
    s_act, s_grp = LAYOUT.slices["activity"], LAYOUT.slices["group"]
    rng = np.random.default_rng(0)

    def act(obs: dict, infos: dict) -> dict:
        agents = list(obs)
        o = np.stack([obs[a]["obs"] for a in agents]).astype(np.float32)
        acts = np.zeros(len(agents), np.int64)
        line_act, line_grp = o[:, s_act].argmax(1), o[:, s_grp].argmax(1)
        for g in Group:
            for at in ActivityType:
                idx = np.flatnonzero((line_grp == int(g)) & (line_act == int(at)))
                if idx.size:
                    acts[idx] = store.runner(g, at).sample(o[idx], rng, greedy=True)[0]
        return {a: int(acts[i]) for i, a in enumerate(agents)}

    return act


def _train_ours(algorithm: str, sc: Scale, seed: int, out: Path, env, progress) -> dict:
    from firefleet.marl.bench import evaluate_act
    from firefleet.train import TrainConfig, train
    from ground_station.phase2.bank import PolicyBank
    from ground_station.phase2.seed import seed_actor

    shutil.rmtree(out, ignore_errors=True)
    episodes = sc.steps // sc.max_cycles
    chunks = np.array_split(np.arange(episodes), max(1, min(sc.checkpoints, episodes)))
    seeds = [EVAL_SEED_BASE + k for k in range(sc.eval_fires)]
    t0 = time.monotonic()
    curve, done, eval_s = [], 0, 0.0
    for c, chunk in enumerate(chunks):
        # train() draws fires scenario_seed * 1000 + iteration, below the held-out range (scenario_seed <= 9)
        cfg = TrainConfig(iterations=len(chunk), agents=sc.agents, episode_s=sc.max_cycles * 5.0, train_sizes=[sc.size],
                          train_hotspots=[sc.hotspots], grid_cells=sc.grid_cells, scenario_seed=1 + (seed * len(chunks) + c) % 9,
                          policy_seed=seed, seed_steps=sc.seed_steps, algorithm=algorithm, reward_region="threat", eval_every=0,
                          dqn=dict(sc.dqn))
        cfg.validate()
        if c == 0:  # Π⁰ before any update: the curve's first point
            bank = PolicyBank(out / "bank")
            bank.ensure_seeded(lambda: seed_actor(seed=seed, steps=sc.seed_steps), created_s=0.0)
            t = time.monotonic()
            curve.append((0, float(np.mean(evaluate_act(env, _bank_act(out / "bank"), seeds)))))
            eval_s += time.monotonic() - t
        train(cfg, out)
        done += len(chunk) * sc.max_cycles
        t = time.monotonic()
        rets = evaluate_act(env, _bank_act(out / "bank"), seeds)
        eval_s += time.monotonic() - t
        curve.append((done, float(np.mean(rets))))
        if progress:
            progress(f"two-phase {algorithm} seed {seed}: {done} steps, eval return {np.mean(rets):.3f}")
    return {"curve": curve, "final": rets, "wall_s": time.monotonic() - t0, "eval_s": eval_s, "steps": done}


# -- run -------------------------------------------------------------------------------------
def _say(msg: str) -> None:
    print(f"[algorithms] {msg}", flush=True)


VALIDATION_EVAL_FRAMES = 500_000
"""The validation's curve: an evaluation every eighth of the run, at least every this many frames."""
VALIDATION_CHECKPOINT_FRAMES = 200_000
"""How often the validation writes a checkpoint (about 12 min of MAPPO on simple_spread here), so a
stopped run loses little and `--resume` can carry it to the paper's 20M frames."""


def _validation(sc: Scale, out: Path, resume: bool = False) -> None:
    from firefleet.marl.bench import EnvSpec, Say, random_returns, train_arm

    batch = sc.mpe_batch or PAPER_MPE_BATCH
    # collected from copies in lockstep, as the paper's rollout threads (3200 = 128 x 25)
    env = EnvSpec("simple_spread", {"N": 3, "max_cycles": 25, "local_ratio": 0.5}, 25, batched=math.gcd(batch, PAPER_ROLLOUT_THREADS))
    seeds = [MPE_EVAL_SEED_BASE + k for k in range(sc.mpe_eval)]
    rows, curve = [], []
    rnd = random_returns(env, seeds, n_actions=5)
    rows.append({"algorithm": "random", "batch": 0, "seed": 0, "frames": 0, "eval_return": float(np.mean(rnd)), "wall_s": 0.0})
    for algo in sc.mpe_algorithms:
        r = train_arm(algo, env, 0, sc.mpe_frames, seeds, max(1, min(sc.mpe_frames // 8, VALIDATION_EVAL_FRAMES)), out / "benchmarl" / f"mpe_{algo}_{batch}",
                      Say(f"algorithms simple_spread {algo}"), frames_per_batch=sc.mpe_batch,
                      checkpoint_every=min(VALIDATION_CHECKPOINT_FRAMES, max(1, sc.mpe_frames // 8)), resume=resume)
        collection = f"{env.batched} copies in lockstep, own seeds"
        rows.append({"algorithm": algo, "batch": batch, "seed": 0, "frames": r.frames, "eval_return": float(np.mean(r.final)),
                     "wall_s": round(r.wall_s, 1), "collection": collection})
        curve += [{"algorithm": algo, "batch": batch, "seed": 0, "frames": f, "eval_return": v, "collection": collection}
                  for f, v in r.curve]
    _merge_keyed(out / f"{NAME}_validation.csv", rows, VALIDATION_KEY)
    _merge_keyed(out / f"{NAME}_validation_curve.csv", curve, VALIDATION_KEY)


def _comparison(sc: Scale, arms: list[str], out: Path, first_seed: int = 0) -> None:
    from firefleet.marl.bench import EnvSpec, Say, random_returns, train_arm

    env = EnvSpec("firefleet", sc.env_kwargs(), sc.max_cycles)
    seeds = [EVAL_SEED_BASE + k for k in range(sc.eval_fires)]
    rows, curve = [], []
    rnd = random_returns(env, seeds, n_actions=18)
    rows.append({"arm": "random", "seed": 0, "budget": 0, "steps": 0, "eval_return": float(np.mean(rnd)), "wall_s": 0.0, "eval_s": 0.0})
    for seed in range(first_seed, first_seed + sc.seeds):
        for arm in arms:
            _say(f"seed {seed}: {arm}")
            if arm in MARL_ARMS:
                r = train_arm(arm, env, seed, sc.steps, seeds, max(1, sc.steps // sc.checkpoints),
                              out / "benchmarl" / f"{arm}_{seed}", Say(f"algorithms {arm} seed {seed}"),
                              frames_per_batch=sc.fire_batch)
                res = {"curve": r.curve, "final": r.final, "wall_s": r.wall_s, "eval_s": r.eval_s, "steps": r.frames}
            else:
                res = _train_ours(arm, sc, seed, out / "two_phase" / f"{arm}_{seed}", env, _say)
            rows.append({"arm": arm, "seed": seed, "budget": sc.steps, "steps": res["steps"], "eval_return": float(np.mean(res["final"])),
                         "wall_s": round(res["wall_s"], 1), "eval_s": round(res["eval_s"], 1)})
            curve += [{"arm": arm, "seed": seed, "budget": sc.steps, "steps": f, "eval_return": v} for f, v in res["curve"]]
            # as it goes: an interrupted full run keeps the seeds it finished; rows of other
            # (arm, seed, budget) triples already in OUT (another invocation's --arms, --steps) are kept
            _merge_rows(out / f"{NAME}.csv", rows)
            _merge_rows(out / f"{NAME}_curve.csv", curve)


def _merge_rows(path: Path, rows: list[dict]) -> None:
    """Write `rows` over the file's rows of the same (arm, seed, budget), keeping the others."""
    _merge_keyed(path, rows, ("arm", "seed", "budget"))


def _budget(r: dict) -> int:
    """A row's training budget; rows written before the budget column were all of the default's."""
    b = r.get("budget")
    return int(b) if b not in (None, "") else (0 if r["arm"] == "random" else FULL.steps)


VALIDATION_KEY = ("algorithm", "batch", "collection")


def _batch(r: dict) -> int:
    """A validation row's frames per update; rows from before the column: the paper's batch (random: 0)."""
    b = r.get("batch")
    return int(b) if b not in (None, "") else (0 if r["algorithm"] == "random" else PAPER_MPE_BATCH)


def _collection(r: dict) -> str:
    """How a validation row's frames were collected; rows from before the column: `SAME_SEED_COPIES`."""
    return r.get("collection") or ("-" if r["algorithm"] == "random" else SAME_SEED_COPIES)


def _merge_keyed(path: Path, rows: list[dict], key: tuple[str, ...]) -> None:
    import csv

    def k(r: dict) -> tuple:
        return tuple(str(r.get(f, "")) for f in key)

    mine = {k(r) for r in rows}
    kept = _read(path)
    if "budget" in key:
        for r in kept:
            r["budget"] = str(_budget(r))
    kept = [r for r in kept if k(r) not in mine]
    if key == VALIDATION_KEY:  # rows written before the batch / collection columns: the paper's batch, 8 copies
        for r in rows + kept:
            r["collection"] = _collection(r)
            r["batch"] = str(_batch(r))
        mine = {k(r) for r in rows}
        kept = [r for r in kept if k(r) not in mine]
    fields = list(dict.fromkeys([f for r in kept + rows for f in r]))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, restval="")
        w.writeheader()
        w.writerows(kept + rows)


def _read(path: Path) -> list[dict]:
    import csv

    if not path.exists():
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


def _plots(rows: list[dict], curve: list[dict], vcurve: list[dict], vrows: list[dict], out: Path) -> list[Path]:
    from matplotlib.figure import Figure

    files = []
    budgets = _budgets(rows)
    series = [(a, b) for b in budgets for a in (*OUR_ARMS, *MARL_ARMS) if any(r["arm"] == a and _budget(r) == b for r in rows)]

    def name(a: str, b: int) -> str:
        return LABELS[a] + (f", {b} steps" if len(budgets) > 1 else "")

    rnd = [float(r["eval_return"]) for r in rows if r["arm"] == "random"]
    if series:
        fig = Figure(figsize=(11, 4.2))
        ax, bx = fig.subplots(1, 2)
        for a, b in series:
            pts: dict[int, list[float]] = {}
            for r in curve:
                if r["arm"] == a and _budget(r) == b:
                    pts.setdefault(int(r["steps"]), []).append(float(r["eval_return"]))
            xs = sorted(pts)
            cis = [mean_ci(pts[x]) for x in xs]
            ax.plot(xs, [c.mean for c in cis], marker="o", label=name(a, b), color=f"C{(*OUR_ARMS, *MARL_ARMS).index(a)}",
                    ls="-" if b == budgets[-1] else "--")
            lo = [c.lo if math.isfinite(c.lo) else c.mean for c in cis]
            hi = [c.hi if math.isfinite(c.hi) else c.mean for c in cis]
            ax.fill_between(xs, lo, hi, alpha=0.15)
        if rnd:
            ax.axhline(rnd[0], color="grey", ls="--", label="random")
        ax.set_xlabel("training steps (fleet decision steps)")
        ax.set_ylabel("evaluation return per agent")
        ax.set_title("learning curves (mean, 95 % CI over seeds)")
        ax.legend(fontsize=7)
        cis = [mean_ci(float(r["eval_return"]) for r in rows if r["arm"] == a and _budget(r) == b) for a, b in series]
        err = [[c.mean - c.lo if math.isfinite(c.lo) else 0 for c in cis], [c.hi - c.mean if math.isfinite(c.hi) else 0 for c in cis]]
        bx.bar(range(len(series)), [c.mean for c in cis], yerr=err, capsize=4,
               color=["C0" if a in OUR_ARMS else "C1" for a, _ in series])
        if rnd:
            bx.axhline(rnd[0], color="grey", ls="--")
        bx.set_xticks(range(len(series)), [name(a, b).replace(" (BenchMARL)", "") for a, b in series], rotation=25, fontsize=7)
        bx.set_ylabel("final evaluation return per agent")
        bx.set_title("after training (95 % CI over seeds)")
        fig.tight_layout()
        p = out / f"{NAME}_fire.png"
        fig.savefig(p, dpi=110)
        files.append(p)
    if vcurve:
        fig = Figure(figsize=(5.5, 4))
        ax = fig.subplots()
        for algo, b, c in sorted({(r["algorithm"], str(_batch(r)), _collection(r)) for r in vcurve}):
            pts = sorted((int(r["frames"]), float(r["eval_return"])) for r in vcurve
                         if r["algorithm"] == algo and str(_batch(r)) == b and _collection(r) == c)
            ax.plot([f for f, _ in pts], [v for _, v in pts], marker="o" if len(pts) < 20 else None,
                    ls=":" if c == SAME_SEED_COPIES else "-", label=f"{LABELS[algo]}, {b} frames/update, {c}")
        for r in vrows:
            if r["algorithm"] == "random":
                ax.axhline(float(r["eval_return"]), color="grey", ls="--", label="random")
        ax.axhline(MPE_PUBLISHED, color="green", ls=":", label="Yu et al. MAPPO (20M steps), mpe2 scale")
        ax.set_xlabel("frames")
        ax.set_ylabel("evaluation return per agent")
        ax.set_title("validation: mpe2 simple_spread, 3 agents")
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = out / f"{NAME}_validation.png"
        fig.savefig(p, dpi=110)
        files.append(p)
    return files


def _budgets(rows: list[dict]) -> list[int]:
    return sorted({_budget(r) for r in rows if r["arm"] != "random"})


def _table(rows: list[dict], curve: list[dict]) -> str:
    lines = ["| arm | seeds | steps | before training | after training (95 % CI over seeds) | wall s per seed |",
             "|---|---|---|---|---|---|"]
    rnd = [r for r in rows if r["arm"] == "random"]
    if rnd:
        lines.append(f"| {LABELS['random']} | - | 0 | - | {float(rnd[0]['eval_return']):.3f} | 0 |")
    for b in _budgets(rows):
        for a in (*OUR_ARMS, *MARL_ARMS):
            rs = [r for r in rows if r["arm"] == a and _budget(r) == b]
            if not rs:
                continue
            ci: MeanCI = mean_ci(float(r["eval_return"]) for r in rs)
            before = [float(c["eval_return"]) for c in curve if c["arm"] == a and _budget(c) == b and int(c["steps"]) == 0]
            wall = np.mean([float(r["wall_s"]) for r in rs])
            lines.append(f"| {LABELS[a]} | {len(rs)} | {b} | {f'{np.mean(before):.3f}' if before else '-'} | {ci.fmt(3)} | {wall:.0f} |")
    return "\n".join(lines) + "\n"


def _verdict(rows: list[dict]) -> str:
    """The paper's Figure 6 claim against these numbers, per training budget, in words computed from them."""
    text = ("\nThe paper (Figure 6): the two-phase algorithms significantly outperform MAPPO, MA-A2C and QMIX, PPO the best "
            "of them, with much wider CIs for the MARL baselines, at budgets of 2 000 to 20 000 steps.")
    verdicts = []
    for b in _budgets(rows):
        def ci(a: str) -> MeanCI:
            return mean_ci(float(r["eval_return"]) for r in rows if r["arm"] == a and _budget(r) == b)

        ours = [a for a in OUR_ARMS if ci(a).n]
        theirs = [a for a in MARL_ARMS if ci(a).n]
        if not ours or not theirs:
            continue
        best_ours = max(ours, key=lambda a: ci(a).mean)
        best_theirs = max(theirs, key=lambda a: ci(a).mean)
        worst_ours = min(ours, key=lambda a: ci(a).mean)
        o, t = ci(worst_ours), ci(best_theirs)
        every = o.mean > t.mean
        # separated in the direction found: ours above theirs, or theirs above ours
        lower, upper = (t, o) if every else (o, t)
        sep = o.n >= 2 and t.n >= 2 and math.isfinite(lower.hi) and math.isfinite(upper.lo) and upper.lo > lower.hi
        verdicts.append(every)
        pair = f"({LABELS[best_theirs]}, {t.fmt(3)}; the weakest two-phase arm, {LABELS[worst_ours]}: {o.fmt(3)})"
        text += (f" At {b} steps ({', '.join(LABELS[a] for a in ours)} against {', '.join(LABELS[a] for a in theirs)}): "
                 + (f"every two-phase arm is above the best MARL baseline {pair}" if every else
                    f"the best MARL baseline is above the weakest two-phase arm {pair}")
                 + (", with non-overlapping 95 % CIs" if sep else ", CIs not separable at these seed counts")
                 + (f"; the best two-phase arm is {LABELS[best_ours]}" if len(ours) > 1 else "")
                 + _best_against_best(rows, b, best_ours, best_theirs) + ".")
    if not verdicts:
        return ""
    text += (" Much of the gap is the two-phase fleet's start: its Π⁰ (the 'before training' column) is "
             "cloned from the scripted teacher, and phase 1 gives each drone a target, while the MARL baselines start "
             "from scratch; a deterministic evaluation of a barely trained MARL policy sends every drone the same "
             "way (its mode), which can score 0. "
             + ("The claim's direction is confirmed at every budget run here.\n" if all(verdicts) else
                "The claim is not confirmed at every budget run here.\n"))
    return text


def _best_against_best(rows: list[dict], budget: int, ours: str, theirs: str, alpha: float = 0.05) -> str:
    """The best arm of each side at one budget, by Welch's t-test over training seeds (words)."""
    from scipy import stats as sstats

    a = [float(r["eval_return"]) for r in rows if r["arm"] == ours and _budget(r) == budget]
    b = [float(r["eval_return"]) for r in rows if r["arm"] == theirs and _budget(r) == budget]
    if len(a) < 2 or len(b) < 2:
        return ""
    p = float(sstats.ttest_ind(a, b, equal_var=False).pvalue)
    diff = float(np.mean(a) - np.mean(b))
    head = f"; best against best, {LABELS[ours]} − {LABELS[theirs]} = {diff:+.1f} (Welch's t-test over seeds, p = {p:.2g}): "
    if not p < alpha:
        return head + "no significant difference"
    return head + ("the two-phase arm significantly above" if diff > 0 else "the MARL baseline significantly above")


def _vverdict(vrows: list[dict], vcurve: list[dict]) -> str:
    """What the longest paper-batch MAPPO run says about the baseline, in words computed from it."""
    rnd = next((float(r["eval_return"]) for r in vrows if r["algorithm"] == "random"), None)
    runs = [r for r in vrows if r["algorithm"] == "mappo" and _batch(r) == PAPER_MPE_BATCH]
    if rnd is None or not runs:
        return ""
    # a run whose copies played different episodes, when there is one: the same-seed runs saw 1/8 of the layouts
    runs = [r for r in runs if _collection(r) != SAME_SEED_COPIES] or runs
    r = max(runs, key=lambda r: int(r["frames"]))
    frames, ret, wall = int(r["frames"]), float(r["eval_return"]), float(r["wall_s"])
    pts = sorted((int(c["frames"]), float(c["eval_return"])) for c in vcurve
                 if c["algorithm"] == "mappo" and _batch(c) == PAPER_MPE_BATCH
                 and _collection(c) == _collection(r))
    half = min(pts, key=lambda p: abs(p[0] - frames / 2)) if pts else None
    text = (f"\nThe longest run at the paper's batch ({_collection(r)}): {frames} frames ({100.0 * frames / MPE_PUBLISHED_FRAMES:.1f} % of the "
            f"paper's 20M), evaluation return {ret:.2f}, {_gap_closed(ret, rnd):.0f} % of the way from random ({rnd:.2f}) to "
            f"the published ≈ {MPE_PUBLISHED}")
    if half is not None and half[0] < frames:
        text += f"; at {half[0]} frames it was {half[1]:.2f} ({_gap_closed(half[1], rnd):.0f} %)"
    if wall > 0 and frames > 0:
        text += f". At this run's {wall / frames * 1e4:.0f} s per 10 000 frames the paper's budget would take {wall / frames * MPE_PUBLISHED_FRAMES / 3600:.0f} h per seed"
    return text + ".\n"


def _gap_closed(ret: float, random_ret: float) -> float:
    """Share (%) of the way from the random policy's return to the published MAPPO return."""
    return 100.0 * (ret - random_ret) / (MPE_PUBLISHED - random_ret)


def _vtable(vrows: list[dict]) -> str:
    rnd = next((float(r["eval_return"]) for r in vrows if r["algorithm"] == "random"), None)
    lines = ["| policy | frames per update | collected from | frames | evaluation return per agent | random → published gap closed, % | wall s |",
             "|---|---|---|---|---|---|---|"]
    for r in vrows:
        b = str(_batch(r))
        gap = f"{_gap_closed(float(r['eval_return']), rnd):.0f}" if rnd is not None and r["algorithm"] != "random" else "-"
        lines.append(f"| {LABELS[r['algorithm']]} | {b if b != '0' else '-'} | {_collection(r)} | {r['frames']} | {float(r['eval_return']):.2f} | "
                     f"{gap} | {float(r['wall_s']):.0f} |")
    lines.append(f"| Yu et al. 2022 MAPPO, 20M steps (≈ −120 on the on-policy scale) | {PAPER_MPE_BATCH} | 128 rollout threads | 20 000 000 | "
                 f"≈ {MPE_PUBLISHED} | 100 | - |")
    return "\n".join(lines) + "\n"


def _markdown(sc: Scale, args: argparse.Namespace, rows: list[dict], vrows: list[dict], wall_s: float, images: list[Path],
              out_dir: Path) -> str:
    from importlib.metadata import PackageNotFoundError, version

    from firefleet.report.html import machine_info

    def ver(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "(not installed)"

    m = machine_info()
    q = " (--quick: checks the pipeline only; these numbers mean nothing)" if args.quick else ""
    md = [f"### Algorithms (Figure 6): two-phase PPO/A2C/DQN vs MAPPO, MA-A2C, QMIX{q}\n"]
    md.append(f"The PettingZoo fire world `sim.env.parallel_env(agents={sc.agents}, size={sc.size!r}, hotspots={sc.hotspots}, "
              f"grid_cells={sc.grid_cells}, max_cycles={sc.max_cycles}, reward='threat')`; each arm trained for the "
              "table's fleet decision steps (5 simulated s each; whole episodes/batches) per seed, then evaluated with "
              f"deterministic actions on {sc.eval_fires} fixed training fires (env seeds {EVAL_SEED_BASE}…): the mean over "
              "agents of each agent's episode return. 95 % CIs over training seeds (Student t). MARL baselines: BenchMARL "
              f"{ver('benchmarl')} on torchrl {ver('torchrl')}, torch {ver('torch')}, set to the papers in `firefleet/marl/configs/` (MAPPO with value normalisation, "
              "advantage normalisation, Huber δ = 10, agent-specific critic input; MA-A2C the same without clipping, one "
              "pass; QMIX's hypernetwork mixer, embed 32, hard target updates every 200 episodes, ε 1 → 0.05, Adam not "
              "RMSprop, MLP not GRU agents). Two-phase arms: `firefleet train` on the same fires (phase 1 every report "
              f"round, phase 2 per (group, activity) from the behaviour-cloned Π⁰ of {sc.seed_steps} steps, so their curves "
              "start from the cloned teacher, the MARL arms from scratch).\n")
    if rows:
        md.append(_table(rows, _read(out_dir / f"{NAME}_curve.csv")))
        md.append(_verdict(rows))
        md.append(f"\n![algorithms]({NAME}_fire.png)\n")
    else:
        md.append("\n(comparison not run: `--part comparison`)\n")
    md.append("\n**Validation** of the MARL baselines on mpe2 `simple_spread_v3` (N = 3, local_ratio 0.5, 25 steps, "
              f"discrete actions): MAPPO with the paper's settings, its batch of {PAPER_MPE_BATCH} frames (128 threads × 25; "
              "\"collected from\" says how: since 83b80a2 copies in lockstep, `firefleet.marl.batched`, each with its own seed; "
              f"before, \"{SAME_SEED_COPIES}\": BenchMARL's serial copies were all seeded alike and played the same episodes) "
              "and, where a row says so, a smaller batch (more updates in the same frames), 10 epochs, 1 minibatch, one "
              "seed, at a budget below the paper's 20M steps; evaluated with "
              f"deterministic actions on {sc.mpe_eval} fixed episodes (seeds {MPE_EVAL_SEED_BASE}…), the mean per-agent return. "
              "The published figure is converted to mpe2's scale as in `../shared/notes/marl-baselines.md` §4 "
              "(R_mpe2 ≈ (R_onpolicy + 75) / 6).\n\n")
    vrows = sorted(vrows, key=lambda r: (r["algorithm"] != "random", r["algorithm"], -int(r.get("batch") or 0)))
    md.append(_vtable(vrows) if vrows else "(validation not run: `--part validation`)\n")
    md.append(_vverdict(vrows, _read(out_dir / f"{NAME}_validation_curve.csv")))
    if vrows:
        md.append(f"\n![validation]({NAME}_validation.png)\n")
    runs = (out_dir / f"{NAME}_runs.txt").read_text().strip().splitlines() if (out_dir / f"{NAME}_runs.txt").exists() else []
    md.append(f"\nMachine: {m['host']} ({m['platform']}, {m['cpus']} CPUs, Python {m['python']}); report written "
              f"{time.strftime('%Y-%m-%d')}. The runs whose CSVs this section reads (wall time, 1-min load average at "
              "their end, what else ran beside them):\n\n" + "".join(f"- {r}\n" for r in runs)
              + f"\nThis section: `{args.command_line}` (commit {m['commit']}).\n")
    return "".join(md)


def run(args: argparse.Namespace, out: Path) -> Section:
    sc = _scale(args)
    if args.part != "report":
        _need_benchmarl()
    # the baselines first, then ours: an interrupted run keeps the most-asked-for arms
    arms = list(args.arms) if args.arms else ["mappo", "qmix", "ppo", "ma_a2c", "a2c", "dqn"]
    t0 = time.monotonic()
    if args.part in ("all", "validation"):
        _validation(sc, out, args.resume)
    if args.part in ("all", "comparison"):
        if args.first_seed < 0:
            raise ValueError(f"--first-seed must be >= 0, got {args.first_seed}")
        _comparison(sc, arms, out, args.first_seed)
    if args.part != "report":
        import os

        with open(out / f"{NAME}_runs.txt", "a") as f:
            f.write(f"`{args.command_line}`: {time.monotonic() - t0:.0f} s, load {os.getloadavg()[0]:.1f}\n")
    rows, curve = _read(out / f"{NAME}.csv"), _read(out / f"{NAME}_curve.csv")
    vrows, vcurve = _read(out / f"{NAME}_validation.csv"), _read(out / f"{NAME}_validation_curve.csv")
    images = _plots(rows, curve, vcurve, vrows, out)
    files = [p for p in (out / f"{NAME}.csv", out / f"{NAME}_curve.csv", out / f"{NAME}_validation.csv",
                         out / f"{NAME}_validation_curve.csv") if p.exists()] + images
    return Section(NAME, _markdown(sc, args, rows, vrows, time.monotonic() - t0, images, out), files)
