"""A tiny episodic grid task for testing shared-learning updates with real torch.

A 5x5 grid, a random start and a random goal cell (never the same). Four actions move the
agent one cell (0: +y, 1: -y, 2: +x, 3: -x); a move into the wall leaves it in place.
Reaching the goal gives +1 and ends the episode (`terminated`); every other step costs
STEP_COST. After HORIZON steps without reaching the goal the episode is cut (time limit):
the segment is not terminated and bootstraps from the observation after its last action.

Observation (OBS_DIM = 6, all in [-1, 1]): agent (x, y), goal (x, y), and goal - agent,
each divided by SIZE - 1. A fresh (near-uniform) actor scores about -0.43 and finds the
goal in a third of the episodes; the optimal policy scores about 0.88.

`collect` runs an actor exactly like the drones' PolicyRunner does (float64 log-softmax of
the logits, Gumbel-max sampling from a numpy Generator) and records the behaviour
log-probability of every action, so updates see the same kind of Segment the ground
station receives. Episodes run side by side: one actor call per time step.
"""

from __future__ import annotations

import numpy as np
import torch

from ground_station.phase2.nets import Actor
from ground_station.phase2.ppo import Segment

SIZE = 5
OBS_DIM = 6
N_ACTIONS = 4
HORIZON = 20
GOAL_REWARD = 1.0
STEP_COST = 0.05
MOVES = np.array([[0, 1], [0, -1], [1, 0], [-1, 0]], dtype=np.int64)


def observe(pos: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """float32[N, OBS_DIM] for positions and goals int64[N, 2]."""
    scale = float(SIZE - 1)
    return np.concatenate([pos / scale, goal / scale, (goal - pos) / scale], axis=1).astype(np.float32)


def _starts(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    pos = rng.integers(0, SIZE, size=(n, 2))
    goal = rng.integers(0, SIZE, size=(n, 2))
    same = np.all(pos == goal, axis=1)
    while same.any():  # redraw the goal where it coincides with the start
        goal[same] = rng.integers(0, SIZE, size=(int(same.sum()), 2))
        same = np.all(pos == goal, axis=1)
    return pos, goal


def _act(actor: Actor, obs: np.ndarray, rng: np.random.Generator, greedy: bool) -> tuple[np.ndarray, np.ndarray]:
    """(actions int64[N], logp float32[N]) as edge_agent.policy.runner.PolicyRunner.sample."""
    with torch.no_grad():
        logits = actor(torch.as_tensor(obs)).numpy().astype(np.float64)
    logits -= logits.max(axis=1, keepdims=True)
    logp_all = logits - np.log(np.exp(logits).sum(axis=1, keepdims=True))
    if greedy:
        actions = np.argmax(logp_all, axis=1)
    else:
        actions = np.argmax(logp_all + rng.gumbel(size=logp_all.shape), axis=1)
    return actions.astype(np.int64), logp_all[np.arange(len(actions)), actions].astype(np.float32)


def run_episodes(actor: Actor, n_episodes: int, rng: np.random.Generator, greedy: bool = False) -> list[Segment]:
    """n_episodes whole episodes (one Segment each) under `actor`."""
    pos, goal = _starts(n_episodes, rng)
    obs_rows: list[list[np.ndarray]] = [[] for _ in range(n_episodes)]
    act_rows: list[list[int]] = [[] for _ in range(n_episodes)]
    logp_rows: list[list[float]] = [[] for _ in range(n_episodes)]
    rew_rows: list[list[float]] = [[] for _ in range(n_episodes)]
    done = np.zeros(n_episodes, dtype=bool)
    for _t in range(HORIZON):
        idx = np.flatnonzero(~done)
        if idx.size == 0:
            break
        obs = observe(pos[idx], goal[idx])
        actions, logp = _act(actor, obs, rng, greedy)
        pos[idx] = np.clip(pos[idx] + MOVES[actions], 0, SIZE - 1)
        reached = np.all(pos[idx] == goal[idx], axis=1)
        for j, i in enumerate(idx):
            obs_rows[i].append(obs[j])
            act_rows[i].append(int(actions[j]))
            logp_rows[i].append(float(logp[j]))
            rew_rows[i].append(GOAL_REWARD if reached[j] else -STEP_COST)
        done[idx[reached]] = True
    last_obs = observe(pos, goal)
    return [
        Segment(
            obs=np.stack([*obs_rows[i], last_obs[i]]).astype(np.float32),
            actions=np.asarray(act_rows[i], dtype=np.int64),
            logp=np.asarray(logp_rows[i], dtype=np.float32),
            rewards=np.asarray(rew_rows[i], dtype=np.float32),
            terminated=bool(done[i]),
        )
        for i in range(n_episodes)
    ]


def cut(seg: Segment, length: int) -> list[Segment]:
    """Split a segment into pieces of at most `length` steps, as an upload period would.

    Only the last piece keeps `terminated`; the others bootstrap from their next observation.
    """
    pieces = []
    for start in range(0, seg.steps, length):
        stop = min(start + length, seg.steps)
        pieces.append(
            Segment(
                seg.obs[start : stop + 1].copy(),
                seg.actions[start:stop].copy(),
                seg.logp[start:stop].copy(),
                seg.rewards[start:stop].copy(),
                seg.terminated and stop == seg.steps,
            )
        )
    return pieces


def collect(actor: Actor, n_episodes: int, rng: np.random.Generator, segment_len: int | None = None) -> list[Segment]:
    """Experience of n_episodes sampled episodes, cut into segments of at most `segment_len` steps."""
    episodes = run_episodes(actor, n_episodes, rng)
    if segment_len is None:
        return episodes
    return [piece for seg in episodes for piece in cut(seg, segment_len)]


def mean_return(actor: Actor, n_episodes: int, rng: np.random.Generator, greedy: bool = False) -> float:
    """Mean undiscounted episode return under `actor` (sampled, or argmax if greedy)."""
    return float(np.mean([seg.rewards.sum() for seg in run_episodes(actor, n_episodes, rng, greedy)]))
