"""`firefleet replay FILE`: a recording's raw Zenoh payloads put back on their original keys.

Only the raw channels (`format.RAW_PREFIX`) are replayed: they hold the exact msgpack bytes
and the key; the Foxglove channels are views of them. Messages go out in log-time order,
paced by the recorded log times divided by `--speed`, each with the QoS `shared.keys` fixes
for its key. The whole file is read once before the first put, so a truncated or corrupt
file publishes nothing and is one line on stderr (exit 2). Keys outside Firefleet's tree, and
the simulator's `sim/**`, are never published. Loopback by default: a peer session that
connects to tcp/127.0.0.1:7447 (where `firefleet ground` listens), waiting (bounded) until it
is connected. Signed messages keep their signatures and sequence numbers, so agents refuse
replayed assignments and commands as replays; a station ingests replayed reports and uploads.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from ground_station.recording.format import KEY_METADATA, RAW_PREFIX, TRAJECTORY_TEMPLATE
from shared import codec, keys
from shared.cliutil import LOG_LEVELS, OneLineParser, fail, positive_float, stop_on_signals
from shared.errors import BadMessage, TransportError
from shared.messages import TrajectoryBatch
from shared.transport import TransportConfig, ZenohTransport

log = logging.getLogger(__name__)


class RecordingError(Exception):
    """The file is not a readable Firefleet recording (one line, names the file)."""


@dataclass(frozen=True)
class RawMessage:
    log_time_ns: int
    key: str
    payload: bytes


@dataclass
class ReplayResult:
    published: int = 0
    per_key: Counter = field(default_factory=Counter)
    skipped: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0
    stopped: bool = False


def _resolve_key(template: str, payload: bytes) -> str | None:
    """The concrete key of a raw message; trajectory channels fill episode/part from the payload."""
    if not template.endswith(TRAJECTORY_TEMPLATE):
        return template
    try:
        batch = codec.decode(payload)
    except BadMessage:
        return None
    if not isinstance(batch, TrajectoryBatch):
        return None
    return template[: -len(TRAJECTORY_TEMPLATE)] + f"{int(batch.episode)}/{int(batch.part)}"


def iter_raw(path: Path) -> Iterator[RawMessage]:
    """The raw messages of a recording in log-time order; RecordingError if it does not read
    to its end (truncated, corrupt, not MCAP)."""
    from mcap.reader import make_reader  # lazy: the ground extra has it, `firefleet --help` needs none

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(log_time_order=True):
                if not channel.topic.startswith(RAW_PREFIX):
                    continue
                key = channel.metadata.get(KEY_METADATA) or channel.topic[len(RAW_PREFIX):]
                yield RawMessage(int(message.log_time), key, bytes(message.data))
    except OSError as e:
        raise RecordingError(f"{path}: {e.strerror or e}") from None
    except Exception as e:  # the mcap reader raises many types (EndOfFile, InvalidMagic, struct.error...)
        text = " ".join(str(e).split())[:200] or type(e).__name__
        raise RecordingError(f"{path}: not a readable MCAP recording (truncated or corrupt?): {type(e).__name__}: {text}") from None


def check_recording(path: Path) -> tuple[int, int]:
    """Read the whole file once: (raw messages, distinct keys); RecordingError if unreadable."""
    n, seen = 0, set()
    for m in iter_raw(path):
        n += 1
        seen.add(m.key)
    return n, len(seen)


def replay(path: Path, put: Callable[[str, bytes, keys.QoS], None], speed: float = 1.0,
           stop: threading.Event | None = None, kinds: set[str] | None = None) -> ReplayResult:
    """Put every raw message of `path` with `put(key, payload, qos)`, paced by log time / speed.
    `kinds`: only keys of these `keys.key_kind`s (None: all)."""
    if not speed > 0:
        raise ValueError("speed must be > 0")
    check_recording(path)  # nothing goes out from a file that does not read to its end
    res = ReplayResult()
    stop = stop or threading.Event()
    t0 = time.monotonic()
    first_ns: int | None = None
    for m in iter_raw(path):
        if stop.is_set():
            res.stopped = True
            break
        key = _resolve_key(m.key, m.payload)
        qos = keys.qos_for_key(key) if key else None
        kind = keys.key_kind(key) if key else ""
        why = "bad_key" if qos is None else ("filtered" if kinds is not None and kind not in kinds else "")
        if why:
            res.skipped[why] = res.skipped.get(why, 0) + 1
            continue
        if first_ns is None:
            first_ns = m.log_time_ns
        wait = t0 + (m.log_time_ns - first_ns) / 1e9 / speed - time.monotonic()
        if wait > 0 and stop.wait(wait):
            res.stopped = True
            break
        put(key, m.payload, qos)
        res.published += 1
        res.per_key[key] += 1
    res.seconds = time.monotonic() - t0
    return res


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=(
        "Play a Firefleet MCAP recording back onto Zenoh: every recorded payload on its original key, "
        "paced by the recorded times (docs/recordings.md)."))
    p.add_argument("file", type=Path, help="the recording (.mcap), e.g. runs/demo/run.mcap")
    p.add_argument("--speed", type=positive_float, default=1.0, help="time factor: 2 plays twice as fast (default 1)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (default tcp/127.0.0.1:7447 without --listen/--zenoh-config)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to listen on")
    p.add_argument("--zenoh-config", type=Path, help="Zenoh JSON5 config file (a router client, TLS, credentials)")
    p.add_argument("--only", default="", metavar="KINDS",
                   help="comma-separated key kinds to replay, e.g. report,trajectory (default all)")
    p.add_argument("--wait-s", type=float, default=10.0,
                   help="wait this long for a Zenoh peer or router before the first put (0: do not wait; default 10)")
    p.add_argument("--log-level", default="WARNING", type=str.upper, choices=LOG_LEVELS, help="logging level (default WARNING)")
    return p


KINDS = ("report", "agent_status", "assignment", "command", "trajectory", "policy", "detector", "station_status",
         "report_batch", "status_batch", "assignment_batch")


def main(argv: list[str] | None = None, prog: str = "firefleet replay") -> int:
    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    kinds = {k.strip() for k in args.only.split(",") if k.strip()} or None
    if kinds is not None and not kinds <= set(KINDS):
        return fail(prog, f"--only: unknown kind(s) {sorted(kinds - set(KINDS))}; choose from {', '.join(KINDS)}")
    if not args.file.is_file():
        return fail(prog, f"{args.file}: no such file")
    try:
        n, n_keys = check_recording(args.file)
    except RecordingError as e:
        return fail(prog, e)
    if n == 0:
        return fail(prog, f"{args.file}: no raw Zenoh channels ({RAW_PREFIX}...) to replay; not a Firefleet recording?")
    connect = args.connect if args.connect is not None else ([] if args.listen or args.zenoh_config else ["tcp/127.0.0.1:7447"])
    tcfg = TransportConfig(listen=args.listen, connect=connect, config_file=str(args.zenoh_config) if args.zenoh_config else None)
    stop = stop_on_signals()
    try:
        transport = ZenohTransport(tcfg).open()
    except TransportError as e:
        return fail(prog, e)
    with transport:
        if args.wait_s > 0:
            deadline = time.monotonic() + args.wait_s
            while transport.connected() == 0 and time.monotonic() < deadline and not stop.is_set():
                time.sleep(0.05)
            if transport.connected() == 0:
                return fail(prog, f"no Zenoh peer or router connected within {args.wait_s:g} s "
                                  f"({'; '.join(connect + args.listen) or args.zenoh_config}); nothing replayed", 1)
            time.sleep(0.5)  # the peer's subscriber declarations arrive just after the link
        try:
            res = replay(args.file, transport.put, args.speed, stop, kinds)
        except RecordingError as e:  # the file changed between the check and the replay
            return fail(prog, e)
        time.sleep(0.5)  # let the last puts leave before the session closes
    skipped = ", ".join(f"{k} {v}" for k, v in sorted(res.skipped.items())) or "none"
    print(f"replayed {res.published} of {n} messages on {len(res.per_key)} of {n_keys} keys from {args.file} in {res.seconds:.1f} s "
          f"(skipped: {skipped}){' - stopped' if res.stopped else ''}")
    return 0
