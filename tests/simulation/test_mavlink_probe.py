"""`MavlinkProbe` against the MAVLink emulator on 127.0.0.1: the probe is a second client on the
emulator's extra output (as on SITL's `--out`) while a GCS-like client on the first link turns
the pump on and arms/disarms; the probe's position must be the emulator's, its tank estimate
must follow the emulator's tank, and a disarm on the ground refills it."""

from __future__ import annotations

import time

import pytest

from shared.geo import enu_to_global
from shared.groups import CAPABILITIES, Group
from shared.transport import free_udp_port
from sim.mavlink_emulator import MavlinkVehicleEmulator
from sim.mavlink_probe import MavlinkProbe, ProbeTimeout

pytestmark = pytest.mark.timeout(60)

SPEED = 4.0


def _gcs(port: int):
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    assert conn.wait_heartbeat(timeout=10) is not None, "no heartbeat from the emulator"
    return conn


def _command(conn, command: int, *params: float) -> None:
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(1, 1, command, 0, *p)
    # The emulator sends every message on all its links, so the probe's own SET_MESSAGE_INTERVAL
    # acks reach this client too (a MAVSDK client also matches acks by command).
    deadline = time.monotonic() + 10.0
    ack = None
    while time.monotonic() < deadline and (ack is None or ack.command != command):
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
    assert ack is not None and ack.command == command and ack.result == 0, ack


def _wait(cond, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return False


def test_the_probe_follows_the_vehicles_position_and_tank_over_its_second_output() -> None:
    from pymavlink import mavutil

    gcs_port, probe_port = free_udp_port(), free_udp_port()
    cap = CAPABILITIES[Group.MEDIUM]
    with MavlinkVehicleEmulator(f"udpout:127.0.0.1:{gcs_port}", Group.MEDIUM, speed_scale=SPEED,
                                outputs=[f"udpout:127.0.0.1:{probe_port}"]) as emu, \
            MavlinkProbe(f"udpin:127.0.0.1:{probe_port}", Group.MEDIUM, first_fix_timeout_s=10.0) as probe:
        gcs = _gcs(gcs_port)
        try:
            first = probe.sample()
            lat, lon, amsl = enu_to_global(*emu.state.position_enu, emu.home_origin)
            assert first.lat_deg == pytest.approx(lat, abs=2e-7) and first.lon_deg == pytest.approx(lon, abs=2e-7)
            assert first.amsl_m == pytest.approx(amsl, abs=0.01)
            assert first.water_l == cap.water_capacity_l
            assert _wait(lambda: probe.counters.servo_samples >= 3)

            w0 = emu.state.water_l
            _command(gcs, mavutil.mavlink.MAV_CMD_DO_SET_SERVO, 9, 1900)
            assert _wait(lambda: emu.state.water_l < w0 - 0.3 * cap.water_capacity_l)
            _command(gcs, mavutil.mavlink.MAV_CMD_DO_SET_SERVO, 9, 1100)
            time.sleep(0.5)  # servo samples carrying the pump-off arrive
            used_emu = w0 - emu.state.water_l
            used_probe = cap.water_capacity_l - probe.sample().water_l
            # One stream period (0.1 s wall = 0.4 s of vehicle time) of flow either side, no more.
            assert used_probe == pytest.approx(used_emu, abs=2 * 0.1 * SPEED * cap.spray_rate_lps)
            time.sleep(0.5)
            assert cap.water_capacity_l - probe.sample().water_l == pytest.approx(used_probe), "pump off: no more flow"

            # Armed on the ground, then disarmed: a refill at the base (the emulator's tank stays as it is).
            _command(gcs, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert _wait(lambda: emu.state.armed)
            _command(gcs, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            assert _wait(lambda: probe.counters.refills == 1)
            assert probe.sample().water_l == cap.water_capacity_l
            assert probe.counters.time_jumps == 0
        finally:
            gcs.close()


def test_a_probe_that_hears_nothing_times_out_with_the_reason() -> None:
    with MavlinkProbe(f"udpin:127.0.0.1:{free_udp_port()}", Group.SMALL, first_fix_timeout_s=0.3) as probe:
        with pytest.raises(ProbeTimeout, match="no GLOBAL_POSITION_INT"):
            probe.sample()


def test_an_extra_output_must_send_first() -> None:
    with pytest.raises(ValueError, match="udpout"):
        MavlinkVehicleEmulator("udpout:127.0.0.1:14550", outputs=["udpin:127.0.0.1:14551"])


def test_firefleet_sim_bridge_errors_are_one_line() -> None:
    import subprocess
    import sys

    def cli(*a: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "firefleet.cli", "sim", "bridge", *a], capture_output=True,
                              text=True, timeout=60)

    r = cli("--mavlink", "udpin:127.0.0.1:1", "--world", "d1")
    assert r.returncode == 2 and "--group" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    # No router: the bridge says so in one line (exit 1 or 2), without a traceback.
    r = cli("--mavlink", f"udpin:127.0.0.1:{free_udp_port()}", "--world", "d1", "--group", "medium",
            "--connect", "tcp/127.0.0.1:1", "--join-timeout-s", "2", "--log-level", "ERROR")
    assert r.returncode in (1, 2) and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("firefleet sim bridge: ")
