"""The two-phase loop in one process, deterministic for a seed: for evaluation and training.

`firefleet demo` runs the station and the swarm as two Zenoh peers, paced by wall-clock
waits; that is the deployment shape, but its timing makes two runs of one seed differ
(a round planned with 290 of 300 reports is another round). An evaluation that compares
arms must be reproducible, so `World` wires the very same components directly:

    SimulatedVehicleArray + simulated sensors (sim)         the world
    AgentRuntime (edge_agent), one per world                 operateAgent, batched
    FireMap.ingest + phase1.periodic + plan_round (station)  every report round
    AgentRuntime.end_episode -> TrajectoryBatch               what the learner merges

Messages are the real `SensorReport` / `Assignment` / `TrajectoryBatch` structs, passed as
objects instead of bytes. Nothing here is a second copy of station or agent logic.

The station's planning clock here is the simulated clock: the world's `PeriodicPlanner` has
the report interval as its period, and every report round (all agents report at one tick) is
planned at that tick, once, exactly as before the station planned on its own period; training
stays with the caller (`firefleet train` updates synchronously between episodes), so a seed
gives the same run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from edge_agent.runtime import AgentRuntime, DecisionStep, RuntimeConfig
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from ground_station.phase1.assign import Distributor, make_distributor
from ground_station.phase1.decompose import EDGE_MODES, DecomposeConfig
from ground_station.phase1.edges import EdgeTracker
from ground_station.phase1.fusion import FireMap
from ground_station.phase1.terrain import Terrain
from ground_station.phase1.periodic import PeriodicConfig, PeriodicPlanner
from ground_station.phase1.planner import HOTSPOT_MODES, plan_round
from shared.activities import ActivityType
from shared.groups import Group, fleet_groups
from shared.heuristic import heuristic_actions
from shared.ids import swarm_agent_id
from shared.messages import Assignment, SensorReport, TrajectoryBatch, header
from shared.reward import RewardConfig
from firefleet.team_reward import TeamReward
from sim.critic_state import CriticState
from sim.threat_reward import ThreatReward, fly_and_spray
from shared.units import REPORT_PERIOD_S, m2_to_fire_units
from sim.scenario import Scenario, ScenarioConfig, build_scenario
from sim.sensors import SimulatedEnvironmentSensor, SimulatedFireSensor
# returns_by_policy lives beside the timeline (the swarm host needs it too); re-exported here.
from sim.timeline import Timeline, returns_by_policy, versions_of

STATION_ID = "inproc"


class Runner(Protocol):
    def sample(self, obs: np.ndarray, rng: np.random.Generator, greedy: bool = False) -> tuple[np.ndarray, np.ndarray]: ...


class Controller(Protocol):
    """Flies the whole fleet instead of phase 1 and the policies (a non-learning baseline,
    e.g. firefleet.baseline.NearestFireController): called on every decision tick."""

    def decide(self, world: "World", now_s: float) -> None: ...


class PolicySource(Protocol):
    """What `AgentRuntime` asks of its policy store."""

    def runner(self, group: Group, activity: ActivityType): ...

    def version(self, group: Group, activity: ActivityType) -> int: ...


@dataclass(frozen=True)
class _TeacherManifest:
    version: int = 0


class _TeacherRunner:
    """The scripted teacher (`shared.heuristic`) behind the policy-runner interface."""

    manifest = _TeacherManifest()

    def sample(self, obs: np.ndarray, rng: np.random.Generator, greedy: bool = False) -> tuple[np.ndarray, np.ndarray]:
        actions = heuristic_actions(obs)
        # A deterministic policy: the chosen action has probability 1.
        return actions.astype(np.int64), np.zeros(len(actions), np.float32)


class TeacherPolicies:
    """A policy store whose every (group, activity) flies the scripted teacher (version 0)."""

    def runner(self, group: Group, activity: ActivityType) -> _TeacherRunner:
        return _TeacherRunner()

    def version(self, group: Group, activity: ActivityType) -> int:
        return 0


@dataclass(frozen=True)
class WorldConfig:
    agents: int = 300
    fire_dt_s: float = 1.0
    decision_period_s: float = 5.0
    report_period_s: float = REPORT_PERIOD_S
    greedy: bool = False
    distributor: str = "lsap"
    edges: str = "contour"
    """How phase 1 cuts the edge (phase1.decompose.EDGE_MODES), as the station's `edges`; it sets
    the decompose config's mode when that config is left at its default "contour"."""
    kappa: int = 1
    hotspots: str = "threshold"
    """How phase 1 finds hotspots (phase1.planner.HOTSPOT_MODES), as the station's `hotspots`:
    "forecast" needs `forecaster_dir` (a `train-forecaster` release)."""
    forecaster_dir: str = ""
    seed: int = 1
    """Seed of the agents' action sampling (the fire has the scenario's own seed)."""
    id_prefix: str = "ev"
    reward_region: str = "view"
    """The agents' reward: shared.reward over "view" or "sprayed" cells (onboard), "team": the
    activity-level reward from the station's fused map (firefleet.team_reward), or "threat":
    the fire threat each drone's own water removed (sim.threat_reward, simulator only)."""
    critic_state: bool = False
    """Record the centralised critic's state beside each observation (sim.critic_state) and
    upload it with the trajectories (PPOConfig.critic_state)."""


@dataclass
class RunResult:
    """What one `World.run` call measured (ground truth from the simulator)."""

    sim_s: float
    wall_s: float
    contained_s: float | None
    """Simulated time (since the world was built) when no cell burned any more; None if it still burns."""
    burning_fu: float
    """Burning area at the end, fire units."""
    burnt_km2: float
    """Area that burned at any time since the world was built, km^2."""
    water_l: float
    """Litres sprayed during this run."""
    area_curve: list[tuple[float, float]] = field(default_factory=list)
    """(sim s, burning fire units) at every report round."""
    timeline: Timeline = field(default_factory=Timeline)
    """This run's samples at every report round and at its end (times and water from the run's start)."""


def _scenario_terrain(sc: Scenario) -> Terrain:
    fire = sc.fire
    fuel = np.asarray(fire.fuel_fraction, dtype=np.float64) * np.asarray(fire.burnable, dtype=np.float64)
    value = np.zeros_like(fuel)
    landscape = getattr(fire, "landscape", None)  # the Rothermel fire's: its urban cells (code 91) are at risk
    if landscape is not None:
        value = (np.asarray(landscape.fuel_code) == 91).astype(np.float64)
    return Terrain(float(fire.origin_en_m[0]), float(fire.origin_en_m[1]), sc.config.cell_m, fuel.copy(), value)


class World:
    """One fire, one fleet, one policy source; `run` advances it, `end_episode` collects trajectories."""

    def __init__(self, scenario: Scenario | ScenarioConfig, policies: PolicySource, cfg: WorldConfig = WorldConfig(),
                 distributor: Distributor | None = None, decompose_cfg: DecomposeConfig = DecomposeConfig(),
                 controller: Controller | None = None) -> None:
        self.sc = build_scenario(scenario) if isinstance(scenario, ScenarioConfig) else scenario
        self.cfg = cfg
        self.fire = self.sc.fire
        groups: list[Group] = fleet_groups(cfg.agents)
        self.ids = [swarm_agent_id(cfg.id_prefix, i) for i in range(cfg.agents)]
        self.vehicles = SimulatedVehicleArray.from_groups(groups, self.sc.staging(groups))
        extent = self.sc.extent_m
        n_cells = int(round(extent / self.sc.config.cell_m))
        self.firemap = FireMap(float(self.fire.origin_en_m[0]), float(self.fire.origin_en_m[1]), self.sc.config.cell_m, (n_cells, n_cells))
        # "team" and "threat" replace the onboard reward with one computed beside the agents.
        self.credit = ThreatReward(self.fire, cfg.agents) if cfg.reward_region == "threat" else None
        reward_fn = TeamReward(self.firemap) if cfg.reward_region == "team" else self.credit
        self.runtime = AgentRuntime(
            self.ids, groups, self.vehicles, SimulatedFireSensor(self.fire), SimulatedEnvironmentSensor(self.fire),
            policies,  # type: ignore[arg-type]  # any store with runner()/version()
            rng=np.random.default_rng([cfg.seed, 100]),
            config=RuntimeConfig(decision_period_s=cfg.decision_period_s, greedy=cfg.greedy,
                                 reward=RewardConfig(region="view" if reward_fn is not None else cfg.reward_region),
                                 reward_fn=reward_fn, state_fn=CriticState(self.fire) if cfg.critic_state else None),
        )
        self.distributor = distributor or make_distributor(cfg.distributor)
        if cfg.edges not in EDGE_MODES:
            raise ValueError(f"world edges must be one of {list(EDGE_MODES)}, got {cfg.edges!r}")
        if decompose_cfg.edges == "contour" and cfg.edges != "contour":
            decompose_cfg = replace(decompose_cfg, edges=cfg.edges)
        self.decompose_cfg = decompose_cfg
        self.edge_tracker = EdgeTracker()
        # The station-side terrain layer, from what the simulator knows before the fire burns it:
        # its fuel where the ground can burn (0 on the lake and rock); values at risk only where
        # the landscape has urban cells (the Rothermel fire's; the grid fire has no settlements).
        self.terrain = _scenario_terrain(self.sc) if decompose_cfg.edges == "progression" else None
        self.forecaster = None
        if cfg.hotspots not in HOTSPOT_MODES:
            raise ValueError(f"world hotspots must be one of {list(HOTSPOT_MODES)}, got {cfg.hotspots!r}")
        if cfg.hotspots == "forecast":
            if not cfg.forecaster_dir:
                raise ValueError('world hotspots = "forecast" needs forecaster_dir')
            from ground_station.phase1.forecast import Forecaster

            self.forecaster = Forecaster.load(cfg.forecaster_dir, cell_m=self.sc.config.cell_m)
            # the forecaster's fuel channel: the same terrain layer the progression edges read
            self.terrain = self.terrain if self.terrain is not None else _scenario_terrain(self.sc)
        self.controller = controller
        """None: the two-phase fleet. Otherwise it flies the drones, and no report round is
        planned (the baseline has no station)."""
        report_every = int(round(cfg.report_period_s / cfg.fire_dt_s))
        # the station's planner on the simulated clock; its period is the report interval as ticked
        self.planner = PeriodicPlanner(PeriodicConfig(period_s=report_every * cfg.fire_dt_s))
        self.fleet: dict[str, SensorReport] = self.planner.latest
        self.previous: dict[str, str] = {}
        self.now_s = 0.0
        self.ever_burning = self.fire.burning().copy()
        self.contained_s: float | None = None if self.ever_burning.any() else 0.0
        self.violations = 0
        self.rounds = 0
        self._seq = 0
        self._tick = 0
        self._open_decision = False
        """next_decision stopped in the middle of a deciding tick; the next call finishes it."""

    def set_policies(self, policies: PolicySource) -> None:
        """Swap the policy source (a new bank version) without touching the world."""
        self.runtime.store = policies  # type: ignore[assignment]

    # -- phase 1, exactly as the station plans it ----------------------------------------------
    def _report_round(self) -> None:
        for rep in self.runtime.reports(self.now_s):
            if rep.fire is not None:
                self.firemap.ingest(rep.fire, rep.sent_s)
            self.planner.offer(rep, self.cfg.id_prefix, self.now_s)
        inp = self.planner.take(self.now_s)
        if inp is None:  # the report interval is the planning period: every round is due at its tick
            raise RuntimeError(f"report round at {self.now_s} s was not due on the planning period")
        plan = plan_round(self.firemap, inp.reports, self.previous, self.distributor, inp.round_s, self.cfg.kappa,
                          self.decompose_cfg, self.edge_tracker, self.terrain, self.forecaster)
        self.violations += plan.violations.total
        self.previous = plan.previous()
        for a in plan.agents:
            self._seq += 1
            self.runtime.on_assignment(Assignment(**header(STATION_ID, self._seq, self.now_s), agent_id=a.agent_id,
                                                  round_s=self.now_s, activities=plan.assignment.get(a.agent_id, [])))
        self.rounds += 1

    # -- the simulation ----------------------------------------------------------------------
    # One fire tick is: the report round if one is due, the agents' decision if one is due,
    # then the vehicles fly and spray and the fire steps. `run` drives whole ticks with the
    # agents' own policies; `next_decision` / `act` stop in the middle of a deciding tick so
    # that an outside learner (sim.env) chooses the actions, on the very same sequence.
    def _tick_start(self, curve: list[tuple[float, float]] | None = None, sample=None) -> bool:
        """The report round, if due; True if the agents decide on this tick. `sample()` is
        called after the round (the timeline sees the assignments it made)."""
        cfg = self.cfg
        report_due = self._tick % int(round(cfg.report_period_s / cfg.fire_dt_s)) == 0
        if report_due:
            if cfg.agents > 0 and self.controller is None:
                self._report_round()
            if curve is not None:
                curve.append((self.now_s, m2_to_fire_units(self.fire.burning_area_m2())))
            if sample is not None:
                sample()
        return cfg.agents > 0 and self._tick % int(round(cfg.decision_period_s / cfg.fire_dt_s)) == 0

    def _tick_end(self) -> None:
        """Vehicles fly and spray for one tick, the fire steps, ground truth is kept."""
        cfg, fire = self.cfg, self.fire
        if cfg.agents > 0:
            fly_and_spray(self.vehicles, fire, cfg.fire_dt_s, self.credit)
        fire.step(cfg.fire_dt_s)
        self._tick += 1
        self.now_s += cfg.fire_dt_s
        burning = fire.burning()
        self.ever_burning |= burning
        if self.contained_s is None and not burning.any():
            self.contained_s = self.now_s

    def next_decision(self) -> DecisionStep:
        """Advance tick by tick, as `run` does, to the next tick on which the agents decide and
        return the first half of that decision (`AgentRuntime.prepare`: observations, the
        reward of the step that closed, who acts). Fly it with `act`, then call again."""
        if self.cfg.agents == 0:
            raise ValueError("a world without agents has no decisions")
        if self.controller is not None:
            raise ValueError("a world flown by a controller has no decisions for an outside learner")
        if self._open_decision:
            self._tick_end()  # the rest of the previous deciding tick
        while not self._tick_start():
            self._tick_end()
        self._open_decision = True
        return self.runtime.prepare(self.now_s)

    def act(self, step: DecisionStep) -> None:
        """Fly the decision `next_decision` returned (the store's runners choose the actions)."""
        self.runtime.act(step)

    def run(self, duration_s: float, stop_when_contained: bool = True,
            progress: Callable[[float], None] | None = None) -> RunResult:
        """Advance `duration_s` simulated seconds (or until no cell burns, if asked)."""
        if self._open_decision:
            raise RuntimeError("World.run after next_decision: a world is stepped one way or the other")
        cfg, fire = self.cfg, self.fire
        wall0 = time.monotonic()
        water0 = float(fire.water_applied_l)
        steps = int(round(duration_s / cfg.fire_dt_s))
        start_s = self.now_s
        curve: list[tuple[float, float]] = []
        timeline = Timeline()

        def sample() -> None:
            timeline.sample(self.now_s - start_s, fire, float(fire.water_applied_l) - water0,
                            self.runtime.activity_id, versions_of(self.runtime.store))

        for k in range(steps):
            if self._tick_start(curve, sample):
                if self.controller is not None:
                    self.controller.decide(self, self.now_s)
                else:
                    self.runtime.decide(self.now_s)
            self._tick_end()
            if progress is not None and k % 60 == 0:
                progress((k + 1) / steps)
            if stop_when_contained and self.contained_s is not None:
                break
        sample()
        return RunResult(
            sim_s=self.now_s - start_s,
            wall_s=time.monotonic() - wall0,
            contained_s=self.contained_s,
            burning_fu=m2_to_fire_units(fire.burning_area_m2()),
            burnt_km2=float(self.ever_burning.sum()) * fire.cell_area_m2 / 1e6,
            water_l=float(fire.water_applied_l) - water0,
            area_curve=curve,
            timeline=timeline,
        )

    def end_episode(self, episode: int) -> list[TrajectoryBatch]:
        """This episode's trajectory uploads, as every agent would send them."""
        if self.cfg.agents == 0:
            return []
        return self.runtime.end_episode(episode, self.now_s)


class StagedPolicies:
    """A staged rollout: a fixed share of the fleet flies a candidate version per (group,
    activity), the rest the incumbent. Which agents are in the candidate cohort is drawn once
    (seeded) and kept, so the share holds however agents move between activities.

    `runners_for` is the hook `AgentRuntime.decide` uses to split a batch of agents; each
    cohort's transitions are recorded under its own version, so the returns of candidate
    and incumbent can be compared from the trajectory uploads (`ground_station.phase2.rollout.compare_rollout`).
    """

    def __init__(self, incumbent: PolicySource, candidate: PolicySource, n_agents: int, share: float, seed: int = 0) -> None:
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"rollout share must be within [0, 1], got {share}")
        self.incumbent, self.candidate = incumbent, candidate
        n_cand = int(round(share * n_agents))
        self.on_candidate = np.zeros(n_agents, dtype=bool)
        self.on_candidate[np.random.default_rng([seed, 7]).choice(n_agents, n_cand, replace=False)] = True
        self.share = share

    def runner(self, group: Group, activity: ActivityType):
        return self.incumbent.runner(group, activity)

    def version(self, group: Group, activity: ActivityType) -> int:
        return self.incumbent.version(group, activity)

    def runners_for(self, group: Group, activity: ActivityType, idx: np.ndarray) -> list[tuple[np.ndarray, object]]:
        cand = self.on_candidate[idx]
        return [(idx[~cand], self.incumbent.runner(group, activity)), (idx[cand], self.candidate.runner(group, activity))]


__all__ = ["World", "WorldConfig", "Controller", "RunResult", "TeacherPolicies", "PolicySource", "StagedPolicies", "returns_by_policy"]
