"""Issue 12 item 3: stopping the agent leaves the vehicle in RTL or LAND, never hovering in
GUIDED/BRAKE with nobody flying it; the agent waits for a serial device and a router that
are not there yet instead of exiting. MAVSDK against the project's MAVLink emulator and
real Zenoh on 127.0.0.1, as in test_agent_mavsdk.py."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from edge_agent.agent import DeviceMissing, EdgeAgent
from edge_agent.config import decode_agent_config
from edge_agent.policy.store import PolicyStore
from edge_agent.startup import StartupWait, serial_device_of
from edge_agent.vehicle.mavsdk_vehicle import MavsdkVehicle
from edge_agent.vehicle.simulated import CopterMode
from shared.groups import Group
from shared.clock import ScaledClock
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port, free_udp_port
from sim.mavlink_emulator import MavlinkVehicleEmulator

ROOT = Path(__file__).resolve().parents[2]
SPEED = 4.0
needs_mavsdk = pytest.mark.skipif(importlib.util.find_spec("mavsdk") is None, reason="mavsdk (the [edge] extra) not installed")


def agent_config(url: str, on_stop: str, zport: int, **agent: object):
    return decode_agent_config({
        "agent": {"id": "stop-1", "decision_period_s": 2.0, "tick_s": 0.2, **agent},
        "vehicle": {"backend": "mavsdk", "url": url, "takeoff_alt_m": 8.0, "connect_timeout_s": 20.0,
                    "wait_for_station": False},
        "zenoh": {"connect": [f"tcp/127.0.0.1:{zport}"]},
        "home": {"east_m": 0.0, "north_m": 0.0},
        "geofence": {"polygon_en_m": [[-200.0, -200.0], [200.0, -200.0], [200.0, 200.0], [-200.0, 200.0]]},
        # no station ever: HOLD at once (zero velocity in GUIDED: the hover that used to be left behind)
        "failsafe": {"link_hold_after_s": 0.0, "link_rtl_after_s": 600.0, "on_stop": on_stop},
    }, "stop")


@needs_mavsdk
@pytest.mark.timeout(120)
@pytest.mark.parametrize("on_stop,mode", [("rtl", CopterMode.RTL), ("land", CopterMode.LAND)])
def test_stopping_a_flying_agent_leaves_the_vehicle_in_its_safe_mode(on_stop: str, mode: CopterMode) -> None:
    udp, zport = free_udp_port(), free_tcp_port()
    cfg = agent_config(f"udpin://127.0.0.1:{udp}", on_stop, zport)
    clock = ScaledClock(SPEED)
    stop = threading.Event()
    errors: list[BaseException] = []
    with MavlinkVehicleEmulator(f"udpout:127.0.0.1:{udp}", Group.MEDIUM, speed_scale=SPEED) as emulator, \
            ZenohTransport(TransportConfig(connect=[f"tcp/127.0.0.1:{zport}"])) as t:
        agent = EdgeAgent(cfg, t, clock, PolicyStore(), vehicle=MavsdkVehicle(cfg.vehicle.url, Group.MEDIUM, clock))

        def run() -> None:
            try:
                agent.run(stop)
            except BaseException as e:  # surfaced below
                errors.append(e)

        thread = threading.Thread(target=run, name="edge-agent")
        thread.start()
        deadline = time.monotonic() + 40.0
        while time.monotonic() < deadline and not errors:
            s = emulator.state
            # airborne and flown by the agent's setpoints (GUIDED): the state a stop used to leave hovering
            if s.position_enu[2] > 6.0 and s.mode == CopterMode.GUIDED and agent.single is not None \
                    and agent.single.setpoints_sent >= 2:
                break
            time.sleep(0.05)
        else:
            stop.set()
            thread.join(30.0)
            pytest.fail(f"never flew under the agent: {emulator.state} {errors}")
        stopped_at = time.monotonic()
        stop.set()
        thread.join(30.0)
        assert not thread.is_alive() and not errors, errors
        assert time.monotonic() - stopped_at < 20.0
        time.sleep(1.0)  # the agent is gone: nothing may pull the vehicle back into GUIDED/BRAKE
        s = emulator.state
        assert s.mode == mode, s
        assert not s.pump_on
        if on_stop == "land":
            assert s.velocity_enu[2] < 0.0 or s.landed  # descending where it was


@needs_mavsdk
@pytest.mark.timeout(60)
def test_a_serial_device_that_never_appears_is_retried_then_fails(tmp_path: Path) -> None:
    device = tmp_path / "ttyACM0"
    cfg = agent_config(f"serial://{device}:115200", "rtl", free_tcp_port(), startup_wait_s=2.5)
    assert serial_device_of(cfg.vehicle.url) == str(device)
    with ZenohTransport(TransportConfig(connect=[f"tcp/127.0.0.1:{free_tcp_port()}"])) as t:
        agent = EdgeAgent(cfg, t, ScaledClock(1.0), PolicyStore())
        started = time.monotonic()
        with pytest.raises(DeviceMissing, match=f"{device} does not exist"):
            agent.run(threading.Event())
        # retried (1 s, then 2 s capped by what is left) for the whole wait, not failed at once
        assert 2.5 <= time.monotonic() - started < 10.0


def test_startup_wait_returns_on_success_and_on_stop() -> None:
    calls = []

    def flaky() -> str:
        calls.append(time.monotonic())
        if len(calls) < 3:
            raise ConnectionError("not yet")
        return "up"

    w = StartupWait(10.0, first_delay_s=0.05, max_delay_s=0.1)
    assert w.retry("thing", flaky, (ConnectionError,)) == "up" and w.attempts == 3
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    w = StartupWait(30.0, stop, first_delay_s=5.0)
    started = time.monotonic()
    assert w.retry("never", lambda: (_ for _ in ()).throw(ConnectionError("down")), (ConnectionError,)) is None
    assert time.monotonic() - started < 2.0  # a stop ends the wait within about a second


def _agent(cfg: Path, env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "firefleet", "agent", "--config", str(cfg)], cwd=cfg.parent,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.timeout(120)
def test_the_agent_waits_for_a_late_router_and_gives_up_on_a_missing_one(tmp_path: Path) -> None:
    port = free_tcp_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cfg = tmp_path / "agent.toml"
    cfg.write_text(f'[agent]\nid = "late-1"\nduration_s = 1.0\nstartup_wait_s = 60.0\n[vehicle]\nbackend = "simulated"\n'
                   f'[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:{port}"]\n')
    p = _agent(cfg, env)
    try:
        time.sleep(4.0)  # the router comes up after the agent (a client session fails at once without one)
        assert p.poll() is None, p.communicate()
        with ZenohTransport(TransportConfig(mode="router", listen=[f"tcp/127.0.0.1:{port}"])):
            _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, err[-2000:]
    assert "the Zenoh router: cannot open the Zenoh session" in err and "retrying in" in err
    cfg.write_text(cfg.read_text().replace("startup_wait_s = 60.0", "startup_wait_s = 1.5"))
    r = subprocess.run([sys.executable, "-m", "firefleet", "agent", "--config", str(cfg)], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "giving up after" in r.stderr  # 1: systemd restarts it later
