"""Radio fallback: reports keep reaching the station over MAVLink when the Zenoh link is cut.

A pymavlink udpout/udpin pair on 127.0.0.1 stands in for the SiK radio pair (and for
ArduPilot's routing between the companion port and the telemetry port, which forwards the
frames unchanged).
"""

from __future__ import annotations

import socket
import struct

import numpy as np
import pytest

from edge_agent.env_sensors import CompositeEnvironmentSensor, MavlinkWindSource, ThermoHygro
from edge_agent.policy.store import PolicyStore
from edge_agent.radio import (
    CHUNK_HEADER,
    FIREFLEET_TUNNEL_PAYLOAD_TYPE,
    TUNNEL_PAYLOAD_BYTES,
    ByteBudget,
    CompactReport,
    LinkWatchdog,
    RadioConfig,
    RadioFallback,
    Reassembler,
    SendResult,
    agent_tag,
    chunk_body,
)
from edge_agent.runtime import AgentRuntime
from edge_agent.sensors import NullFireSensor
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from ground_station.radio_bridge import RadioBridge, RadioBridgeConfig
from shared import codec, keys
from shared.clock import ManualClock
from shared.errors import BadMessage
from shared.groups import Group
from shared.messages import Assignment, Detection, SensorReport, header
from shared.testing import example_activity, example_messages
from shared.transport import Inbox, TransportConfig, ZenohTransport, free_udp_port
from tests.conftest import wait_until

pytestmark = pytest.mark.timeout(60)


class Capture:
    """A ByteWriter that keeps every write (one MAVLink frame each)."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))

    @property
    def nbytes(self) -> int:
        return sum(map(len, self.frames))


class Flag:
    def __init__(self, up: bool = True) -> None:
        self.up = up

    def __call__(self) -> bool:
        return self.up


def example_report() -> SensorReport:
    return example_messages()["report"]  # type: ignore[return-value]


def decode_reports(inbox: Inbox) -> list[SensorReport]:
    out = []
    for key, payload in inbox.drain():
        out.append(codec.decode_ingress(payload, SensorReport, sender_in_key=keys.chunk(key, keys.AGENT_ID_CHUNK)))
    return out


# --- the compact format ----------------------------------------------------------------------------
def test_compact_report_round_trips_the_essentials_in_one_frame() -> None:
    rep = example_report()
    body = CompactReport.from_report(rep).encode()
    chunks = chunk_body(body, agent_tag(rep.agent_id), 7)
    assert len(chunks) == 1 and len(chunks[0]) <= TUNNEL_PAYLOAD_BYTES
    back = CompactReport.decode(body).to_report()
    assert back.radio and back.fire is None and rep.fire is not None
    assert (back.agent_id, back.sender, back.seq, back.sent_s, back.group) == (
        rep.agent_id, rep.agent_id, rep.seq, rep.sent_s, rep.group)
    assert (back.state, back.activity_id, back.activity_type, back.policy_version) == (
        rep.state, rep.activity_id, rep.activity_type, rep.policy_version)
    for f in ("east_m", "north_m", "up_m", "vel_east_mps", "vel_north_mps", "battery_pct", "water_l",
              "wind_speed_mps", "wind_from_deg", "temperature_c", "humidity_pct"):
        # f32 positions, f16 for the rest: well inside what the station's fusion resolves
        assert getattr(back, f) == pytest.approx(getattr(rep, f), rel=2e-3, abs=1e-2), f
    assert len(back.detections) == len(rep.detections)
    for b, d in zip(back.detections, rep.detections):
        assert (b.east_m, b.north_m, b.area_m2) == (d.east_m, d.north_m, d.area_m2)
        assert b.intensity == pytest.approx(d.intensity, abs=1e-3)  # f16
    # and the station's own ingress check accepts it
    assert codec.decode_ingress(codec.encode(back), SensorReport, sender_in_key=rep.agent_id) == back


def test_long_ids_and_many_detections_span_chunks_that_reassemble_in_any_order() -> None:
    rep = example_report()
    dets = [Detection(east_m=float(i), north_m=-float(i), area_m2=1e5 + i, intensity=i / 20) for i in range(15)]
    long = SensorReport(**{**{f: getattr(rep, f) for f in rep.__struct_fields__}, "agent_id": "a" * 32,
                           "sender": "a" * 32, "activity_id": "x" * 40, "detections": dets,
                           "state": "custom-state"})
    c = CompactReport.from_report(long, max_detections=15)
    assert c.activity_id is not None and c.activity_id.startswith("~")  # long ids travel hashed
    body = c.encode()
    chunks = chunk_body(body, agent_tag(long.agent_id), 65535)
    assert len(chunks) >= 3
    r = Reassembler()
    assert r.add((1, 191), chunks[2], 0.0) is None
    assert r.add((1, 191), chunks[0], 0.0) is None
    assert r.add((1, 191), chunks[0], 0.0) is None  # a duplicate changes nothing
    got = None
    for ch in chunks[1:2] + chunks[3:]:
        got = r.add((1, 191), ch, 0.1)
    assert got == body and len(r) == 0
    back = CompactReport.decode(got).to_report()
    assert back.agent_id == "a" * 32 and back.state == "custom-state"
    assert [d.intensity for d in back.detections] == pytest.approx(sorted((d.intensity for d in dets), reverse=True),
                                                                    abs=1e-3)


def test_malformed_bodies_and_chunks_raise_bad_message_only() -> None:
    body = CompactReport.from_report(example_report()).encode()
    for bad in (b"", b"\x01", body[:-1], body[:10] + b"\xff" + body[11:], bytes(len(body))):
        with pytest.raises(BadMessage):
            CompactReport.decode(bad)
    r = Reassembler()
    for bad in (b"", b"\x02" + bytes(10), CHUNK_HEADER.pack(1, 0, 0, 3, 2), CHUNK_HEADER.pack(1, 0, 0, 0, 0)):
        with pytest.raises(BadMessage):
            r.add((1, 1), bad, 0.0)


# --- the sender -----------------------------------------------------------------------------------
def test_fallback_is_silent_while_zenoh_is_up_and_uses_its_own_ids() -> None:
    from pymavlink.dialects.v20 import ardupilotmega as apm

    link, out, clock = Flag(True), Capture(), ManualClock()
    fb = RadioFallback(link, out, clock)
    assert fb.send(example_report()) is SendResult.LINK_UP and out.frames == []
    link.up = False
    assert fb.send(example_report()) is SendResult.SENT
    (frame,) = out.frames
    (m,) = apm.MAVLink(None).parse_buffer(frame)
    assert m.get_type() == "TUNNEL" and (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)
    assert (m.target_system, m.target_component, m.payload_type) == (250, 190, FIREFLEET_TUNNEL_PAYLOAD_TYPE)
    assert fb.stats.bytes_sent == len(frame) and fb.stats.frames_sent == 1


def test_bandwidth_cap_is_respected_per_agent() -> None:
    clock, out = ManualClock(), Capture()
    cfg = RadioConfig(rate_bytes_per_s=40.0, burst_bytes=300)
    fb = RadioFallback(Flag(False), out, clock, cfg)
    rep = example_report()
    results = [fb.send(rep) for _ in range(50)]  # a runaway caller at one instant
    assert out.nbytes <= cfg.burst_bytes
    assert results.count(SendResult.SENT) >= 1 and SendResult.OVER_BUDGET in results
    for _ in range(600):  # then 60 s of a report every 0.1 s
        clock.advance(0.1)
        fb.send(rep)
    assert out.nbytes <= cfg.burst_bytes + cfg.rate_bytes_per_s * 60.0
    assert out.nbytes >= 0.8 * cfg.rate_bytes_per_s * 60.0  # and the budget is actually used
    assert fb.stats.bytes_sent == out.nbytes
    # another agent behind the same radio has its own bucket
    other = SensorReport(**{**{f: getattr(rep, f) for f in rep.__struct_fields__}, "agent_id": "sw1-00002",
                            "sender": "sw1-00002"})
    assert fb.send(other) is SendResult.SENT
    # a report larger than the whole burst can never go: said so, not silently starved
    tiny = RadioFallback(Flag(False), Capture(), clock, RadioConfig(burst_bytes=50))
    assert tiny.send(rep) is SendResult.TOO_LARGE


def test_budget_and_watchdog_follow_the_injected_clock() -> None:
    clock = ManualClock()
    b = ByteBudget(10.0, 100.0, clock.now())
    assert b.try_spend(100, 0.0) and not b.try_spend(1, 0.0)
    assert b.try_spend(50, 5.0) and not b.try_spend(1, 5.0)
    w = LinkWatchdog(clock, timeout_s=45.0)
    assert w()
    clock.advance(46.0)
    assert not w()
    w.heard()
    assert w()


# --- end to end -------------------------------------------------------------------------------------
def make_agent(clock: ManualClock) -> tuple[AgentRuntime, MavlinkWindSource]:
    wind = MavlinkWindSource(clock)

    class Thermo:
        def sample(self) -> ThermoHygro:
            return ThermoHygro(33.0, 15.0)

    v = SimulatedVehicleArray.from_groups([Group.SMALL], np.array([[120.0, -40.0]]))
    rt = AgentRuntime(["d1"], [Group.SMALL], v, NullFireSensor(), CompositeEnvironmentSensor(Thermo(), wind),
                      PolicyStore(), np.random.default_rng(0))
    act = example_activity()
    rt.on_assignment(Assignment(**header("gs1", 1, 0.0), agent_id="d1", round_s=0.0, activities=[act]))
    return rt, wind


def send_reports(rt: AgentRuntime, transport: ZenohTransport, radio: RadioFallback, now_s: float) -> None:
    """The wiring AgentLink.send_reports gets: Zenoh while it is up, the radio while it is not."""
    rt.decide(now_s)  # the agent's loop senses (BME280, WIND) every decision step
    for r in rt.reports(now_s):
        if radio.active:
            radio.send(r)
        else:
            transport.put(keys.agent_report(r.agent_id), codec.encode(r), keys.QOS_REPORT)


def test_cutting_zenoh_reports_keep_arriving_over_the_radio(zenoh_pair) -> None:
    from pymavlink import mavutil

    station, agent_t = zenoh_pair
    inbox = station.inbox(keys.ALL_REPORTS)
    clock = ManualClock()
    rt, wind = make_agent(clock)
    port = free_udp_port()
    # the station's bridge: its own Zenoh session into the station's, the ground radio on udpin
    with ZenohTransport(TransportConfig(connect=list(station.config.listen))) as bridge_t:
        bridge = RadioBridge(bridge_t, RadioBridgeConfig(url=f"udpin:127.0.0.1:{port}"), clock=clock)
        air = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=191)
        try:
            wifi = Flag(True)
            radio = RadioFallback(wifi, air, clock)
            got: list[SensorReport] = []

            def over_zenoh() -> bool:
                clock.advance(15.0)
                wind.on_wind(45.0, 5.0)  # ArduPilot streams WIND at 1-2 Hz
                send_reports(rt, agent_t, radio, clock.now())
                got.extend(decode_reports(inbox))
                return bool(got)

            assert wait_until(over_zenoh, timeout_s=10.0, poll=lambda: bridge.poll_once(0.0))
            assert all(not r.radio and r.fire is not None for r in got)
            assert radio.stats.frames_sent == 0 and bridge.stats.tunnel_frames == 0

            # the WiFi goes out of range: the agent's Zenoh session is gone
            agent_t.close()
            wifi.up = False
            cut_s = clock.now()
            got.clear()
            sent_at: list[float] = []
            late: list[SensorReport] = []

            def over_radio() -> bool:
                if len(sent_at) < 4:
                    clock.advance(15.0)
                    wind.on_wind(45.0, 5.0)
                    sent_at.append(clock.now())
                    send_reports(rt, agent_t, radio, clock.now())
                bridge.poll_once(0.05)
                for r in decode_reports(inbox):
                    (got if r.radio else late).append(r)
                return len(got) >= 4

            assert wait_until(over_radio, timeout_s=15.0)
            assert all(r.sent_s <= cut_s for r in late)  # only Zenoh puts already in flight at the cut
            assert [r.sent_s for r in got] == sent_at
            assert all(r.radio and r.fire is None and r.agent_id == "d1" for r in got)
            seqs = [r.seq for r in got]
            assert seqs == sorted(seqs) and len(set(seqs)) == 4
            last = got[-1]
            assert last.activity_id == example_activity().id and last.group is Group.SMALL
            assert (last.east_m, last.north_m) == pytest.approx((120.0, -40.0))
            assert last.wind_speed_mps == pytest.approx(5.0, abs=0.01)
            assert last.wind_from_deg == pytest.approx(45.0, abs=0.1)
            assert (last.temperature_c, last.humidity_pct) == pytest.approx((33.0, 15.0), abs=0.05)
            # 4 reports in 45 s of agent clock: far under the per-agent cap
            assert radio.stats.bytes_sent <= RadioConfig().burst_bytes + RadioConfig().rate_bytes_per_s * 45.0
            assert bridge.drops.total == 0
            # the bridge announces itself back over the radio: ArduPilot forwards addressed
            # messages only to a port where it has seen the target system
            clock.advance(1.0)
            bridge.poll_once(0.0)
            # parsed with our own dialect object: recv_match would switch pymavlink's global dialect
            from pymavlink.dialects.v20 import ardupilotmega as apm

            parser, beats = apm.MAVLink(None), []

            def heartbeat_back() -> bool:
                data = air.recv()
                if data:
                    beats.extend(m for m in parser.parse_buffer(bytes(data)) or [] if m.get_type() == "HEARTBEAT")
                return bool(beats)

            assert wait_until(heartbeat_back, timeout_s=5.0)
            assert (beats[0].get_srcSystem(), beats[0].get_srcComponent(), beats[0].type) == (250, 190, 6)  # GCS
        finally:
            air.close()
            bridge.close()


def test_malformed_mavlink_is_counted_and_dropped_never_fatal(zenoh_pair) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as apm

    station, _ = zenoh_pair
    inbox = station.inbox(keys.ALL_REPORTS)
    clock = ManualClock()
    port = free_udp_port()
    with ZenohTransport(TransportConfig(connect=list(station.config.listen))) as bridge_t:
        bridge = RadioBridge(bridge_t, RadioBridgeConfig(url=f"udpin:127.0.0.1:{port}", heartbeat_period_s=0),
                             clock=clock)
        tx_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            mav = apm.MAVLink(None, srcSystem=1, srcComponent=191)

            def tunnel(payload: bytes, ptype: int = FIREFLEET_TUNNEL_PAYLOAD_TYPE, length: int | None = None) -> bytes:
                n = len(payload) if length is None else length
                return apm.MAVLink_tunnel_message(250, 190, ptype, n, payload + bytes(128 - len(payload))).pack(mav)

            body = CompactReport.from_report(example_report()).encode()
            good = tunnel(chunk_body(body, 1, 1)[0])
            bad_crc = bytearray(good)
            bad_crc[-1] ^= 0x5A
            bad_body = bytearray(chunk_body(body, 1, 2)[0])
            bad_body[20] ^= 0xFF
            two = chunk_body(body + bytes(200), 1, 3)  # a multi-chunk message whose other chunks never come
            sends = [
                b"\x00garbage that is no MAVLink at all\xff" * 3,
                bytes(bad_crc),
                tunnel(b"\x09" + bytes(20)),                           # unknown format version
                tunnel(struct.pack("<BHHBB", 1, 1, 4, 5, 2)),          # chunk 5 of 2
                tunnel(bytes(bad_body)),                               # body crc fails
                tunnel(b"", length=200),                               # payload_length past 128
                tunnel(b"someone else's tunnel", ptype=0x8001),        # not ours: ignored, not counted
                apm.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(mav),  # the vehicle's own telemetry
                tunnel(two[0]),
            ]
            for s in sends:
                tx_sock.sendto(s, ("127.0.0.1", port))
            assert wait_until(lambda: bridge.drops.total >= 6, timeout_s=5.0, poll=lambda: bridge.poll_once(0.05))
            clock.advance(11.0)  # past the reassembly timeout: the lone first chunk is given up
            tx_sock.sendto(good, ("127.0.0.1", port))  # and a good report still goes through
            got: list[SensorReport] = []

            def arrived() -> bool:
                bridge.poll_once(0.05)
                got.extend(decode_reports(inbox))
                return bool(got)

            assert wait_until(arrived, timeout_s=10.0)
            assert got[0].radio and got[0].agent_id == example_report().agent_id
            drops = bridge.drops.snapshot()
            assert drops.get("radio/bad_frame", 0) >= 1
            assert drops["radio/bad_crc"] == 1
            assert drops["radio/bad_chunk"] == 3
            assert drops["radio/bad_body"] == 1
            assert drops["radio/partial"] == 1
            assert bridge.stats.reports_published == 1
        finally:
            tx_sock.close()
            bridge.close()
