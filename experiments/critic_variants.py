"""Which critic explains the next fire's returns best? An offline ranking of critic variants.

    python experiments/critic_variants.py BANK [--fires 8] [--cache DIR] [--variants a,b,...]

Flies BANK's served policies (frozen) on a sequence of training fires (medium, 10 and 30
hotspots alternating, 300 agents, 300 s, threat reward, centralised critic state recorded),
then replays what training does to a critic, per variant: for each fire in turn, score the
critic as it stands on that fire (the explained variance of `losses/explained_variance`:
values before the update against the TD(lambda) returns computed with them), then fit it
on that fire (and, with replay, the last K fires) for the update's epochs. Prints the mean
over fires 2.. per line and transition-weighted. The policy does not change here, so this
isolates the critic; a variant that wins here is then checked in a real training run.
"""
from __future__ import annotations

import argparse
import copy
import os
import sys
from dataclasses import dataclass

import numpy as np
import torch

from firefleet.evaluate import store_from_bank, training_scenario
from firefleet.world import World, WorldConfig
from ground_station.phase2.bank import PolicyBank
from ground_station.phase2.learner import segment_from_batch
from ground_station.phase2.nets import layer_init
from ground_station.phase2.returns import ValueNorm, compute_gae
from shared.observation import LAYOUT

torch.set_num_threads(1)
GAMMA, LAM, SCALE, CLIP = 0.99, 0.95, 0.01, 5.0


def collect(bank: str, n: int, cache: str) -> list[dict]:
    fires = []
    pol = None
    for i in range(n):
        path = os.path.join(cache, f"fire{i}.npz")
        if not os.path.exists(path):
            pol = pol or store_from_bank(PolicyBank(bank))
            seed, hot = 5001 + i, (10, 30)[i % 2]
            w = World(training_scenario(seed, "medium", hot), pol,
                      WorldConfig(agents=300, reward_region="threat", seed=seed, critic_state=True))
            w.run(300.0, stop_when_contained=False)
            segs = [segment_from_batch(b) for b in w.end_episode(0) if b.actions.shape[0]]
            obs = [s.obs for s in segs]; st = [s.state for s in segs]
            rew = [s.rewards for s in segs]; term = [bool(s.terminated) for s in segs]
            np.savez(path, n=len(segs), term=np.array(term),
                     **{f"o{j}": o for j, o in enumerate(obs)}, **{f"s{j}": x for j, x in enumerate(st)},
                     **{f"r{j}": r for j, r in enumerate(rew)})
            print(f"fire {i}: {len(segs)} segments", file=sys.stderr, flush=True)
        z = np.load(path)
        segs = []
        for j in range(int(z["n"])):
            o, s = z[f"o{j}"], z[f"s{j}"]
            line = (int(np.argmax(o[0, LAYOUT.slices["group"]])), int(np.argmax(o[0, LAYOUT.slices["activity"]])))
            r = np.clip(z[f"r{j}"].astype(np.float64) * SCALE, -CLIP, CLIP)
            segs.append(dict(x=np.concatenate([o, s], 1).astype(np.float32), r=r, term=bool(z["term"][j]), line=line))
        fires.append(segs)
    return fires


@dataclass
class Variant:
    name: str
    hidden: int = 128
    layers: int = 2
    shared: bool = False  # one critic for every line (the line is in the observation's one-hots)
    input_norm: bool = False  # running per-feature mean/std of the inputs
    replay: int = 0
    epochs: int = 14
    lr: float = 5e-4
    wd: float = 0.0
    layernorm: bool = False


class Net(torch.nn.Module):
    def __init__(self, dim: int, v: Variant):
        super().__init__()
        mods: list[torch.nn.Module] = []
        if v.layernorm:
            mods.append(torch.nn.LayerNorm(dim))
        d = dim
        for _ in range(v.layers):
            mods += [layer_init(torch.nn.Linear(d, v.hidden)), torch.nn.Tanh()]
            d = v.hidden
        mods.append(layer_init(torch.nn.Linear(d, 1), std=1.0))
        self.net = torch.nn.Sequential(*mods)
        self.register_buffer("mu", torch.zeros(dim)); self.register_buffer("sd", torch.ones(dim))
        self.norm_n = 0

    def forward(self, x):
        return self.net((x - self.mu) / self.sd).squeeze(-1)


class CriticLine:
    def __init__(self, dim: int, v: Variant, seed: int):
        torch.manual_seed(seed)
        self.v, self.net, self.vn = v, Net(dim, v), ValueNorm()
        self.opt = torch.optim.AdamW(self.net.parameters(), v.lr, eps=1e-5, weight_decay=v.wd) if v.wd else \
            torch.optim.Adam(self.net.parameters(), v.lr, eps=1e-5)
        self.memory: list[list[dict]] = []

    def values(self, x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.vn.denormalize(self.net(torch.as_tensor(x)).numpy().astype(np.float64))

    def targets(self, segs):
        xs, rets, vals = [], [], []
        for s in segs:
            v = self.values(s["x"])
            _, ret = compute_gae(s["r"], v[:-1], v[-1], s["term"], GAMMA, LAM)
            xs.append(s["x"][:-1]); rets.append(ret.astype(np.float64)); vals.append(v[:-1])
        return np.concatenate(xs), np.concatenate(rets), np.concatenate(vals)

    def fit(self, segs, rng):
        self.memory = (self.memory + [segs])[-(self.v.replay + 1):]
        x_new, ret_new, _ = self.targets(segs)
        if self.v.input_norm:  # running per-feature statistics, like the value norm
            n0, n1 = self.net.norm_n, len(x_new)
            mu0, var0 = self.net.mu.numpy().astype(np.float64), (self.net.sd.numpy().astype(np.float64) ** 2)
            m1, v1 = x_new.mean(0), x_new.var(0)
            if n0 == 0:
                mu, var = m1, v1
            else:
                n = n0 + n1; d = m1 - mu0
                mu = mu0 + d * n1 / n; var = (var0 * n0 + v1 * n1 + d * d * n0 * n1 / n) / n
            self.net.mu.copy_(torch.as_tensor(mu, dtype=torch.float32))
            self.net.sd.copy_(torch.as_tensor(np.sqrt(np.maximum(var, 1e-6)), dtype=torch.float32))
            self.net.norm_n = n0 + n1
        self.vn.update(ret_new)
        parts = [self.targets(m) for m in self.memory]
        x = torch.as_tensor(np.concatenate([p[0] for p in parts]))
        y = torch.as_tensor(self.vn.normalize(np.concatenate([p[1] for p in parts])), dtype=torch.float32)
        for _ in range(self.v.epochs):
            perm = torch.as_tensor(rng.permutation(len(y)))
            for i in range(0, len(y), 256):
                idx = perm[i:i + 256]
                loss = 0.5 * ((self.net(x[idx]) - y[idx]) ** 2).mean()
                self.opt.zero_grad(); loss.backward()
                torch.nn.utils.clip_grad_norm_(self.net.parameters(), 0.5); self.opt.step()


def ev(pred, true):
    var = np.var(true)
    return float("nan") if var == 0 else 1 - np.var(true - pred) / var


def run(fires, v: Variant, seed: int = 0):
    dim = fires[0][0]["x"].shape[1]
    rng = np.random.default_rng(seed)
    critics: dict = {}
    scores: dict = {}
    for k, segs in enumerate(fires):
        by_line: dict = {}
        for s in segs:
            by_line.setdefault("all" if v.shared else s["line"], []).append(s)
        for key, ss in sorted(by_line.items(), key=str):
            c = critics.setdefault(key, CriticLine(dim, v, seed))
            if k > 0 and c.memory:
                # score per line even with a shared critic
                _, ret, val = c.targets(ss)
                lines = np.concatenate([[s["line"]] * len(s["r"]) for s in ss]) if not v.shared else None
                if v.shared:
                    for s_line in sorted({s["line"] for s in ss}):
                        sub = [s for s in ss if s["line"] == s_line]
                        _, r2, v2 = c.targets(sub)
                        scores.setdefault(s_line, []).append((ev(v2, r2), len(r2)))
                else:
                    scores.setdefault(key, []).append((ev(val, ret), len(ret)))
            c.fit(ss, rng)
    return scores


def summary(scores) -> str:
    out, allw, alln = [], 0.0, 0
    meds = []
    for line, xs in sorted(scores.items()):
        e = np.array([a for a, _ in xs]); n = np.array([b for _, b in xs])
        ok = np.isfinite(e); e, n = e[ok], n[ok]
        if not len(e):
            continue
        out.append(f"{line}:{np.mean(e):.2f}({int(n.mean())})")
        allw += float((e * n).sum()); alln += int(n.sum()); meds += list(e)
    return f"weighted {allw / alln:.3f} median {np.median(meds):.3f} | " + " ".join(out)


VARIANTS = {
    "base": Variant("base"),
    "replay4": Variant("replay4", replay=4),
    "inorm": Variant("inorm", input_norm=True),
    "inorm_r4": Variant("inorm_r4", input_norm=True, replay=4),
    "shared": Variant("shared", shared=True),
    "shared_inorm_r4": Variant("shared_inorm_r4", shared=True, input_norm=True, replay=4),
    "w256": Variant("w256", hidden=256),
    "ln": Variant("ln", layernorm=True),
    "wd": Variant("wd", wd=1e-2),
    "ep30": Variant("ep30", epochs=30),
    "ep6": Variant("ep6", epochs=6),
    "lr1e3": Variant("lr1e3", lr=1e-3),
    "replay8": Variant("replay8", replay=8),
    "replay8_ep20": Variant("replay8_ep20", replay=8, epochs=20),
    "replay8_w256": Variant("replay8_w256", replay=8, hidden=256),
    "replay4_w256": Variant("replay4_w256", replay=4, hidden=256),
    "replay4_ep8": Variant("replay4_ep8", replay=4, epochs=8),
}

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("bank")
    ap.add_argument("--fires", type=int, default=8)
    ap.add_argument("--cache", default="runs/probe")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    a = ap.parse_args()
    os.makedirs(a.cache, exist_ok=True)
    fires = collect(a.bank, a.fires, a.cache)
    print("transitions per fire", [sum(len(s["r"]) for s in f) for f in fires], flush=True)
    for name in a.variants.split(","):
        print(f"{name:18s}", summary(run(fires, VARIANTS[name])), flush=True)
