"""End to end on loopback: `EdgeAgent` with the mavsdk backend flies `MavsdkVehicle` against
the MAVLink emulator (ArduCopter stand-in) while a Zenoh station stand-in declares its
liveliness and publishes an assignment whose target lies outside the geofence.

The agent connects, waits for the station, arms, takes off, then flies the policy's velocity
commands through `SingleVehicleArray`; the vehicle must close on the (projected) target and
never leave the fence. Time: the emulator runs `SPEED`x faster than the wall clock and so
does the agent's injected clock, so every duration (decision period, fence horizon, ArduPilot's
3 s setpoint timeout) means the same in both.
"""

from __future__ import annotations

import importlib.util
import math
import threading
import time

import numpy as np
import pytest

from edge_agent.agent import EdgeAgent
from edge_agent.config import decode_agent_config
from edge_agent.failsafe import FailsafeAction, Geofence
from edge_agent.policy.store import PolicyStore
from edge_agent.vehicle.mavsdk_vehicle import MavsdkVehicle
from edge_agent.vehicle.single import SingleVehicleArray
from shared import codec, keys
from shared.action import MOTION_DIRS_EN, N_ACTIONS, N_MOTIONS
from shared.activities import Activity, ActivityType
from shared.groups import Group
from shared.messages import Assignment, PolicyManifest, header
from shared.observation import LAYOUT, OBS_DIM
from shared.clock import ScaledClock
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port, free_udp_port
from sim.mavlink_emulator import MavlinkVehicleEmulator

pytestmark = pytest.mark.skipif(importlib.util.find_spec("mavsdk") is None, reason="mavsdk (the [edge] extra) not installed")

SPEED = 4.0
FENCE = [(-40.0, -40.0), (90.0, -40.0), (90.0, 60.0), (-40.0, 60.0)]
TARGET = (300.0, 200.0)  # outside: projected to the corner (90, 60)


def go_to_target_onnx() -> bytes:
    """A linear ONNX policy (onnx helper API, no torch): logits favour the motion closest to
    the target direction, never spray, so the flight is deterministic enough to check."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    w = np.zeros((OBS_DIM, N_ACTIONS), np.float32)
    td = LAYOUT.slices["target_dir"]
    w[td.start, 1:N_MOTIONS] = 40.0 * MOTION_DIRS_EN[1:, 0]
    w[td.start + 1, 1:N_MOTIONS] = 40.0 * MOTION_DIRS_EN[1:, 1]
    b = np.zeros(N_ACTIONS, np.float32)
    b[N_MOTIONS:] = -100.0  # spray actions: never
    graph = helper.make_graph(
        [helper.make_node("Gemm", ["obs", "W", "B"], ["logits"])], "go_to_target",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["n", OBS_DIM])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["n", N_ACTIONS])],
        [numpy_helper.from_array(w, "W"), numpy_helper.from_array(b, "B")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def install_policy(store: PolicyStore, group: Group) -> None:
    import hashlib

    blob = go_to_target_onnx()
    store.install(PolicyManifest(group=group, activity_type=ActivityType.FIGHT_HOTSPOT, version=1, parent_version=0,
                                 algorithm="scripted", sha256=hashlib.sha256(blob).hexdigest(), size_bytes=len(blob),
                                 obs_layout_version=1, action_layout_version=1, obs_dim=OBS_DIM, n_actions=N_ACTIONS,
                                 input_name="obs", output_name="logits", created_s=0.0), blob, persist=False)


@pytest.mark.timeout(90)
def test_edge_agent_flies_mavsdk_vehicle_to_an_assignment_inside_the_fence(station_signer) -> None:
    group = Group.MEDIUM
    udp, zport = free_udp_port(), free_tcp_port()
    cfg = decode_agent_config({
        "agent": {"id": "e2e-1", "group": group.key, "decision_period_s": 2.0, "report_period_s": 4.0, "tick_s": 0.2},
        "vehicle": {"backend": "mavsdk", "url": f"udpin://127.0.0.1:{udp}", "takeoff_alt_m": 8.0, "connect_timeout_s": 20.0},
        "zenoh": {"connect": [f"tcp/127.0.0.1:{zport}"]},
        "geofence": {"polygon_en_m": [list(p) for p in FENCE], "braking_accel_mps2": 2.5},
        "failsafe": {"link_rtl_after_s": 600.0},
        "security": {"station_public_key": station_signer.public_hex},
    }, "e2e")
    fence = Geofence(FENCE)
    goal = fence.project_inside(np.array([TARGET]))[0]
    clock = ScaledClock(SPEED)
    store = PolicyStore()
    install_policy(store, group)
    stop = threading.Event()
    errors: list[BaseException] = []
    track: list[tuple[float, float, float]] = []

    with MavlinkVehicleEmulator(f"udpout:127.0.0.1:{udp}", group, speed_scale=SPEED) as emulator, \
            ZenohTransport(TransportConfig(listen=[f"tcp/127.0.0.1:{zport}"])) as station, \
            ZenohTransport(TransportConfig(connect=[f"tcp/127.0.0.1:{zport}"])) as agent_t:
        agent = EdgeAgent(cfg, agent_t, clock, store, vehicle=MavsdkVehicle(cfg.vehicle.url, group, clock))
        assert isinstance(agent.vehicles, SingleVehicleArray)
        reports = station.inbox(keys.agent_report("e2e-1"))

        def run() -> None:
            try:
                agent.run(stop)
            except BaseException as e:  # surfaced in the test thread below
                errors.append(e)

        thread = threading.Thread(target=run, name="edge-agent")
        started = time.monotonic()
        thread.start()
        # The agent waits on the ground for the station: none yet, so nothing may take off.
        time.sleep(1.0)
        assert emulator.state.landed and not errors
        station.declare_alive(keys.station_alive("gs-e2e"))
        assignment = station_signer.sign(Assignment(**header("gs-e2e", 1, 0.0), agent_id="e2e-1", round_s=0.0, activities=[
            Activity(id="h-1", type=ActivityType.FIGHT_HOTSPOT, target_east_m=TARGET[0], target_north_m=TARGET[1],
                     radius_m=10.0, complexity=1.0, min_group=group)]))
        deadline = started + 45.0
        closest = math.inf
        next_put = 0.0
        try:
            while time.monotonic() < deadline and not errors:
                if time.monotonic() >= next_put:  # like the station: the assignment of every round
                    station.put(keys.agent_assignment("e2e-1"), codec.encode(assignment), keys.QOS_ASSIGNMENT)
                    next_put = time.monotonic() + 1.0
                s = emulator.state
                track.append(s.position_enu)
                closest = min(closest, math.dist(s.position_enu[:2], goal))
                if closest < 20.0:
                    break
                time.sleep(0.02)
        finally:
            stop.set()
            thread.join(30.0)
        elapsed = time.monotonic() - started
        assert not thread.is_alive() and not errors, errors
        state = emulator.state

    pos = np.array(track)
    airborne = pos[pos[:, 2] > 1.0]
    assert len(airborne) > 20, "never took off"
    assert airborne[:, 2].max() == pytest.approx(8.0, abs=1.5)
    # Toward the target: from the home 108 m away to within 20 m of the projected corner.
    assert closest < 20.0, f"closest {closest:.1f} m to {goal}"
    # Never outside the fence (1 m for telemetry lag against the command cadence).
    _, out_by, _ = fence.nearest_boundary(pos[:, :2])
    outside = ~fence.contains(pos[:, :2])
    assert not outside.any() or out_by[outside].max() < 1.0, f"left the fence by {out_by[outside].max():.2f} m"
    assert reports.drain(), "the agent never reported"
    assert agent.runtime.failsafe_actions[0] == FailsafeAction.NONE
    assert agent.single is not None and agent.single.setpoints_sent >= 3 and agent.single.errors == 0
    assert not state.pump_on
    assert elapsed < 60.0
