"""Radio fallback on the agent: while the Zenoh link is down, reports go as MAVLink TUNNEL
frames through the flight controller's telemetry radio.

The wire format (CompactReport, chunking, reassembly) is shared with the station's radio
bridge and lives in `shared.radio_codec`; this module adds the sender: a byte budget, a link
watchdog and `RadioFallback`, the only part that needs pymavlink.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from shared.clock import Clock
from shared.messages import SensorReport
from shared.radio_codec import *  # noqa: F403  (re-exported: callers import the format from here too)
from shared.radio_codec import __all__ as _codec_names

log = logging.getLogger(__name__)

# -- the sender ----------------------------------------------------------------------------------
class ByteWriter(Protocol):
    """Where MAVLink bytes go: a pymavlink connection (`mavutil.mavlink_connection`) or any
    object with `write(bytes)` (a serial port, a UDP socket wrapper, a test buffer)."""

    def write(self, buf: bytes) -> Any: ...


@dataclass
class RadioConfig:
    source_system: int = 1
    """Our MAVLink system id: must equal the flight controller's SYSID_THISMAV (a companion
    computer is a component of its vehicle's system)."""
    source_component: int = 191
    """MAV_COMP_ID_ONBOARD_COMPUTER. MAVSDK's companion mode uses 195, so the two never clash."""
    target_system: int = DEFAULT_BRIDGE_SYSTEM
    target_component: int = DEFAULT_BRIDGE_COMPONENT
    payload_type: int = FIREFLEET_TUNNEL_PAYLOAD_TYPE
    rate_bytes_per_s: float = 100.0
    """Average wire bytes per second per agent. A 57600-baud SiK link moves ~5760 B/s, most
    of it ArduPilot's own telemetry; one report is ~100-150 B every 15 s (~10 B/s), so
    100 B/s is 1.7 % of the link and only bites a misbehaving caller."""
    burst_bytes: int = 600
    """Bucket depth: a whole report (1-2 frames) always fits after a quiet period."""
    max_detections: int = 3
    """The strongest detections kept; 3 keeps a typical report in one 128-byte frame."""
    signing_key: bytes | None = None
    """MAVLink 2 signing secret (32 bytes) shared with the station's bridge; None: unsigned
    (a bridge with a key refuses such frames)."""
    signing_link_id: int = 1
    """Signing link id of this radio link (0..255; distinct per link of one system)."""
    wall_time: Callable[[], float] = time.time
    """Unix time for signing timestamps (the protocol's, whatever clock drives the agent)."""


class SendResult(enum.Enum):
    SENT = "sent"
    LINK_UP = "link_up"
    """Zenoh is up: the radio stays quiet, the report goes over Zenoh."""
    OVER_BUDGET = "over_budget"
    TOO_LARGE = "too_large"
    WRITE_FAILED = "write_failed"


@dataclass
class RadioStats:
    reports_sent: int = 0
    frames_sent: int = 0
    bytes_sent: int = 0
    over_budget: int = 0
    too_large: int = 0
    write_failed: int = 0


class ByteBudget:
    """A token bucket in wire bytes on the injected clock."""

    def __init__(self, rate_bytes_per_s: float, burst_bytes: float, now_s: float) -> None:
        if rate_bytes_per_s <= 0 or burst_bytes <= 0:
            raise ValueError("radio budget must be positive")
        self.rate, self.burst = float(rate_bytes_per_s), float(burst_bytes)
        self.tokens, self._t = self.burst, now_s

    def _refill(self, now_s: float) -> None:
        self.tokens = min(self.burst, self.tokens + max(0.0, now_s - self._t) * self.rate)
        self._t = max(self._t, now_s)

    def try_spend(self, n: float, now_s: float) -> bool:
        self._refill(now_s)
        if n > self.tokens:
            return False
        self.tokens -= n
        return True


class LinkWatchdog:
    """`link_up` from traffic: up while something arrived over Zenoh within `timeout_s`.

    AgentLink calls `heard()` for every inbound payload (assignments each report round,
    station status every few seconds); three missed report rounds mean the WiFi is gone.
    """

    def __init__(self, clock: Clock, timeout_s: float = 45.0, start_up: bool = True) -> None:
        self.clock, self.timeout_s = clock, timeout_s
        self._last = clock.now() if start_up else -math.inf

    def heard(self) -> None:
        self._last = self.clock.now()

    def __call__(self) -> bool:
        return self.clock.now() - self._last <= self.timeout_s


class RadioFallback:
    """Sends reports over MAVLink TUNNEL while `link_up()` is False; does nothing otherwise.

    `mav` is where the bytes go (see ByteWriter). The MAVLink framing is done by our own
    dialect `MAVLink` object, so our frames carry our system/component id and sequence
    whatever the connection's own settings (and no pymavlink module global is touched).
    Call from one thread (the agent's loop).
    """

    def __init__(self, link_up: Callable[[], bool], mav: ByteWriter, clock: Clock,
                 config: RadioConfig | None = None) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as dialect  # lazy: the codec above needs no pymavlink

        self.cfg = config or RadioConfig()
        self.link_up = link_up
        self.clock = clock
        self._dialect = dialect
        self._mav = dialect.MAVLink(mav, srcSystem=self.cfg.source_system, srcComponent=self.cfg.source_component)
        if self.cfg.signing_key is not None:
            setup_signing(self._mav, self.cfg.signing_key, self.cfg.signing_link_id, self.cfg.wall_time())
        self._budgets: dict[str, ByteBudget] = {}
        self._msg_seq = 0
        self._was_active = False
        self.stats = RadioStats()

    @property
    def active(self) -> bool:
        """True while reports should go over the radio (the Zenoh link is down)."""
        active = not self.link_up()
        if active != self._was_active:  # log the transitions only, not every report
            if active:
                log.warning("Zenoh link is down: reports go over the telemetry radio")
            else:
                log.info("Zenoh link is back: radio fallback idle")
            self._was_active = active
        return active

    def send(self, report: SensorReport) -> SendResult:
        if not self.active:
            return SendResult.LINK_UP
        now = self.clock.now()
        body = CompactReport.from_report(report, self.cfg.max_detections).encode()
        chunks = chunk_body(body, agent_tag(report.agent_id), self._msg_seq)
        self._msg_seq = (self._msg_seq + 1) & 0xFFFF
        signed = getattr(self._mav.signing, "sign_outgoing", False)
        need = sum(frame_bytes_upper_bound(c, signed) for c in chunks)
        budget = self._budgets.get(report.agent_id)
        if budget is None:
            budget = self._budgets[report.agent_id] = ByteBudget(self.cfg.rate_bytes_per_s, self.cfg.burst_bytes, now)
        if need > budget.burst:
            self.stats.too_large += 1
            if self.stats.too_large == 1:  # a configuration problem: say it once, count the rest
                log.warning("a %d-byte radio report of %s exceeds the %d-byte burst; dropped", need,
                            report.agent_id, int(budget.burst))
            return SendResult.TOO_LARGE
        if not budget.try_spend(need, now):
            # reports are snapshots: dropping one now loses nothing the next one will not carry
            self.stats.over_budget += 1
            return SendResult.OVER_BUDGET
        before = self._mav.total_bytes_sent
        if self.cfg.signing_key is not None:
            advance_signing_clock(self._mav, self.cfg.wall_time())
        try:
            for c in chunks:
                payload = c + bytes(TUNNEL_PAYLOAD_BYTES - len(c))
                self._mav.send(self._dialect.MAVLink_tunnel_message(
                    self.cfg.target_system, self.cfg.target_component, self.cfg.payload_type, len(c), payload))
                self.stats.frames_sent += 1
        except OSError as e:  # a dead serial port must not stop the agent's loop
            self.stats.write_failed += 1
            log.warning("radio write failed: %s", e)
            return SendResult.WRITE_FAILED
        finally:
            self.stats.bytes_sent += self._mav.total_bytes_sent - before
        self.stats.reports_sent += 1
        return SendResult.SENT
