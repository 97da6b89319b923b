"""Operator commands reach the agent over Zenoh; reports fall back to the radio when the
link is down; a detector's hotspots ride in the report."""

from __future__ import annotations

import numpy as np
import pytest

from edge_agent.link import AgentLink
from edge_agent.policy.store import PolicyStore
from edge_agent.radio import RadioConfig, RadioFallback
from edge_agent.runtime import AgentRuntime
from edge_agent.sensors import NullEnvironmentSensor, NullFireSensor
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from shared import codec, keys
from shared.clock import ManualClock
from shared.groups import Group
from shared.messages import AgentCommand, CommandKind, Detection, header
from shared.radio_codec import CompactReport, Reassembler
from tests.conftest import wait_until


def _runtime(fire=None) -> AgentRuntime:
    v = SimulatedVehicleArray.from_groups([Group.MEDIUM], np.zeros((1, 2)))
    return AgentRuntime(["cmd-00001"], [Group.MEDIUM], v, fire or NullFireSensor(), NullEnvironmentSensor(),
                        PolicyStore(), np.random.default_rng(0))


@pytest.mark.timeout(60)
def test_operator_command_over_zenoh_reaches_the_runtime(zenoh_pair, station_signer, trust) -> None:
    station, agent = zenoh_pair
    rt = _runtime()
    link = AgentLink(agent, rt, PolicyStore(trust=trust), clock=ManualClock())
    cmd = station_signer.sign(AgentCommand(**header("gs1", 1, 0.0), agent_id="cmd-00001", command=CommandKind.HOLD,
                                           reason="test"))
    assert wait_until(lambda: (station.put(keys.agent_command("cmd-00001"), codec.encode(cmd), keys.QOS_COMMAND),
                               link.poll(), link.commands_received > 0)[-1], 10.0)
    rt.decide(0.0)
    assert rt.state_of(0) == "failsafe"
    # a command naming another agent on this agent's key, and garbage, are dropped and counted
    other = station_signer.sign(AgentCommand(**header("gs1", 2, 0.0), agent_id="cmd-00002", command=CommandKind.RTL))
    station.put(keys.agent_command("cmd-00001"), codec.encode(other), keys.QOS_COMMAND)
    station.put(keys.agent_command("cmd-00001"), b"\x00garbage", keys.QOS_COMMAND)
    assert wait_until(lambda: link.drops.snapshot().get("command/sender_mismatch") == 1
                      and link.drops.snapshot().get("command/undecodable") == 1, 10.0, poll=link.poll)
    d = link.drops.snapshot()
    # the wait above re-sent the same signed command until one got through: the others are replays
    assert set(d) <= {"command/sender_mismatch", "command/undecodable", "command/replayed"}, d
    assert link.commands_received == 1


class _Buffer:
    def __init__(self) -> None:
        self.data = bytearray()

    def write(self, b: bytes) -> int:
        self.data += b
        return len(b)


@pytest.mark.timeout(60)
def test_reports_go_over_the_radio_while_the_link_is_down(zenoh_pair) -> None:
    station, agent = zenoh_pair
    rt = _runtime()
    clock = ManualClock()
    up = {"link": True}
    buf = _Buffer()
    radio = RadioFallback(lambda: up["link"], buf, clock, RadioConfig())
    link = AgentLink(agent, rt, PolicyStore(), clock=clock, radio=radio)
    inbox = station.inbox(keys.ALL_REPORTS)
    assert wait_until(lambda: (link.send_reports(clock.now()), inbox.get(0.2))[-1] is not None, 10.0)
    assert not buf.data
    up["link"] = False
    inbox.drain()
    clock.advance(15.0)
    link.send_reports(clock.now())
    assert inbox.get(0.5) is None  # nothing on Zenoh
    from pymavlink.dialects.v20 import ardupilotmega as mav

    parser = mav.MAVLink(None)
    frames = [m for m in (parser.parse_buffer(bytes(buf.data)) or []) if m.get_type() == "TUNNEL"]
    assert frames
    rs = Reassembler()
    bodies = [b for f in frames if (b := rs.add((f.get_srcSystem(), f.get_srcComponent()), bytes(f.payload[: f.payload_length]), 0.0)) is not None]
    report = CompactReport.decode(bodies[0]).to_report()
    assert report.agent_id == "cmd-00001" and report.radio


def test_detector_hotspots_ride_in_the_report() -> None:
    class DetectingSensor(NullFireSensor):
        last_detections = [Detection(east_m=10.0, north_m=20.0, area_m2=900.0, intensity=0.7)]

    rt = _runtime(DetectingSensor())
    (rep,) = rt.reports(0.0)
    assert rep.detections == DetectingSensor.last_detections


@pytest.mark.timeout(120)
def test_agent_started_before_the_station_gets_its_policies(seeded_bank, trust) -> None:
    """Announcements made while the agent could not hear them are caught up when a station appears."""
    import threading

    from ground_station.config import StationConfig
    from ground_station.station import Station
    from shared.transport import ZenohTransport, loopback_pair_configs

    st_cfg, ag_cfg = loopback_pair_configs()
    # the agent listens and the station connects later, as a drone powered up before the station would
    ag_cfg, st_cfg = type(st_cfg)(listen=st_cfg.listen), type(ag_cfg)(connect=ag_cfg.connect)
    with ZenohTransport(ag_cfg) as ag_t:
        rt = _runtime()
        link = AgentLink(ag_t, rt, PolicyStore(trust=trust), clock=ManualClock())
        link.poll()
        assert link.store.versions() == {}
        with ZenohTransport(st_cfg) as st_t:
            station = Station(StationConfig(bank_dir=str(seeded_bank)), st_t, ManualClock())
            stop = threading.Event()
            th = threading.Thread(target=station.run, args=(stop,), daemon=True)
            th.start()
            try:
                assert wait_until(lambda: len(link.store.versions()) == 6, 20.0, poll=link.poll)
            finally:
                stop.set()
                th.join(timeout=10)
