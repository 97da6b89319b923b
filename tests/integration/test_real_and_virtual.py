"""Real and virtual together (issue 10 item 5), over a real Zenoh router on 127.0.0.1: a drone
flown through the MAVLink emulator joins a simulation world beside a virtual swarm host through
its vehicle bridge (`sim.vehicle_bridge`). Its water must land on the virtual host's replica at
the drone's place in the fire's frame (the world's announced geodetic origin, not the emulator's
home), and the drone's `[sensors] fire = "world"` sensor (`edge_agent.world_sensor`, over Zenoh)
must read exactly the world's fire under it.

Time: the emulator runs SPEED x faster than the wall clock and the world is paced (`realtime`)
on a clock sped up the same, so a fire second is a vehicle second, as with a real drone at 1x."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from edge_agent.world_sensor import WorldFireSensor
from firefleet.router import router_config
from shared import codec
from shared.geo import GeoOrigin, enu_to_global
from shared.groups import Group
from shared.clock import ScaledClock
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port, free_udp_port
from sim.lockstep import Drops, scenario_config
from sim.mavlink_emulator import MavlinkVehicleEmulator
from sim.scenario import ScenarioConfig, build_scenario
from sim.sensors import SimulatedFireSensor
from sim.mavlink_probe import MavlinkProbe
from sim.vehicle_bridge import EmulatorProbe, VehicleBridge
from sim.world_link import WorldLink
from sim.world_server import WorldServer, WorldServerConfig

pytestmark = pytest.mark.timeout(120)

SPEED = 4.0
STEPS = 24
SCENARIO = ScenarioConfig(seed=5, grid_cells=60, fire_units=0.2, hotspots=3)
ORIGIN = GeoOrigin(lat_deg=45.18, lon_deg=5.72, amsl_m=300.0)
"""The world's frame: deliberately not the emulator's default home (SITL's CMAC)."""


class _Thread(threading.Thread):
    def __init__(self, target, name: str) -> None:
        super().__init__(name=name, daemon=True)
        self._fn = target
        self.value: object = None
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self.value = self._fn()
        except BaseException as e:
            self.error = e

    def result(self, timeout_s: float = 90.0) -> object:
        self.join(timeout_s)
        assert not self.is_alive(), f"{self.name} did not finish in {timeout_s} s"
        if self.error is not None:
            raise self.error
        return self.value


def _pump_on(udp: int) -> None:
    """What the drone's MavsdkVehicle.spray sends (DO_SET_SERVO 9, 1900 us), as a GCS would."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp}", source_system=255)
    try:
        assert conn.wait_heartbeat(timeout=10) is not None, "no heartbeat from the emulator"
        conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_DO_SET_SERVO, 0, 9, 1900, 0, 0, 0, 0, 0)
        # Match the command: the emulator sends on all its links, so a MavlinkProbe's own
        # SET_MESSAGE_INTERVAL acks can reach this client first.
        deadline = time.monotonic() + 10.0
        ack = None
        while time.monotonic() < deadline and (ack is None or ack.command != mavutil.mavlink.MAV_CMD_DO_SET_SERVO):
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
        assert ack is not None and ack.command == mavutil.mavlink.MAV_CMD_DO_SET_SERVO and ack.result == 0
    finally:
        conn.close()


@pytest.fixture
def net():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = ZenohTransport(router_config([ep])).open()
    sessions: list[ZenohTransport] = []

    def client() -> ZenohTransport:
        t = ZenohTransport(TransportConfig(mode="client", connect=[ep])).open()
        sessions.append(t)
        return t

    yield client
    for t in reversed(sessions):
        t.close()
    router.close()


def _burning_cell_en(fire) -> np.ndarray:
    r, c = np.unravel_index(np.argmax(fire.intensity), fire.shape)
    return fire.origin_en_m + np.array([(c + 0.5) * fire.cell_m, (r + 0.5) * fire.cell_m])


@pytest.mark.parametrize("probe_kind", ["emulator", "mavlink"])
def test_an_emulated_drone_waters_the_shared_fire_and_senses_it_through_zenoh(net, probe_kind) -> None:
    """`emulator`: the bridge reads the emulator object; `mavlink`: it reads the vehicle's MAVLink
    stream on a second output (`MavlinkProbe`), as it would with SITL or hardware."""
    control = build_scenario(SCENARIO).fire
    spot = _burning_cell_en(control)
    udp, probe_udp = free_udp_port(), free_udp_port()
    clock = ScaledClock(SPEED)
    cfg = WorldServerConfig(hosts=2, iterations=1, episode_s=float(STEPS), report_period_s=6.0, join_timeout_s=30.0,
                            realtime=True, origin=ORIGIN)
    server = WorldServer(build_scenario(SCENARIO), cfg, net(), pace_clock=clock)
    stop = threading.Event()
    world_t = _Thread(lambda: server.run(stop), "world")

    def virtual_host():  # a swarm host of 2 drones that never spray: its replica is the witness
        link = WorldLink(net(), "ha", agents=2, join_timeout_s=30.0, world_timeout_s=30.0)
        ann = link.join()
        fire = build_scenario(scenario_config(ann.scenario)).fire
        for k in range(ann.steps):
            link.step(k, fire, Drops.of_vehicles(np.zeros((2, 2)), np.zeros(2)))
        return fire, link

    replicas: dict[int, np.ndarray] = {}
    home = enu_to_global(float(spot[0]), float(spot[1]), 0.0, ORIGIN)
    with MavlinkVehicleEmulator(f"udpout:127.0.0.1:{udp}", Group.MEDIUM, home=GeoOrigin(*home),
                                speed_scale=SPEED, outputs=[f"udpout:127.0.0.1:{probe_udp}"]) as emulator, \
            MavlinkProbe(f"udpin:127.0.0.1:{probe_udp}", Group.MEDIUM, first_fix_timeout_s=10.0) as mavlink_probe:
        probe = EmulatorProbe(emulator) if probe_kind == "emulator" else mavlink_probe
        water0 = emulator.state.water_l
        _pump_on(udp)
        drone_side = net()
        sensor = WorldFireSensor(drone_side, "d1", clock, max_age_s=3.0)
        bridge = VehicleBridge(net(), "d1", probe, join_timeout_s=30.0, world_timeout_s=30.0,
                               on_step=lambda k, fire: replicas.__setitem__(k, fire.intensity.copy()))
        bridge_t = _Thread(bridge.run, "bridge")
        host_t = _Thread(virtual_host, "host-a")
        world_t.start()
        host_t.start()
        bridge_t.start()
        fire_a, link_a = host_t.result()
        res = bridge_t.result()
        world = world_t.result()
        deadline = time.monotonic() + 5.0
        while (sensor.latest is None or sensor.latest.step < STEPS - 1) and time.monotonic() < deadline:
            time.sleep(0.02)
        sensed = sensor.sense(np.array([spot]))
        water_left = emulator.state.water_l

    # The drone sat at the fire's hottest cell, in the world's frame, with its pump on.
    assert world.divergences == 0 and link_a.divergences == 0 and res.divergences == 0
    assert res.steps == STEPS and world.hosts == ["d1", "ha"]
    np.testing.assert_allclose(res.positions_en_m, np.repeat(spot[None], STEPS, 0), atol=0.05)
    # Its water is what left its tank (at most one step's flow still in flight), and the world took all of it.
    assert 10.0 < res.water_l <= water0 - water_left + 1e-3
    assert world.water_l == pytest.approx(res.water_l)
    # ... and it landed under the drone on the other host's replica: cooler there than the same fire left dry.
    for _ in range(STEPS):
        control.step(cfg.fire_dt_s)
    r, c = (int(a[0]) for a in fire_a.cells_of(spot[None]))
    assert fire_a.s.water_on_cell_l[r, c] > 0
    assert fire_a.intensity[r - 1:r + 2, c - 1:c + 2].sum() < control.intensity[r - 1:r + 2, c - 1:c + 2].sum()
    # The drone's sensor, across Zenoh, reads the world's fire under it after the last step.
    truth = SimulatedFireSensor(fire_a).sense(np.array([spot]))
    assert sensor.latest.step == STEPS - 1 and sensor.drops.total == 0
    np.testing.assert_array_equal(sensed.patch, truth.patch)
    np.testing.assert_allclose(sensed.origin_en_m, truth.origin_en_m)
    assert sensed.patch.max() > 0
    np.testing.assert_array_equal(replicas[STEPS - 1], fire_a.intensity)


@pytest.mark.skipif(__import__("importlib").util.find_spec("mavsdk") is None, reason="mavsdk (the [edge] extra) not installed")
def test_a_real_drone_agent_flies_beside_a_swarm_host_over_one_fire(net, seeded_bank, station_signer) -> None:
    """The whole chain through the router: the station, a realtime world, a swarm host of 3 virtual
    drones, and `EdgeAgent` with the MAVSDK backend flying the emulator with `[sensors] fire =
    "world"` and its bridge. The station assigns the drone as it does the virtual ones, the
    drone's sensor reads the world's fire under it, and every replica stays the world's."""
    from edge_agent.agent import EdgeAgent
    from edge_agent.config import decode_agent_config
    from edge_agent.policy.store import PolicyStore
    from edge_agent.vehicle.mavsdk_vehicle import MavsdkVehicle
    from ground_station.config import StationConfig
    from ground_station.station import Station
    from shared.clock import WallClock
    from sim.swarm import SwarmConfig, SwarmHost

    sc = ScenarioConfig(seed=5, grid_cells=60, fire_units=0.2, hotspots=3, staging_ring_m=0.0)
    spot = _burning_cell_en(build_scenario(sc).fire)
    udp = free_udp_port()
    clock = ScaledClock(SPEED)
    station = Station(StationConfig(bank_dir=str(seeded_bank), map_size_m=sc.grid_cells * sc.cell_m, map_cell_m=sc.cell_m,
                                    plan_period_s=0.1, episode_timeout_s=3.0, seed=1), net(), WallClock())
    # episode_timeout_s: the drone numbers and ends its own episodes (its `episode_s`, 300 s), so the
    # station waits that long for its upload of the swarm's episode, then trains without it (docs/multi-host.md)
    stop = threading.Event()
    st_thread = threading.Thread(target=station.run, args=(stop,), name="station", daemon=True)
    wcfg = WorldServerConfig(hosts=2, iterations=1, episode_s=30.0, report_period_s=15.0, join_timeout_s=60.0,
                             realtime=True, origin=ORIGIN)
    server = WorldServer(build_scenario(sc), wcfg, net(), pace_clock=clock)
    world_t = _Thread(lambda: server.run(stop), "world")

    def swarm_host():
        t = net()
        link = WorldLink(t, "ha", agents=3, join_timeout_s=60.0, world_timeout_s=60.0)
        ann = link.join()
        cfg = SwarmConfig(agents=3, id_prefix="ha", iterations=ann.iterations, episode_s=ann.episode_s, seed=1,
                          station_public_key=station_signer.public_hex, training_timeout_s=60.0)
        h = SwarmHost(build_scenario(scenario_config(ann.scenario)), cfg, t, world=link)
        return h, h.run()

    cfg = decode_agent_config({
        "agent": {"id": "d1", "group": Group.MEDIUM.key, "decision_period_s": 5.0, "report_period_s": 5.0, "tick_s": 0.2},
        "vehicle": {"backend": "mavsdk", "url": f"udpin://127.0.0.1:{udp}", "takeoff_alt_m": 8.0, "connect_timeout_s": 20.0},
        "home": {"east_m": float(spot[0]), "north_m": float(spot[1])},
        "sensors": {"fire": "world", "fire_max_age_s": 4.0},
        "failsafe": {"link_rtl_after_s": 600.0},
        "security": {"station_public_key": station_signer.public_hex},
    }, "real-drone")
    home = enu_to_global(float(spot[0]), float(spot[1]), 0.0, ORIGIN)
    agent_errors: list[BaseException] = []
    with MavlinkVehicleEmulator(f"udpout:127.0.0.1:{udp}", Group.MEDIUM, home=GeoOrigin(*home),
                                speed_scale=SPEED) as emulator:
        agent = EdgeAgent(cfg, net(), clock, PolicyStore(), vehicle=MavsdkVehicle(cfg.vehicle.url, Group.MEDIUM, clock))
        sensor = agent.runtime.fire_sensor
        assert isinstance(sensor, WorldFireSensor)
        bridge = VehicleBridge(net(), "d1", EmulatorProbe(emulator), join_timeout_s=60.0, world_timeout_s=60.0)

        def fly() -> None:
            try:
                agent.run(stop)
            except BaseException as e:
                agent_errors.append(e)

        agent_t = threading.Thread(target=fly, name="edge-agent", daemon=True)
        bridge_t = _Thread(bridge.run, "bridge")
        host_t = _Thread(swarm_host, "host-a")
        try:
            st_thread.start()
            agent_t.start()
            world_t.start()
            bridge_t.start()
            host_t.start()
            host, swarm_res = host_t.result(110.0)
            res = bridge_t.result(30.0)
            world = world_t.result(30.0)
            last = sensor.latest
        finally:
            stop.set()
            agent_t.join(30.0)
            st_thread.join(30.0)
    assert not agent_t.is_alive() and not agent_errors, agent_errors
    assert world.hosts == ["d1", "ha"] and world.gone == [] and world.divergences == 0 and res.divergences == 0
    assert world.water_l == pytest.approx(res.water_l + swarm_res.water_used_l)
    # the station planned the real drone like the virtual ones
    assert agent.link.assignments_received > 0 and swarm_res.assignments_received > 0
    # the drone flew on the world's patches, and the last is the world's fire where the bridge saw it
    assert sensor.used > 0 and sensor.drops.total == 0
    assert last is not None and last.step == wcfg.steps - 1
    truth = SimulatedFireSensor(host.sc.fire).sense(np.array([last.pos_en_m]))
    np.testing.assert_array_equal(codec.unpack_array(last.patch, "float32"), truth.patch[0])
    np.testing.assert_array_equal(SimulatedFireSensor(host.sc.fire).sense(np.array([last.pos_en_m])).patch,
                                  SimulatedFireSensor(server.sc.fire).sense(np.array([last.pos_en_m])).patch)
    # it took off from its home at the fire's hottest cell, in the world's frame
    assert max(abs(e - spot[0]) + abs(n - spot[1]) for e, n in res.positions_en_m[:3]) < 1.0
    # the swarm's episode was trained (without the drone's upload, which its own episode clock has not sent)
    assert station.stats.episodes_trained == host.episodes == [0] and swarm_res.late_trainings == 0


def test_firefleet_sim_vehicle_world_bridges_the_emulator_and_stops_with_the_world(tmp_path) -> None:
    """`firefleet sim vehicle --world d1`: the emulator and its bridge in one process join a world,
    run its steps and print the bridge's result; with no world, one line and exit 1."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = ZenohTransport(router_config([ep])).open()
    try:
        def cli(*extra: str) -> subprocess.CompletedProcess:
            return subprocess.run([sys.executable, "-m", "firefleet", "sim", "vehicle", "--listen",
                                   f"udp:127.0.0.1:{free_udp_port()}", "--world", "d1", "--connect", ep,
                                   "--log-level", "WARNING", *extra], capture_output=True, text=True, timeout=60, env=env)

        lonely = cli("--join-timeout-s", "1")
        assert lonely.returncode == 1 and "Traceback" not in lonely.stderr, lonely.stderr[-1500:]
        assert lonely.stderr.strip().splitlines()[-1].endswith("is `firefleet sim world` running?")
        world_side = ZenohTransport(TransportConfig(mode="client", connect=[ep])).open()
        try:
            server = WorldServer(build_scenario(SCENARIO), WorldServerConfig(hosts=1, episode_s=8.0, join_timeout_s=60.0),
                                 world_side)
            world_t = _Thread(server.run, "world")
            world_t.start()
            done = cli("--join-timeout-s", "30")
            res = world_t.result(30.0)
        finally:
            world_side.close()
    finally:
        router.close()
    assert done.returncode == 0, done.stderr[-1500:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out == {"agent": "d1", "steps": 8, "water_l": 0.0, "patches": 8, "divergences": 0}
    assert res.hosts == ["d1"] and res.steps == 8 and res.divergences == 0
