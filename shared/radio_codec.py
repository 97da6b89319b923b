"""The radio wire format: the essentials of a SensorReport over the flight controller's telemetry radio.

When the WiFi (Zenoh) link is out of range the agent still has the SiK telemetry radio that
the flight controller (ArduPilot) drives. `RadioFallback` packs each report into a small
binary `CompactReport` (no fire raster: a 11x11 patch alone is bigger than the whole
budget), cuts it into MAVLink `TUNNEL` messages and writes them, as its own MAVLink
component (companion computer, 1/191 by default), to a link that reaches the flight
controller. ArduPilot routes them to its telemetry port; the station's
`ground_station.radio_bridge.RadioBridge` reassembles them and republishes a SensorReport
with `radio=True` on the normal report key.

Why TUNNEL (see docs/radio-fallback.md for the long version):
* it is addressed (target_system/target_component), so ArduPilot's router
  (libraries/GCS_MAVLink/MAVLink_routing.cpp) forwards it only to the port where it has
  seen the bridge's heartbeat, instead of broadcasting it to every port as it does with
  target-less messages such as DATA96 / ENCAPSULATED_DATA;
* `payload_type` values above 32767 are reserved for private use, so our frames cannot be
  mistaken for another registered tunnel user;
* 128 payload bytes per frame (DATA96 carries 96).
ArduPilot must know the message to route it (unknown ids fail the CRC check and are
dropped): TUNNEL is in ArduPilot's dialect from 4.2 on (ArduPilot PR #18390; issue #19953
is the 4.1 firmware not routing it).

The compact format, its chunking and the reassembler live here, dependency free, because
both ends need the same code; the pymavlink dialect is imported only by `RadioFallback`.

Wire format (little-endian), version 1
--------------------------------------
Each TUNNEL payload is one chunk: a 7-byte header then up to 121 body bytes::

    u8 format (1) | u16 agent tag (crc32(agent_id) & 0xffff) | u16 message seq
    | u8 chunk index | u8 chunk count | body bytes

The body (all chunks of one message, in index order) is::

    u8 len + agent id | u8 group | u32 report seq | f64 sent_s
    | f32 east, north, up | f16 vel east, vel north | f16 battery %, water l
    | u8 state code (255: u8 len + text follows) | u8 activity type (255: none)
    | u8 activity id len (255: none) + id | u32 policy version
    | f16 wind speed, wind from deg, temperature C, humidity %
    | u8 n detections + n x (f32 east, f32 north, f32 area m2, f16 intensity)
    | u16 crc32(body so far) & 0xffff
"""

from __future__ import annotations

import enum
import hashlib
import logging
import math
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from shared.activities import ActivityType
from shared.clock import Clock
from shared.errors import BadMessage, ContractError
from shared.groups import Group
from shared.ids import check_id
from shared.messages import AgentState, Detection, SensorReport, header

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
FIREFLEET_TUNNEL_PAYLOAD_TYPE = 0xF1E1
"""TUNNEL.payload_type of Firefleet compact reports (> 32767: the private range)."""

TUNNEL_PAYLOAD_BYTES = 128
CHUNK_HEADER = struct.Struct("<BHHBB")
CHUNK_BODY_BYTES = TUNNEL_PAYLOAD_BYTES - CHUNK_HEADER.size  # 121
MAX_CHUNKS = 16
"""Bounds the reassembly memory per message (16 x 121 B); a report needs 1 or 2."""

MAVLINK2_OVERHEAD = 12
"""Header (10) + CRC (2) of an unsigned MAVLink 2 frame; signing adds 13."""
TUNNEL_FIXED_FIELDS = 5
"""target_system, target_component, payload_type (u16), payload_length."""

MAX_ACTIVITY_ID_BYTES = 24
"""Longer activity ids travel as '~' + 12 hex digits of their BLAKE2 hash."""

DEFAULT_BRIDGE_SYSTEM = 250
"""The station bridge's MAVLink system id: not 255, so it does not feed ArduPilot's GCS
failsafe (which only counts heartbeats from SYSID_MYGCS, 255 by default)."""
DEFAULT_BRIDGE_COMPONENT = 190  # MAV_COMP_ID_MISSIONPLANNER: a ground-station component

# Stable drop reasons (the bridge counts them in a shared.codec.DropCounter under "radio").
BAD_FRAME = "bad_frame"
BAD_CRC = "bad_crc"
UNKNOWN_MSGID = "unknown_msgid"
BAD_CHUNK = "bad_chunk"
BAD_BODY = "bad_body"
PARTIAL = "partial"
BAD_REPORT = "bad_report"
UNSIGNED = "unsigned"
"""A Firefleet TUNNEL frame without a MAVLink 2 signature on a link that requires one."""
BAD_SIGNATURE = "bad_signature"
"""A signature that does not verify: wrong key, or a timestamp not newer than the stream's
last one (a replay) or over a minute older than ours for a new stream."""

_STATES: tuple[str, ...] = tuple(s.value for s in AgentState)
_NONE = 0xFF
_F16_MAX = 65504.0
_F32_MAX = 3.4e38


def agent_tag(agent_id: str) -> int:
    return zlib.crc32(agent_id.encode()) & 0xFFFF


def _crc16(data: bytes) -> int:
    return zlib.crc32(data) & 0xFFFF


def _clamp(x: float, limit: float) -> float:
    # struct raises OverflowError past a format's range; NaN passes through untouched
    x = float(x)
    if math.isnan(x):
        return x
    return max(-limit, min(limit, x))


def short_activity_id(activity_id: str | None) -> str | None:
    """The id as sent: itself when short (the station's ids are like 'e-3-7'), else a hash."""
    if activity_id is None:
        return None
    raw = activity_id.encode()
    if len(raw) <= MAX_ACTIVITY_ID_BYTES:
        return activity_id
    return "~" + hashlib.blake2s(raw, digest_size=6).hexdigest()


class _Writer:
    def __init__(self) -> None:
        self.parts: list[bytes] = []

    def pack(self, fmt: str, *values: Any) -> None:
        self.parts.append(struct.pack("<" + fmt, *values))

    def text(self, s: str, max_len: int = 254) -> None:
        raw = s.encode()
        if len(raw) > max_len:
            raise ContractError(f"text of {len(raw)} bytes does not fit the compact report")
        self.parts.append(bytes([len(raw)]) + raw)

    def getvalue(self) -> bytes:
        return b"".join(self.parts)


class _Reader:
    def __init__(self, data: bytes) -> None:
        self.data, self.pos = data, 0

    def unpack(self, fmt: str) -> tuple:
        s = struct.Struct("<" + fmt)
        if self.pos + s.size > len(self.data):
            raise BadMessage(BAD_BODY, f"body ends at {len(self.data)} reading {fmt!r} at {self.pos}")
        out = s.unpack_from(self.data, self.pos)
        self.pos += s.size
        return out

    def u8(self) -> int:
        return self.unpack("B")[0]

    def text(self, n: int | None = None) -> str:
        n = self.u8() if n is None else n
        if self.pos + n > len(self.data):
            raise BadMessage(BAD_BODY, "text runs past the body")
        raw = self.data[self.pos:self.pos + n]
        self.pos += n
        try:
            return raw.decode()
        except UnicodeDecodeError as e:
            raise BadMessage(BAD_BODY, f"text is not utf-8: {e}") from None


@dataclass(frozen=True)
class CompactReport:
    """What of a SensorReport crosses the radio: everything but the fire raster."""

    agent_id: str
    group: Group
    seq: int
    sent_s: float
    east_m: float
    north_m: float
    up_m: float
    vel_east_mps: float
    vel_north_mps: float
    battery_pct: float
    water_l: float
    state: str
    activity_type: ActivityType | None
    activity_id: str | None
    policy_version: int
    wind_speed_mps: float
    wind_from_deg: float
    temperature_c: float
    humidity_pct: float
    detections: tuple[Detection, ...] = ()

    @classmethod
    def from_report(cls, r: SensorReport, max_detections: int = 3) -> "CompactReport":
        # the strongest detections are the ones the station's fusion needs first
        top = sorted(r.detections, key=lambda d: d.intensity, reverse=True)[:max(0, min(max_detections, 15))]
        return cls(
            agent_id=r.agent_id, group=r.group, seq=r.seq, sent_s=r.sent_s,
            east_m=r.east_m, north_m=r.north_m, up_m=r.up_m,
            vel_east_mps=r.vel_east_mps, vel_north_mps=r.vel_north_mps,
            battery_pct=r.battery_pct, water_l=r.water_l, state=r.state,
            activity_type=r.activity_type, activity_id=short_activity_id(r.activity_id),
            policy_version=r.policy_version, wind_speed_mps=r.wind_speed_mps, wind_from_deg=r.wind_from_deg,
            temperature_c=r.temperature_c, humidity_pct=r.humidity_pct, detections=tuple(top),
        )

    def to_report(self) -> SensorReport:
        """The SensorReport the station sees: radio=True, no fire patch."""
        return SensorReport(
            **header(self.agent_id, self.seq, self.sent_s),
            agent_id=self.agent_id, group=self.group,
            east_m=self.east_m, north_m=self.north_m, up_m=self.up_m,
            vel_east_mps=self.vel_east_mps, vel_north_mps=self.vel_north_mps,
            battery_pct=self.battery_pct, water_l=self.water_l, state=self.state,
            activity_id=self.activity_id, activity_type=self.activity_type,
            policy_version=self.policy_version, wind_speed_mps=self.wind_speed_mps,
            wind_from_deg=self.wind_from_deg, temperature_c=self.temperature_c,
            humidity_pct=self.humidity_pct, fire=None, detections=list(self.detections), radio=True,
        )

    # -- body codec --------------------------------------------------------------------------
    def encode(self) -> bytes:
        w = _Writer()
        w.text(check_id(self.agent_id, "agent id"), 32)
        w.pack("B", int(self.group))
        w.pack("I", int(self.seq) % (1 << 32))
        w.pack("d", float(self.sent_s))
        w.pack("fff", *(_clamp(v, _F32_MAX) for v in (self.east_m, self.north_m, self.up_m)))
        w.pack("eeee", *(_clamp(v, _F16_MAX) for v in (self.vel_east_mps, self.vel_north_mps,
                                                         self.battery_pct, self.water_l)))
        if self.state in _STATES:
            w.pack("B", _STATES.index(self.state))
        else:
            w.pack("B", _NONE)
            w.text(self.state, 64)
        w.pack("B", _NONE if self.activity_type is None else int(self.activity_type))
        if self.activity_id is None:
            w.pack("B", _NONE)
        else:
            w.text(self.activity_id, MAX_ACTIVITY_ID_BYTES)
        w.pack("I", max(0, int(self.policy_version)) % (1 << 32))
        w.pack("eeee", *(_clamp(v, _F16_MAX) for v in (self.wind_speed_mps, self.wind_from_deg,
                                                         self.temperature_c, self.humidity_pct)))
        if len(self.detections) > 15:
            raise ContractError("at most 15 detections fit a compact report")
        w.pack("B", len(self.detections))
        for d in self.detections:
            w.pack("fffe", _clamp(d.east_m, _F32_MAX), _clamp(d.north_m, _F32_MAX),
                   _clamp(d.area_m2, _F32_MAX), _clamp(d.intensity, _F16_MAX))
        body = w.getvalue()
        return body + struct.pack("<H", _crc16(body))

    @classmethod
    def decode(cls, data: bytes) -> "CompactReport":
        """Raises BadMessage(bad_body | bad_report); never anything else on any input."""
        if len(data) < 3:
            raise BadMessage(BAD_BODY, f"{len(data)} bytes")
        body, (crc,) = data[:-2], struct.unpack("<H", data[-2:])
        if _crc16(body) != crc:
            raise BadMessage(BAD_BODY, "body crc mismatch")
        r = _Reader(body)
        agent_id = r.text()
        try:
            check_id(agent_id, "agent id")
            group = Group(r.u8())
        except (ContractError, ValueError) as e:
            raise BadMessage(BAD_REPORT, str(e)) from None
        (seq,) = r.unpack("I")
        (sent_s,) = r.unpack("d")
        east, north, up = r.unpack("fff")
        ve, vn, batt, water = r.unpack("eeee")
        code = r.u8()
        if code == _NONE:
            state = r.text()
        elif code < len(_STATES):
            state = _STATES[code]
        else:
            raise BadMessage(BAD_REPORT, f"state code {code}")
        at = r.u8()
        try:
            activity_type = None if at == _NONE else ActivityType(at)
        except ValueError:
            raise BadMessage(BAD_REPORT, f"activity type {at}") from None
        n = r.u8()
        if n == _NONE:
            activity_id = None
        elif n <= MAX_ACTIVITY_ID_BYTES:
            activity_id = r.text(n)
        else:
            raise BadMessage(BAD_REPORT, f"activity id of {n} bytes")
        (policy_version,) = r.unpack("I")
        wind_speed, wind_from, temp, hum = r.unpack("eeee")
        n_det = r.u8()
        if n_det > 15:
            raise BadMessage(BAD_REPORT, f"{n_det} detections")
        dets = []
        for _ in range(n_det):
            de, dn, area, inten = r.unpack("fffe")
            dets.append(Detection(east_m=de, north_m=dn, area_m2=area, intensity=inten))
        if r.pos != len(body):
            raise BadMessage(BAD_BODY, f"{len(body) - r.pos} trailing bytes")
        return cls(agent_id=agent_id, group=group, seq=seq, sent_s=sent_s, east_m=east, north_m=north, up_m=up,
                   vel_east_mps=ve, vel_north_mps=vn, battery_pct=batt, water_l=water, state=state,
                   activity_type=activity_type, activity_id=activity_id, policy_version=policy_version,
                   wind_speed_mps=wind_speed, wind_from_deg=wind_from, temperature_c=temp, humidity_pct=hum,
                   detections=tuple(dets))


# -- chunking ----------------------------------------------------------------------------------
def chunk_body(body: bytes, tag: int, msg_seq: int) -> list[bytes]:
    """Cut one encoded body into TUNNEL payloads (header + <= 121 bytes each)."""
    parts = [body[i:i + CHUNK_BODY_BYTES] for i in range(0, len(body), CHUNK_BODY_BYTES)] or [b""]
    if len(parts) > MAX_CHUNKS:
        raise ContractError(f"a {len(body)}-byte body needs {len(parts)} chunks (max {MAX_CHUNKS})")
    return [CHUNK_HEADER.pack(FORMAT_VERSION, tag & 0xFFFF, msg_seq & 0xFFFF, i, len(parts)) + p
            for i, p in enumerate(parts)]


def frame_bytes_upper_bound(chunk: bytes, signed: bool = False) -> int:
    """Bytes a TUNNEL frame carrying `chunk` takes on the wire (MAVLink 2 trims trailing
    zeros, so the real size may be smaller)."""
    return MAVLINK2_OVERHEAD + TUNNEL_FIXED_FIELDS + len(chunk) + (13 if signed else 0)


@dataclass
class _Partial:
    count: int
    first_s: float
    parts: dict[int, bytes] = field(default_factory=dict)


class Reassembler:
    """Collects chunks per (link source, agent tag, message seq) until a message is whole.

    Chunks may arrive in any order and twice; a message not whole within `timeout_s` is
    dropped (counted by the caller as `partial`). At most `max_pending` messages are held,
    so a flood of first chunks cannot grow memory without bound.
    """

    def __init__(self, timeout_s: float = 10.0, max_pending: int = 64) -> None:
        self.timeout_s = timeout_s
        self.max_pending = max_pending
        self._pending: dict[tuple, _Partial] = {}

    def __len__(self) -> int:
        return len(self._pending)

    def add(self, source: tuple[int, int], payload: bytes, now_s: float) -> bytes | None:
        """The whole body when this chunk completes a message, else None.

        Raises BadMessage(bad_chunk) for a chunk that cannot be ours; evictions of old
        partial messages are returned by `expire` and counted there.
        """
        if len(payload) < CHUNK_HEADER.size:
            raise BadMessage(BAD_CHUNK, f"{len(payload)}-byte chunk")
        version, tag, seq, index, count = CHUNK_HEADER.unpack_from(payload)
        if version != FORMAT_VERSION:
            raise BadMessage(BAD_CHUNK, f"format {version}")
        if not 1 <= count <= MAX_CHUNKS or index >= count:
            raise BadMessage(BAD_CHUNK, f"chunk {index} of {count}")
        data = bytes(payload[CHUNK_HEADER.size:])
        if count == 1:
            return data
        key = (source, tag, seq)
        p = self._pending.get(key)
        if p is not None and p.count != count:
            del self._pending[key]
            raise BadMessage(BAD_CHUNK, f"chunk count changed from {p.count} to {count}")
        if p is None:
            p = self._pending[key] = _Partial(count, now_s)
        p.parts.setdefault(index, data)
        if len(p.parts) == count:
            del self._pending[key]
            return b"".join(p.parts[i] for i in range(count))
        return None

    def expire(self, now_s: float) -> int:
        """Forget partial messages past the timeout or over the cap; returns how many."""
        old = [k for k, p in self._pending.items() if now_s - p.first_s > self.timeout_s]
        for k in old:
            del self._pending[k]
        dropped = len(old)
        while len(self._pending) > self.max_pending:
            oldest = min(self._pending, key=lambda k: self._pending[k].first_s)
            del self._pending[oldest]
            dropped += 1
        return dropped


# -- MAVLink 2 signing (pymavlink's `MAVLink.signing`; no pymavlink import needed here) -------

MAVLINK_MSG_ID_TUNNEL = 385
SIGNING_EPOCH_UNIX_S = 1420070400
"""MAVLink signing timestamps count 10 microsecond units since 2015-01-01 00:00:00 UTC."""


def signing_timestamp(unix_s: float) -> int:
    """The MAVLink 2 signing timestamp (10 us units since 2015-01-01 UTC) of a wall time."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * 100_000))


def parse_signing_key(text: str, what: str = "signing key") -> bytes:
    """A 32-byte MAVLink 2 secret key from 64 hex digits (`secrets.token_hex(32)`)."""
    t = text.strip()
    try:
        key = bytes.fromhex(t)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise ValueError(f"{what} must be 64 hex digits (32 bytes), e.g. python -c 'import secrets; print(secrets.token_hex(32))'")
    return key


def read_signing_key_file(path: str) -> bytes:
    """The key from a file holding its 64 hex digits (keep it mode 0600)."""
    with open(path, encoding="ascii") as f:
        return parse_signing_key(f.read(), f"signing key in {path}")


def setup_signing(mav: Any, key: bytes, link_id: int, unix_s: float, sign_outgoing: bool = True) -> None:
    """Configure a pymavlink `MAVLink` object for MAVLink 2 signing with `key`.

    Outgoing frames are signed (with `sign_outgoing`) on link `link_id`, starting at the
    current wall time's timestamp. Incoming TUNNEL frames (Firefleet's payloads) must carry a
    valid signature: the allow_unsigned callback refuses them unsigned or wrongly signed, and
    pymavlink then reports them as BAD_DATA "Invalid signature". Other message kinds (the
    vehicle's own telemetry sharing the radio) pass even unsigned: nothing acts on them.
    """
    if len(key) != 32:
        raise ValueError("a MAVLink 2 signing key has 32 bytes")
    if not 0 <= int(link_id) <= 255:
        raise ValueError("a MAVLink 2 signing link id is 0..255")
    mav.signing.secret_key = bytes(key)
    mav.signing.link_id = int(link_id)
    mav.signing.timestamp = signing_timestamp(unix_s)
    mav.signing.sign_outgoing = bool(sign_outgoing)
    mav.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id != MAVLINK_MSG_ID_TUNNEL
    mav.check_signature = lambda msgbuf, src_system, src_component: check_signature(mav, msgbuf, src_system,
                                                                                    src_component)


def check_signature(mav: Any, msgbuf: bytes | bytearray, src_system: int, src_component: int) -> bool:
    """pymavlink's `MAVLink.check_signature` with the order fixed: the signature is verified
    *before* the stream's timestamp is recorded. pymavlink 2.4.50 records first, so one frame
    signed with a wrong key but a far-future timestamp made every genuine frame of that
    (link id, system, component) stream look replayed (measured; tests/security). Same
    acceptance rules otherwise: a stream's timestamps must increase, a new stream may be at
    most one minute behind our own timestamp."""
    signing = mav.signing
    h = hashlib.sha256()
    h.update(signing.secret_key)
    h.update(bytes(msgbuf[:-6]))
    if h.digest()[:6] != bytes(msgbuf[-6:]):
        return False
    link_id = msgbuf[-13]
    timestamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
    stream = (link_id, src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None and timestamp <= last:
        return False  # a replay, or an older frame
    if last is None and timestamp + 6000 * 1000 < signing.timestamp:
        return False  # a new stream over a minute behind
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


def advance_signing_clock(mav: Any, unix_s: float) -> None:
    """Keep the outgoing timestamp at least the wall time's (a receiver that meets our stream
    anew, e.g. a restarted station, refuses timestamps over a minute behind its own)."""
    mav.signing.timestamp = max(int(mav.signing.timestamp), signing_timestamp(unix_s))


__all__ = ['agent_tag', 'short_activity_id', 'CompactReport', 'chunk_body', 'frame_bytes_upper_bound', 'Reassembler', 'FORMAT_VERSION', 'FIREFLEET_TUNNEL_PAYLOAD_TYPE', 'TUNNEL_PAYLOAD_BYTES', 'CHUNK_HEADER', 'CHUNK_BODY_BYTES', 'MAX_CHUNKS', 'MAVLINK2_OVERHEAD', 'TUNNEL_FIXED_FIELDS', 'MAX_ACTIVITY_ID_BYTES', 'DEFAULT_BRIDGE_SYSTEM', 'DEFAULT_BRIDGE_COMPONENT', 'BAD_FRAME', 'BAD_CRC', 'UNKNOWN_MSGID', 'BAD_CHUNK', 'BAD_BODY', 'PARTIAL', 'BAD_REPORT', 'UNSIGNED', 'BAD_SIGNATURE', 'MAVLINK_MSG_ID_TUNNEL', 'signing_timestamp', 'parse_signing_key', 'read_signing_key_file', 'setup_signing', 'advance_signing_clock', 'check_signature']
