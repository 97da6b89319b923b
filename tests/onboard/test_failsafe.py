"""Failsafes (edge_agent.failsafe) on their own and inside AgentRuntime.decide: the geofence is
never left whatever the policy, targets and link do; link loss holds, returns home and resumes
on time; the battery reserve follows the distance home; operator commands latch."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_agent.failsafe import (
    Failsafe,
    FailsafeAction,
    FailsafeConfig,
    FailsafeInputs,
    FailsafeReason,
    Geofence,
    OperatorCommand,
    battery_reserve_pct,
    command,
)
from edge_agent.link import AgentLink
from edge_agent.policy.store import PolicyStore
from edge_agent.runtime import AgentRuntime, RuntimeConfig
from edge_agent.sensors import NullEnvironmentSensor, NullFireSensor
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from shared import keys
from shared.action import N_ACTIONS
from shared.activities import Activity, ActivityType
from shared.clock import ManualClock
from shared.groups import CAPABILITIES, Group
from shared.messages import Assignment, header
from shared.transport import TransportConfig, ZenohTransport
from tests.conftest import wait_until

SQUARE = [(0.0, 0.0), (100.0, 0.0), (100.0, 100.0), (0.0, 100.0)]
# A "U": the notch (40..60 east, 30..100 north) is outside; straight lines across it leave.
U_SHAPE = [(0.0, 0.0), (100.0, 0.0), (100.0, 100.0), (60.0, 100.0), (60.0, 30.0), (40.0, 30.0), (40.0, 100.0), (0.0, 100.0)]


# ---------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("poly", [SQUARE, SQUARE[::-1]], ids=["ccw", "cw"])
def test_fence_contains_projects_and_clips_in_either_orientation(poly) -> None:
    f = Geofence(poly)
    assert f.area_m2 == pytest.approx(10_000.0)
    pts = np.array([[50, 50], [0, 50], [100, 100], [150, 50], [-10, -10]], dtype=float)
    np.testing.assert_array_equal(f.contains(pts), [True, True, True, False, False])
    np.testing.assert_allclose(f.project_inside(pts), [[50, 50], [0, 50], [100, 100], [100, 50], [0, 0]])
    # 10 m from the east edge, 5 m/s east for 5 s would go 15 m out: scaled to arrive at the edge.
    v, changed = f.clip_velocity(np.array([[90.0, 50.0]]), np.array([[5.0, 0.0]]), 5.0)
    np.testing.assert_allclose(v, [[2.0, 0.0]])
    assert changed.all()
    # Inward and along-the-edge motion on the edge passes untouched; outward is cut to zero.
    on_edge = np.array([[100.0, 50.0]] * 3)
    v, _ = f.clip_velocity(on_edge, np.array([[-3.0, 0.0], [0.0, 3.0], [3.0, 0.0]]), 5.0)
    np.testing.assert_allclose(v, [[-3.0, 0.0], [0.0, 3.0], [0.0, 0.0]], atol=1e-12)
    # Diagonally out through the edge: the outward part goes, the slide along the edge stays.
    v, _ = f.clip_velocity(on_edge[:1], np.array([[3.0, 4.0]]), 5.0)
    np.testing.assert_allclose(v, [[0.0, 4.0]], atol=1e-12)
    # Outside: steered back to the nearest boundary point at most at max speed.
    v, _ = f.clip_velocity(np.array([[150.0, 50.0]]), np.array([[5.0, 5.0]]), 5.0, max_speed_mps=4.0)
    np.testing.assert_allclose(v, [[-4.0, 0.0]])


def test_fence_stops_before_a_notch_and_keeps_the_braking_distance() -> None:
    f = Geofence(U_SHAPE)
    # From the west arm flying east across the notch: both ends inside, the middle not.
    v, _ = f.clip_velocity(np.array([[20.0, 60.0]]), np.array([[10.0, 0.0]]), 5.0)
    assert v[0, 0] == pytest.approx(4.0)  # 20 m to the notch in 5 s
    braking = Geofence(U_SHAPE, braking_accel_mps2=2.0)
    v, _ = braking.clip_velocity(np.array([[20.0, 60.0]]), np.array([[10.0, 0.0]]), 5.0)
    s = v[0, 0]
    assert s * 5.0 + s**2 / (2 * 2.0) == pytest.approx(20.0)  # path + stopping distance = 20 m
    assert Geofence(U_SHAPE, min_alt_m=5.0).clip_up(np.array([1.0, 50.0, 500.0])).tolist() == [5.0, 50.0, 120.0]


@pytest.mark.parametrize("bad", [[(0, 0), (1, 1)], [(0, 0), (1, 0), (2, 0)], [(0, 0), (0, 0), (1, 1)]])
def test_degenerate_fences_are_refused(bad) -> None:
    with pytest.raises(ValueError):
        Geofence(bad)


def star_polygon(radii: list[float], centre: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """A simple, usually non-convex polygon: vertices at evenly spaced angles, given radii."""
    ang = np.linspace(0, 2 * np.pi, len(radii), endpoint=False)
    r = np.asarray(radii)
    return np.stack([centre[0] + r * np.cos(ang), centre[1] + r * np.sin(ang)], axis=1)


# ---------------------------------------------------------------------------------------
# Property: nothing the policy, the targets or the link do leaves the fence
# ---------------------------------------------------------------------------------------


class RandomRunner:
    """A policy stand-in: uniformly random actions (so every direction gets tried)."""

    @dataclass
    class _M:
        version: int = 1

    manifest = _M()

    def sample(self, obs: np.ndarray, rng: np.random.Generator, greedy: bool = False) -> tuple[np.ndarray, np.ndarray]:
        return rng.integers(0, N_ACTIONS, len(obs)), np.zeros(len(obs), np.float32)


class RandomStore(PolicyStore):
    def runner(self, group, activity):  # noqa: ANN001, ANN201
        return RandomRunner()


def activity_at(east: float, north: float) -> Activity:
    return Activity(id="a-1", type=ActivityType.FIGHT_HOTSPOT, target_east_m=east, target_north_m=north,
                    radius_m=10.0, complexity=1.0, min_group=Group.SMALL)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None)
@given(
    radii=st.lists(st.floats(60.0, 400.0), min_size=3, max_size=12),
    n=st.integers(1, 12),
    seed=st.integers(0, 2**31 - 1),
    braking=st.sampled_from([math.inf, 5.0]),
    steps=st.integers(5, 25),
)
def test_fence_is_never_left_by_policy_targets_refill_or_link_loss(radii, n, seed, braking, steps) -> None:
    rng = np.random.default_rng(seed)
    fence = Geofence(star_polygon(radii), braking_accel_mps2=braking)
    # Homes near the centre, inside the fence (the property is about drones that start inside).
    home = rng.uniform(-30, 30, (n, 2))
    home[~fence.contains(home)] = 0.0  # the centre is inside every star polygon
    groups = [Group(int(g)) for g in rng.integers(0, 3, n)]
    v = BatteryVehicles.make_groups(groups, home, battery=rng.uniform(20, 100, n))
    period = 5.0
    rt = AgentRuntime([f"p-{i}" for i in range(n)], groups, v, NullFireSensor(), NullEnvironmentSensor(), RandomStore(),
                      rng, RuntimeConfig(decision_period_s=period, refill_time_s=10.0, fence=fence,
                                         failsafe=FailsafeConfig(link_hold_after_s=0.0, link_rtl_after_s=20.0)))
    now, last_seen, present = 0.0, 0.0, True
    for k in range(steps):
        # Random assignments, many with targets far outside the fence.
        for i in np.flatnonzero(rng.random(n) < 0.3):
            tgt = rng.uniform(-1000, 1000, 2)
            rt.on_assignment(Assignment(**header("gs", k, now), agent_id=rt.ids[i], round_s=now,
                                        activities=[activity_at(*tgt)]))
        assert fence.contains(rt.target_en[rt.has_activity]).all()
        # Link outages of random length; an occasional empty tank (refill flights).
        if rng.random() < 0.2:
            present = not present
        last_seen = now if present else last_seen
        rt.station_present, rt.station_last_seen_s = present, last_seen
        if rng.random() < 0.2:
            v.water_l[rng.integers(0, n)] = 0.0
        # Batteries drain (some reach the reserve) and operators send commands.
        v.battery_pct -= rng.uniform(0, 5, n)
        if rng.random() < 0.3:
            rt.apply_operator_command(int(rng.integers(0, n)), str(rng.choice(["hold", "rtl", "land", "resume"])))
        rt.decide(now)
        # The drones fly the commands for one decision period in uneven substeps.
        cuts = np.sort(rng.uniform(0, period, 3))
        for dt in np.diff(np.concatenate([[0.0], cuts, [period]])):
            v.step(float(dt))
            inside = fence.contains(v.pos_en)
            assert inside.all(), f"step {k}: left the fence at {v.pos_en[~inside]}"
        now += period
    assert (np.hypot(*v.vel_en.T) <= v.max_speed_mps + 1e-9).all()


@settings(max_examples=60, deadline=None, database=None)
@given(radii=st.lists(st.floats(20.0, 300.0), min_size=3, max_size=10), seed=st.integers(0, 2**31 - 1))
def test_clip_velocity_keeps_whole_paths_inside(radii, seed) -> None:
    """Straight from the filter: random inside points, random velocities, paths sampled densely."""
    rng = np.random.default_rng(seed)
    fence = Geofence(star_polygon(radii))
    pts = rng.uniform(-300, 300, (400, 2))
    pts = pts[fence.contains(pts)]
    vel = rng.normal(0, 30, (len(pts), 2))
    out, _ = fence.clip_velocity(pts, vel, 5.0)
    for frac in np.linspace(0, 1, 21):
        assert fence.contains(pts + out * 5.0 * frac, tol_m=1e-6).all()
    assert (np.hypot(*out.T) <= np.hypot(*vel.T) + 1e-9).all()  # the fence never speeds anything up


# ---------------------------------------------------------------------------------------
# Link loss: hold, then RTL, then resume (ManualClock, real Zenoh presence)
# ---------------------------------------------------------------------------------------


def make_runtime(n: int = 1, cfg: RuntimeConfig | None = None, vehicles=None, home=(0.0, 0.0)) -> AgentRuntime:  # noqa: ANN001
    groups = [Group.MEDIUM] * n
    v = vehicles if vehicles is not None else SimulatedVehicleArray.from_groups(groups, np.tile(home, (n, 1)))
    return AgentRuntime([f"f-{i}" for i in range(n)], groups, v, NullFireSensor(), NullEnvironmentSensor(), PolicyStore(),
                        np.random.default_rng(0), cfg or RuntimeConfig())


def test_link_rule_timing_is_pure() -> None:
    cfg = FailsafeConfig(link_hold_after_s=2.0, link_rtl_after_s=30.0)
    fs = Failsafe(1, cfg)

    def at(now: float, present: bool | None, seen: float) -> tuple[FailsafeAction, FailsafeReason]:
        d = fs.evaluate(FailsafeInputs(now, np.zeros((1, 2)), np.zeros((1, 2)), np.ones(1), np.zeros(1, bool),
                                       None, present, seen))
        return FailsafeAction(int(d.actions[0])), FailsafeReason(int(d.reasons[0]))

    assert at(100.0, None, -math.inf) == (FailsafeAction.NONE, FailsafeReason.NONE)  # not tracked
    assert at(10.0, True, 10.0)[0] == FailsafeAction.NONE
    assert at(11.9, False, 10.0)[0] == FailsafeAction.NONE  # inside the grace time
    assert at(12.0, False, 10.0) == (FailsafeAction.HOLD, FailsafeReason.LINK_HOLD)
    assert at(39.9, False, 10.0)[0] == FailsafeAction.HOLD
    assert at(40.0, False, 10.0) == (FailsafeAction.RTL, FailsafeReason.LINK_RTL)
    assert at(41.0, True, 41.0)[0] == FailsafeAction.NONE  # back: resume


@pytest.mark.timeout(60)
def test_station_presence_drives_hold_rtl_resume_on_a_manual_clock() -> None:
    """Real Zenoh liveliness: the station's token goes (its session closes) and comes back."""
    clock = ManualClock(1000.0)
    rt = make_runtime(cfg=RuntimeConfig(decision_period_s=5.0, failsafe=FailsafeConfig(link_hold_after_s=0.0, link_rtl_after_s=30.0)))
    rt.vehicles.pos_en[:] = (400.0, 300.0)  # away from home: RTL has somewhere to go
    from shared.transport import free_tcp_port

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"

    def station() -> ZenohTransport:
        t = ZenohTransport(TransportConfig(connect=[ep])).open()
        t.declare_alive(keys.station_alive("gs-test"))
        return t

    with ZenohTransport(TransportConfig(listen=[ep])) as agent_t:
        link = AgentLink(agent_t, rt, PolicyStore(), clock=clock)

        def decide() -> FailsafeAction:
            link.poll()
            rt.station_present, rt.station_last_seen_s = link.station_present, link.station_last_seen_s
            rt.decide(clock.now())
            return FailsafeAction(int(rt.failsafe_actions[0]))

        assert not link.station_present and link.station_last_seen_s == -math.inf
        st_t = station()
        assert wait_until(lambda: link.station_present, 10.0, poll=link.poll)
        assert link.station_last_seen_s == 1000.0
        assert decide() == FailsafeAction.NONE
        st_t.close()  # the station vanishes
        assert wait_until(lambda: not link.station_present, 10.0, poll=link.poll)
        lost_at = link.station_last_seen_s
        assert lost_at == 1000.0
        clock.advance(5.0)
        assert decide() == FailsafeAction.HOLD
        np.testing.assert_array_equal(rt.vehicles.vel_en, [[0.0, 0.0]])
        assert rt.state_of(0) == "failsafe"
        clock.set(lost_at + 29.9)
        assert decide() == FailsafeAction.HOLD
        clock.set(lost_at + 30.0)
        assert decide() == FailsafeAction.RTL
        heading = -rt.vehicles.vel_en[0] / np.linalg.norm(rt.vehicles.vel_en[0])
        np.testing.assert_allclose(heading, np.array([400.0, 300.0]) / 500.0)  # straight home
        st_t = station()  # it comes back
        try:
            assert wait_until(lambda: link.station_present, 10.0, poll=link.poll)
            clock.advance(5.0)
            assert decide() == FailsafeAction.NONE
            assert link.station_last_seen_s == clock.now()
        finally:
            st_t.close()


# ---------------------------------------------------------------------------------------
# Battery reserve
# ---------------------------------------------------------------------------------------


@dataclass
class BatteryVehicles(SimulatedVehicleArray):
    """A point-mass array that also reports a battery: the runtime then runs the battery rule."""

    battery_pct: np.ndarray = None  # type: ignore[assignment]

    @classmethod
    def make(cls, n: int, battery: float) -> "BatteryVehicles":
        return cls.make_groups([Group.MEDIUM] * n, np.zeros((n, 2)), np.full(n, battery))

    @classmethod
    def make_groups(cls, groups: list[Group], home: np.ndarray, battery: np.ndarray) -> "BatteryVehicles":
        base = SimulatedVehicleArray.from_groups(groups, home)
        fields = {f: getattr(base, f) for f in SimulatedVehicleArray.__dataclass_fields__}
        return cls(**fields, battery_pct=np.asarray(battery, dtype=np.float64).copy())


def test_battery_reserve_grows_with_distance_home_and_latches() -> None:
    cfg = FailsafeConfig(battery_drain_pct_per_s=0.05, battery_margin_pct=10.0, battery_resume_pct=90.0)
    speed = CAPABILITIES[Group.MEDIUM].max_speed_mps  # 10 m/s
    # 2 km home at 10 m/s = 200 s x 0.05 %/s = 10 % + 10 % margin.
    assert battery_reserve_pct(cfg, np.array([0.0, 2000.0]), np.array([speed, speed])).tolist() == [10.0, 20.0]
    v = BatteryVehicles.make(3, 50.0)
    v.pos_en[:] = [[2000.0, 0.0], [2000.0, 0.0], [100.0, 0.0]]
    v.battery_pct[:] = [19.0, 21.0, 19.0]  # below, above, below-but-near-home
    rt = make_runtime(3, RuntimeConfig(failsafe=cfg), vehicles=v)
    rt.decide(0.0)
    assert rt.failsafe_actions.tolist() == [FailsafeAction.RTL, FailsafeAction.NONE, FailsafeAction.NONE]
    assert rt.failsafe.last.reasons[0] == FailsafeReason.BATTERY_RESERVE
    assert rt.vehicles.vel_en[0, 0] == pytest.approx(-speed)  # flying home at the group speed
    # Latched: closer to home the reserve falls below the battery, and still RTL ...
    v.pos_en[0] = (500.0, 0.0)
    rt.decide(5.0)
    assert rt.failsafe_actions[0] == FailsafeAction.RTL
    # ... until a fresh pack; an operator RESUME does not clear it either.
    rt.apply_operator_command(0, "resume")
    rt.decide(10.0)
    assert rt.failsafe_actions[0] == FailsafeAction.RTL
    v.battery_pct[0] = 95.0
    rt.decide(15.0)
    assert rt.failsafe_actions[0] == FailsafeAction.NONE
    # NaN (no reading yet) skips the rule for that drone only.
    v.battery_pct[1] = np.nan
    rt.decide(20.0)
    assert rt.failsafe_actions[1] == FailsafeAction.NONE


def test_vehicles_without_battery_skip_the_rule() -> None:
    rt = make_runtime(1)
    rt.vehicles.pos_en[0] = (1e5, 0.0)  # impossibly far: any battery would be short
    rt.decide(0.0)
    assert rt.failsafe_actions[0] == FailsafeAction.NONE


# ---------------------------------------------------------------------------------------
# Operator commands and the refill cycle
# ---------------------------------------------------------------------------------------


def test_operator_commands_latch_until_resume_and_outrank_the_link() -> None:
    rt = make_runtime(4)
    rt.vehicles.pos_en[:] = (300.0, 400.0)
    assert rt.apply_operator_command(0, "hold") == OperatorCommand.HOLD
    rt.apply_operator_command(1, "RTL")
    rt.apply_operator_command(2, "land")
    rt.decide(0.0)
    assert rt.failsafe_actions.tolist() == [FailsafeAction.HOLD, FailsafeAction.RTL, FailsafeAction.LAND, FailsafeAction.NONE]
    np.testing.assert_allclose(rt.vehicles.vel_en[[0, 2]], 0.0)
    np.testing.assert_allclose(rt.vehicles.vel_en[1], [-6.0, -8.0])  # home at 10 m/s
    assert not rt.vehicles.spraying.any()
    # The link is lost for long: RTL for all, but LAND stays LAND and HOLD (operator) ranks above link RTL.
    rt.station_present, rt.station_last_seen_s = False, -1000.0
    rt.decide(5.0)
    assert rt.failsafe_actions.tolist() == [FailsafeAction.HOLD, FailsafeAction.RTL, FailsafeAction.LAND, FailsafeAction.RTL]
    rt.station_present = True
    for i in range(3):
        rt.apply_operator_command(i, "resume")
    rt.decide(10.0)
    assert (rt.failsafe_actions == FailsafeAction.NONE).all()
    with pytest.raises(ValueError, match="unknown operator command"):
        rt.apply_operator_command(0, "flip")
    with pytest.raises(ValueError, match="agent index"):
        rt.apply_operator_command(9, "hold")


def test_refill_flight_home_is_the_runtimes_cycle_and_fenced() -> None:
    fence = Geofence(U_SHAPE)
    rt = make_runtime(1, RuntimeConfig(decision_period_s=5.0, refill_time_s=10.0, home_radius_m=5.0, fence=fence),
                      home=(20.0, 60.0))
    v = rt.vehicles
    v.pos_en[0] = (80.0, 60.0)  # east arm; home is in the west arm, across the notch
    v.water_l[0] = 0.0
    rt.decide(0.0)
    assert rt.refilling[0] and rt.failsafe_actions[0] == FailsafeAction.REFILL
    assert rt.state_of(0) == "refilling"
    # Straight home would cross the notch: the fence cuts the leg at the notch's east side.
    assert v.vel_en[0, 0] == pytest.approx(-20.0 / 5.0)
    v.step(5.0)
    assert fence.contains(v.pos_en).all()
    # At home: the runtime refills after refill_time_s and the agent resumes.
    v.pos_en[0] = (20.0, 60.0)
    rt.decide(5.0)
    rt.decide(15.0)
    assert not rt.refilling[0] and v.water_l[0] == v.water_capacity_l[0]
    assert rt.failsafe_actions[0] == FailsafeAction.NONE


def test_pure_command_filter_without_fence_matches_the_old_refill_flight() -> None:
    """The refill flight moved from the runtime into the failsafe filter unchanged."""
    rng = np.random.default_rng(3)
    n = 50
    pos, home = rng.uniform(-2000, 2000, (n, 2)), rng.uniform(-100, 100, (n, 2))
    speed = rng.choice([5.0, 10.0, 20.0], n)
    fs = Failsafe(n)
    refilling = rng.random(n) < 0.5
    d = fs.evaluate(FailsafeInputs(0.0, pos, home, speed, refilling))
    vel, _, _ = command(d, np.zeros((n, 2)), np.zeros(n, bool), pos, home, speed, 5.0, 30.0, None)
    home_dir = home - pos
    dist = np.linalg.norm(home_dir, axis=1, keepdims=True)
    want = home_dir / np.maximum(dist, 1e-6) * np.minimum(speed[:, None], dist / 5.0)
    going = refilling & (dist[:, 0] >= 30.0)
    np.testing.assert_allclose(vel[going], want[going])
    np.testing.assert_allclose(vel[~going], 0.0)
