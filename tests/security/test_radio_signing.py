"""MAVLink 2 signing on the telemetry-radio fallback: the agent signs its TUNNEL frames, the
station's bridge refuses unsigned, wrongly signed and replayed ones and counts them."""

from __future__ import annotations

import importlib.util
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from edge_agent.config import ConfigError, decode_agent_config
from edge_agent.radio import RadioConfig, RadioFallback
from ground_station.radio_bridge import RadioBridge, RadioBridgeConfig
from shared import codec, keys
from shared.clock import ManualClock
from shared.messages import SensorReport
from shared.radio_codec import BAD_SIGNATURE, UNSIGNED, parse_signing_key, signing_timestamp
from shared.testing import example_messages
from shared.transport import TransportConfig, ZenohTransport
from tests.conftest import wait_until

pytestmark = pytest.mark.timeout(60)
KEY = bytes(range(32))
OTHER = bytes(range(1, 33))
NOW = 1_800_000_000.0  # a fixed wall time (2027) for signing timestamps


class Capture:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))

    def recv(self, n: int | None = None) -> bytes:
        return b""


class Published:
    """Stands in for the bridge's Zenoh transport: keeps what it would publish."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: bytes, qos: Any) -> None:
        self.puts.append((key, payload))


def report(agent_id: str = "sw1-00001") -> SensorReport:
    import msgspec

    r = example_messages()["report"]
    return msgspec.structs.replace(r, agent_id=agent_id, sender=agent_id)  # type: ignore[arg-type]


def frames_of(key: bytes | None, agent_id: str = "sw1-00001", wall: float = NOW, link_id: int = 1) -> list[bytes]:
    out = Capture()
    radio = RadioFallback(lambda: False, out, ManualClock(),
                          RadioConfig(signing_key=key, signing_link_id=link_id, wall_time=lambda: wall))
    radio.send(report(agent_id))
    assert out.frames
    return out.frames


def bridge(key: bytes | None = KEY) -> tuple[RadioBridge, Published]:
    pub = Published()
    b = RadioBridge(pub, RadioBridgeConfig(heartbeat_period_s=0, signing_key=key, wall_time=lambda: NOW),  # type: ignore[arg-type]
                    clock=ManualClock(), link=Capture())
    return b, pub


def test_signed_frames_carry_the_signature_and_pass() -> None:
    frames = frames_of(KEY)
    assert all(f[0] == 0xFD and f[2] & 0x01 for f in frames)  # MAVLink 2, incompat flag SIGNED
    b, pub = bridge()
    assert sum(b.feed(f) for f in frames) == 1
    (key, payload), = pub.puts
    assert key == keys.agent_report("sw1-00001") and codec.decode(payload).radio
    assert b.drops.snapshot() == {}


@pytest.mark.parametrize("sender_key,reason", [(None, UNSIGNED), (OTHER, BAD_SIGNATURE)])
def test_unsigned_and_wrongly_signed_frames_are_refused_and_counted(sender_key: bytes | None, reason: str) -> None:
    b, pub = bridge()
    frames = frames_of(sender_key)
    assert sum(b.feed(f) for f in frames) == 0 and pub.puts == []
    assert b.drops.snapshot() == {f"radio/{reason}": len(frames)}
    assert sum(b.feed(f) for f in frames_of(KEY, agent_id="sw1-00002")) == 1  # the same bridge still takes good ones


def test_replayed_and_stale_frames_are_refused() -> None:
    b, pub = bridge()
    frames = frames_of(KEY)
    assert sum(b.feed(f) for f in frames) == 1
    assert sum(b.feed(f) for f in frames) == 0  # the same bytes again: timestamp not newer
    stale = frames_of(KEY, agent_id="sw1-00003", wall=NOW - 120, link_id=7)  # a new stream 2 min behind
    assert sum(b.feed(f) for f in stale) == 0
    assert len(pub.puts) == 1
    assert b.drops.snapshot() == {f"radio/{BAD_SIGNATURE}": len(frames) + len(stale)}


def test_other_traffic_on_the_radio_is_not_counted_as_an_attack() -> None:
    """The vehicle's own telemetry shares the link unsigned; only TUNNEL frames must be signed."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    hb = apm.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(apm.MAVLink(None, srcSystem=1, srcComponent=1))
    b, _ = bridge()
    assert b.feed(hb) == 0 and b.drops.snapshot() == {} and b.stats.frames_in == 1


def test_bridge_without_a_key_keeps_taking_unsigned_frames_and_signs_heartbeats_with_one() -> None:
    b, pub = bridge(key=None)
    assert sum(b.feed(f) for f in frames_of(None)) == 1
    link = Capture()
    sb = RadioBridge(Published(), RadioBridgeConfig(signing_key=KEY, wall_time=lambda: NOW), clock=ManualClock(),  # type: ignore[arg-type]
                     link=link)
    sb.poll_once(0.0)
    assert link.frames and link.frames[0][2] & 0x01
    ts = int.from_bytes(link.frames[0][-12:-6], "little")
    assert abs(ts - signing_timestamp(NOW)) <= 10


def test_signed_radio_over_udp_into_zenoh(zenoh_pair) -> None:
    """End to end on 127.0.0.1: a signed agent link reaches the station; an unsigned sender on
    the same radio port is refused and counted."""
    from pymavlink import mavutil

    station, _ = zenoh_pair
    inbox = station.inbox(keys.ALL_REPORTS)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with ZenohTransport(TransportConfig(connect=list(station.config.listen))) as bridge_t:
        b = RadioBridge(bridge_t, RadioBridgeConfig(url=f"udpin:127.0.0.1:{port}", heartbeat_period_s=0, signing_key=KEY),
                        clock=ManualClock())
        air = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=191)
        rogue = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=191)
        try:
            RadioFallback(lambda: False, rogue, ManualClock()).send(report("sw1-00009"))
            RadioFallback(lambda: False, air, ManualClock(), RadioConfig(signing_key=KEY)).send(report("sw1-00001"))
            got: list[str] = []
            assert wait_until(lambda: "sw1-00001" in got, timeout_s=10.0,
                              poll=lambda: (b.poll_once(0.05), got.extend(codec.decode(p).agent_id for _, p in inbox.drain())))
            b.poll_once(0.1)
            got.extend(codec.decode(p).agent_id for _, p in inbox.drain())
            assert got == ["sw1-00001"]
            assert b.drops.snapshot().get(f"radio/{UNSIGNED}", 0) >= 1
        finally:
            air.close()
            rogue.close()
            b.close()


def test_agent_config_radio_signing_key(tmp_path: Path) -> None:
    hexkey = KEY.hex()
    assert decode_agent_config({"radio": {"signing_key": hexkey}}).radio.signing_secret() == KEY
    f = tmp_path / "radio.key"
    f.write_text(hexkey + "\n")
    assert decode_agent_config({"radio": {"signing_key_file": str(f)}}).radio.signing_secret() == KEY
    assert decode_agent_config({}).radio.signing_secret() is None
    for bad in ({"signing_key": "abc"}, {"signing_key": hexkey, "signing_key_file": str(f)}, {"signing_link_id": 256}):
        with pytest.raises(ConfigError):
            decode_agent_config({"radio": bad})
    with pytest.raises(ConfigError, match="signing_key_file"):
        decode_agent_config({"radio": {"signing_key_file": str(tmp_path / "missing")}}).radio.signing_secret()
    with pytest.raises(ValueError):
        parse_signing_key("zz" * 32)


@pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="`firefleet ground` needs the [ground] extra")
def test_ground_refuses_a_bad_radio_key_file_in_one_line(tmp_path: Path) -> None:
    f = tmp_path / "radio.key"
    f.write_text("not a key")
    r = subprocess.run([sys.executable, "-m", "firefleet.cli", "ground", "--radio", "udpin:127.0.0.1:1",
                        "--radio-signing-key-file", str(f)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--radio-signing-key-file" in r.stderr and "Traceback" not in r.stderr


def test_a_forged_future_timestamp_cannot_lock_out_the_real_agent() -> None:
    """pymavlink 2.4.50 alone records a stream's timestamp before checking the signature; the
    bridge's check verifies first, so a keyless attacker cannot poison the agent's stream."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    forged = frames_of(OTHER, wall=NOW + 3600)  # same stream (link 1, system 1, component 191)
    genuine = frames_of(KEY)
    b, pub = bridge()
    assert sum(b.feed(f) for f in forged) == 0
    assert sum(b.feed(f) for f in genuine) == 1 and len(pub.puts) == 1
    # the unpatched pymavlink parser is locked out by the same two frames (the measured bug)
    raw = apm.MAVLink(None)
    raw.robust_parsing = True
    raw.signing.secret_key, raw.signing.timestamp = KEY, signing_timestamp(NOW)
    raw.signing.allow_unsigned_callback = lambda m, i: False
    kinds = [m.get_type() for f in forged + genuine for m in (raw.parse_buffer(f) or [])]
    assert "TUNNEL" not in kinds
