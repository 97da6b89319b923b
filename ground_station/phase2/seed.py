"""The initial population Pi^0(b): every policy in the bank starts as a behaviour-cloned copy
of the scripted fire fighter (`shared.heuristic.heuristic_actions`).

The paper's drones use "a pre-trained population policy bank" (A.3.3); cloning the
heuristic gives version 1 of each (group, activity) policy a behaviour that already flies
to its activity and sprays over fire, so the first merged trajectories carry signal.
Training needs no simulator: observations are sampled synthetically from the layout in
`shared.observation` (so the station never imports `sim`), labelled by the heuristic.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ground_station.phase2.nets import Actor
from shared.action import N_ACTIONS
from shared.activities import ActivityType
from shared.errors import FirefleetError
from shared.groups import Group
from shared.heuristic import heuristic_actions
from shared.observation import LAYOUT, OBS_DIM, PATCH_CELLS

log = logging.getLogger(__name__)


class SeedingStopped(FirefleetError):
    """Behaviour cloning was asked to stop (the station is shutting down); nothing was stored."""

    default_message = "seeding stopped"


@dataclass(frozen=True)
class SeedConfig:
    steps: int = 1500
    """Gradient steps of behaviour cloning (91-92 % agreement). On the shared, loaded 2-core VM
    10-11 s with one torch thread, 29-141 s with two (they fight the other jobs for the cores;
    docs/benchmarks.md "Station start"); the station clones with `train_threads`, caches the
    result (`seed_cache`) and seeds in the background."""
    batch_size: int = 1024
    """Observations per step."""
    dataset_size: int = 120_000
    """Synthetic observations sampled once and reused (~12 passes at the default steps);
    fewer steps sample proportionally fewer, at least 20 000."""
    lr: float = 2.5e-2
    """Peak Adam step size of a one-cycle schedule. High for a 2x128 MLP, but the budget is
    a few seconds and the one-cycle warm-up and anneal keep it stable."""


def sample_observations(n: int, rng: np.random.Generator) -> np.ndarray:
    """Plausible observations float32[n, OBS_DIM] for cloning and for measuring agreement.

    Half the drones are close to their target (where the heuristic works the fire locally),
    half anywhere within the clipped 3 km; fire patches are empty, faint, one to three
    smooth blobs (an edge or a hotspot under the drone), or a few scattered spot fires.
    """
    s = LAYOUT.slices
    obs = np.zeros((n, OBS_DIM), dtype=np.float32)
    ang = rng.uniform(0.0, 2.0 * np.pi, n)
    obs[:, s["target_dir"]] = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    near = rng.random(n) < 0.5
    obs[:, s["target_dist"].start] = np.where(near, rng.uniform(0.0, 0.3, n), rng.uniform(0.0, 3.0, n))
    vang = rng.uniform(0.0, 2.0 * np.pi, n)
    vmag = rng.random(n)
    obs[:, s["velocity"]] = np.stack([np.cos(vang), np.sin(vang)], axis=1) * vmag[:, None]
    u = rng.random(n)
    obs[:, s["water"].start] = np.where(u < 0.1, 0.0, np.where(u < 0.2, 1.0, rng.random(n)))
    obs[:, s["wind"]] = np.clip(rng.normal(0.0, 0.6, (n, 2)), -3.0, 3.0)
    rows = np.arange(n)
    obs[rows, s["activity"].start + rng.integers(0, len(ActivityType), n)] = 1.0
    obs[rows, s["group"].start + rng.integers(0, len(Group), n)] = 1.0
    obs[:, s["fire_patch"]] = _fire_patches(n, rng).reshape(n, -1)
    return obs


def _fire_patches(n: int, rng: np.random.Generator) -> np.ndarray:
    k = PATCH_CELLS
    rr, cc = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    patch = np.zeros((n, k, k))
    kind = rng.random(n)
    blob = kind >= 0.35
    # Blobs: 1-3 Gaussians whose centres may lie off the patch (a fire front at the edge).
    for j in range(3):
        use = blob & ((j == 0) | (rng.random(n) < 0.4))
        cr = rng.uniform(-2.0, k + 1.0, n)
        cc0 = rng.uniform(-2.0, k + 1.0, n)
        sig = rng.uniform(0.6, 2.5, n)
        peak = rng.uniform(0.1, 1.0, n)
        d2 = (rr[None] - cr[:, None, None]) ** 2 + (cc[None] - cc0[:, None, None]) ** 2
        patch += np.where(use[:, None, None], peak[:, None, None] * np.exp(-d2 / (2 * sig[:, None, None] ** 2)), 0.0)
    # Spot fires: a few isolated burning cells.
    spots = (kind >= 0.2) & (kind < 0.35)
    for _ in range(3):
        idx = rng.integers(0, k * k, n)
        val = rng.uniform(0.05, 1.0, n) * (rng.random(n) < 0.7)
        flat = patch.reshape(n, -1)
        flat[np.arange(n), idx] += np.where(spots, val, 0.0)
    # Faint haze below the spray threshold everywhere a little, more in "faint" patches.
    faint = (kind >= 0.1) & (kind < 0.2)
    patch += rng.uniform(0.0, 0.02, (n, k, k)) * (faint | blob)[:, None, None]
    # The detector reports uint8 intensities; quantise the same way.
    return np.round(np.clip(patch, 0.0, 1.0) * 255.0) / 255.0


def agreement(actor: Actor, obs: np.ndarray) -> float:
    """Fraction of observations where the actor's greedy action equals the heuristic's."""
    with torch.no_grad():
        pred = actor(torch.as_tensor(obs, dtype=torch.float32)).argmax(dim=1).numpy()
    return float(np.mean(pred == heuristic_actions(obs)))


def seed_actor(obs_dim: int = OBS_DIM, n_actions: int = N_ACTIONS, seed: int = 0, steps: int = SeedConfig.steps,
               should_stop: Callable[[], bool] | None = None) -> Actor:
    """An actor behaviour-cloned from the heuristic; the same seed gives the same weights.

    `should_stop` is asked before every gradient step (milliseconds apart): when it returns
    True, SeedingStopped is raised, so a station told to stop does not train on for minutes."""
    if obs_dim != OBS_DIM or n_actions != N_ACTIONS:
        raise ValueError(f"the heuristic speaks the shared layout ({OBS_DIM} -> {N_ACTIONS}), got {obs_dim} -> {n_actions}")
    cfg = SeedConfig(steps=steps)
    rng = np.random.default_rng(seed)
    n_data = min(cfg.dataset_size, max(20_000, cfg.steps * cfg.batch_size // 12))
    obs = sample_observations(n_data, rng)
    labels = torch.as_tensor(heuristic_actions(obs), dtype=torch.int64)
    x = torch.as_tensor(obs)
    # Seeded locally: building the bank must not reseed (or consume) the caller's global RNG.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        actor = Actor(obs_dim, n_actions)
        opt = torch.optim.Adam(actor.parameters(), lr=cfg.lr)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=max(1, cfg.steps), pct_start=0.1)
        actor.train()
        loss = torch.zeros(())
        for _ in range(cfg.steps):
            if should_stop is not None and should_stop():
                raise SeedingStopped(f"behaviour cloning stopped before its {cfg.steps} steps ended")
            idx = torch.as_tensor(rng.integers(0, n_data, cfg.batch_size))
            loss = F.cross_entropy(actor(x[idx]), labels[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        actor.eval()
    log.info("seed actor (seed %d, %d steps): final BC loss %.4f", seed, cfg.steps, loss.item())
    return actor
