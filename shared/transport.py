"""The one Zenoh adapter every side uses (the only module in `shared` that imports zenoh).

Zenoh's Python API is callback based; callbacks run on Zenoh threads. This adapter keeps
every declared handle (so callbacks stop when the transport closes), applies the QoS that
`shared.keys` fixes for each key, and offers an `Inbox` (a thread-safe queue) for owners
that poll from their own loop. Defaults are the embedded ones: peer mode, multicast
scouting off, explicit tcp/127.0.0.1 endpoints, so parallel runs never cross-talk.
"""

from __future__ import annotations

import json
import logging
import re
import socket
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from shared.errors import TransportError, TransportUnreachable
from shared.keys import QoS

log = logging.getLogger(__name__)


def free_tcp_port() -> int:
    """A port that was free a moment ago on 127.0.0.1 (for tests and the demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_udp_port() -> int:
    """A UDP port that was free a moment ago on 127.0.0.1 (a MAVLink endpoint in tests and the demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class TransportConfig:
    mode: str | None = None
    """peer | client | router; None: the config file's mode, or peer without a file."""
    listen: list[str] = field(default_factory=list)
    """e.g. ["tcp/127.0.0.1:7447"]."""
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    lease_ms: int | None = None
    config_file: str | None = None
    """A Zenoh JSON5 config (routers, TLS, user/password, ACL: deploy/zenoh/); the fields
    above are applied on top of it, except `mode`, which comes from the file unless given."""
    overrides: dict[str, object] = field(default_factory=dict)
    """Zenoh config keys ("transport/link/tls/root_ca_certificate") set last, as JSON values."""
    declared_publishers: bool | None = None
    """Put through declared publishers (`ZenohTransport.put`). None: yes, except in client mode.
    Zenoh 1.x's declared publisher filters on the writer side, from the subscriber declarations
    its router forwards; the ACL router of deploy/zenoh forwards none to clients, and there the
    publishers dropped puts (measured: tests/security lost reports and assignments), so a client
    puts through its session and the router routes (/work/shared/notes/integration-facts.md)."""

    def to_zenoh(self) -> zenoh.Config:
        cfg = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        if self.mode is not None or not self.config_file:
            cfg.insert_json5("mode", json.dumps(self.mode or "peer"))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        if self.listen:
            cfg.insert_json5("listen/endpoints", json.dumps(self.listen))
        if self.connect:
            cfg.insert_json5("connect/endpoints", json.dumps(self.connect))
        if self.lease_ms is not None:
            cfg.insert_json5("transport/link/tx/lease", json.dumps(self.lease_ms))
        for key, value in self.overrides.items():
            cfg.insert_json5(key, json.dumps(value))
        return cfg


def _zenoh_message(e: Exception) -> str:
    """Zenoh's error text without its Rust source locations, on one line."""
    text = re.sub(r" at /\S+?\.rs:\d+\.?", "", str(e))
    return " ".join(text.split())[:400]


def loopback_pair_configs(port: int | None = None) -> tuple[TransportConfig, TransportConfig]:
    """A listening and a connecting config on tcp/127.0.0.1 (station side, swarm side)."""
    p = port or free_tcp_port()
    ep = f"tcp/127.0.0.1:{p}"
    return TransportConfig(listen=[ep]), TransportConfig(connect=[ep])


class Inbox:
    """Samples (key, payload bytes) queued by Zenoh threads, drained by the owner's loop.

    Bounded by `max_messages` and `max_bytes` (None: unbounded, for tests and tools; the
    station's and the agent's inboxes set both, `shared.limits`). When a push would exceed a bound, `policy` decides what goes:
    "drop_oldest" (fresh data matters: reports) evicts queued samples from the front,
    "drop_newest" (order matters: trajectory parts) refuses the new one. Every sample
    dropped is counted in `dropped`; `on_drop(key)` is called for each (outside the lock).
    A single payload larger than `max_bytes` is always refused.
    """

    POLICIES = ("drop_oldest", "drop_newest")

    def __init__(self, max_messages: int | None = None, max_bytes: int | None = None,
                 policy: str = "drop_oldest", on_drop: Callable[[str], None] | None = None) -> None:
        if policy not in self.POLICIES:
            raise ValueError(f"inbox policy must be one of {self.POLICIES}, got {policy!r}")
        if (max_messages is not None and max_messages < 1) or (max_bytes is not None and max_bytes < 1):
            raise ValueError("inbox bounds must be >= 1")
        self.max_messages = max_messages
        self.max_bytes = max_bytes
        self.policy = policy
        self.on_drop = on_drop
        self.dropped = 0
        self.received = 0
        """Samples pushed (kept or dropped): the inbox's message count, for rates."""
        self.high_water = 0
        self.high_water_bytes = 0
        """The most samples / bytes ever queued at once (what a soak reports: bounded or not)."""
        self._q: deque[tuple[str, bytes]] = deque()
        self._bytes = 0
        self._cv = threading.Condition()

    def _full(self, extra_bytes: int) -> bool:
        return ((self.max_messages is not None and len(self._q) + 1 > self.max_messages)
                or (self.max_bytes is not None and self._bytes + extra_bytes > self.max_bytes))

    def push(self, key: str, payload: bytes) -> None:
        dropped: list[str] = []
        with self._cv:
            n = len(payload)
            if self.max_bytes is not None and n > self.max_bytes:
                dropped.append(key)
            elif self.policy == "drop_newest" and self._full(n):
                dropped.append(key)
            else:
                while self._q and self._full(n):
                    old_key, old = self._q.popleft()
                    self._bytes -= len(old)
                    dropped.append(old_key)
                self._q.append((key, payload))
                self._bytes += n
                self.high_water = max(self.high_water, len(self._q))
                self.high_water_bytes = max(self.high_water_bytes, self._bytes)
                self._cv.notify()
            self.received += 1
            self.dropped += len(dropped)
        if self.on_drop is not None:
            for k in dropped:
                self.on_drop(k)

    def get(self, timeout_s: float | None = None) -> tuple[str, bytes] | None:
        with self._cv:
            if not self._q and timeout_s:
                self._cv.wait_for(lambda: bool(self._q), timeout=timeout_s)
            if not self._q:
                return None
            key, payload = self._q.popleft()
            self._bytes -= len(payload)
            return key, payload

    def drain(self, limit: int = 1_000_000) -> list[tuple[str, bytes]]:
        out: list[tuple[str, bytes]] = []
        with self._cv:
            while self._q and len(out) < limit:
                item = self._q.popleft()
                self._bytes -= len(item[1])
                out.append(item)
        return out

    @property
    def queued_bytes(self) -> int:
        with self._cv:
            return self._bytes

    def __len__(self) -> int:
        with self._cv:
            return len(self._q)


@dataclass
class TransportCounters:
    """What one session put and what its subscribers received (messages and payload bytes), for
    rates in benchmarks and soaks. Incremented without a lock from the putting thread and from
    Zenoh's callback threads: an int `+=` under the GIL may, rarely, lose a count between two
    threads; these are figures, never a protocol's state."""

    puts: int = 0
    put_bytes: int = 0
    received: int = 0
    received_bytes: int = 0


@dataclass(frozen=True)
class _SessionPut:
    """A key without a declared publisher: `put(payload)` through the session, same QoS."""

    session: zenoh.Session
    key: str
    qos: dict

    def put(self, payload: bytes) -> None:
        self.session.put(self.key, payload, **self.qos)


QueryHandler = Callable[[str, str], list[tuple[str, bytes]]]
"""(selector key expression, parameters) -> replies as (concrete key, payload); [] for none.

The key expression of a query may hold wildcards (`policy/*/*/latest`), so a handler answers
with one reply per concrete key it serves."""


class ZenohTransport:
    """A Zenoh session with Firefleet's QoS conventions. Use as a context manager."""

    def __init__(self, config: TransportConfig) -> None:
        self.config = config
        self._session: zenoh.Session | None = None
        self._handles: list[object] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._pub_lock = threading.Lock()
        self._puts_seen: dict[str, int] = {}
        """Puts per key not yet hot (`HOT_AFTER`), bounded."""
        self._declare_publishers = True
        self.counters = TransportCounters()
        """Puts may come from several threads (a replay, the recorder's tap): one declaration per key."""

    # -- lifetime ------------------------------------------------------------------------
    def open(self) -> "ZenohTransport":
        """Open the session; TransportError (one line, naming the endpoints) if Zenoh refuses."""
        if self._session is None:
            try:
                zcfg = self.config.to_zenoh()
                use = self.config.declared_publishers
                self._declare_publishers = use if use is not None else json.loads(zcfg.get_json("mode")) != "client"
                self._session = zenoh.open(zcfg)
            except zenoh.ZError as e:
                c = self.config
                where = "; ".join(f"{k} {', '.join(v)}" for k, v in (("listen", c.listen), ("connect", c.connect)) if v)
                if c.config_file:
                    where = f"{where}; config {c.config_file}" if where else f"config {c.config_file}"
                text = _zenoh_message(e)
                # Zenoh 1.10's words when no connect endpoint answers (client mode); the rest
                # (bad endpoint, address in use, bad config) will not change by retrying.
                kind = TransportUnreachable if "Unable to connect to any of" in text else TransportError
                raise kind(f"cannot open the Zenoh session ({where or 'defaults'}): {text}") from None
        return self

    def close(self) -> None:
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except zenoh.ZError as e:  # already gone with the session
                log.debug("undeclare failed: %s", e)
        self._publishers.clear()
        for h in reversed(self._handles):
            try:
                h.undeclare()  # type: ignore[attr-defined]
            except zenoh.ZError as e:  # already gone with the session
                log.debug("undeclare failed: %s", e)
        self._handles.clear()
        self._publishers.clear()
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> "ZenohTransport":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("transport is not open")
        return self._session

    # -- publish -------------------------------------------------------------------------
    MAX_PUBLISHERS = 256
    """Declared publishers kept at once; past it, new keys put through the session. Declaring
    one costs ~170 us here (docs/benchmarks.md, "Batched traffic"): worth it for a key put again
    and again (a host's batch keys, a drone's own keys, the station's status and per-host
    assignment keys), not for thousands of per-agent keys or one-off trajectory parts."""
    HOT_AFTER = 2
    """A key gets a declared publisher on this many-th put (keys put once never do)."""

    def put(self, key: str, payload: bytes, qos: QoS) -> None:
        """Put through a publisher declared once per (key, QoS) and kept: a declared publisher
        resolves its key and QoS once, where `session.put` does it on every call (issue 10 item 2:
        the hot keys are a host's batch keys, the station's per-host assignment keys and its
        status; docs/benchmarks.md, "Batched traffic", for what a put costs either way). A
        client session puts through the session (`TransportConfig.declared_publishers`)."""
        self.counters.puts += 1
        self.counters.put_bytes += len(payload)
        if not self._declare_publishers:
            self.session.put(key, payload, **self._qos_args(qos))
            return
        try:
            self._publisher(key, qos).put(payload)
        except zenoh.ZError:
            # Undeclared under us (evicted by another thread's put beyond MAX_PUBLISHERS): the
            # session's own put has the same QoS and delivery; a closed session raises again here.
            self.session.put(key, payload, **self._qos_args(qos))

    @staticmethod
    def _qos_args(qos: QoS) -> dict:
        return {"congestion_control": zenoh.CongestionControl.BLOCK if qos.reliable_block else zenoh.CongestionControl.DROP,
                "priority": getattr(zenoh.Priority, qos.priority), "express": qos.express}

    def _publisher(self, key: str, qos: QoS) -> "zenoh.Publisher | _SessionPut":
        """The key's declared publisher, or the session (which puts the same way) for a key not
        hot yet or once MAX_PUBLISHERS are declared."""
        pk = f"{key}\0{qos.reliable_block}{qos.priority}{qos.express}"
        pub = self._publishers.get(pk)
        if pub is not None:
            return pub
        with self._pub_lock:
            pub = self._publishers.get(pk)
            if pub is not None:
                return pub
            n = self._puts_seen.get(pk, 0) + 1
            if n < self.HOT_AFTER or len(self._publishers) >= self.MAX_PUBLISHERS:
                if len(self._puts_seen) >= 16 * self.MAX_PUBLISHERS:
                    self._puts_seen.clear()  # bounded: a forgotten key just waits for its HOT_AFTER again
                self._puts_seen[pk] = n
                return _SessionPut(self.session, key, self._qos_args(qos))
            self._puts_seen.pop(pk, None)
            pub = self.session.declare_publisher(key, **self._qos_args(qos))
            self._publishers[pk] = pub
            return pub

    # -- subscribe -----------------------------------------------------------------------
    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> None:
        def _cb(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            try:
                payload = sample.payload.to_bytes()
                self.counters.received += 1
                self.counters.received_bytes += len(payload)
                callback(str(sample.key_expr), payload)
            except Exception:  # a handler bug must not kill Zenoh's thread; it is logged with its trace
                log.exception("subscriber callback for %s failed", key_expr)

        self._handles.append(self.session.declare_subscriber(key_expr, _cb))

    def inbox(self, key_expr: str, into: Inbox | None = None) -> Inbox:
        box = into if into is not None else Inbox()
        self.subscribe(key_expr, box.push)
        return box

    # -- query ---------------------------------------------------------------------------
    def queryable(self, key_expr: str, handler: QueryHandler) -> None:
        def _cb(query: zenoh.Query) -> None:
            key = str(query.key_expr)
            try:
                replies = handler(key, str(query.parameters))
            except Exception:  # a handler bug answers an error instead of leaving the querier waiting
                log.exception("queryable %s failed", key_expr)
                query.reply_err(b"internal error")
                return
            for reply_key, payload in replies:
                query.reply(reply_key, payload)

        self._handles.append(self.session.declare_queryable(key_expr, _cb))

    def get(self, selector: str, timeout_s: float = 5.0) -> list[tuple[str, bytes]]:
        out: list[tuple[str, bytes]] = []
        for reply in self.session.get(selector, timeout=timeout_s):
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        return out

    def connected(self) -> int:
        """How many peers and routers this session is connected to now (a replay waits for one
        before its first put: puts before anyone is connected go nowhere)."""
        info = self.session.info
        return len(info.peers_zid()) + len(info.routers_zid())

    # -- presence ------------------------------------------------------------------------
    def declare_alive(self, key: str) -> None:
        self._handles.append(self.session.liveliness().declare_token(key))

    def alive_now(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        """The liveliness tokens matching `key_expr` alive now (a blocking query, bounded)."""
        return [str(r.ok.key_expr) for r in self.session.liveliness().get(key_expr, timeout=timeout_s) if r.ok is not None]

    def watch_alive(self, key_expr: str, callback: Callable[[str, bool], None]) -> None:
        def _cb(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback for %s failed", key_expr)

        self._handles.append(self.session.liveliness().declare_subscriber(key_expr, _cb, history=True))
