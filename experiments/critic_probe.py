"""How much of the threat return can a critic on the drone's observation explain on a new fire?

    python experiments/critic_probe.py [GAMMA] [BANK]

Flies BANK's served policies on two training fires (seeds 1001, 1002; medium, 10 hotspots, 300
agents, 300 s, threat reward), fits a fresh 2x128 critic for 60 epochs on the first fire's
Monte-Carlo returns and prints its explained variance there and on the second fire, pooled and
per capability group, twice: on the drone's observation alone (a ceiling for what a local
critic can explain) and on the observation with the centralised critic's state appended
(shared.critic_state, what `ppo.critic_state = true` gives the critic).
"""
import numpy as np, torch, sys
torch.set_num_threads(2)
from firefleet.world import World, WorldConfig
from firefleet.evaluate import training_scenario, store_from_bank
from ground_station.phase2.bank import PolicyBank
from ground_station.phase2.learner import segment_from_batch
from ground_station.phase2.nets import Critic
from shared.observation import OBS_DIM, LAYOUT
from shared.critic_state import STATE_DIM

gamma = float(sys.argv[1]) if len(sys.argv) > 1 else 0.99
pol = store_from_bank(PolicyBank(sys.argv[2] if len(sys.argv) > 2 else "runs/threat80/bank"))

def episode(seed):
    w = World(training_scenario(seed, "medium", 10), pol, WorldConfig(agents=300, reward_region="threat", seed=seed, critic_state=True))
    w.run(300.0, stop_when_contained=False)
    segs = [segment_from_batch(b) for b in w.end_episode(0) if b.actions.shape[0]]
    X, Y, G = [], [], []
    for s in segs:
        r = s.rewards.astype(np.float64) * 0.01
        ret = np.zeros_like(r); acc = 0.0
        for t in range(len(r) - 1, -1, -1):
            acc = r[t] + gamma * acc; ret[t] = acc
        X.append(np.concatenate([s.obs[:-1], s.state[:-1]], axis=1)); Y.append(ret)
        G.append(np.full(len(r), int(np.argmax(s.obs[0, LAYOUT.slices["group"]]))))
    return np.concatenate(X), np.concatenate(Y), np.concatenate(G)

XA, YA, GA = episode(1001); XB, YB, GB = episode(1002)
print("transitions", len(YA), len(YB))
def ev(p, y): return 1 - np.var(y - p) / np.var(y)
for name, dim in (("obs", OBS_DIM), ("obs+state", OBS_DIM + STATE_DIM)):
  for g in (None, 0, 1, 2):
      ma = np.ones(len(YA), bool) if g is None else GA == g
      mb = np.ones(len(YB), bool) if g is None else GB == g
      torch.manual_seed(0)
      c = Critic(dim); opt = torch.optim.Adam(c.parameters(), 1e-3)
      xa, ya = torch.as_tensor(XA[ma][:, :dim]), torch.as_tensor(YA[ma], dtype=torch.float32)
      mu, sd = float(ya.mean()), float(ya.std()) + 1e-8
      for ep in range(60):
          perm = torch.randperm(len(ya))
          for i in range(0, len(ya), 256):
              idx = perm[i:i+256]
              loss = ((c(xa[idx]) - (ya[idx] - mu) / sd) ** 2).mean()
              opt.zero_grad(); loss.backward(); opt.step()
      with torch.no_grad():
          pa = c(xa).numpy() * sd + mu; pb = c(torch.as_tensor(XB[mb][:, :dim])).numpy() * sd + mu
      print(name, "group", g, "n", int(ma.sum()), "in-sample EV", round(ev(pa, YA[ma]), 3), "next-fire EV", round(ev(pb, YB[mb]), 3))
