"""The station's radio bridge: compact reports from the telemetry radio back onto Zenoh.

The ground SiK radio (or MAVProxy / mavlink-router in front of it) gives us the vehicle's
whole MAVLink stream. The bridge parses it with its own pymavlink dialect object, keeps
only TUNNEL frames with Firefleet's payload type, reassembles them
(`shared.radio_codec.Reassembler`), rebuilds a `SensorReport` with `radio=True` and publishes
it on the agent's normal report key, so the station service cannot tell the difference
except by that flag (and the missing fire patch).

It also sends a GCS-type HEARTBEAT every second: ArduPilot forwards an addressed message
only to a port where it has seen the target system (MAVLink_routing.cpp, rule 2c), so the
flight controller must learn the bridge's route on its telemetry port first.

Anything malformed (bad MAVLink CRC, unknown ids, foreign garbage, bad chunks, bodies that
fail their CRC or validation, messages that never complete) is counted in `drops` under
"radio/<reason>" and dropped; `poll_once` never raises for what arrives on the link.

With `signing_key` set (MAVLink 2 signing, `shared.radio_codec.setup_signing`), a Firefleet
TUNNEL frame must carry a valid signature by that key: unsigned ones are dropped as
"radio/unsigned", wrong-key or replayed ones as "radio/bad_signature".

Wire format and the ArduPilot setup: docs/radio-fallback.md.
"""

from __future__ import annotations

import logging
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from shared.radio_codec import (
    BAD_CHUNK,
    BAD_CRC,
    BAD_FRAME,
    BAD_REPORT,
    BAD_SIGNATURE,
    DEFAULT_BRIDGE_COMPONENT,
    DEFAULT_BRIDGE_SYSTEM,
    FIREFLEET_TUNNEL_PAYLOAD_TYPE,
    PARTIAL,
    TUNNEL_PAYLOAD_BYTES,
    UNKNOWN_MSGID,
    UNSIGNED,
    CompactReport,
    Reassembler,
    setup_signing,
)
from shared import codec, keys
from shared.clock import Clock, WallClock
from shared.errors import BadMessage, ContractError
from shared.messages import SensorReport
from shared.transport import ZenohTransport

log = logging.getLogger(__name__)

DROP_WHERE = "radio"
PUBLISH_FAILED = "publish_failed"

MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4


class MavlinkLink(Protocol):
    """What the bridge needs of a link: a pymavlink `mavfile` (serial, udpin, tcp) fits."""

    def recv(self, n: int | None = None) -> bytes | str: ...

    def write(self, buf: bytes) -> Any: ...


@dataclass
class RadioBridgeConfig:
    url: str = "udpin:127.0.0.1:14600"
    """pymavlink connection string: "udpin:HOST:PORT", "tcp:HOST:PORT" or a serial device,
    optionally with its baud rate after a comma ("/dev/ttyUSB0,57600")."""
    baud: int = 57600
    """Serial baud rate when `url` names none (SiK radios default to 57600)."""
    source_system: int = DEFAULT_BRIDGE_SYSTEM
    source_component: int = DEFAULT_BRIDGE_COMPONENT
    payload_type: int = FIREFLEET_TUNNEL_PAYLOAD_TYPE
    heartbeat_period_s: float = 1.0
    """0 disables the heartbeat (e.g. when MAVProxy in front already announces a GCS route)."""
    reassembly_timeout_s: float = 10.0
    max_pending: int = 64
    read_size: int = 4096
    max_reads_per_poll: int = 256
    signing_key: bytes | None = None
    """MAVLink 2 signing secret (32 bytes) shared with the agents' radio links. Set: TUNNEL
    frames must be signed with it (unsigned ones are dropped as radio/unsigned, wrong key or
    replayed timestamp as radio/bad_signature) and the bridge's heartbeats are signed."""
    signing_link_id: int = 0
    """Signing link id of the bridge's own (heartbeat) stream, 0..255."""
    wall_time: Callable[[], float] = time.time
    """Unix time for signing timestamps."""


def open_link(url: str, baud: int, source_system: int, source_component: int) -> Any:
    """A pymavlink connection for `url`; "device,baud" is split here (pymavlink does not)."""
    from pymavlink import mavutil

    device = url
    if "," in url and not url.startswith(("udp", "tcp")):
        device, b = url.rsplit(",", 1)
        baud = int(b)
    # no `dialect=` argument: that would set pymavlink's module-wide dialect; the bridge
    # parses with its own dialect object and only uses the connection's raw recv/write
    return mavutil.mavlink_connection(device, baud=baud, source_system=source_system,
                                      source_component=source_component)


@dataclass
class BridgeStats:
    bytes_in: int = 0
    frames_in: int = 0
    tunnel_frames: int = 0
    reports_published: int = 0
    heartbeats_sent: int = 0


class RadioBridge:
    """Reads the telemetry radio, republishes Firefleet compact reports on Zenoh.

    `transport` is an open ZenohTransport the caller owns. `link` is an already opened
    MAVLink link (tests, or a caller that shares one); without it `config.url` is opened.
    One thread calls `poll_once` / `run`.
    """

    def __init__(self, transport: ZenohTransport, config: RadioBridgeConfig | None = None,
                 clock: Clock | None = None, link: MavlinkLink | None = None) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as dialect

        self.cfg = config or RadioBridgeConfig()
        self.t = transport
        self.clock = clock or WallClock()
        self._owns_link = link is None
        self.link: Any = link if link is not None else open_link(
            self.cfg.url, self.cfg.baud, self.cfg.source_system, self.cfg.source_component)
        self._dialect = dialect
        # the parser: robust mode turns bad bytes into BAD_DATA messages instead of raising
        self._parser = dialect.MAVLink(None, srcSystem=self.cfg.source_system, srcComponent=self.cfg.source_component)
        self._parser.robust_parsing = True
        # the sender (heartbeats): our ids, our sequence, written to the link
        self._tx = dialect.MAVLink(self.link, srcSystem=self.cfg.source_system, srcComponent=self.cfg.source_component)
        if self.cfg.signing_key is not None:
            setup_signing(self._parser, self.cfg.signing_key, self.cfg.signing_link_id, self.cfg.wall_time(),
                          sign_outgoing=False)
            setup_signing(self._tx, self.cfg.signing_key, self.cfg.signing_link_id, self.cfg.wall_time())
        self.reassembler = Reassembler(self.cfg.reassembly_timeout_s, self.cfg.max_pending)
        self.drops = codec.DropCounter()
        self.stats = BridgeStats()
        self._next_heartbeat = self.clock.now()

    # -- lifetime ------------------------------------------------------------------------
    def close(self) -> None:
        if self._owns_link:
            try:
                self.link.close()
            except OSError as e:
                log.debug("closing the radio link: %s", e)

    def run(self, stop: threading.Event, poll_timeout_s: float = 0.1) -> None:
        log.info("radio bridge on %s", self.cfg.url if self._owns_link else type(self.link).__name__)
        while not stop.is_set():
            try:
                self.poll_once(poll_timeout_s)
            except OSError as e:  # the port itself failed (USB radio unplugged): retry, never exit
                log.warning("radio link error: %s; retrying in 1 s", e)
                stop.wait(1.0)

    # -- one step ------------------------------------------------------------------------
    def poll_once(self, timeout_s: float = 0.0) -> int:
        """Read what the link has (waiting up to `timeout_s` for the first bytes), publish
        every report completed; returns how many were published."""
        self._maybe_heartbeat()
        fd = getattr(self.link, "fd", None)
        if timeout_s > 0 and isinstance(fd, int) and fd >= 0:
            try:
                select.select([fd], [], [], timeout_s)
            except (OSError, ValueError):
                pass
        published = 0
        for _ in range(self.cfg.max_reads_per_poll):
            data = self.link.recv(self.cfg.read_size)
            if not data:
                break
            if isinstance(data, str):  # pymavlink's udp recv returns "" on EAGAIN
                data = data.encode("latin-1")
            self.stats.bytes_in += len(data)
            published += self.feed(bytes(data))
        for _ in range(self.reassembler.expire(self.clock.now())):
            self.drops.drop(DROP_WHERE, PARTIAL)
        return published

    def feed(self, data: bytes) -> int:
        """Parse raw link bytes; returns how many reports were published."""
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception as e:  # robust parsing should not raise; a pymavlink bug must not kill the bridge
            self.drops.drop(DROP_WHERE, BAD_FRAME, f"parser raised {e!r}")
            return 0
        return sum(self.handle_message(m) for m in msgs)

    def handle_message(self, m: Any) -> int:
        kind = m.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(m, "reason", ""))
            if "Invalid signature" in reason:
                # a TUNNEL frame refused by the signing check: signed (incompat flag 0x01 of a
                # MAVLink 2 frame) with the wrong key or a replayed timestamp, or not signed
                raw = bytes(getattr(m, "data", b""))
                signed = len(raw) > 2 and raw[0] == 0xFD and bool(raw[2] & 0x01)
                self.drops.drop(DROP_WHERE, BAD_SIGNATURE if signed else UNSIGNED, reason)
                return 0
            code = BAD_CRC if "CRC" in reason else UNKNOWN_MSGID if "unknown MAVLink message" in reason else BAD_FRAME
            self.drops.drop(DROP_WHERE, code, reason)
            return 0
        self.stats.frames_in += 1
        if kind != "TUNNEL" or m.payload_type != self.cfg.payload_type:
            return 0  # the vehicle's own telemetry and other tunnel users share this link
        self.stats.tunnel_frames += 1
        n = int(m.payload_length)
        if n > TUNNEL_PAYLOAD_BYTES:
            self.drops.drop(DROP_WHERE, BAD_CHUNK, f"payload_length {n}")
            return 0
        payload = bytes(m.payload[:n])
        now = self.clock.now()
        try:
            body = self.reassembler.add((m.get_srcSystem(), m.get_srcComponent()), payload, now)
            if body is None:
                return 0
            rep = CompactReport.decode(body).to_report()
            payload = codec.encode(rep)
            # the station will run exactly this check; failing it here keeps junk off Zenoh
            codec.decode_ingress(payload, SensorReport, sender_in_key=rep.agent_id)
        except BadMessage as e:
            self.drops.drop(DROP_WHERE, e.reason, e.detail)
            return 0
        except (ContractError, ValueError, OverflowError) as e:
            self.drops.drop(DROP_WHERE, BAD_REPORT, str(e))
            return 0
        try:
            self.t.put(keys.agent_report(rep.agent_id), payload, keys.QOS_REPORT)
        except Exception as e:  # a closing Zenoh session must not kill the radio loop
            self.drops.drop(DROP_WHERE, PUBLISH_FAILED, repr(e))
            return 0
        self.stats.reports_published += 1
        return 1

    def _maybe_heartbeat(self) -> None:
        if self.cfg.heartbeat_period_s <= 0:
            return
        now = self.clock.now()
        if now < self._next_heartbeat:
            return
        self._next_heartbeat = now + self.cfg.heartbeat_period_s
        try:
            self._tx.send(self._dialect.MAVLink_heartbeat_message(
                MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE, 3))
            self.stats.heartbeats_sent += 1
        except OSError as e:
            log.debug("heartbeat not sent: %s", e)
