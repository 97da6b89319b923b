"""The agent runtime: operateAgent (the paper's Algorithm 3) for every agent a process hosts.

One `AgentRuntime` drives N agents through the same arrays: a real drone is N = 1, a swarm
host thousands. The per-step hot path (`decide`) is sense -> reward -> featurize -> one
policy call per (group, activity) -> decode -> command -> record, all on arrays. Per-agent
Python runs only on events: a new assignment, a policy swap, the 15 s report, the
episode's trajectory upload.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from collections.abc import Callable
from typing import Protocol

import numpy as np

from edge_agent.failsafe import (Failsafe, FailsafeAction, FailsafeConfig, FailsafeDecision, FailsafeInputs, Geofence,
                                 OperatorCommand, command)
from edge_agent.policy.store import PolicyStore
from edge_agent.recorder import Segment, TrajectoryRecorder
from edge_agent.sensors import EnvironmentSensor, FireSensor, SensedFire
from shared.action import decode_actions
from shared.activities import ActivityType
from shared.codec import pack_array
from shared.groups import CAPABILITIES, Group
from shared.messages import AgentState, Array, Assignment, FirePatch, SensorReport, TrajectoryBatch, header
from shared.critic_state import STATE_DIM
from shared.observation import OBS_DIM, featurize
from shared.reward import DEFAULT_REWARD, RewardConfig, reward

log = logging.getLogger(__name__)

BURNING = 0.05


class VehicleArray(Protocol):
    """What the runtime needs of N vehicles (see edge_agent.vehicle.simulated.SimulatedVehicleArray)."""

    pos_en: np.ndarray
    vel_en: np.ndarray
    water_l: np.ndarray
    home_en: np.ndarray

    def command_velocity(self, vel_en: np.ndarray) -> None: ...

    def command_spray(self, on: np.ndarray) -> None: ...

    def refill(self, mask: np.ndarray) -> None: ...


@dataclass
class RuntimeConfig:
    decision_period_s: float = 5.0
    refill_time_s: float = 20.0
    home_radius_m: float = 30.0
    """Within this distance of home a refilling drone lands and refills."""
    executing_margin_m: float = 60.0
    """Closer than the activity radius plus this margin, an agent reports 'executing'."""
    reward: RewardConfig = DEFAULT_REWARD
    failsafe: FailsafeConfig = FailsafeConfig()
    """Link-loss, battery and RTL thresholds (edge_agent.failsafe); its home_radius_m is
    replaced by `home_radius_m` above so refill and RTL agree on what "home" is."""
    fence: Geofence | None = None
    """Every commanded velocity and activity target stays inside it; None: no fence (the swarm)."""
    reward_fn: Callable[["AgentRuntime", SensedFire | None, SensedFire], np.ndarray] | None = None
    """Replaces the onboard reward (shared.reward over the drone's own patch) with another
    per-agent reward, e.g. the activity-level team reward the training loop computes from the
    station's fused map (firefleet.team_reward). None: the onboard reward."""
    state_fn: Callable[["AgentRuntime"], np.ndarray] | None = None
    """A simulator host's centralised-critic state, float32[N, shared.critic_state.STATE_DIM]
    (sim.critic_state.CriticState), recorded beside each observation and uploaded with the
    trajectories for the critic only. None (a real drone): no state."""
    greedy: bool = False
    """Act on the most probable action instead of sampling (evaluation); recorded log-probs
    are still those of the chosen action under the policy."""


@dataclass(frozen=True)
class DecisionStep:
    """What `AgentRuntime.prepare` found at one decision step, for `act` to fly."""

    obs: np.ndarray
    """float32[N, OBS_DIM], every hosted agent's observation."""
    rewards: np.ndarray
    """float32[N], the reward of the step that just closed."""
    state: np.ndarray | None
    """float32[N, STATE_DIM], the centralised critic's state (RuntimeConfig.state_fn), or None."""
    acting: np.ndarray
    """bool[N], agents that fly their policy this step: assigned, not refilling, no failsafe hold."""
    decision: FailsafeDecision


class AgentRuntime:
    def __init__(
        self,
        agent_ids: list[str],
        groups: list[Group],
        vehicles: VehicleArray,
        fire_sensor: FireSensor,
        env_sensor: EnvironmentSensor,
        store: PolicyStore,
        rng: np.random.Generator,
        config: RuntimeConfig | None = None,
    ) -> None:
        n = len(agent_ids)
        self.ids = list(agent_ids)
        self.index = {a: i for i, a in enumerate(agent_ids)}
        self.host_id = self.ids[0] if n == 1 else ""
        """The host process these agents run in, named in every report and upload (schema 1.6):
        a drone is its own host; the link (`AgentLink`) sets a swarm host's id prefix."""
        self.groups = np.array([int(g) for g in groups], dtype=np.int64)
        self.vehicles = vehicles
        self.fire_sensor = fire_sensor
        self.env_sensor = env_sensor
        self.store = store
        self.rng = rng
        self.cfg = config or RuntimeConfig()
        self.max_speed = np.array([CAPABILITIES[Group(g)].max_speed_mps for g in self.groups])
        self.capacity_l = np.array([CAPABILITIES[Group(g)].water_capacity_l for g in self.groups])
        # activity state
        self.has_activity = np.zeros(n, dtype=bool)
        self.activity_type = np.zeros(n, dtype=np.int64)
        self.ever_assigned = np.zeros(n, dtype=bool)
        self.target_en = vehicles.pos_en.copy()
        self.activity_radius = np.zeros(n)
        self.activity_id: list[str | None] = [None] * n
        self.staged_version = np.zeros(n, dtype=np.int64)
        """Per agent, the staged version of its line the station put it on (0: the installed one)."""
        self.refilling = np.zeros(n, dtype=bool)
        self.refill_done_s = np.full(n, np.inf)
        self.hold = np.zeros(n, dtype=bool)
        """Agents a failsafe (HOLD, RTL, LAND) keeps from flying their policy this step."""
        self.failsafe = Failsafe(n, replace(self.cfg.failsafe, home_radius_m=self.cfg.home_radius_m), self.cfg.fence)
        self.failsafe_actions = np.zeros(n, dtype=np.int8)
        """FailsafeAction per agent chosen by the last decide()."""
        self.station_present: bool | None = None
        """Set by the owner (EdgeAgent from its link); None: not tracked, no link-loss rule."""
        self.station_last_seen_s = -np.inf
        self.last_round_s = np.full(n, -np.inf)
        # sensing memory for the reward and the reports
        self._prev: SensedFire | None = None
        self._sprayed = np.zeros(n, dtype=bool)
        """Whether each agent sprayed during the step that is closing (the "sprayed" reward region)."""
        self._last_sensed: SensedFire | None = None
        self._last_env = None
        self.recorder = TrajectoryRecorder(n, OBS_DIM, STATE_DIM if self.cfg.state_fn is not None else 0)
        self._state: np.ndarray | None = None
        """The critic state of the last observe() (state_fn's), or None."""
        self._seq = np.zeros(n, dtype=np.int64)
        self.steps = 0

    @property
    def n(self) -> int:
        return len(self.ids)

    # -- events ------------------------------------------------------------------------------
    def on_assignment(self, msg: Assignment) -> bool:
        """Apply an assignment; False if it is for an agent this runtime does not host."""
        i = self.index.get(msg.agent_id)
        if i is None:
            return False
        self.last_round_s[i] = msg.round_s
        self.staged_version[i] = max(0, int(msg.policy_version))
        if not msg.activities:
            self.has_activity[i] = False
            self.activity_id[i] = None
            return True
        act = msg.activities[0]  # kappa = 1 in this build: the first activity is the one flown
        self.has_activity[i] = True
        self.ever_assigned[i] = True
        self.activity_type[i] = int(act.type)
        self.target_en[i] = (act.target_east_m, act.target_north_m)
        if self.failsafe.fence is not None:  # a target outside the fence is flown to its nearest inside point
            self.target_en[i] = self.failsafe.fence.project_inside(self.target_en[i : i + 1])[0]
        self.activity_radius[i] = act.radius_m
        self.activity_id[i] = act.id
        return True

    def apply_operator_command(self, agent_index: int, name: str) -> OperatorCommand:
        """HOLD / RTL / LAND / RESUME for one hosted agent (see edge_agent.failsafe)."""
        return self.failsafe.apply_operator_command(agent_index, name)

    def policy_version_of(self, i: int) -> int:
        return self.store.version(Group(int(self.groups[i])), ActivityType(int(self.activity_type[i])))

    # -- hot path ----------------------------------------------------------------------------
    def observe(self) -> tuple[np.ndarray, SensedFire, np.ndarray]:
        """Sense, featurize all agents, and compute the reward of the last step."""
        v = self.vehicles
        sensed = self.fire_sensor.sense(v.pos_en)
        env = self.env_sensor.read(v.pos_en)
        self._last_env = env
        obs = featurize(
            v.pos_en, v.vel_en, self.max_speed, v.water_l / self.capacity_l, self.target_en,
            np.nan_to_num(env.wind_en_mps), self.activity_type, self.groups, sensed.patch,
        )
        rewards = (self.cfg.reward_fn(self, self._prev, sensed) if self.cfg.reward_fn is not None
                   else self._local_reward(self._prev, sensed))
        self._prev = sensed
        self._last_sensed = sensed
        self._state = self.cfg.state_fn(self) if self.cfg.state_fn is not None else None
        return obs, sensed, rewards

    def decide(self, now_s: float) -> None:
        self.act(self.prepare(now_s))

    def prepare(self, now_s: float) -> DecisionStep:
        """The first half of a decision step: sense, reward the step that closes, run the refill
        cycle and the failsafe, and say who flies a policy now. `act` is the second half;
        `decide` runs both. Split so that an outside learner (sim.env) can see the
        observations and choose the actions in between, on exactly the drones' step."""
        v = self.vehicles
        obs, _, rewards = self.observe()
        self.recorder.close_step(obs, rewards, self._state)
        at_home = np.linalg.norm(v.pos_en - v.home_en, axis=1) < self.cfg.home_radius_m
        # refill cycle: an empty tank sends the drone home, it refills, then resumes
        empty = (v.water_l <= 1e-6) & ~self.refilling
        self.refilling |= empty
        arrived = self.refilling & at_home & ~np.isfinite(self.refill_done_s)
        self.refill_done_s[arrived] = now_s + self.cfg.refill_time_s
        done = self.refilling & (self.refill_done_s <= now_s)
        if done.any():
            v.refill(done)
            self.refilling[done] = False
            self.refill_done_s[done] = np.inf
        battery = getattr(v, "battery_pct", None)  # only vehicles that report one get the battery rule
        decision = self.failsafe.evaluate(FailsafeInputs(
            now_s, v.pos_en, v.home_en, self.max_speed, self.refilling,
            None if battery is None else np.asarray(battery, dtype=np.float64),
            self.station_present, self.station_last_seen_s))
        self.failsafe_actions = decision.actions
        self.hold = decision.actions >= FailsafeAction.HOLD
        acting = self.has_activity & ~self.refilling & ~self.hold
        return DecisionStep(obs, rewards, self._state, acting, decision)

    def act(self, step: DecisionStep) -> None:
        """The second half of a decision step: one policy call per (group, activity) over the
        acting agents, decode, failsafe overrides, command the vehicles, record."""
        v, obs, acting, decision = self.vehicles, step.obs, step.acting, step.decision
        vel = np.zeros((self.n, 2))
        spray = np.zeros(self.n, dtype=bool)
        for g in np.unique(self.groups[acting]):
            for a in ActivityType:
                idx = np.flatnonzero(acting & (self.groups == g) & (self.activity_type == int(a)))
                if len(idx) == 0:
                    continue
                for sub, runner in self._runners(Group(int(g)), a, idx):
                    if runner is None or len(sub) == 0:
                        continue  # no policy yet: hover until one is installed
                    actions, logp = runner.sample(obs[sub], self.rng, greedy=self.cfg.greedy)
                    vel[sub], spray[sub] = decode_actions(actions, self.max_speed[sub])
                    key = np.full(len(sub), int(a) * 1_000_000 + runner.manifest.version)
                    self.recorder.record(sub, obs[sub], actions, logp, key, None if step.state is None else step.state[sub])
        # Refill and RTL flights home, holds, and the fence on every velocity: edge_agent.failsafe.
        vel, spray, _ = command(decision, vel, spray, v.pos_en, v.home_en, self.max_speed,
                                self.cfg.decision_period_s, self.cfg.home_radius_m, self.failsafe.fence)
        v.command_velocity(vel)
        v.command_spray(spray)
        self._sprayed = np.asarray(spray, dtype=bool).copy()
        self.steps += 1

    def _runners(self, group: Group, activity: ActivityType, idx: np.ndarray) -> list[tuple[np.ndarray, object]]:
        """Which runner flies which of the agents `idx` (all on one line)."""
        split = getattr(self.store, "runners_for", None)
        if split is not None:  # an in-process store that splits agents itself (firefleet.world)
            return split(group, activity, idx)
        installed = self.store.runner(group, activity)
        staged = self.staged_version[idx]
        if not staged.any():
            return [(idx, installed)]
        parts: list[tuple[np.ndarray, object]] = []
        on_installed = np.ones(len(idx), dtype=bool)
        for v in np.unique(staged[staged > 0]):
            runner = self.store.runner_at(group, activity, int(v))
            if runner is None:
                continue  # not fetched (yet), or already overtaken: the installed one flies
            mask = staged == v
            on_installed &= ~mask
            parts.append((idx[mask], runner))
        return [(idx[on_installed], installed), *parts]

    def missing_staged(self) -> set[tuple[Group, ActivityType, int]]:
        """Staged versions some assigned agent should fly that the store does not hold."""
        staged = self.has_activity & (self.staged_version > 0)
        if not staged.any():
            return set()
        # A few distinct (line, version) triples however many agents a host stages: check those.
        triples = np.unique(np.stack([self.groups[staged], self.activity_type[staged], self.staged_version[staged]], 1), axis=0)
        out: set[tuple[Group, ActivityType, int]] = set()
        for g_, a_, v_ in triples:
            g, a, v = Group(int(g_)), ActivityType(int(a_)), int(v_)
            if self.store.runner_at(g, a, v) is None and self.store.version(g, a) < v:
                out.add((g, a, v))
        return out

    def _local_reward(self, prev: SensedFire | None, cur: SensedFire) -> np.ndarray:
        """R over the cells each agent saw at both steps (shared.reward), vectorised."""
        n = self.n
        if prev is None or prev.patch.shape != cur.patch.shape:
            return np.zeros(n, np.float32)
        k = cur.patch.shape[-1]
        d = np.rint((prev.origin_en_m - cur.origin_en_m) / cur.cell_m).astype(np.int64)  # (N, 2) east, north
        rows = np.arange(k)[None, :, None] + d[:, 1, None, None]
        cols = np.arange(k)[None, None, :] + d[:, 0, None, None]
        valid = (rows >= 0) & (rows < k) & (cols >= 0) & (cols < k)
        after = cur.patch[np.arange(n)[:, None, None], np.clip(rows, 0, k - 1), np.clip(cols, 0, k - 1)]
        before = prev.patch
        if self.cfg.reward.region == "sprayed":
            valid = valid & self._path_cells(d, k) & self._sprayed[:, None, None]
        i0 = (before * valid).sum(axis=(1, 2))
        i1 = (after * valid).sum(axis=(1, 2))
        a0 = ((before > BURNING) & valid).sum(axis=(1, 2))
        a1 = ((after > BURNING) & valid).sum(axis=(1, 2))
        return reward(i0, i1, a0, a1, self.cfg.reward)

    @staticmethod
    def _path_cells(d: np.ndarray, k: int, samples: int = 6) -> np.ndarray:
        """(N, k, k) mask of the previous patch's cells on the straight path from its centre
        (where the drone was) to the centre of the current patch (where it is): the ground
        its spray reached during the step. `d` is the patch shift in cells (east, north)."""
        n = d.shape[0]
        c = k // 2
        f = np.linspace(0.0, 1.0, samples)
        cols = np.clip(np.rint(c - f[None, :] * d[:, 0, None]).astype(np.int64), 0, k - 1)
        rows = np.clip(np.rint(c - f[None, :] * d[:, 1, None]).astype(np.int64), 0, k - 1)
        mask = np.zeros((n, k, k), dtype=bool)
        mask[np.repeat(np.arange(n), samples), rows.ravel(), cols.ravel()] = True
        return mask

    # -- reports and uploads -----------------------------------------------------------------
    def state_of(self, i: int) -> str:
        if self.refilling[i]:
            return AgentState.REFILLING.value
        if self.hold[i]:
            return AgentState.FAILSAFE.value
        if not self.has_activity[i]:
            return AgentState.IDLE.value
        dist = float(np.linalg.norm(self.target_en[i] - self.vehicles.pos_en[i]))
        near = dist <= self.activity_radius[i] + self.cfg.executing_margin_m
        return (AgentState.EXECUTING if near else AgentState.TRANSIT).value

    def next_seq(self, i: int) -> int:
        self._seq[i] += 1
        return int(self._seq[i])

    def reports(self, now_s: float) -> list[SensorReport]:
        """One SensorReport per agent from the latest sensing (runs every 15 s, per-agent Python)."""
        v = self.vehicles
        if self._last_sensed is None:
            self.observe()
        sensed, env = self._last_sensed, self._last_env
        assert sensed is not None and env is not None
        patches = np.clip(sensed.patch * 255.0 + 0.5, 0, 255).astype(np.uint8)
        wind = np.nan_to_num(env.wind_en_mps)
        speed = np.linalg.norm(wind, axis=1)
        wind_from = (np.degrees(np.arctan2(wind[:, 0], wind[:, 1])) + 180.0) % 360.0
        # A detector-backed sensor (one drone) keeps the hotspots of its latest frame.
        last = getattr(self.fire_sensor, "last_detections", None)
        detections = [list(last)] if last is not None and self.n == 1 else None
        # Per-agent values computed for all agents at once; the loop only builds the structs
        # (a 3000-agent swarm host builds a round every 15 s: issue 10, "report building").
        n = self.n
        pos, vel, water = v.pos_en.tolist(), v.vel_en.tolist(), v.water_l.tolist()
        alt = np.asarray(getattr(v, "alt", np.zeros(n)), dtype=np.float64).tolist()
        battery = np.asarray(getattr(v, "battery_pct", np.full(n, 100.0)), dtype=np.float64).tolist()
        states = self.states()
        groups = [Group(int(g)) for g in self.groups]
        atypes = {int(a): ActivityType(int(a)) for a in np.unique(self.activity_type)}
        versions: dict[tuple[Group, ActivityType], int] = {}
        speed_l, from_l = speed.tolist(), wind_from.tolist()
        temp_l, hum_l = env.temperature_c.tolist(), env.humidity_pct.tolist()
        origin, cell_m = sensed.origin_en_m.tolist(), float(sensed.cell_m)
        shape = list(patches.shape[1:])
        out = []
        for i, aid in enumerate(self.ids):
            atype = atypes[int(self.activity_type[i])] if self.ever_assigned[i] else None
            version = 0
            if atype is not None:
                key = (groups[i], atype)
                version = versions.get(key, -1)
                if version < 0:
                    version = versions[key] = self.store.version(*key)
            out.append(
                SensorReport(
                    **header(aid, self.next_seq(i), now_s),
                    agent_id=aid,
                    group=groups[i],
                    east_m=pos[i][0],
                    north_m=pos[i][1],
                    up_m=alt[i],
                    vel_east_mps=vel[i][0],
                    vel_north_mps=vel[i][1],
                    battery_pct=battery[i],
                    water_l=water[i],
                    state=states[i],
                    activity_id=self.activity_id[i],
                    activity_type=atype,
                    policy_version=version,
                    wind_speed_mps=speed_l[i],
                    wind_from_deg=from_l[i],
                    temperature_c=temp_l[i],
                    humidity_pct=hum_l[i],
                    fire=FirePatch(
                        origin_east_m=origin[i][0],
                        origin_north_m=origin[i][1],
                        cell_m=cell_m,
                        intensity=Array(dtype="uint8", shape=list(shape), data=patches[i].tobytes()),
                    ),
                    detections=detections[i] if detections is not None else [],
                    host_id=self.host_id,
                )
            )
        return out

    def states(self) -> list[str]:
        """`state_of` of every agent, computed at once."""
        dist = np.linalg.norm(self.target_en - self.vehicles.pos_en, axis=1)
        near = dist <= self.activity_radius + self.cfg.executing_margin_m
        st = np.where(near, AgentState.EXECUTING.value, AgentState.TRANSIT.value).astype(object)
        st[~self.has_activity] = AgentState.IDLE.value
        st[self.hold] = AgentState.FAILSAFE.value
        st[self.refilling] = AgentState.REFILLING.value
        return st.tolist()

    def end_episode(self, episode: int, now_s: float) -> list[TrajectoryBatch]:
        """Close the last step and cut this episode's segments into upload messages.

        Every hosted agent sends at least one batch marked `final` (an empty one if it never
        acted), so the station knows who has finished contributing.
        """
        obs, _, rewards = self.observe()
        self.recorder.close_step(obs, rewards, self._state)
        segments = self.recorder.cut()
        by_agent: dict[int, list[Segment]] = {}
        for s in segments:
            by_agent.setdefault(s.agent, []).append(s)
        out: list[TrajectoryBatch] = []
        for i, aid in enumerate(self.ids):
            segs = by_agent.get(i, [])
            g = Group(int(self.groups[i]))
            if not segs:
                empty = np.zeros((1, OBS_DIM), np.float32)
                out.append(self._batch(aid, g, int(self.activity_type[i]), 0, episode, 0, True, empty,
                                       np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.float32), now_s))
                continue
            for part, s in enumerate(segs):
                out.append(self._batch(aid, g, s.activity_type, s.policy_version, episode, part, part == len(segs) - 1,
                                       s.obs, s.actions, s.logp, s.rewards, now_s, s.state))
        return out

    def _batch(self, aid: str, g: Group, atype: int, version: int, episode: int, part: int, final: bool,
               obs: np.ndarray, actions: np.ndarray, logp: np.ndarray, rewards: np.ndarray, now_s: float,
               state: np.ndarray | None = None) -> TrajectoryBatch:
        i = self.index[aid]
        return TrajectoryBatch(
            **header(aid, self.next_seq(i), now_s),
            agent_id=aid, group=g, activity_type=ActivityType(atype), policy_version=version,
            episode=episode, part=part, final=final,
            obs=pack_array(obs.astype(np.float32)), actions=pack_array(actions.astype(np.int64)),
            logp=pack_array(logp.astype(np.float32)), rewards=pack_array(rewards.astype(np.float32)),
            terminated=False,
            state=None if state is None else pack_array(state.astype(np.float32)),
            host_id=self.host_id,
        )
