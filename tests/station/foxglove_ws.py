"""A minimal Foxglove WebSocket client for tests: RFC 6455 over a plain socket (stdlib only).

Enough of the protocol to check what a live view receives: the handshake with the
`foxglove.sdk.v1` subprotocol (what foxglove-sdk's server speaks), text frames (JSON: the
`serverInfo` and `advertise` operations), binary frames (opcode 0x01 "message data": uint32
subscription id, uint64 log time in ns, the payload, little-endian), `subscribe`. Not a
general client: no extensions, no TLS, frames of one fragment unless the server splits them.
Every read is bounded by the socket's timeout.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01


@dataclass(frozen=True)
class MessageData:
    subscription_id: int
    log_time_ns: int
    payload: bytes


class FoxgloveWsClient:
    def __init__(self, host: str, port: int, timeout_s: float = 5.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self._buf = b""
        self._send_lock = threading.Lock()  # a reader thread answers pings while the test subscribes
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                           f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n").encode())
        while b"\r\n\r\n" not in self._buf:
            self._fill()
        head, self._buf = self._buf.split(b"\r\n\r\n", 1)
        lines = head.decode("latin-1").split("\r\n")
        if not lines[0].startswith("HTTP/1.1 101"):
            raise ConnectionError(f"no WebSocket upgrade: {lines[0]}")
        headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
        self.subprotocol = headers.get("sec-websocket-protocol", "")

    def _fill(self) -> None:
        chunk = self.sock.recv(65536)  # socket.timeout past the timeout: the caller's bound
        if not chunk:
            raise ConnectionError("the server closed the connection")
        self._buf += chunk

    def _frame(self) -> tuple[bool, int, bytes] | None:
        """(fin, opcode, payload) of the first whole frame in the buffer, taken out of it; None
        while it is incomplete (so a read that times out mid-frame loses nothing)."""
        b = self._buf
        if len(b) < 2:
            return None
        n, i = b[1] & 0x7F, 2
        if n == 126:
            if len(b) < 4:
                return None
            n, i = struct.unpack_from(">H", b, 2)[0], 4
        elif n == 127:
            if len(b) < 10:
                return None
            n, i = struct.unpack_from(">Q", b, 2)[0], 10
        mask = b""
        if b[1] & 0x80:
            mask, i = b[i:i + 4], i + 4
        if len(b) < i + n:
            return None
        data = b[i:i + n]
        self._buf = b[i + n:]
        if mask:
            data = bytes(x ^ mask[j % 4] for j, x in enumerate(data))
        return bool(b[0] & 0x80), b[0] & 0x0F, data

    def _send(self, opcode: int, data: bytes) -> None:
        mask = os.urandom(4)  # client frames must be masked (RFC 6455 5.3)
        n = len(data)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        with self._send_lock:
            self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def send_json(self, obj: dict) -> None:
        self._send(0x1, json.dumps(obj).encode())

    def recv(self) -> str | MessageData:
        """The next text message (str) or message-data frame; pings answered on the way."""
        payload, opcode = b"", None
        while True:
            f = self._frame()
            if f is None:
                self._fill()
                continue
            fin, op, data = f
            if op == 0x8:
                raise ConnectionError("the server sent close")
            if op == 0x9:
                self._send(0xA, data)
                continue
            if op == 0xA:
                continue
            opcode = op if op else opcode
            payload += data
            if fin:
                break
        if opcode == 0x1:
            return payload.decode()
        if payload[0] != MESSAGE_DATA:
            return MessageData(-payload[0], 0, payload[1:])  # another binary op (time, service reply): not data
        sub, ns = struct.unpack_from("<IQ", payload, 1)
        return MessageData(sub, ns, payload[13:])

    def close(self) -> None:
        try:
            self._send(0x8, struct.pack(">H", 1000))
        except OSError:
            pass
        self.sock.close()

    def __enter__(self) -> "FoxgloveWsClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class Received:
    channel: dict
    """The channel as advertised: id, topic, encoding, schemaName, schemaEncoding, schema."""
    messages: list[MessageData] = field(default_factory=list)


class LiveCollector:
    """A client on a thread: subscribes to every advertised channel whose topic `wanted` accepts
    (as soon as it is advertised) and keeps what arrives, by topic.

    foxglove-sdk 0.30.3 can advertise a channel to a client a moment before it accepts
    subscriptions to it: a subscribe sent at once is then refused with a status "Unknown
    channel ID: N" (seen about once in ten runs on loopback). The collector tries again, a few
    times, as a viewer would."""

    RETRIES = 20

    def __init__(self, host: str, port: int, wanted: Callable[[str], bool], connect_timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + connect_timeout_s
        while True:  # the server may not be up yet (a station still starting)
            try:
                self.client = FoxgloveWsClient(host, port, timeout_s=1.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        self.wanted = wanted
        self.server_info: dict | None = None
        self.by_topic: dict[str, Received] = {}
        """The subscribed channels and what came on each."""
        self.advertised: dict[str, dict] = {}
        """Every channel advertised, by topic."""
        self.ops: list[tuple[str, object]] = []
        """Every JSON operation received: (op, [(channel id, topic)] or the message), for failure messages."""
        self._by_sub: dict[int, str] = {}
        self._retries: dict[int, int] = {}
        self.error: BaseException | None = None
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="live-collector", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.client.recv()
            except socket.timeout:
                continue
            except (OSError, ValueError) as e:
                self.error = e
                return
            if isinstance(m, MessageData):
                with self.lock:
                    topic = self._by_sub.get(m.subscription_id)
                    if topic is not None:
                        self.by_topic[topic].messages.append(m)
                continue
            op = json.loads(m)
            self.ops.append((op.get("op"), [(c.get("id"), c.get("topic")) for c in op.get("channels", [])] or op))
            if op.get("op") == "serverInfo":
                self.server_info = op
            elif op.get("op") == "status" and str(op.get("message", "")).startswith("Unknown channel ID: "):
                self._resubscribe(int(op["message"].rsplit(" ", 1)[1]))
            elif op.get("op") == "advertise":
                subs = []
                with self.lock:
                    for ch in op["channels"]:
                        self.advertised[ch["topic"]] = ch
                        if self.wanted(ch["topic"]) and ch["topic"] not in self.by_topic:
                            sub_id = len(self._by_sub) + 1
                            self._by_sub[sub_id] = ch["topic"]
                            self.by_topic[ch["topic"]] = Received(ch)
                            subs.append({"id": sub_id, "channelId": ch["id"]})
                if subs:
                    self.client.send_json({"op": "subscribe", "subscriptions": subs})

    def _resubscribe(self, channel_id: int) -> None:
        with self.lock:
            sub = next((sid for sid, topic in self._by_sub.items()
                        if self.by_topic[topic].channel["id"] == channel_id), None)
            tries = self._retries.get(channel_id, 0)
            if sub is None or tries >= self.RETRIES:
                return
            self._retries[channel_id] = tries + 1
        time.sleep(0.05)
        self.client.send_json({"op": "subscribe", "subscriptions": [{"id": sub, "channelId": channel_id}]})

    def messages(self, topic: str) -> list[MessageData]:
        with self.lock:
            r = self.by_topic.get(topic)
            return list(r.messages) if r is not None else []

    def topics(self) -> list[str]:
        with self.lock:
            return sorted(self.by_topic)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5.0)
        self.client.close()
