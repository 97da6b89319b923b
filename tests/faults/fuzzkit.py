"""Fuzz targets and mutators shared by tests/faults and benchmarks/bench_faults.py.

A *target* is one decode entry point a process runs on bytes from the network, with the
key context it runs under: the station's report and trajectory ingress, the agent link's
assignment, command, status, announcement and blob ingress, and the radio bridge's TUNNEL
frames. `Target.decode(key, payload)` calls the same `shared.codec` / `shared.radio_codec`
functions with the same arguments the process does, and returns the message or raises
`BadMessage`; anything else escaping is a crash.

Mutators take a `random.Random` (hypothesis's `st.randoms()` in the tests, a seeded one in
the benchmark) so both draw from the same payload families: random bytes, random msgpack
values, bit flips, truncations, splices of two valid messages, field-type swaps, huge
sizes and arrays, deep nesting, and keys whose agent id disagrees with the payload.
"""

from __future__ import annotations

import math
import random
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import msgspec

from shared import batch, codec, keys, limits
from shared.errors import BadMessage
from shared.messages import (
    AgentCommand,
    Assignment,
    AssignmentBatch,
    DetectorAnnouncement,
    DetectorBlob,
    HostJoin,
    MergedDrops,
    SensedPatch,
    PolicyAnnouncement,
    PolicyBlob,
    ReportBatch,
    SensorReport,
    StationStatus,
    StatusBatch,
    TrajectoryBatch,
    WaterDrops,
    WorldAnnouncement,
)
from shared.radio_codec import (
    CompactReport,
    Reassembler,
    agent_tag,
    chunk_body,
)
from shared.testing import example_messages
from shared.transport import Inbox

AGENT = "sw1-00001"
"""The agent id of every example message that names one."""
HOST = "sw1"
"""The host id of the example batches (`shared.testing`)."""

REASONS = frozenset({
    codec.UNDECODABLE, codec.UNKNOWN_KIND, codec.INCOMPATIBLE_MAJOR, codec.SENDER_MISMATCH, codec.BAD_ARRAY,
    codec.WRONG_KIND, codec.BAD_ID, codec.TOO_LARGE, codec.BAD_VALUE, codec.WRONG_HOST,
    codec.DUPLICATE,  # a second item for one agent in a host's batch (shared.batch)
    # shared.radio_codec
    "bad_body", "bad_report", "bad_chunk",
})
"""Every reason a decoder may give; a BadMessage with another reason is a contract break."""

_ENC = msgspec.msgpack.Encoder()

# Agent ids a key may carry: the payload's, another valid one, and ones that are not ids.
_KEY_IDS = [AGENT, AGENT, AGENT, "sw1-00002", "gs1", "", "a b", "x" * 300, "é", "*", "$*", "..", "sw1-00001\x00"]


@dataclass(frozen=True)
class Target:
    """One network decode entry point and the valid payloads mutations start from."""

    name: str
    kind: type
    decode: Callable[[str, bytes], object]
    """(key the payload arrived on, payload) -> message; raises BadMessage."""
    key_for: Callable[[str], str]
    """The key a payload about agent `id` arrives on (`id` may be invalid)."""
    seeds: list[bytes] = field(default_factory=list)
    fixup: Callable[[bytes], bytes] | None = None
    """Applied to most mutations: re-seals an integrity field (the radio body's CRC) so the
    mutation reaches the parser behind it instead of stopping at the checksum."""


def _raw_key(template: str, aid: str) -> str:
    # Built by hand, not with shared.keys: fuzzed ids are deliberately not valid key chunks.
    return template.replace("{id}", aid)


def _agent_key(kind: str) -> Callable[[str], str]:
    tmpl = keys.agent_report("idx").replace("/idx/report", "/{id}/" + kind)
    return lambda aid: _raw_key(tmpl, aid)


def _traj_key(aid: str) -> str:
    return _raw_key(keys.agent_trajectory("idx", 0, 0).replace("/idx/", "/{id}/"), aid)


def decode_report(key: str, payload: bytes) -> SensorReport:
    """What `Station._ingest_reports` runs (then `FireMap.ingest` on the patch)."""
    return codec.decode_ingress(payload, SensorReport, sender_in_key=keys.chunk(key, keys.AGENT_ID_CHUNK))


def decode_trajectory(key: str, payload: bytes) -> TrajectoryBatch:
    """What `Station._ingest_trajectories` runs: ingress, then the key's episode/part."""
    batch = codec.decode_ingress(payload, TrajectoryBatch, sender_in_key=keys.chunk(key, keys.AGENT_ID_CHUNK))
    if key.split("/")[-2:] != [str(batch.episode), str(batch.part)]:
        raise BadMessage(codec.SENDER_MISMATCH, f"episode/part {batch.episode}/{batch.part} on {key}")
    return batch


def _addressed(kind: type) -> Callable[[str, bytes], object]:
    """`AgentLink._addressed`: the agent id in the key is the payload's `agent_id`."""
    return lambda key, payload: codec.decode_ingress(payload, kind, agent_in_key=keys.chunk(key, keys.AGENT_ID_CHUNK))


def _broadcast(kind: type) -> Callable[[str, bytes], object]:
    """`AgentLink._signed_ingress` / `fetch` without a key id (announcements, status, blobs)."""
    return lambda key, payload: codec.decode_ingress(payload, kind)


def _host_key(leaf: str) -> Callable[[str], str]:
    """The key of a host's batches: the example host for the example agent, else the fuzzed id."""
    tmpl = keys.host_reports("idx").replace("/idx/reports", "/{id}/" + leaf)
    return lambda aid: _raw_key(tmpl, HOST if aid == AGENT else aid)


def _items_checked(got: batch.Unpacked):
    """A batch's per-item refusals must carry reasons of the contract too."""
    stray = [r for r, _ in got.refused if r not in REASONS]
    if stray:
        raise AssertionError(f"item reasons outside REASONS: {stray}")
    return got.batch


def decode_report_batch(key: str, payload: bytes) -> ReportBatch:
    """What `ReportIngest.reports` runs on a host's batch (then `FireMap.ingest_many`)."""
    return _items_checked(batch.unpack_reports(payload, keys.chunk(key, keys.HOST_ID_CHUNK)))


def decode_status_batch(key: str, payload: bytes) -> StatusBatch:
    return _items_checked(batch.unpack_statuses(payload, keys.chunk(key, keys.HOST_ID_CHUNK)))


def decode_assignment_batch(key: str, payload: bytes) -> AssignmentBatch:
    """What `AgentLink._on_assignment_batch` runs, its signature check aside (as for singles)."""
    host = keys.chunk(key, keys.HOST_ID_CHUNK)
    return _items_checked(batch.assignment_items(batch.decode_assignment_batch(payload, host), host))


def decode_radio_body(key: str, payload: bytes) -> SensorReport:
    """What `RadioBridge.handle_message` runs on a reassembled body before publishing it."""
    rep = CompactReport.decode(payload).to_report()
    return codec.decode_ingress(codec.encode(rep), SensorReport, sender_in_key=rep.agent_id)


def reseal_radio_body(body: bytes) -> bytes:
    """The body with its trailing crc16 recomputed (what a sender of garbage would do)."""
    if len(body) < 3:
        return body
    return body[:-2] + struct.pack("<H", zlib.crc32(body[:-2]) & 0xFFFF)


def decode_radio_chunk(key: str, payload: bytes) -> bytes | None:
    """`Reassembler.add` for one chunk (a fresh reassembler: single-chunk messages complete)."""
    return Reassembler().add((1, 191), payload, 0.0)


def _sim_host_key(leaf: str) -> Callable[[str], str]:
    """A host's `sim/host/{id}/...` key (schema 1.9): the example host "ha", else the fuzzed id."""
    tmpl = keys.sim_host_drops("idx").replace("/idx/drops", "/{id}/" + leaf)
    return lambda aid: _raw_key(tmpl, "ha" if aid == AGENT else aid)


def decode_water_drops(key: str, payload: bytes):
    """What `WorldServer._take_drops` runs on a host's drops, then `_collect` on its arrays."""
    from sim import lockstep

    msg = lockstep.decode_drops(key, payload)
    lockstep.unpack_drops(msg)
    return msg


def decode_merged_drops(key: str, payload: bytes):
    """What `WorldLink._wait_merged` runs on the world's merge."""
    from sim import lockstep

    return lockstep.decode_merged(payload)[0]


def targets() -> list[Target]:
    ex = example_messages()
    enc = {k: codec.encode(v) for k, v in ex.items()}  # type: ignore[arg-type]
    fixed = lambda k: (lambda aid: k)
    radio_body = CompactReport.from_report(ex["report"]).encode()  # type: ignore[arg-type]
    return [
        Target("station/report", SensorReport, decode_report, _agent_key("report"), [enc["report"]]),
        Target("station/trajectory", TrajectoryBatch, decode_trajectory, _traj_key, [enc["trajectory"]]),
        Target("agent/assignment", Assignment, _addressed(Assignment), _agent_key("assignment"), [enc["assignment"]]),
        Target("agent/command", AgentCommand, _addressed(AgentCommand), _agent_key("command"), [enc["agent_command"]]),
        Target("agent/station_status", StationStatus, _broadcast(StationStatus), fixed(keys.station_status("gs1")),
               [enc["station_status"]]),
        Target("agent/policy_announcement", PolicyAnnouncement, _broadcast(PolicyAnnouncement),
               fixed(keys.ALL_POLICY_LATEST), [enc["policy_announcement"]]),
        Target("agent/detector_announcement", DetectorAnnouncement, _broadcast(DetectorAnnouncement),
               fixed(keys.detector_latest()), [enc["detector_announcement"]]),
        Target("agent/policy_blob", PolicyBlob, _broadcast(PolicyBlob), fixed(keys.ALL_POLICY_LATEST), [enc["policy_blob"]]),
        Target("agent/detector_blob", DetectorBlob, _broadcast(DetectorBlob), fixed(keys.detector_latest()),
               [enc["detector_blob"]]),
        Target("station/report_batch", ReportBatch, decode_report_batch, _host_key("reports"), [enc["report_batch"]]),
        Target("station/status_batch", StatusBatch, decode_status_batch, _host_key("statuses"), [enc["status_batch"]]),
        Target("agent/assignment_batch", AssignmentBatch, decode_assignment_batch, _host_key("assignments"),
               [enc["assignment_batch"]]),
        Target("world/water_drops", WaterDrops, decode_water_drops, _sim_host_key("drops"), [enc["water_drops"]]),
        Target("world/host_join", HostJoin,
               lambda key, p: codec.decode_ingress(p, HostJoin, sender_in_key=keys.chunk(key, keys.SIM_HOST_ID_CHUNK)),
               _sim_host_key("join"), [enc["host_join"]]),
        Target("host/merged_drops", MergedDrops, decode_merged_drops, fixed(keys.SIM_WORLD_DROPS), [enc["merged_drops"]]),
        Target("host/world_announcement", WorldAnnouncement,
               lambda key, p: codec.decode_ingress(p, WorldAnnouncement, sender_in_key="world"),
               fixed(keys.SIM_WORLD_ANNOUNCE), [enc["world_announcement"]]),
        Target("agent/sensed_patch", SensedPatch,
               lambda key, p: __import__("edge_agent.world_sensor", fromlist=["x"]).decode_sensed_patch(
                   keys.chunk(key, keys.SIM_HOST_ID_CHUNK), p),
               lambda aid: _raw_key(keys.sim_sensed("idx").replace("/idx/", "/{id}/"), "d1" if aid == AGENT else aid),
               [enc["sensed_patch"]]),
        Target("radio/compact_report", SensorReport, decode_radio_body, fixed("radio"), [radio_body],
               fixup=reseal_radio_body),
        Target("radio/chunk", bytes, decode_radio_chunk, fixed("radio"),
               chunk_body(radio_body, agent_tag(AGENT), 7)),
    ]


# -- values -------------------------------------------------------------------------------

_WEIRD_FLOATS = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 5e-324]
_WEIRD_INTS = [0, -1, 1, 2**31, -(2**31), 2**53 + 1, 2**63 - 1, -(2**63), 2**64 - 1]


def random_value(rng: random.Random, depth: int = 0) -> object:
    """A random msgpack-encodable value of any type (the field-type swap)."""
    c = rng.randrange(10 if depth < 3 else 7)
    if c == 0:
        return None
    if c == 1:
        return rng.random() < 0.5
    if c == 2:
        return rng.choice(_WEIRD_INTS) if rng.random() < 0.5 else rng.randint(-(2**63), 2**64 - 1)
    if c == 3:
        return rng.choice(_WEIRD_FLOATS) if rng.random() < 0.5 else rng.uniform(-1e6, 1e6)
    if c == 4:
        return "".join(chr(rng.randrange(0x20, 0x2FF)) for _ in range(rng.randrange(12)))
    if c == 5:
        return rng.randbytes(rng.randrange(16))
    if c == 6:
        return rng.choice(["report", "assignment", "trajectory", "agent_command", "station_status", "policy_blob",
                           "detector_blob", "policy_announcement", "detector_announcement", "agent_status",
                           "report_batch", "status_batch", "assignment_batch", AGENT])
    if c == 7:
        return [random_value(rng, depth + 1) for _ in range(rng.randrange(4))]
    if c == 8:
        return {str(random_value(rng, depth + 1)): random_value(rng, depth + 1) for _ in range(rng.randrange(4))}
    return {"dtype": rng.choice(["uint8", "float32", "int64", "object", "<U8", ""]),
            "shape": [rng.choice(_WEIRD_INTS + [0, 11, 4096]) for _ in range(rng.randrange(4))],
            "data": rng.randbytes(rng.randrange(64))}


def _huge(rng: random.Random, old: object) -> object:
    """A large version of a field: long text, long lists, big arrays, declared-huge shapes."""
    c = rng.randrange(5)
    if c == 0:
        return "x" * rng.choice([limits.MAX_TEXT + 1, 10_000, 200_000])
    if c == 1 and isinstance(old, list):
        n = rng.choice([limits.MAX_DETECTIONS + 1, limits.MAX_ACTIVITIES + 1, 5000])
        return [old[0] if old else 0] * n
    if c == 2:
        return {f"k{i}": i for i in range(rng.choice([limits.MAX_POLICY_VERSIONS_ENTRIES + 1, 2000]))}
    if c == 3:
        return rng.randbytes(rng.choice([70_000, 300_000]))
    # an array header that declares far more elements than it carries
    return {"dtype": "uint8", "shape": [rng.choice([2**31, 2**40, 10**6]), rng.choice([0, 1, 2**31])], "data": b""}


def deep(depth: int) -> bytes:
    """A msgpack array nested `depth` levels (unknown fields are skipped recursively)."""
    return b"\x91" * depth + b"\x01"


# -- mutators -----------------------------------------------------------------------------

def _walk(obj: object, rng: random.Random, fn: Callable[[object], object], p: float) -> object:
    """Apply `fn` to each node with probability `p` (at least the root's children are visited)."""
    if isinstance(obj, dict):
        return {k: (fn(v) if rng.random() < p else _walk(v, rng, fn, p)) for k, v in obj.items()}
    if isinstance(obj, list):
        return [(fn(v) if rng.random() < p else _walk(v, rng, fn, p)) for v in obj]
    return obj


def structural(rng: random.Random, seed: bytes) -> bytes:
    """Decode a valid payload to builtins, change fields (types, values, sizes), re-encode."""
    try:
        doc = msgspec.msgpack.decode(seed)
    except msgspec.DecodeError:
        return seed
    if not isinstance(doc, dict):
        return seed
    doc = dict(doc)
    names = list(doc)
    for _ in range(rng.randrange(1, 4)):
        name = rng.choice(names)
        if name not in doc:
            continue
        op = rng.randrange(8)
        if op == 0:
            doc[name] = random_value(rng)  # type swap
        elif op == 1:
            doc[name] = _huge(rng, doc[name])
        elif op == 2:
            doc.pop(name, None)  # a required field missing
        elif op == 3:
            doc[rng.choice(["zzz", "radio", "extra", name + "_"])] = random_value(rng)  # an unknown field
        elif op == 4:
            doc = _walk(doc, rng, lambda v: random_value(rng) if rng.random() < 0.5 else _weird_scalar(rng, v), 0.2)
        elif op == 5:
            doc["schema"] = [rng.choice([0, 1, 2, 255, -1, 2**40]), rng.choice([0, 3, 99])]
        elif op == 6:
            doc["kind"] = random_value(rng) if rng.random() < 0.3 else rng.choice(
                ["report", "assignment", "trajectory", "agent_command", "station_status", "policy_blob",
                 "detector_blob", "policy_announcement", "detector_announcement", "agent_status", "report_batch",
                 "status_batch", "assignment_batch"])
        else:
            for k in ("agent_id", "sender", "host_id"):
                if k in doc:
                    doc[k] = rng.choice(_KEY_IDS)
            for items in ("reports", "statuses", "assignments"):  # one item of a batch claims another id
                # only items still dicts: an earlier walk (op 4) may have turned others into scalars
                dicts = [it for it in doc[items] if isinstance(it, dict)] if isinstance(doc.get(items), list) else []
                if dicts:
                    item = dict(rng.choice(dicts))
                    item[rng.choice(["agent_id", "sender", "host_id"])] = rng.choice(_KEY_IDS)
                    doc[items] = [*doc[items], item]
    try:
        out = _ENC.encode(doc)
    except (TypeError, OverflowError, ValueError):
        return seed
    if rng.random() < 0.05:
        # unknown field holding a deeply nested value: the decoder's skip recursion
        body = msgspec.msgpack.encode({k: v for k, v in list(doc.items())[:14]})
        n = body[0] & 0x0F if body and body[0] & 0xF0 == 0x80 else None
        if n is not None and n < 15:
            out = bytes([0x80 | (n + 1)]) + body[1:] + _ENC.encode("deep") + deep(rng.choice([200, 2000, 100_000]))
    return out


def _weird_scalar(rng: random.Random, v: object) -> object:
    if isinstance(v, bool):
        return not v
    if isinstance(v, int):
        return rng.choice(_WEIRD_INTS)
    if isinstance(v, float):
        return rng.choice(_WEIRD_FLOATS)
    if isinstance(v, str):
        return rng.choice(["", "x" * 300, "é" * 200, v * 50, v[::-1]])
    if isinstance(v, bytes):
        return v[: rng.randrange(len(v) + 1)] if v else rng.randbytes(8)
    return v


def bitflip(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data or b"\x00")
    for _ in range(rng.randrange(1, 9)):
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    return bytes(b)


def truncate(rng: random.Random, data: bytes) -> bytes:
    return data[: rng.randrange(len(data) + 1)]


def splice(rng: random.Random, a: bytes, b: bytes) -> bytes:
    return a[: rng.randrange(len(a) + 1)] + b[rng.randrange(len(b) + 1):]


def byte_edits(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randrange(1, 6)):
        op = rng.randrange(3)
        i = rng.randrange(len(b) + 1)
        if op == 0:
            b[i:i] = rng.randbytes(rng.randrange(1, 8))
        elif op == 1 and b:
            del b[i: i + rng.randrange(1, 8)]
        elif b:
            b[min(i, len(b) - 1)] = rng.choice([0x00, 0xFF, 0x7F, 0x80, 0xC1, 0xDC, 0xDD, 0xDE, 0xDF, 0xC4, 0xC6])
    return bytes(b)


MUTATORS = ("random_bytes", "random_msgpack", "bitflip", "truncate", "splice", "byte_edits", "structural", "valid")


def mutate(rng: random.Random, target: Target, pool: list[bytes], how: str | None = None) -> bytes:
    """One payload for `target`: `how` is one of MUTATORS (None: drawn)."""
    how = how or rng.choice(MUTATORS)
    out = _mutate(rng, target, pool, how)
    if target.fixup is not None and how != "valid" and rng.random() < 0.8:
        out = target.fixup(out)
    return out


def _mutate(rng: random.Random, target: Target, pool: list[bytes], how: str) -> bytes:
    seed = rng.choice(target.seeds)
    if how == "random_bytes":
        return rng.randbytes(rng.choice([0, 1, 2, 8, 64, 512, 4096]))
    if how == "random_msgpack":
        try:
            return _ENC.encode(random_value(rng))
        except (TypeError, OverflowError):
            return b"\xc0"
    if how == "bitflip":
        return bitflip(rng, seed)
    if how == "truncate":
        return truncate(rng, seed)
    if how == "splice":
        return splice(rng, seed, rng.choice(pool))
    if how == "byte_edits":
        return byte_edits(rng, seed)
    if how == "structural":
        return structural(rng, seed)
    return seed


def fuzz_key(rng: random.Random, target: Target) -> str:
    """Mostly the right key, sometimes another agent's or an invalid id (wrong id vs key)."""
    return target.key_for(rng.choice(_KEY_IDS))


def all_seeds() -> list[bytes]:
    return [s for t in targets() for s in t.seeds]


@dataclass
class Outcome:
    """What one decoder did with a batch of payloads."""

    payloads: int = 0
    accepted: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    crashes: dict[str, int] = field(default_factory=dict)
    """Exception type name -> count: anything but BadMessage (must stay empty)."""
    bad_reasons: dict[str, int] = field(default_factory=dict)
    """BadMessage reasons outside REASONS (must stay empty)."""
    first_crash: tuple[str, bytes] | None = None


def run_one(target: Target, key: str, payload: bytes, out: Outcome, drops: codec.DropCounter) -> None:
    """Decode one payload; a reject is counted in `drops` the way the processes count it."""
    out.payloads += 1
    try:
        msg = target.decode(key, payload)
    except BadMessage as e:
        drops.drop(target.name, e.reason, e.detail)
        out.dropped[e.reason] = out.dropped.get(e.reason, 0) + 1
        if e.reason not in REASONS:
            out.bad_reasons[e.reason] = out.bad_reasons.get(e.reason, 0) + 1
        return
    except Exception as e:  # noqa: BLE001  (the property: nothing else may escape)
        name = type(e).__name__
        out.crashes[name] = out.crashes.get(name, 0) + 1
        if out.first_crash is None:
            out.first_crash = (f"{name}: {str(e)[:200]} on key {key!r}", payload[:2000])
        return
    if target.kind is not bytes and msg is not None and not isinstance(msg, target.kind):
        out.crashes["wrong_type"] = out.crashes.get("wrong_type", 0) + 1
        return
    out.accepted += 1


class FakeTransport:
    """The parts of ZenohTransport the station, the link and the bridge call; puts are kept
    and `get` answers with `replies` (the fuzzed blobs)."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []
        self.replies: list[tuple[str, bytes]] = []

    def inbox(self, key_expr: str, into=None):
        return into if into is not None else Inbox()

    def watch_alive(self, key_expr: str, callback: Callable[[str, bool], None]) -> None:
        pass

    def alive_now(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        return []

    def queryable(self, key_expr: str, handler) -> None:
        pass

    def declare_alive(self, key: str) -> None:
        pass

    def put(self, key: str, payload: bytes, qos) -> None:
        self.puts.append((key, payload))

    def get(self, selector: str, timeout_s: float = 5.0) -> list[tuple[str, bytes]]:
        out, self.replies = self.replies, []
        return out


def array_dims(msg: object) -> list[int]:
    """Every declared array dimension in a decoded message (for the allocation property)."""
    dims: list[int] = []
    for f in getattr(msg, "__struct_fields__", ()):
        v = getattr(msg, f)
        if isinstance(v, msgspec.Struct):
            dims += array_dims(v)
        elif type(v).__name__ == "Array":
            dims += list(v.shape)
    return dims


__all__ = [
    "AGENT",
    "MUTATORS",
    "REASONS",
    "Outcome",
    "Target",
    "all_seeds",
    "array_dims",
    "deep",
    "fuzz_key",
    "mutate",
    "random_value",
    "run_one",
    "structural",
    "targets",
]
