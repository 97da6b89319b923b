"""Every vehicle backend passes the same conformance mission; plus the emulator's ArduPilot rules.

* SimulatedVehicle in simulated time (every group, both clock arrangements) - milliseconds.
* MavsdkVehicle (MAVSDK 4.1) against MavlinkVehicleEmulator over UDP on 127.0.0.1 - real
  time, about 45 s.
* The emulator directly through pymavlink: the 3 s velocity timeout, DO_REPOSITION only as
  COMMAND_INT, parameters.
* Error paths name the failing call; SimulatedVehicleArray is vectorised and keeps limits.
"""

from __future__ import annotations

import asyncio
import importlib.util
import math
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from edge_agent.vehicle.base import FlightMode, Vehicle, VehicleNotConnected, VehicleRejected
from edge_agent.vehicle.conformance import ConformanceConfig, vehicle_conformance_test
from edge_agent.vehicle.mavsdk_vehicle import GeoOrigin, MavsdkVehicle, enu_to_global, global_to_enu
from edge_agent.vehicle.simulated import (
    CommandResult,
    CopterConfig,
    CopterMode,
    CopterModel,
    SimulatedVehicle,
    SimulatedVehicleArray,
)
from shared.clock import ManualClock, WallClock
from shared.transport import free_udp_port
from shared.groups import CAPABILITIES, Group
from sim.mavlink_emulator import MavlinkVehicleEmulator, build_parser, connection_for_cli

requires_mavsdk = pytest.mark.skipif(importlib.util.find_spec("mavsdk") is None, reason="mavsdk (the [edge] extra) not installed")


# ---------------------------------------------------------------------------------------
# Conformance: simulated backend
# ---------------------------------------------------------------------------------------


@pytest.mark.timeout(30)
@pytest.mark.parametrize("group", list(Group), ids=lambda g: g.key)
def test_simulated_vehicle_conformance_on_injected_manual_clock(group: Group) -> None:
    clock = ManualClock()
    vehicle = SimulatedVehicle(group, clock, east_m=100.0, north_m=-50.0)
    assert isinstance(vehicle, Vehicle)

    async def advance(dt_s: float) -> None:
        clock.advance(dt_s)

    report = asyncio.run(vehicle_conformance_test(vehicle, advance))
    assert [name for name, _ in report.steps] == [
        "connect", "arm", "takeoff", "goto", "spray", "velocity", "hold", "land", "takeoff again", "rtl"]
    assert report.total_s < 120.0  # simulated seconds
    assert vehicle.model.water_l < CAPABILITIES[group].water_capacity_l


@pytest.mark.timeout(30)
def test_simulated_vehicle_conformance_stepped_explicitly() -> None:
    vehicle = SimulatedVehicle(Group.SMALL)  # owns its clock; step() drives it

    async def advance(dt_s: float) -> None:
        vehicle.step(dt_s)

    asyncio.run(vehicle_conformance_test(vehicle, advance))
    assert vehicle.clock.now() > 20.0


def test_simulated_vehicle_is_deterministic() -> None:
    def run() -> tuple[float, ...]:
        clock = ManualClock()
        vehicle = SimulatedVehicle(Group.MEDIUM, clock)

        async def advance(dt_s: float) -> None:
            clock.advance(dt_s)

        report = asyncio.run(vehicle_conformance_test(vehicle, advance))
        s = vehicle.model.snapshot()
        return (report.total_s, s.east_m, s.north_m, s.water_l, s.battery_pct)

    assert run() == run()


# ---------------------------------------------------------------------------------------
# Conformance: MAVSDK backend against the MAVLink emulator (real time, loopback UDP)
# ---------------------------------------------------------------------------------------


@pytest.mark.timeout(120)
@requires_mavsdk
def test_mavsdk_vehicle_conformance_against_emulator() -> None:
    port = free_udp_port()
    group = Group.SMALL
    with MavlinkVehicleEmulator(f"udpout:127.0.0.1:{port}", group) as emulator:
        vehicle = MavsdkVehicle(f"udpin://127.0.0.1:{port}", group, WallClock())

        async def run() -> None:
            async with vehicle:
                report = await vehicle_conformance_test(vehicle, config=ConformanceConfig(connect_timeout_s=20.0))
                print("MAVSDK conformance steps:", [(n, round(s, 1)) for n, s in report.steps], f"total {report.total_s:.1f} s")
                # The agent's water estimate and the emulator's tank agree (both spray-rate x time).
                assert emulator.state.water_l == pytest.approx(vehicle.water_l, abs=0.3)

        started = time.monotonic()
        asyncio.run(run())
        elapsed = time.monotonic() - started

        state = emulator.state
        assert not state.armed and state.landed and not state.pump_on
        assert state.water_l < CAPABILITIES[group].water_capacity_l - 0.4
        assert emulator.servo_pwm[9] == 1100  # the pump servo was switched off with DO_SET_SERVO
        commands = {(r.command, r.via, r.result) for r in emulator.command_log}
        assert (mavlink.MAV_CMD_DO_REPOSITION, "COMMAND_INT", CommandResult.ACCEPTED) in commands
        assert (mavlink.MAV_CMD_DO_SET_SERVO, "COMMAND_LONG", CommandResult.ACCEPTED) in commands
        assert emulator.position_targets_received > 40  # the offboard stream at 20 Hz
        assert elapsed < 90.0


# ---------------------------------------------------------------------------------------
# The emulator through pymavlink: ArduPilot's rules
# ---------------------------------------------------------------------------------------


class MavlinkClient:
    """A minimal GCS on a UDP socket with an explicit pymavlink MAVLink object."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.peer: tuple[str, int] | None = None
        self.mav = mavlink.MAVLink(self, srcSystem=255, srcComponent=190)

    def write(self, buf: bytes) -> None:
        assert self.peer is not None, "no heartbeat heard yet"
        self.sock.sendto(buf, self.peer)

    def recv_match(self, kind: str, timeout_s: float = 5.0, condition=lambda m: True):  # noqa: ANN001
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            ready, _, _ = select.select([self.sock], [], [], 0.05)
            if not ready:
                continue
            data, addr = self.sock.recvfrom(65535)
            self.peer = addr
            for msg in self.mav.parse_buffer(data) or []:
                if msg.get_type() == kind and condition(msg):
                    return msg
        raise AssertionError(f"no {kind} within {timeout_s} s")

    def command_long(self, command: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(1, 1, command, 0, *p)
        return self.recv_match("COMMAND_ACK", condition=lambda m: m.command == command).result

    def command_int(self, command: int, frame: int, params: tuple[float, float, float, float], x: int, y: int, z: float) -> int:
        self.mav.command_int_send(1, 1, frame, command, 0, 0, *params, x, y, z)
        return self.recv_match("COMMAND_ACK", condition=lambda m: m.command == command).result

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def emulator_and_client(request: pytest.FixtureRequest) -> Iterator[tuple[MavlinkVehicleEmulator, MavlinkClient]]:
    speed_scale = getattr(request, "param", 1.0)
    port = free_udp_port()
    client = MavlinkClient(port)
    with MavlinkVehicleEmulator(f"udpout:127.0.0.1:{port}", Group.MEDIUM, speed_scale=speed_scale) as emulator:
        client.recv_match("HEARTBEAT")
        yield emulator, client
    client.close()


def poll_state(emulator: MavlinkVehicleEmulator, condition, timeout_s: float):  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = emulator.state
        if condition(s):
            return s
        time.sleep(0.01)
    raise AssertionError(f"emulator state never matched; last {emulator.state}")


@pytest.mark.timeout(30)
@pytest.mark.parametrize("emulator_and_client", [2.0], indirect=True)  # 2x time: the 3 s timeout in 1.5 s
def test_emulator_velocity_target_stops_3s_after_the_last_one(emulator_and_client) -> None:  # noqa: ANN001
    emulator, client = emulator_and_client
    assert client.command_long(mavlink.MAV_CMD_DO_SET_MODE, 1, CopterMode.GUIDED) == mavlink.MAV_RESULT_ACCEPTED
    assert client.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert client.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0) == mavlink.MAV_RESULT_ACCEPTED
    hover = poll_state(emulator, lambda s: s.position_enu[2] > 4.8 and abs(s.velocity_enu[2]) < 0.1, 10.0)

    sent_at = emulator.state.time_s
    # One velocity target, 4 m/s north, never refreshed (velocity-only type_mask 3527).
    client.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 3527, 0, 0, 0, 4.0, 0, 0, 0, 0, 0, 0, 0)
    moving = poll_state(emulator, lambda s: s.time_s > sent_at + 1.5, 10.0)
    assert moving.velocity_enu[1] > 3.5, "should fly the target before the timeout"
    stopped = poll_state(emulator, lambda s: s.time_s > sent_at + 3.0 and math.hypot(*s.velocity_enu[:2]) < 0.05, 10.0)
    assert stopped.mode == CopterMode.GUIDED and stopped.armed
    # Where it stopped says when the target expired, whatever the polling latency: 0.8 s
    # accelerating to 4 m/s (1.6 m), 2.2 s at 4 m/s (8.8 m), 0.8 s braking (1.6 m) = 12 m.
    # Without a timeout it would not stop at all; a 2 s or 4 s timeout gives 8 m or 16 m.
    travelled_m = stopped.position_enu[1] - hover.position_enu[1]
    assert 11.0 <= travelled_m <= 13.0
    later = poll_state(emulator, lambda s: s.time_s > stopped.time_s + 2.0, 10.0)
    assert math.dist(later.position_enu, stopped.position_enu) < 0.5


@pytest.mark.timeout(30)
def test_emulator_denies_do_reposition_as_command_long(emulator_and_client) -> None:  # noqa: ANN001
    emulator, client = emulator_and_client
    home = emulator.home_origin
    lat, lon, amsl = enu_to_global(10.0, 20.0, 10.0, home)
    x, y = int(lat * 1e7), int(lon * 1e7)
    # As COMMAND_LONG: DENIED whatever the flags (ArduCopter handles it only as COMMAND_INT).
    assert client.command_long(mavlink.MAV_CMD_DO_REPOSITION, -1, 1, 0, 0, lat, lon, amsl) == mavlink.MAV_RESULT_DENIED
    # As COMMAND_INT outside GUIDED without the change-mode flag: DENIED.
    frame = mavlink.MAV_FRAME_GLOBAL_INT
    assert client.command_int(mavlink.MAV_CMD_DO_REPOSITION, frame, (-1, 0, 0, 0), x, y, amsl) == mavlink.MAV_RESULT_DENIED
    assert emulator.state.mode == CopterMode.STABILIZE
    # With MAV_DO_REPOSITION_FLAGS_CHANGE_MODE: accepted, and the vehicle is now in GUIDED.
    assert client.command_int(mavlink.MAV_CMD_DO_REPOSITION, frame, (-1, 1, 0, 0), x, y, amsl) == mavlink.MAV_RESULT_ACCEPTED
    assert emulator.state.mode == CopterMode.GUIDED
    # Unknown commands still get an ACK.
    assert client.command_long(31000) == mavlink.MAV_RESULT_UNSUPPORTED


@pytest.mark.timeout(30)
def test_emulator_answers_params_and_ardupilot_arming_rules(emulator_and_client) -> None:  # noqa: ANN001
    emulator, client = emulator_and_client
    client.mav.param_request_read_send(1, 1, b"WPNAV_SPEED", -1)
    value = client.recv_match("PARAM_VALUE", condition=lambda m: m.param_id == "WPNAV_SPEED")
    assert value.param_value == pytest.approx(CAPABILITIES[Group.MEDIUM].max_speed_mps * 100)
    client.mav.param_request_read_send(1, 1, b"RTL_ALT", -1)
    assert client.recv_match("PARAM_VALUE", condition=lambda m: m.param_id == "RTL_ALT").param_value == 1500
    # NAV_TAKEOFF needs GUIDED and armed; arming is refused in BRAKE.
    assert client.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0) == mavlink.MAV_RESULT_FAILED
    assert client.command_long(mavlink.MAV_CMD_DO_SET_MODE, 1, CopterMode.BRAKE) == mavlink.MAV_RESULT_ACCEPTED
    assert client.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_FAILED
    # The pump follows DO_SET_RELAY too.
    assert client.command_long(mavlink.MAV_CMD_DO_SET_RELAY, 0, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert emulator.state.spraying
    assert client.command_long(mavlink.MAV_CMD_DO_SET_RELAY, 0, 0) == mavlink.MAV_RESULT_ACCEPTED
    assert not emulator.state.pump_on
    # The advertised identity is ArduPilot Copter.
    hb = client.recv_match("HEARTBEAT")
    assert (hb.autopilot, hb.type, hb.custom_mode) == (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_TYPE_QUADROTOR, CopterMode.BRAKE)


@pytest.mark.timeout(30)
def test_emulator_cli_runs_until_ctrl_c() -> None:
    port = free_udp_port()
    client = MavlinkClient(port)
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from sim.mavlink_emulator import main; sys.exit(main(sys.argv[1:]))",
         "--listen", f"udp:127.0.0.1:{port}", "--group", "small", "--log-level", "WARNING"],
        cwd=Path(__file__).resolve().parents[2],
    )
    try:
        hb = client.recv_match("HEARTBEAT", timeout_s=15.0)  # it sends to --listen: we hear it
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        client.mav.param_request_read_send(1, 1, b"WPNAV_SPEED", -1)
        assert client.recv_match("PARAM_VALUE").param_value == pytest.approx(2000.0)  # small: 20 m/s
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        client.close()


@pytest.mark.timeout(30)
@requires_mavsdk
def test_mavsdk_finds_emulator_listening_with_udpin() -> None:
    port = free_udp_port()
    with MavlinkVehicleEmulator(f"udpin:127.0.0.1:{port}", Group.MEDIUM):
        vehicle = MavsdkVehicle(f"udpout://127.0.0.1:{port}", Group.MEDIUM, WallClock())

        async def run() -> None:
            async with vehicle:
                await vehicle.connect(timeout_s=15.0)
                t = await vehicle.telemetry()
                assert t.gps_fix and not t.armed and t.mode == FlightMode.STABILIZE
                assert abs(t.east_m) < 0.1 and abs(t.north_m) < 0.1 and abs(t.up_m) < 0.1

        asyncio.run(run())


def test_emulator_cli_sends_to_the_listen_address() -> None:
    assert connection_for_cli("udp:127.0.0.1:14550") == "udpout:127.0.0.1:14550"
    assert connection_for_cli("udpin:0.0.0.0:14550") == "udpin:0.0.0.0:14550"
    with pytest.raises(ValueError):
        connection_for_cli("tcp:127.0.0.1:5760")
    assert "udpin://" in build_parser().format_help()


# ---------------------------------------------------------------------------------------
# Typed errors naming the call
# ---------------------------------------------------------------------------------------


@pytest.mark.timeout(30)
@requires_mavsdk
def test_mavsdk_connect_without_autopilot_raises_not_connected_in_time() -> None:
    vehicle = MavsdkVehicle(f"udpin://127.0.0.1:{free_udp_port()}", Group.MEDIUM, WallClock())

    async def run() -> None:
        with pytest.raises(VehicleNotConnected, match=r"connect\(udpin://127\.0\.0\.1:\d+\): no autopilot"):
            await vehicle.connect(timeout_s=2.0)

    started = time.monotonic()
    asyncio.run(run())
    assert time.monotonic() - started < 5.0


@pytest.mark.timeout(60)
@requires_mavsdk
def test_mavsdk_arm_refused_raises_rejected_naming_the_call() -> None:
    port = free_udp_port()
    with MavlinkVehicleEmulator(f"udpout:127.0.0.1:{port}", Group.LARGE, prearm_ok=False):
        vehicle = MavsdkVehicle(f"udpin://127.0.0.1:{port}", Group.LARGE, WallClock())

        async def run() -> None:
            async with vehicle:
                await vehicle.connect(timeout_s=20.0)
                with pytest.raises(VehicleRejected, match=r"^arm: "):
                    await vehicle.arm()
                t = await vehicle.telemetry()
                assert t.mode == FlightMode.GUIDED and not t.armed and t.gps_fix

        asyncio.run(run())


def test_calls_before_connect_raise_not_connected() -> None:
    async def run() -> None:
        with pytest.raises(VehicleNotConnected, match="^goto: "):
            await MavsdkVehicle("udpin://127.0.0.1:1", Group.SMALL, WallClock()).goto(1, 2, 3)
        with pytest.raises(VehicleNotConnected, match="^arm: "):
            await SimulatedVehicle(Group.SMALL).arm()

    asyncio.run(run())


def test_simulated_takeoff_refused_outside_guided_is_typed() -> None:
    clock = ManualClock()
    vehicle = SimulatedVehicle(Group.SMALL, clock, prearm_ok=False)

    async def run() -> None:
        await vehicle.connect()
        with pytest.raises(VehicleRejected, match="^arm: FAILED"):
            await vehicle.takeoff(10.0)

    asyncio.run(run())


def test_copter_model_velocity_target_times_out_after_3s() -> None:
    m = CopterModel(CopterConfig.from_group(Group.MEDIUM))
    assert m.set_mode(CopterMode.GUIDED) == m.arm() == m.takeoff(5.0) == CommandResult.ACCEPTED
    for _ in range(200):
        m.step(0.05)
    m.set_velocity_target(0.0, 4.0, 0.0)
    for _ in range(58):  # 2.9 s
        m.step(0.05)
    assert m.vel_n == pytest.approx(4.0)
    for _ in range(40):  # +2 s: timed out and braked
        m.step(0.05)
    assert math.hypot(m.vel_e, m.vel_n) < 0.05


# ---------------------------------------------------------------------------------------
# Geodesy used by the MAVSDK backend and the emulator
# ---------------------------------------------------------------------------------------


def test_enu_global_projection() -> None:
    origin = GeoOrigin(-35.363261, 149.165230, 584.0)
    lat, lon, amsl = enu_to_global(0.0, 1000.0, 10.0, origin)
    assert lat - origin.lat_deg == pytest.approx(0.0089832, rel=1e-4)  # 1 km north
    assert lon == pytest.approx(origin.lon_deg) and amsl == 594.0
    lat, lon, _ = enu_to_global(1000.0, 0.0, 0.0, origin)
    assert (lon - origin.lon_deg) == pytest.approx(0.0089832 / math.cos(math.radians(origin.lat_deg)), rel=1e-4)
    for e, n, u in [(123.4, -567.8, 9.0), (-2000.0, 1500.0, 0.0)]:
        assert global_to_enu(*enu_to_global(e, n, u, origin), origin) == pytest.approx((e, n, u), abs=1e-6)


# ---------------------------------------------------------------------------------------
# SimulatedVehicleArray
# ---------------------------------------------------------------------------------------


def test_vehicle_array_respects_max_speed_and_water() -> None:
    groups = [Group.SMALL, Group.MEDIUM, Group.LARGE, Group.SMALL]
    arr = SimulatedVehicleArray.from_groups(groups, np.zeros((4, 2)))
    arr.command_velocity(np.array([[100.0, 0.0], [0.0, 3.0], [30.0, 40.0], [0.0, 0.0]]))
    np.testing.assert_allclose(arr.speed_mps, [20.0, 3.0, 5.0, 0.0])
    arr.command_spray(np.array([True, True, False, True]))
    total = np.zeros(4)
    for _ in range(100):  # 10 s: the small tanks (10 L at 1 L/s) just run dry
        total += arr.step(0.1)
    np.testing.assert_allclose(total, [10.0, 25.0, 0.0, 10.0])
    for _ in range(200):  # 20 s more: the medium tank (50 L at 2.5 L/s) runs dry, nothing goes negative
        total += arr.step(0.1)
    np.testing.assert_allclose(arr.pos_en[2], [3.0 * 30, 4.0 * 30])
    np.testing.assert_allclose(total, [10.0, 50.0, 0.0, 10.0])
    assert (arr.water_l >= 0).all()
    arr.refill(np.array([True, False, False, False]))
    np.testing.assert_allclose(arr.water_l, [10.0, 0.0, 100.0, 0.0], atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(
    n=st.integers(1, 64),
    seed=st.integers(0, 2**31 - 1),
    dt=st.floats(0.01, 5.0),
)
def test_vehicle_array_step_properties(n: int, seed: int, dt: float) -> None:
    rng = np.random.default_rng(seed)
    groups = [Group(int(g)) for g in rng.integers(0, 3, n)]
    arr = SimulatedVehicleArray.from_groups(groups, rng.normal(0, 100, (n, 2)))
    arr.water_l = rng.uniform(0, arr.water_capacity_l)
    arr.command_velocity(rng.normal(0, 30, (n, 2)))
    on = rng.random(n) < 0.5
    arr.command_spray(on)
    before_pos, before_water = arr.pos_en.copy(), arr.water_l.copy()
    sprayed = arr.step(dt)
    assert (arr.speed_mps <= arr.max_speed_mps + 1e-9).all()
    np.testing.assert_allclose(arr.pos_en, before_pos + arr.vel_en * dt)
    np.testing.assert_allclose(sprayed, np.where(on, np.minimum(before_water, arr.spray_rate_lps * dt), 0.0))
    np.testing.assert_allclose(arr.water_l, before_water - sprayed)
    assert (arr.water_l >= 0).all()


def test_vehicle_array_step_is_vectorised() -> None:
    n = 200_000
    arr = SimulatedVehicleArray.from_group_at(Group.MEDIUM, n)
    arr.command_velocity(np.full((n, 2), 3.0))
    arr.command_spray(np.ones(n, dtype=bool))
    arr.step(0.1)  # warm up
    started = time.perf_counter()
    for _ in range(5):
        sprayed = arr.step(0.1)
    per_step_s = (time.perf_counter() - started) / 5
    assert sprayed.shape == (n,)
    # A per-agent Python loop over 200k drones costs well over 100 ms; numpy takes a few ms.
    assert per_step_s < 0.05, f"step took {per_step_s * 1e3:.1f} ms for {n} drones"
