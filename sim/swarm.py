"""The swarm host: N real edge-agent runtimes on one simulated clock and one Zenoh session.

It owns the simulated world (fire, vehicles, sensors) and steps it at simulated time; the
agents inside it are the unmodified `edge_agent` runtime. The station is only reachable
over Zenoh. Simulated time is paced by the station where the protocol needs an answer:
after each 15 s report round the host waits (bounded, in wall time) for that round's
assignments, and after each episode for the station to finish training on it.

When a round's assignments are flown (`SwarmConfig.assignments`): "at_report" waits for them
right after sending the reports, so the decision at the report instant already flies the new
plan (a station that plans in no time). "next_decision" is the edge agent's own timing
(`edge_agent/agent.py`: it sends its report and decides in the same tick, so the plan of round
t, which reaches it a fraction of a second later, is first flown at the decision after t): the
host sends the reports, flies one decision period on the plan it holds, and waits for round t's
assignments only before that next decision. Simulated time is identical either way (the wait
is at a fixed simulated instant); the station plans while the host flies.

Crash and restart (docs/reliability.md): episodes are numbered from the station's
`next_episode` at connect, so a restarted swarm never reuses one the station trained. While
waiting for training, a new station incarnation (`boot_id`) gets the agents' unacknowledged
uploads re-sent by the link and a fresh `training_timeout_s`; an episode the station marks
lost counts as done.

Training, waited for or overlapped (`SwarmConfig.training`): "wait" stops simulated time after
each episode until the station has trained on it, so the next episode flies the new versions
from its first step (the paper's iteration). "overlap" starts the next episode at once, as a
real fleet would (the fire does not stop while the station trains): the host checks at every
report round whether the station has trained its uploaded episodes, and its agents fly the new
versions from the first decision after the announcement reaches them. The recorder cuts a
segment where the version changes, so every transition is uploaded with the version that flew
it and PPO's importance ratio uses that version's recorded log-probabilities. The last episode
is always waited for, so a run ends on the versions trained on all of it. The overlap is bounded
(`SwarmConfig.overlap_depth`, 1): once more episodes than that are uploaded and untrained, the
host waits for the oldest, so a station that trains slower than the fleet flies (an idle fleet
after the fire is out flies an episode in a few seconds) gets backpressure, not an ever-longer
queue of stale episodes (the soak's training queue grew to 5 and RSS by 22 % without it).

One fire, many hosts (issue 10 item 4): given a `sim.world_link.WorldLink`, the host's fire is a
replica of the simulation world's (`sim.world_server`): every fire step its drones' water goes to
the world and the world's merge of every host's water is what lands on the replica before it
steps. Without one (the default) the host owns its fire, exactly as before.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from edge_agent.link import AgentLink
from edge_agent.policy.store import PolicyStore
from edge_agent.runtime import AgentRuntime, RuntimeConfig
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from shared import codec
from shared.activities import ActivityType
from shared.clock import ManualClock
from shared.groups import Group, fleet_groups
from shared.heap import release_free_heap
from shared.ids import swarm_agent_id
from shared.messages import TrajectoryBatch
from shared.signing import StationTrust
from shared.transport import ZenohTransport
from shared.units import REPORT_PERIOD_S, m2_to_fire_units
from sim.lockstep import Drops
from sim.scenario import Scenario
from sim.sensors import SimulatedEnvironmentSensor, SimulatedFireSensor
from sim.threat_reward import ThreatReward, fly_and_spray
from sim.timeline import Timeline, returns_by_policy
from sim.world_link import WorldLink

log = logging.getLogger(__name__)

TRAINING_MODES = ("wait", "overlap")
ASSIGNMENT_MODES = ("at_report", "next_decision")


@dataclass
class _Uploaded:
    """An uploaded episode whose training the host has not yet seen through."""

    episode: int
    deadline: float
    """Wall clock by which the station must have trained it (renewed by a station restart)."""
    target: dict[str, int] | None = None
    """The versions the status that acknowledged it serves: held, the episode is settled."""
    hold_deadline: float = 0.0


@dataclass
class SwarmConfig:
    agents: int = 300
    id_prefix: str = "sw1"
    iterations: int = 3
    episode_s: float = 300.0
    """Simulated seconds of one two-phase iteration (one episode of every agent)."""
    fire_dt_s: float = 1.0
    decision_period_s: float = 5.0
    report_period_s: float = REPORT_PERIOD_S
    round_timeout_s: float = 15.0
    """Wall seconds to wait for a round's assignments before flying on with the old ones."""
    training_timeout_s: float = 600.0
    station_timeout_s: float = 30.0
    training: str = "wait"
    """"wait" (simulated time stops while the station trains on an episode) or "overlap" (the
    next episode flies on, agents swap versions mid-episode on the announcement): module doc."""
    overlap_depth: int = 1
    """"overlap": uploaded episodes that may still be training when the next upload is made;
    beyond it the host waits for the oldest (backpressure: the station's queue stays bounded)."""
    assignments: str = "at_report"
    """"at_report" (a round's plan flown from the decision at the report instant) or
    "next_decision" (from the decision after it, as the edge agent flies it): module doc."""
    release_heap: bool = False
    """Give freed heap back at each episode's end (`shared.heap`): for a host that is a process of
    its own (`firefleet swarm` sets it). Beside a station in one process (the demo, in-process
    benchmarks) it would trim the station's heap too, and cost ~15 % of throughput there."""
    seed: int = 1
    reward: str = "onboard"
    """The drones' training reward: "onboard" (the paper's, from each drone's sensing) or
    "threat" (`sim.threat_reward`: the fire threat each drone's own water removed; the swarm
    host is the simulator, so it can credit it, and the station learns from it unchanged)."""
    station_public_key: str = ""
    """The station's Ed25519 public key (hex or a station.pub path): the swarm's agents accept
    only what it signed. Empty: they accept nothing (and the run times out)."""


@dataclass
class SwarmResult:
    agents: int
    iterations: int
    fire_area: list[float] = field(default_factory=list)
    fire_intensity: list[float] = field(default_factory=list)
    water_used_l: float = 0.0
    late_rounds: int = 0
    late_trainings: int = 0
    assignments_received: int = 0
    messages_dropped: int = 0
    policy_versions_held: dict[str, int] = field(default_factory=dict)
    sim_seconds: float = 0.0
    wall_seconds: float = 0.0
    transitions: int = 0
    station_restarts: int = 0
    """New station incarnations seen while waiting for training."""
    episodes_lost: int = 0
    """Episodes the station marked lost (it restarted and the re-send did not reach it)."""
    late_policies: int = 0
    """Trainings after which the host did not hold every version the station serves within
    `station_timeout_s` (announcements lost or slow): it fetched them all at once instead, and
    those still missing after that fetch are logged; 0 means every training's versions were
    flown from the next report round on."""
    timeline: Timeline = field(default_factory=Timeline)
    """Ground truth at every report round and at the end; returns per iteration (sim.timeline)."""


Progress = Callable[[str, float], None]
"""progress(label, fraction done 0..1)."""


class SwarmHost:
    def __init__(self, scenario: Scenario, cfg: SwarmConfig, transport: ZenohTransport,
                 progress: Progress | None = None, world: WorldLink | None = None) -> None:
        self.sc = scenario
        self.world = world
        """The simulation world this host's fire replicates (None: the host owns its fire)."""
        if world is not None:
            ann = world.announcement
            if ann is None or not ann.started:
                raise ValueError("join the simulation world (WorldLink.join) before building its swarm host")
            steps = int(round(cfg.episode_s / cfg.fire_dt_s)) * cfg.iterations
            if abs(ann.fire_dt_s - cfg.fire_dt_s) > 1e-9 or steps != ann.steps:
                raise ValueError(f"swarm host: {cfg.iterations} x {cfg.episode_s} s at {cfg.fire_dt_s} s steps does not "
                                 f"match the world's {ann.steps} steps of {ann.fire_dt_s} s")
        self.cfg = cfg
        self.t = transport
        self.progress = progress or (lambda label, frac: None)
        self.clock = ManualClock()
        groups: list[Group] = fleet_groups(cfg.agents)
        self.ids = [swarm_agent_id(cfg.id_prefix, i) for i in range(cfg.agents)]
        homes = scenario.staging(groups)
        self.vehicles = SimulatedVehicleArray.from_groups(groups, homes)
        self.store = PolicyStore(trust=StationTrust.parse(cfg.station_public_key))
        if cfg.training not in TRAINING_MODES:
            raise ValueError(f"swarm training must be one of {TRAINING_MODES}, got {cfg.training!r}")
        if cfg.overlap_depth < 0:
            raise ValueError(f"swarm overlap_depth must be >= 0, got {cfg.overlap_depth}")
        if cfg.assignments not in ASSIGNMENT_MODES:
            raise ValueError(f"swarm assignments must be one of {ASSIGNMENT_MODES}, got {cfg.assignments!r}")
        if cfg.reward not in ("onboard", "threat"):
            raise ValueError(f"swarm reward must be 'onboard' or 'threat', got {cfg.reward!r}")
        self.credit = ThreatReward(scenario.fire, cfg.agents) if cfg.reward == "threat" else None
        self.runtime = AgentRuntime(
            self.ids, groups, self.vehicles, SimulatedFireSensor(scenario.fire),
            SimulatedEnvironmentSensor(scenario.fire), self.store,
            rng=np.random.default_rng(cfg.seed + 100),
            config=RuntimeConfig(decision_period_s=cfg.decision_period_s, reward_fn=self.credit),
        )
        self.link: AgentLink | None = None
        self.next_episode = 0
        """The number the next episode gets (from the station's status at connect)."""
        self.episodes: list[int] = []
        """The episode numbers this run used."""
        self.trained: list[int] = []
        """The episodes whose training this host saw through (versions held), in order."""
        self._uploaded: list[_Uploaded] = []
        self._restarts_seen = 0
        if cfg.agents > 0:
            self.link = AgentLink(transport, self.runtime, self.store, id_prefix=cfg.id_prefix)

    # -- waiting on the station (wall-clock bounded) ---------------------------------------
    def _wait(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while True:
            if self.link is not None:
                self.link.poll()
            if cond():
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.002)

    def _connect(self) -> None:
        assert self.link is not None
        link = self.link
        if not self._wait(lambda: link.latest_station is not None, self.cfg.station_timeout_s):
            raise TimeoutError(f"no ground station status within {self.cfg.station_timeout_s} s; is `firefleet ground` running?")
        # A station on a fresh bank serves while it seeds its policies (ground_station.phase2.seeder):
        # wait (bounded) until its status lists every line, else the first episodes fly no policy.
        lines = len(Group) * len(ActivityType)
        if not self._wait(lambda: link.latest_station is not None and len(link.latest_station.policy_versions) >= lines,
                          self.cfg.station_timeout_s):
            log.warning("the station serves %d of %d policy lines after %.0f s (still seeding?); agents on the others hover",
                        len(link.latest_station.policy_versions) if link.latest_station else 0, lines, self.cfg.station_timeout_s)
        want = len(link.latest_station.policy_versions) if link.latest_station else 0
        self.next_episode = link.latest_station.next_episode if link.latest_station else 0
        deadline = time.monotonic() + self.cfg.station_timeout_s
        while len(self.store.versions()) < want and time.monotonic() < deadline:
            link.fetch_all_latest()
        link.send_status("start")

    def _report_round(self, now_s: float, result: SwarmResult) -> None:
        """A whole round: the reports out, then wait for its assignments."""
        self._send_round(now_s)
        self._await_round(now_s, result)

    def _send_round(self, now_s: float) -> None:
        assert self.link is not None
        self.link.send_reports(now_s)

    def _await_round(self, round_s: float, result: SwarmResult) -> None:
        """Wait (bounded) until every agent holds the assignments of the round reported at `round_s`."""
        assert self.link is not None
        rt = self.runtime
        if not self._wait(lambda: bool(np.all(rt.last_round_s >= round_s - 1e-6)), self.cfg.round_timeout_s):
            result.late_rounds += 1
            log.warning("round %.0f s: %d agents got no assignment in time", round_s,
                        int(np.sum(rt.last_round_s < round_s - 1e-6)))

    def _train_round(self, now_s: float, result: SwarmResult, last: bool = True) -> None:
        """Upload the episode just flown; wait for its training unless overlapping (and not `last`)."""
        assert self.link is not None
        link = self.link
        episode = link.usable_episode(self.next_episode)
        self.next_episode = episode + 1
        self.episodes.append(episode)
        result.transitions += link.rt.recorder.transitions
        link.send_trajectories(episode, now_s)
        result.timeline.end_iteration(now_s, self._episode_returns(episode))
        if not self._uploaded:  # count the station restarts seen while some training is awaited
            self._restarts_seen = link.station_restarts
        self._uploaded.append(_Uploaded(episode, time.monotonic() + self.cfg.training_timeout_s))
        every = self.cfg.training == "wait" or last
        self._settle(result, block=True, keep=0 if every else self.cfg.overlap_depth)
        if self.cfg.release_heap:  # the episode's recording and its encoding are freed
            release_free_heap(f"swarm host {self.cfg.id_prefix}")

    def _settle(self, result: SwarmResult, block: bool, keep: int = 0) -> None:
        """See the uploaded episodes' trainings through, oldest first: at once (`block`: until at
        most `keep` are left, each trained and its versions held or its own deadline passed) or as
        far as they are."""
        if block:  # every episode has its own deadline
            self._wait(lambda: self._settle_step(result) or len(self._uploaded) <= keep, math.inf)
        elif self.link is not None:
            self.link.poll()
            self._settle_step(result)

    def _settle_step(self, result: SwarmResult) -> bool:
        assert self.link is not None
        if self.link.station_restarts != self._restarts_seen:
            # A new station: the link re-sent our uploads to it; give it the full time.
            self._restarts_seen = self.link.station_restarts
            result.station_restarts += 1
            for u in self._uploaded:
                u.deadline = time.monotonic() + self.cfg.training_timeout_s
                log.warning("episode %d: the station restarted while training; waiting for the new one", u.episode)
        while self._uploaded and self._settled(self._uploaded[0], result):
            self._uploaded.pop(0)
        return not self._uploaded

    def _settled(self, u: _Uploaded, result: SwarmResult) -> bool:
        assert self.link is not None
        link, now = self.link, time.monotonic()
        if u.target is None:
            st = link.latest_station
            if st is not None and (u.episode in st.episodes_trained or u.episode in st.episodes_lost):
                if u.episode in st.episodes_lost:
                    result.episodes_lost += 1
                    log.warning("episode %d: the station marked it lost (it restarted and did not get it again)", u.episode)
                # announcements trigger fetches in poll(); settled once we hold what it serves
                u.target, u.hold_deadline = dict(st.policy_versions), now + self.cfg.station_timeout_s
            elif now > u.deadline:
                result.late_trainings += 1
                log.warning("episode %d: the station did not finish training in time", u.episode)
                return True
            else:
                return False
        # Every host waits for the versions, not only the one whose upload finished the episode:
        # its next round's reports must fly what the status acknowledging the episode serves.
        have = self.store.versions()
        if any(have.get(k, 0) < v for k, v in u.target.items()):
            if now <= u.hold_deadline:
                return False
            result.late_policies += 1
            link.fetch_all_latest()
            have = self.store.versions()
            missing = {k: v for k, v in u.target.items() if have.get(k, 0) < v}
            log.warning("episode %d: the station's new versions not all held within %.0f s; fetched them%s", u.episode,
                        self.cfg.station_timeout_s, f", still missing {missing}" if missing else "")
        self._trained(u.episode)
        return True

    def _trained(self, episode: int) -> None:
        """`episode`'s training is through: its versions are in the store, flown from the next decision."""
        self.trained.append(episode)

    def _episode_returns(self, episode: int) -> dict[str, float]:
        """Returns per (group, activity) of what this host just uploaded for `episode`, read back
        from the link's retention (the bytes the station gets); {} if it was too big to keep."""
        assert self.link is not None
        batches = []
        for _, payload in self.link.retained.unacknowledged():
            msg = codec.decode(payload)
            if isinstance(msg, TrajectoryBatch) and msg.episode == episode:
                batches.append(msg)
        return returns_by_policy(batches)

    def _sample(self, now_s: float, result: SwarmResult) -> None:
        result.timeline.sample(now_s, self.sc.fire, result.water_used_l, self.runtime.activity_id, self.store.versions())

    def _world_block_steps(self, decide_every: int, report_every: int) -> int:
        """Fire steps sent to the world at once: a decision period when every report round and
        digest step starts one. Between two decisions nothing a host does reads the fire (the
        vehicles fly the commanded velocities, the pumps run), so its water for the whole period is
        known at the decision: the world's round trips are paid once per period, not per second,
        and the replicas still take every step's water in order (identical to stepping one by one)."""
        if self.world is None or self.world.announcement is None:
            return 1
        digest_every = self.world.announcement.digest_every
        ok = decide_every > 0 and report_every % decide_every == 0 and digest_every % decide_every == 0
        return decide_every if ok else 1

    def _world_block(self, step0: int, k0: int, n: int, now: float, decide_every: int, result: SwarmResult) -> None:
        """Fire steps step0 .. step0+n-1 (k0.. of this episode) on the world's replica: our vehicles
        fly them and their water goes to the world, then the world's merge of every host's water
        lands on the replica step by step (sim.lockstep). Only k0 may be a decision step."""
        assert self.world is not None
        dt = self.cfg.fire_dt_s
        owns: list[Drops] = []
        for j in range(n):
            own = Drops.empty()
            if self.link is not None:
                if (k0 + j) % decide_every == 0:
                    assert j == 0, "a decision inside a block would read a stale replica"
                    self.runtime.decide(now)
                sprayed = self.vehicles.step(dt)
                own = Drops.of_vehicles(self.vehicles.pos_en, sprayed)
                result.water_used_l += float(sprayed.sum())
            self.world.send(step0 + j, self.sc.fire, own)
            owns.append(own)
        poll = self.link.poll if self.link is not None else None
        for j, own in enumerate(owns):
            self.world.receive(step0 + j, self.sc.fire, own, self.credit, self.cfg.agents, poll=poll)

    # -- the run ---------------------------------------------------------------------------------
    def run(self) -> SwarmResult:
        cfg, fire = self.cfg, self.sc.fire
        result = SwarmResult(agents=cfg.agents, iterations=cfg.iterations)
        wall0 = time.monotonic()
        if self.link is not None:
            self._connect()
        steps_per_episode = int(round(cfg.episode_s / cfg.fire_dt_s))
        report_every = int(round(cfg.report_period_s / cfg.fire_dt_s))
        decide_every = int(round(cfg.decision_period_s / cfg.fire_dt_s))
        total = steps_per_episode * cfg.iterations
        block = self._world_block_steps(decide_every, report_every)
        pipelined = cfg.assignments == "next_decision"
        pending: float | None = None
        """next_decision: the report round whose assignments the next decision waits for."""
        for it in range(cfg.iterations):
            for k in range(steps_per_episode):
                now = self.clock.now()
                if self.link is not None and pending is not None and k % decide_every == 0:
                    self._await_round(pending, result)
                    pending = None
                if self.link is not None and k % report_every == 0:
                    if self._uploaded:  # overlapping: an earlier episode's training may be through
                        self._settle(result, block=False)
                    if pipelined:
                        self._send_round(now)
                        pending = now
                    else:
                        self._report_round(now, result)
                if k % report_every == 0:
                    self._sample(now, result)
                if self.world is not None:
                    if k % block == 0:
                        self._world_block(it * steps_per_episode + k, k, min(block, steps_per_episode - k), now,
                                          decide_every, result)
                else:
                    if self.link is not None:
                        if k % decide_every == 0:
                            self.runtime.decide(now)
                        sprayed = fly_and_spray(self.vehicles, fire, cfg.fire_dt_s, self.credit)
                        result.water_used_l += float(sprayed.sum())
                    fire.step(cfg.fire_dt_s)
                self.clock.advance(cfg.fire_dt_s)
                done = it * steps_per_episode + k + 1
                if done % 30 == 0:
                    self.progress(f"iteration {it + 1}/{cfg.iterations}", done / total)
            if pending is not None:  # a round reported after the episode's last decision
                self._await_round(pending, result)
                pending = None
            result.fire_area.append(m2_to_fire_units(fire.burning_area_m2()))
            result.fire_intensity.append(fire.total_intensity())
            if self.link is not None:
                self.progress(f"iteration {it + 1}/{cfg.iterations}: station training", (it + 1) / cfg.iterations)
                self._train_round(self.clock.now(), result, last=it == cfg.iterations - 1)
            else:
                result.timeline.end_iteration(self.clock.now(), {})
        if self.link is not None:
            # a last report round so the station sees which policy version every agent runs
            self._report_round(self.clock.now(), result)
            result.assignments_received = self.link.assignments_received
            result.messages_dropped = self.link.drops.total
        self._sample(self.clock.now(), result)
        result.policy_versions_held = self.store.versions()
        result.sim_seconds = self.clock.now()
        result.wall_seconds = time.monotonic() - wall0
        return result
