"""Records (obs, action, logp, reward) for the agents a process hosts and cuts segments.

The hot path appends one row block per decision step (arrays over acting agents). At the
end of an episode the rows are cut, per agent, into contiguous segments under one
(activity type, policy version); a segment ends where the agent stopped acting (refill,
reassignment, idle) and carries the observation after its last action for bootstrapping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Segment:
    agent: int
    activity_type: int
    policy_version: int
    obs: np.ndarray  # (T+1, D)
    actions: np.ndarray  # (T,)
    logp: np.ndarray  # (T,)
    rewards: np.ndarray  # (T,)
    state: np.ndarray | None = None  # (T+1, S): the critic's state beside each obs row, if recorded


@dataclass
class _Step:
    step: int  # the decision step (several blocks share one: one per policy called)
    agents: np.ndarray  # indices of the agents that acted at this step
    obs: np.ndarray
    actions: np.ndarray
    logp: np.ndarray
    key: np.ndarray  # activity_type * 1_000_000 + policy_version
    rewards: np.ndarray  # filled at the next step
    next_obs: np.ndarray  # the observation after the action, filled at the next step
    state: np.ndarray | None = None
    next_state: np.ndarray | None = None
    closed: bool = False


class TrajectoryRecorder:
    """`state_dim` > 0 also records a critic state row beside every observation row
    (`shared.critic_state`; only a simulator host has one)."""

    def __init__(self, n_agents: int, obs_dim: int, state_dim: int = 0) -> None:
        self.n, self.d, self.sd = n_agents, obs_dim, state_dim
        self._steps: list[_Step] = []
        self._step = 0

    def close_step(self, obs_all: np.ndarray, rewards_all: np.ndarray, state_all: np.ndarray | None = None) -> None:
        """Attach reward and next observation to the rows of the previous decision step,
        then open the next one."""
        for last in reversed(self._steps):
            if last.closed:
                break
            last.rewards[:] = rewards_all[last.agents]
            last.next_obs[:] = obs_all[last.agents]
            if last.next_state is not None and state_all is not None:
                last.next_state[:] = state_all[last.agents]
            last.closed = True
        self._step += 1

    def record(self, agents: np.ndarray, obs: np.ndarray, actions: np.ndarray, logp: np.ndarray, key: np.ndarray,
               state: np.ndarray | None = None) -> None:
        m = len(agents)
        if self.sd and (state is None or state.shape != (m, self.sd)):
            raise ValueError(f"recorder keeps a critic state of {self.sd} columns; got {None if state is None else state.shape}")
        self._steps.append(
            _Step(
                step=self._step,
                agents=agents.copy(),
                obs=obs.astype(np.float32, copy=True),
                actions=actions.astype(np.int64, copy=True),
                logp=logp.astype(np.float32, copy=True),
                key=key.astype(np.int64, copy=True),
                rewards=np.zeros(m, np.float32),
                next_obs=np.zeros((m, self.d), np.float32),
                state=state.astype(np.float32, copy=True) if self.sd else None,
                next_state=np.zeros((m, self.sd), np.float32) if self.sd else None,
            )
        )

    @property
    def transitions(self) -> int:
        return sum(len(s.agents) for s in self._steps)

    def cut(self) -> list[Segment]:
        """All segments recorded so far, then forget them (one call per episode)."""
        if not self._steps:
            return []
        step_idx = np.concatenate([np.full(len(s.agents), s.step) for s in self._steps])
        agents = np.concatenate([s.agents for s in self._steps])
        obs = np.concatenate([s.obs for s in self._steps])
        nxt = np.concatenate([s.next_obs for s in self._steps])
        actions = np.concatenate([s.actions for s in self._steps])
        logp = np.concatenate([s.logp for s in self._steps])
        rewards = np.concatenate([s.rewards for s in self._steps])
        key = np.concatenate([s.key for s in self._steps])
        st = np.concatenate([s.state for s in self._steps]) if self.sd else None
        nst = np.concatenate([s.next_state for s in self._steps]) if self.sd else None
        self._steps.clear()
        order = np.lexsort((step_idx, agents))
        agents, step_idx, key = agents[order], step_idx[order], key[order]
        # a new segment starts where the agent, the key changes or a step was skipped
        brk = np.ones(len(order), dtype=bool)
        brk[1:] = (agents[1:] != agents[:-1]) | (key[1:] != key[:-1]) | (step_idx[1:] != step_idx[:-1] + 1)
        starts = np.flatnonzero(brk)
        ends = np.append(starts[1:], len(order))
        out: list[Segment] = []
        for a, b in zip(starts, ends):
            rows = order[a:b]
            out.append(
                Segment(
                    agent=int(agents[a]),
                    activity_type=int(key[a] // 1_000_000),
                    policy_version=int(key[a] % 1_000_000),
                    obs=np.concatenate([obs[rows], nxt[rows[-1:]]]),
                    actions=actions[rows],
                    logp=logp[rows],
                    rewards=rewards[rows],
                    state=np.concatenate([st[rows], nst[rows[-1:]]]) if st is not None and nst is not None else None,
                )
            )
        return out
