"""The trained critic's explained variance on fires it never saw (the held-out set).

    python experiments/critic_heldout.py BANK [--sizes small medium large] [--hotspots 10 30]
        [--seeds 2] [--episode-s 300] [--agents 300] [--out FILE.md]

Flies BANK's served policies on held-out scenarios (`firefleet.evaluate.held_out_set`: seeds
training never uses), for one training-length episode each, recording the centralised
critic's state, and scores each line's stored critic as `losses/explained_variance` scores
it in training: its values (denormalised with the stored value-normalisation statistics)
against the TD(lambda) returns computed with those values, over every transition of the
line. Prints per line (pooled over the fires, and per fire), the lines' figures weighted by
their transitions, and all lines pooled (each transition scored by its own line's critic; this
also counts the variance between lines, as one explained variance over a MAPPO batch would).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from firefleet.evaluate import held_out_set, store_from_bank
from firefleet.world import World, WorldConfig
from ground_station.phase2.bank import PolicyBank, restore
from ground_station.phase2.learner import segment_from_batch
from ground_station.phase2.ppo import PPOConfig
from ground_station.phase2.returns import ValueNorm, compute_gae
from shared.activities import ActivityType
from shared.groups import Group

torch.set_num_threads(1)


def line_critics(bank: PolicyBank) -> dict[str, tuple[torch.nn.Module, ValueNorm]]:
    out = {}
    for g in Group:
        for a in ActivityType:
            entry = bank.served(g, a)
            if entry is None:
                continue
            state = bank.load_state(entry)
            _, critic, _ = restore(state)
            out[f"{g.key}/{a.key}"] = (critic.eval(), ValueNorm.from_state(state.get("value_norm")))
    return out


def score(batches, critics, cfg: PPOConfig) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per line: (values, returns) of every transition."""
    out: dict[str, list] = {}
    for b in batches:
        if not b.actions.shape[0]:
            continue
        s = segment_from_batch(b)
        key = f"{Group(b.group).key}/{ActivityType(b.activity_type).key}"
        critic, vn = critics[key]
        x = s.obs if critic.obs_dim == s.obs.shape[1] else np.concatenate([s.obs, s.state], 1)
        with torch.no_grad():
            v = vn.denormalize(critic(torch.as_tensor(x, dtype=torch.float32)).numpy().astype(np.float64))
        r = s.rewards.astype(np.float64) * cfg.reward_scale
        if cfg.reward_clip is not None:
            r = np.clip(r, -cfg.reward_clip, cfg.reward_clip)
        _, ret = compute_gae(r, v[:-1], v[-1], bool(s.terminated), cfg.gamma, cfg.gae_lambda)
        out.setdefault(key, []).append((v[:-1], ret.astype(np.float64)))
    return {k: (np.concatenate([a for a, _ in xs]), np.concatenate([b for _, b in xs])) for k, xs in out.items()}


def ev(pred: np.ndarray, true: np.ndarray) -> float:
    var = float(np.var(true))
    return float("nan") if var == 0 else 1.0 - float(np.var(true - pred)) / var


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bank")
    ap.add_argument("--sizes", nargs="+", default=["small", "medium", "large"])
    ap.add_argument("--hotspots", nargs="+", type=int, default=[10, 30])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--episode-s", type=float, default=300.0)
    ap.add_argument("--agents", type=int, default=300)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    bank = PolicyBank(a.bank)
    critics = line_critics(bank)
    pol = store_from_bank(bank)
    cfg = PPOConfig()
    pooled: dict[str, list] = {}
    rows = []
    for sc in held_out_set(a.sizes, a.hotspots, a.seeds):
        w = World(sc.config(), pol, WorldConfig(agents=a.agents, reward_region="threat", seed=sc.seed, critic_state=True))
        w.run(a.episode_s, stop_when_contained=False)
        per = score(w.end_episode(0), critics, cfg)
        for k, (v, r) in per.items():
            pooled.setdefault(k, []).append((v, r))
        allv = np.concatenate([v for v, _ in per.values()]); allr = np.concatenate([r for _, r in per.values()])
        rows.append((sc, ev(allv, allr), {k: (ev(v, r), len(r)) for k, (v, r) in per.items()}))
        print(f"{sc.size}-h{sc.hotspots} seed {sc.seed}: EV {rows[-1][1]:.3f} (" +
              ", ".join(f"{k} {e:.2f} n={n}" for k, (e, n) in sorted(rows[-1][2].items())) + ")", file=sys.stderr, flush=True)
    lines = ["| line | transitions | EV (pooled over fires) | EV per fire, median [min, max] |", "| --- | --- | --- | --- |"]
    for k in sorted(pooled):
        v = np.concatenate([x for x, _ in pooled[k]]); r = np.concatenate([y for _, y in pooled[k]])
        per_fire = [ev(x, y) for x, y in pooled[k] if len(y) > 1]
        lines.append(f"| {k} | {len(r)} | {ev(v, r):.3f} | {np.nanmedian(per_fire):.3f} [{np.nanmin(per_fire):.2f}, {np.nanmax(per_fire):.2f}] |")
    per_line = {k: (ev(np.concatenate([x for x, _ in xs]), np.concatenate([y for _, y in xs])),
                    sum(len(y) for _, y in xs)) for k, xs in pooled.items()}
    weighted = sum(e * n for e, n in per_line.values()) / sum(n for _, n in per_line.values())
    lines.append(f"| lines, transition-weighted (each line's EV x its transitions) | "
                 f"{sum(n for _, n in per_line.values())} | {weighted:.3f} | |")
    fires = [e for _, e, _ in rows]
    allv = np.concatenate([x for k in pooled for x, _ in pooled[k]])
    allr = np.concatenate([y for k in pooled for _, y in pooled[k]])
    # "All lines" pools the lines' own critics' values: each transition scored by its line's critic.
    lines.append(f"| all lines | {len(allr)} | {ev(allv, allr):.3f} | {np.median(fires):.3f} [{min(fires):.2f}, {max(fires):.2f}] |")
    text = "\n".join(lines)
    print(text)
    if a.out:
        open(a.out, "w").write(f"`python experiments/critic_heldout.py {a.bank} ...` ({len(rows)} held-out fires, "
                               f"{a.episode_s:.0f} s, {a.agents} agents)\n\n{text}\n")


if __name__ == "__main__":
    main()
