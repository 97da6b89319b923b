"""Encoding (msgpack via msgspec), array packing, and the one ingress check.

`decode_ingress` is the only way a subscriber turns bytes into a message: it returns the
message or raises `BadMessage` with a stable reason code that `DropCounter` counts.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter

import msgspec
import numpy as np

from shared import limits
from shared.errors import BadMessage, ContractError
from shared.ids import check_id, hosted_by
from shared.messages import (
    AgentCommand,
    AgentStatus,
    Array,
    Assignment,
    AssignmentBatch,
    DetectorBlob,
    HostJoin,
    MergedDrops,
    SensedPatch,
    WaterDrops,
    WorldAnnouncement,
    Message,
    PolicyBlob,
    ReportBatch,
    SensorReport,
    StationStatus,
    StatusBatch,
    TrajectoryBatch,
)
from shared.version import SCHEMA_VERSION, is_compatible

log = logging.getLogger(__name__)

ALLOWED_DTYPES = frozenset({"float32", "float64", "int8", "uint8", "int16", "int32", "int64", "bool"})
MAX_ARRAY_ELEMENTS = 50_000_000

_encoder = msgspec.msgpack.Encoder()
_decoder = msgspec.msgpack.Decoder(Message)

# Stable reason codes (documented contract; tests and dashboards key on them).
UNDECODABLE = "undecodable"
UNKNOWN_KIND = "unknown_kind"
INCOMPATIBLE_MAJOR = "incompatible_major"
SENDER_MISMATCH = "sender_mismatch"
BAD_ARRAY = "bad_array"
UNKNOWN_AGENT = "unknown_agent"
STALE = "stale"
DUPLICATE = "duplicate"
"""A trajectory part the station already holds (same agent, episode, part): a re-send after
a station restart or a link drop-out (docs/reliability.md)."""
WRONG_KIND = "wrong_kind"
BAD_ID = "bad_id"
"""The id in the key or in the payload is not a valid key chunk (`shared.ids.check_id`)."""
TOO_LARGE = "too_large"
"""Over a cap of `shared.limits` (payload bytes, patch cells, transitions, blob bytes...)."""
BAD_VALUE = "bad_value"
"""A field out of its domain: a non-finite position, a negative episode, ..."""
INBOX_FULL = "inbox_full"
"""Dropped by a bounded inbox before decoding (`shared.transport.Inbox`)."""
WRONG_HOST = "wrong_host"
"""The payload's `host_id` cannot speak for its `agent_id` (not a prefix of it, the router
ACL's rule: `shared.ids.hosted_by`): an agent claiming another host (schema 1.6)."""
HOST_ABSENT = "host_absent"
"""A report or status from a host whose liveliness token has just gone (its agents already
left the fleet; what was still in flight must not bring them back). Radio-borne reports are
exempt."""


def encode(msg: msgspec.Struct) -> bytes:
    return _encoder.encode(msg)


def decode(data: bytes) -> Message:
    """Decode any message; raises BadMessage(undecodable | unknown_kind | incompatible_major), nothing else."""
    try:
        msg = _decoder.decode(data)
    except msgspec.ValidationError as e:
        text = str(e)
        reason = UNKNOWN_KIND if "Invalid value" in text and "kind" in text else UNDECODABLE
        raise BadMessage(reason, text) from None
    except msgspec.DecodeError as e:
        raise BadMessage(UNDECODABLE, str(e)) from None
    except RecursionError:
        # msgspec skips unknown fields recursively: a deeply nested one (a few kB of 0x91
        # bytes) exhausts the stack instead of raising DecodeError (found by tests/faults).
        raise BadMessage(UNDECODABLE, "nested too deeply") from None
    if not is_compatible(tuple(msg.schema)):
        raise BadMessage(INCOMPATIBLE_MAJOR, f"schema {tuple(msg.schema)} vs {SCHEMA_VERSION}")
    return msg


def _kind_tag(t: type) -> str:
    return str(t.__struct_config__.tag)


def _payload_cap(expect: type | tuple[type, ...]) -> int:
    kinds = expect if isinstance(expect, tuple) else (expect,)
    return max(limits.MAX_PAYLOAD_BYTES.get(_kind_tag(k), limits.MAX_ANY_PAYLOAD_BYTES) for k in kinds)


def decode_ingress(data: bytes, expect: type | tuple[type, ...], sender_in_key: str | None = None, *,
                   agent_in_key: str | None = None) -> Message:
    """Decode and check a payload against the key it arrived on; BadMessage says why not.

    In order: the payload's size against the kind's cap (before decoding), decoding, the
    kind, the header `sender` against `sender_in_key` (messages an agent sends on its own
    `agent/{id}/...` key), the payload's `agent_id` against the key's id (`agent_in_key`,
    or `sender_in_key` when the message has an `agent_id`: the agent writes about itself),
    both ids valid key chunks, the payload's `host_id` (if any) a prefix of its `agent_id`
    (`WRONG_HOST`: the router's ACL rule for whose keys a host may write), and finally the content caps and domains (`check_bounds`).
    """
    if len(data) > _payload_cap(expect):
        raise BadMessage(TOO_LARGE, f"{len(data)} bytes")
    msg = decode(data)
    if not isinstance(msg, expect):
        raise BadMessage(WRONG_KIND, f"got {type(msg).__name__}")
    key_id = agent_in_key if agent_in_key is not None else sender_in_key
    if key_id is not None:
        try:
            check_id(key_id, "id in the key")
        except ContractError as e:
            raise BadMessage(BAD_ID, str(e)) from None
    if sender_in_key is not None and msg.sender != sender_in_key:
        raise BadMessage(SENDER_MISMATCH, f"sender {msg.sender!r} on key of {sender_in_key!r}")
    aid = getattr(msg, "agent_id", None)
    if key_id is not None and aid is not None and aid != key_id:
        raise BadMessage(SENDER_MISMATCH, f"agent_id {aid!r} on key of {key_id!r}")
    host = getattr(msg, "host_id", "")
    if host and aid is not None and not hosted_by(aid, host):
        raise BadMessage(WRONG_HOST, f"host {host!r} cannot speak for agent {aid!r}")
    check_bounds(msg)
    return msg


def _finite(what: str, *values: float) -> None:
    for v in values:
        if not math.isfinite(v):
            raise BadMessage(BAD_VALUE, f"{what} {v!r}")


def _text(what: str, value: str | None) -> None:
    if value is not None and len(value) > limits.MAX_TEXT:
        raise BadMessage(TOO_LARGE, f"{what}: {len(value)} characters")


def _cells(arr: Array) -> int:
    n = 1
    for s in arr.shape:
        if s < 0:
            raise BadMessage(BAD_ARRAY, f"negative shape {arr.shape}")
        n *= s
    return n


def check_bounds(msg: Message) -> None:
    """The caps of `shared.limits` and the value domains of one decoded message."""
    if isinstance(msg, SensorReport):
        try:
            check_id(msg.agent_id, "agent id")
        except ContractError as e:
            raise BadMessage(BAD_ID, str(e)) from None
        _finite("report", msg.east_m, msg.north_m, msg.up_m, msg.vel_east_mps, msg.vel_north_mps, msg.battery_pct,
                msg.water_l, msg.sent_s)
        _text("state", msg.state)
        _text("activity_id", msg.activity_id)
        if msg.fire is not None:
            f = msg.fire
            _finite("fire patch", f.origin_east_m, f.origin_north_m, f.cell_m)
            if f.cell_m <= 0:
                raise BadMessage(BAD_VALUE, f"fire patch cell_m {f.cell_m}")
            if _cells(f.intensity) > limits.MAX_FIRE_PATCH_CELLS:
                raise BadMessage(TOO_LARGE, f"fire patch {f.intensity.shape}")
            a = f.intensity  # the contract: a uint8 raster whose bytes fill its shape (what fusion reads)
            if a.dtype != "uint8" or len(a.shape) != 2 or len(a.data) != _cells(a):
                raise BadMessage(BAD_ARRAY, f"fire patch intensity {a.dtype!r} {a.shape} with {len(a.data)} bytes")
        if len(msg.detections) > limits.MAX_DETECTIONS:
            raise BadMessage(TOO_LARGE, f"{len(msg.detections)} detections")
    elif isinstance(msg, TrajectoryBatch):
        try:
            check_id(msg.agent_id, "agent id")
        except ContractError as e:
            raise BadMessage(BAD_ID, str(e)) from None
        if msg.episode < 0 or not 0 <= msg.part < limits.MAX_TRAJECTORY_PARTS:
            raise BadMessage(BAD_VALUE, f"episode {msg.episode} part {msg.part}")
        n = msg.actions.shape[0] if msg.actions.shape else 1
        if n > limits.MAX_TRAJECTORY_TRANSITIONS or _cells(msg.obs) > (limits.MAX_TRAJECTORY_TRANSITIONS + 1) * 1024:
            raise BadMessage(TOO_LARGE, f"{n} transitions")
        for a in (msg.actions, msg.logp, msg.rewards):
            if _cells(a) > limits.MAX_TRAJECTORY_TRANSITIONS:
                raise BadMessage(TOO_LARGE, f"array {a.shape}")
    elif isinstance(msg, Assignment):
        _finite("assignment round_s", msg.round_s)  # a NaN round would disable the agent's replay check
        if msg.policy_version < 0:
            raise BadMessage(BAD_VALUE, f"policy_version {msg.policy_version}")
        if len(msg.activities) > limits.MAX_ACTIVITIES:
            raise BadMessage(TOO_LARGE, f"{len(msg.activities)} activities")
        for act in msg.activities:
            _finite("activity", act.target_east_m, act.target_north_m, act.radius_m)
            _text("activity id", act.id)
    elif isinstance(msg, (PolicyBlob, DetectorBlob)):
        if len(msg.onnx) > limits.MAX_BLOB_BYTES:
            raise BadMessage(TOO_LARGE, f"blob of {len(msg.onnx)} bytes")
    elif isinstance(msg, AgentStatus):
        if len(msg.policy_versions) > limits.MAX_POLICY_VERSIONS_ENTRIES:
            raise BadMessage(TOO_LARGE, f"{len(msg.policy_versions)} policy versions")
        _text("state", msg.state)
        _text("event", msg.event)
    elif isinstance(msg, StationStatus):
        if len(msg.policy_versions) > limits.MAX_POLICY_VERSIONS_ENTRIES:
            raise BadMessage(TOO_LARGE, f"{len(msg.policy_versions)} policy versions")
        if max(len(msg.episodes_trained), len(msg.episodes_lost)) > limits.MAX_STATUS_EPISODES:
            raise BadMessage(TOO_LARGE, f"{len(msg.episodes_trained)}/{len(msg.episodes_lost)} episodes")
        _text("boot_id", msg.boot_id)
    elif isinstance(msg, AgentCommand):
        _text("reason", msg.reason)
    elif isinstance(msg, (ReportBatch, StatusBatch, AssignmentBatch)):
        # The batch's own bounds; each item is checked on its own by `shared.batch`.
        try:
            check_id(msg.host_id, "host id")
        except ContractError as e:
            raise BadMessage(BAD_ID, str(e)) from None
        n = len(_batch_items(msg))
        if n > limits.MAX_BATCH_ITEMS:
            raise BadMessage(TOO_LARGE, f"{n} items in one batch (at most {limits.MAX_BATCH_ITEMS})")


    elif isinstance(msg, (WorldAnnouncement, HostJoin, WaterDrops, MergedDrops)):
        _check_world(msg)
    elif isinstance(msg, SensedPatch):
        _check_sensed(msg)


def _check_sensed(msg: "SensedPatch") -> None:
    """Bounds of a bridge's `SensedPatch` (schema 1.10): the patch a square of at most
    `MAX_SENSED_CELLS` finite intensities in 0..1, positions finite, cells > 0."""
    try:
        check_id(msg.agent_id, "agent id")
    except ContractError as e:
        raise BadMessage(BAD_ID, str(e)) from None
    _text("world_id", msg.world_id)
    if len(msg.pos_en_m) != 2 or len(msg.origin_en_m) != 2:
        raise BadMessage(BAD_VALUE, "sensed patch: positions must be (east, north)")
    _finite("sensed patch", msg.time_s, msg.cell_m, *msg.pos_en_m, *msg.origin_en_m)
    if msg.cell_m <= 0 or msg.step < 0:
        raise BadMessage(BAD_VALUE, f"sensed patch: cell {msg.cell_m} m, step {msg.step}")
    if _cells(msg.patch) > limits.MAX_SENSED_CELLS ** 2:
        raise BadMessage(TOO_LARGE, f"sensed patch {msg.patch.shape}")
    a = unpack_array(msg.patch, "float32", ndim=2)
    if a.shape[0] != a.shape[1] or not np.isfinite(a).all() or (a < 0).any() or (a > 1).any():
        raise BadMessage(BAD_VALUE, f"sensed patch {a.shape}: square, finite, 0..1")


def _check_world(msg: "WorldAnnouncement | HostJoin | WaterDrops | MergedDrops") -> None:
    """Bounds of the simulation world's lockstep messages (schema 1.9); the drop arrays' shapes
    and values are checked where they are unpacked (`sim.lockstep.unpack_drops`)."""
    ids = [msg.host_id] if isinstance(msg, (HostJoin, WaterDrops)) else list(getattr(msg, "hosts", []))
    ids += list(getattr(msg, "gone", []))
    for h in ids:
        try:
            check_id(h, "host id")
        except ContractError as e:
            raise BadMessage(BAD_ID, str(e)) from None
    if len(ids) > 2 * limits.MAX_WORLD_HOSTS:
        raise BadMessage(TOO_LARGE, f"{len(ids)} hosts")
    for what in ("world_id", "digest"):
        _text(what, getattr(msg, what, None))
    if isinstance(msg, WorldAnnouncement):
        sc = msg.scenario
        _finite("world", msg.fire_dt_s, msg.episode_s, sc.cell_m, sc.fire_units, sc.wind_speed_mps, sc.wind_to_deg,
                sc.base_moisture, sc.staging_ring_m)
        if (msg.fire_dt_s <= 0 or msg.steps < 0 or msg.iterations < 1 or msg.digest_every < 1
                or not 1 <= sc.grid_cells <= 8192 or sc.cell_m <= 0 or sc.hotspots < 0):
            raise BadMessage(BAD_VALUE, "world announcement out of range")
        _text("fire_model", sc.fire_model)
        _finite("world origin", msg.origin_lat_deg, msg.origin_lon_deg, msg.origin_amsl_m)
        if not (abs(msg.origin_lat_deg) < 89.0 and abs(msg.origin_lon_deg) <= 180.0):
            raise BadMessage(BAD_VALUE, f"world origin {msg.origin_lat_deg}, {msg.origin_lon_deg} out of range")
    elif isinstance(msg, HostJoin):
        if msg.agents < 0:
            raise BadMessage(BAD_VALUE, f"agents {msg.agents}")
    elif isinstance(msg, (WaterDrops, MergedDrops)):
        if msg.step < 0:
            raise BadMessage(BAD_VALUE, f"step {msg.step}")
        arrays = [msg.pos_en_m, msg.litres] + ([msg.agent_index] if isinstance(msg, WaterDrops) else [])
        for a in arrays:
            if _cells(a) > 2 * limits.MAX_WATER_DROPS:
                raise BadMessage(TOO_LARGE, f"drop array {a.shape}")
        if isinstance(msg, MergedDrops):
            if len(msg.counts) != len(msg.hosts) or any(c < 0 for c in msg.counts):
                raise BadMessage(BAD_VALUE, "merged drops: counts do not match hosts")


def _batch_items(msg: ReportBatch | StatusBatch | AssignmentBatch) -> list:
    if isinstance(msg, ReportBatch):
        return msg.reports
    if isinstance(msg, StatusBatch):
        return msg.statuses
    return msg.assignments


def pack_array(a: np.ndarray) -> Array:
    a = np.ascontiguousarray(a)
    if a.dtype.name not in ALLOWED_DTYPES:
        raise ValueError(f"dtype {a.dtype} not allowed on the wire")
    return Array(dtype=a.dtype.name, shape=list(a.shape), data=a.tobytes())


def unpack_array(arr: Array, dtype: str | None = None, ndim: int | None = None) -> np.ndarray:
    """Rebuild an array, raising BadMessage(bad_array) on any inconsistency."""
    if arr.dtype not in ALLOWED_DTYPES or (dtype is not None and arr.dtype != dtype):
        raise BadMessage(BAD_ARRAY, f"dtype {arr.dtype!r}")
    if ndim is not None and len(arr.shape) != ndim:
        raise BadMessage(BAD_ARRAY, f"ndim {len(arr.shape)} != {ndim}")
    if any(s < 0 for s in arr.shape):
        raise BadMessage(BAD_ARRAY, f"negative shape {arr.shape}")
    n = int(np.prod(arr.shape, dtype=np.int64)) if arr.shape else 1
    if n > MAX_ARRAY_ELEMENTS:
        raise BadMessage(BAD_ARRAY, f"{n} elements")
    itemsize = np.dtype(arr.dtype).itemsize
    if len(arr.data) != n * itemsize:
        raise BadMessage(BAD_ARRAY, f"{len(arr.data)} bytes for shape {arr.shape} {arr.dtype}")
    return np.frombuffer(arr.data, dtype=arr.dtype).reshape(arr.shape)


class DropCounter:
    """Counts dropped inbound messages per (key kind, reason); logs each pair once."""

    def __init__(self) -> None:
        self._counts: Counter[str] = Counter()
        self._lock = threading.Lock()

    def drop(self, where: str, reason: str, detail: str = "") -> None:
        k = f"{where}/{reason}"
        with self._lock:
            first = k not in self._counts
            self._counts[k] += 1
        if first:
            log.warning("dropping %s message: %s %s (further drops of this kind are only counted)", where, reason, detail[:200])

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())
