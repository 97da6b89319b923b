"""The paper's adaptation metrics (appendix A.3.6, Table 1), measured on policy banks.

- **Stability KL**: how much the action distributions move under a *minor* perturbation of
  what the drones sense (wind within +-10 % and +-10 deg, fire intensities within +-0.02):
  mean over observations of KL(pi(.|o) || pi(.|o')) for the served policies.
- **Adaptation KL**: how far the policies moved to re-stabilise after a *major* change (the
  run's `firefleet.shift.Shift`: the wind turned by 90 deg, optionally stronger and the fuel
  drier): mean KL(pi_before(.|o) || pi_after(.|o)) over observations of the changed world,
  pi_before the policies served at the change, pi_after those served after re-training on it.
- **Adaptation iterations**: phase-1 -> phase-2 cycles after the change until the fleet is back
  at its pre-change effectiveness (None: not within the budget). Effectiveness is the validation
  growth *relative to the same validation fires flown without drones* (in the world of the
  time), so a change that makes every fire grow faster (or slower) is divided out: without
  that, a turn that makes the fires easier reads as "0 iterations" and a harder one never ends.

Observations come from flying the held-out scenarios (the same featurizer as the drones);
the policies are evaluated with ONNX Runtime, as the drones run them.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge_agent.policy.store import PolicyStore
from firefleet.evaluate import EvalScenario
from firefleet.shift import NO_SHIFT, Shift
from firefleet.world import PolicySource, World, WorldConfig
from ground_station.phase2.bank import parse_bank_key
from shared.codec import unpack_array
from shared.observation import LAYOUT
from sim.scenario import ScenarioConfig

S = LAYOUT.slices


@dataclass(frozen=True)
class ObservationSet:
    """Observations per "group/activity", as the drones recorded them."""

    obs: dict[str, np.ndarray]

    @property
    def size(self) -> int:
        return sum(len(v) for v in self.obs.values())


def collect_observations(policies: PolicySource, scenarios: Sequence[EvalScenario | ScenarioConfig], agents: int,
                         duration_s: float = 300.0, max_per_key: int = 4000, seed: int = 0) -> ObservationSet:
    """Fly each scenario for `duration_s` and keep (up to `max_per_key`) observations per policy key."""
    parts: dict[str, list[np.ndarray]] = {}
    for i, sc in enumerate(scenarios):
        cfg = sc.config() if isinstance(sc, EvalScenario) else sc
        world = World(cfg, policies, WorldConfig(agents=agents, seed=cfg.seed))
        world.run(duration_s, stop_when_contained=False)
        for b in world.end_episode(i):
            if not b.actions.shape or b.actions.shape[0] == 0:
                continue
            parts.setdefault(f"{b.group.key}/{b.activity_type.key}", []).append(unpack_array(b.obs, "float32", 2)[:-1])
    rng = np.random.default_rng(seed)
    out = {}
    for k, v in parts.items():
        a = np.concatenate(v)
        if len(a) > max_per_key:
            a = a[np.sort(rng.choice(len(a), max_per_key, replace=False))]
        out[k] = a
    return ObservationSet(out)


def perturb_minor(obs: np.ndarray, rng: np.random.Generator, wind_frac: float = 0.1, wind_deg: float = 10.0,
                  fire_abs: float = 0.02) -> np.ndarray:
    """Wind speed within +-wind_frac, direction within +-wind_deg, fire intensities within +-fire_abs."""
    o = obs.copy()
    w = o[:, S["wind"]].astype(np.float64)
    ang = np.radians(rng.uniform(-wind_deg, wind_deg, len(o)))
    scale = 1.0 + rng.uniform(-wind_frac, wind_frac, len(o))
    c, s = np.cos(ang), np.sin(ang)
    o[:, S["wind"]] = (np.stack([c * w[:, 0] - s * w[:, 1], s * w[:, 0] + c * w[:, 1]], axis=1) * scale[:, None]).astype(np.float32)
    patch = o[:, S["fire_patch"]]
    o[:, S["fire_patch"]] = np.clip(patch + rng.uniform(-fire_abs, fire_abs, patch.shape) * (patch > 0), 0.0, 1.0)
    return o


def _probs(store: PolicyStore, key: str, obs: np.ndarray) -> np.ndarray:
    runner = store.runner(*parse_bank_key(key))
    if runner is None:
        raise KeyError(f"no policy for {key}")
    logits = runner.logits(obs).astype(np.float64)
    logits -= logits.max(axis=1, keepdims=True)
    p = np.exp(logits)
    return p / p.sum(axis=1, keepdims=True)


def mean_kl(p: np.ndarray, q: np.ndarray) -> float:
    """Mean over rows of KL(p || q) in nats."""
    eps = 1e-12
    return float(np.mean(np.sum(p * (np.log(p + eps) - np.log(q + eps)), axis=1)))


def stability_kl(store: PolicyStore, observations: ObservationSet, seed: int = 0) -> dict[str, float]:
    """Per "group/activity" and "all" (observation-weighted): KL under minor perturbations."""
    rng = np.random.default_rng(seed)
    out, total, n = {}, 0.0, 0
    for key, obs in sorted(observations.obs.items()):
        kl = mean_kl(_probs(store, key, obs), _probs(store, key, perturb_minor(obs, rng)))
        out[key] = kl
        total += kl * len(obs)
        n += len(obs)
    out["all"] = total / max(n, 1)
    return out


def policy_kl(before: PolicyStore, after: PolicyStore, observations: ObservationSet) -> dict[str, float]:
    """Per "group/activity" and "all": KL(pi_before || pi_after) on the same observations."""
    out, total, n = {}, 0.0, 0
    for key, obs in sorted(observations.obs.items()):
        kl = mean_kl(_probs(before, key, obs), _probs(after, key, obs))
        out[key] = kl
        total += kl * len(obs)
        n += len(obs)
    out["all"] = total / max(n, 1)
    return out


def adaptation_iterations(pre_change: float, post_change_curve: Sequence[tuple[int, float]]) -> int | None:
    """Cycles after the change until the (relative) validation growth is back at or below its
    pre-change value; None when it never is within the curve."""
    for it, growth in post_change_curve:
        if growth <= pre_change:
            return it
    return None


def no_drone_growth(vset: Sequence[EvalScenario], grid_cells: int, cap_s: float, shift: Shift = NO_SHIFT) -> float:
    """Mean growth (km²) of the validation fires flown without drones: the yardstick that
    divides a shift's change of difficulty out of the adaptation iterations."""
    from firefleet.evaluate import Arm, evaluate

    rows = evaluate([Arm("none", "none")], vset, 0, cap_s, grid_cells=grid_cells, shift=shift)
    return float(np.mean([r.growth_km2 for r in rows]))


class NoDroneYardstick:
    """`no_drone_growth`, flown once per (validation fires, grid, cap, shift) and then remembered.

    The merge experiment measures nine runs whose validation fires and shift are the same; the
    yardstick is deterministic for them, so flying it again per run only costs time."""

    def __init__(self, measure: Callable[..., float] = no_drone_growth) -> None:
        self._measure = measure
        self._known: dict[tuple, float] = {}

    def growth(self, vset: Sequence[EvalScenario], grid_cells: int, cap_s: float, shift: Shift = NO_SHIFT) -> float:
        key = (tuple(vset), grid_cells, float(cap_s), shift)
        if key not in self._known:
            self._known[key] = self._measure(vset, grid_cells, cap_s, shift)
        return self._known[key]


class AdaptationError(ValueError):
    """A training run the adaptation metrics cannot be measured on (one line: what is missing)."""


def measure_run(run: Path, agents: int = 300, validation_fires: int = 2, duration_s: float = 300.0,
                yardstick: NoDroneYardstick | None = None) -> dict:
    """The three metrics of one `firefleet train` run made with `shift_at > 0`:

    pi_before = the versions validated at the shift (curve.csv, the pre-change row), pi_after =
    what the bank served at the last post-shift validation; observations from flying the run's
    first `validation_fires` validation fires (normal and turned wind) with pi_after, `duration_s` each.
    `yardstick` remembers the no-drone growths across runs of the same validation fires (the
    merge experiment passes one); without it they are flown here.
    Used by `firefleet eval --adaptation` and `firefleet experiment adaptation|merge`."""
    from firefleet.evaluate import store_from_bank
    from firefleet.train import load_train_config, validation_set
    from ground_station.phase2.bank import PolicyBank
    from shared.errors import ConfigError

    try:
        cfg = load_train_config(run / "config.toml")
        curve = list(csv.DictReader(open(run / "curve.csv")))
    except (ConfigError, OSError) as e:
        raise AdaptationError(str(e)) from None
    if cfg.shift_at <= 0:
        raise AdaptationError("the run has no wind shift (shift_at = 0)")
    bank = PolicyBank(run / "bank")
    pre = [r for r in curve if int(r["iteration"]) == cfg.shift_at and r["shifted"] == "False"]
    post = [r for r in curve if r["shifted"] == "True"]
    if not pre or not post:
        raise AdaptationError("curve.csv lacks the validations around the shift")
    before = store_from_bank(bank, versions=json.loads(pre[0]["versions"]))
    after = store_from_bank(bank, versions=json.loads(post[-1]["served"]))
    shift = cfg.shift()
    full_vset = validation_set(cfg)
    vset = full_vset[:validation_fires]
    n = min(agents, cfg.agents)
    obs_normal = collect_observations(after, [s.config(cfg.grid_cells) for s in vset], n, duration_s)
    obs_shift = collect_observations(after, [shift.apply(s.config(cfg.grid_cells)) for s in vset], n, duration_s)
    yardstick = yardstick or NoDroneYardstick()
    none_pre = yardstick.growth(full_vset, cfg.grid_cells, cfg.eval_cap_s)
    none_post = yardstick.growth(full_vset, cfg.grid_cells, cfg.eval_cap_s, shift)
    if none_pre <= 0 or none_post <= 0:
        raise AdaptationError(f"the validation fires do not grow without drones ({none_pre:.4g} / {none_post:.4g} km² "
                              "before / after the shift): no yardstick for the adaptation iterations")
    pre_rel = float(pre[0]["growth_km2"]) / none_pre
    post_rel = [(int(r["iteration"]) - cfg.shift_at, float(r["growth_km2"]) / none_post) for r in post]
    iters = adaptation_iterations(pre_rel, post_rel)
    return {
        "run": str(run),
        "merge": cfg.merge,
        "stability_kl": stability_kl(after, obs_normal)["all"],
        "adaptation_kl": policy_kl(before, after, obs_shift)["all"],
        "adaptation_iterations": iters,
        "post_shift_iterations": cfg.iterations - cfg.shift_at,
        "pre_change_growth_km2": float(pre[0]["growth_km2"]),
        "post_change_growth_km2": [float(r["growth_km2"]) for r in post],
        "no_drone_growth_km2": [none_pre, none_post],
        "pre_change_relative_growth": pre_rel,
        "post_change_relative_growth": [g for _, g in post_rel],
        "shift": shift.describe(),
        "observations": obs_normal.size + obs_shift.size,
    }
