"""`StationRecorder`: what flows through a station, to MCAP and/or a live view, off the station's threads.

Who calls what:
- Zenoh's threads: `offer_sample(key, payload)` for every put on `keys.RECORDED` (the
  recorder taps the station's own session, so the station's puts are seen too);
- the station's loop: `offer_round(...)` after each planned round (the fused map and the plan
  are station state, not on the wire);
- any thread that logs under `ground_station`: a logging handler, `offer_log`.
Every offer only appends to a bounded queue (messages and bytes) and returns: when it is
full the item is dropped and counted (`stats.dropped`), nothing ever waits for the disk. One
writer thread owns the Foxglove channels, the sinks and the per-drone state it derives (last
position, track), converts (`foxglove_msgs`) and logs each message once; foxglove-sdk hands it
to every sink (`sinks`): an MCAP file (`[recording] path`) and/or a Foxglove WebSocket server
(`[live]`, `live.LiveSink`), so both carry the same channels. A Foxglove message that no sink
takes (live only, nobody subscribed) is not built. Log times come from one clock read inside
the queue's lock, so they never go back in the file, whatever thread offered. Files are
bounded: a segment is closed and the next begun past `max_file_mb`, and only the newest
`max_files` segments are kept. `close()` drains the queue, closes the file and stops the
server, so a station stopped by SIGTERM leaves a readable recording.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import foxglove
import numpy as np
from foxglove.channels import GeoJsonChannel, GridChannel, LocationFixChannel, LogChannel, SceneUpdateChannel

from ground_station.config import LiveConfig, RecordingConfig, StationConfig
from ground_station.phase1.fusion import FireMap
from ground_station.phase1.planner import RoundPlan
from ground_station.recording import foxglove_msgs as fx
from ground_station.recording.format import (
    KEY_METADATA, RAW_ENCODING, RAW_SCHEMA_ENCODING, RAW_SCHEMA_NAME, RAW_SCHEMA_TEXT, TOPIC_DRONES, TOPIC_FIRE_GRID,
    TOPIC_FIRE_MAP, TOPIC_LOG, TOPIC_PLAN, TRAJECTORY_TEMPLATE, fix_topic, raw_topic)
from ground_station.recording.live import LiveSink
from ground_station.recording.sinks import McapSink, Sink
from shared import codec, keys
from shared.activities import Activity
from shared.errors import BadMessage
from shared.geo import SITL_HOME, GeoOrigin
from shared.groups import Group
from shared.ids import hosted_by
from shared.messages import (AgentCommand, AgentStatus, DetectorAnnouncement, PolicyAnnouncement, ReportBatch, SensorReport,
                             StatusBatch, TrajectoryBatch)
from shared.version import SCHEMA_VERSION

log = logging.getLogger(__name__)

SAMPLE, ROUND, LOG, STOP = "sample", "round", "log", "stop"


@dataclass(frozen=True)
class RoundSnapshot:
    """What the loop hands over after a round: copies, so the writer never reads live state."""

    round_s: float
    intensity_u8: np.ndarray
    origin_east_m: float
    origin_north_m: float
    cell_m: float
    activities: list[Activity]
    assignment: dict[str, list[Activity]]
    violations: int


@dataclass
class _Item:
    kind: str
    ns: int
    data: object
    nbytes: int


@dataclass
class RecorderStats:
    offered: int = 0
    samples: int = 0
    """Zenoh samples among `offered` (each put the tap saw)."""
    written: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    """"queue_full" (and "write_failed") -> count."""
    not_converted: int = 0
    """Raw payloads recorded as raw only (undecodable, or not matching their key)."""
    files: list[str] = field(default_factory=list)
    """Every segment opened, oldest first (some may have been deleted since: `deleted`)."""
    deleted: list[str] = field(default_factory=list)
    live: str | None = None
    """The live view's URL (ws://host:port) while it is served."""

    def as_dict(self) -> dict:
        return {"offered": self.offered, "samples": self.samples, "written": self.written, "dropped": dict(self.dropped),
                "not_converted": self.not_converted, "files": list(self.files), "deleted": list(self.deleted),
                "live": self.live}


class _BoundedQueue:
    """FIFO bounded in items and bytes; `push` never waits (False when full)."""

    def __init__(self, max_items: int, max_bytes: int) -> None:
        self.max_items, self.max_bytes = max_items, max_bytes
        self._q: deque[_Item] = deque()
        self._bytes = 0
        self._cv = threading.Condition()
        self._t0_wall = time.time_ns()
        self._t0_mono = time.monotonic_ns()
        self._last_ns = 0

    def push(self, kind: str, data: object, nbytes: int, force: bool = False) -> bool:
        with self._cv:
            if not force and (len(self._q) >= self.max_items or self._bytes + nbytes > self.max_bytes):
                return False
            # Wall time carried by the monotonic clock, read under the lock: log times follow the
            # queue's order and never go back (an NTP step would otherwise reorder the file).
            now = self._t0_wall + (time.monotonic_ns() - self._t0_mono)
            self._last_ns = max(self._last_ns, now)
            self._q.append(_Item(kind, self._last_ns, data, nbytes))
            self._bytes += nbytes
            self._cv.notify()
            return True

    def pop(self, timeout_s: float) -> _Item | None:
        with self._cv:
            if not self._q:
                self._cv.wait(timeout_s)
            if not self._q:
                return None
            item = self._q.popleft()
            self._bytes -= item.nbytes
            return item

    def __len__(self) -> int:
        with self._cv:
            return len(self._q)


class _LogHandler(logging.Handler):
    """Station log lines into the recording (formatted here: the record's args may change)."""

    def __init__(self, recorder: "StationRecorder") -> None:
        super().__init__(level=logging.DEBUG)
        self.recorder = recorder
        self._busy = threading.local()

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(self._busy, "on", False):  # a log line about recording must not recurse
            return
        self._busy.on = True
        try:
            text = record.getMessage()
            if record.exc_info:
                text += "\n" + logging.Formatter().formatException(record.exc_info)
            self.recorder.offer_log(record.levelno, record.name, text, record.pathname, record.lineno)
        except Exception:
            self.handleError(record)
        finally:
            self._busy.on = False


def geo_origin(cfg: RecordingConfig) -> GeoOrigin:
    if cfg.origin_lat_deg is None or cfg.origin_lon_deg is None:
        return GeoOrigin(SITL_HOME.lat_deg, SITL_HOME.lon_deg, SITL_HOME.amsl_m)
    return GeoOrigin(cfg.origin_lat_deg, cfg.origin_lon_deg, cfg.origin_amsl_m)


class StationRecorder:
    def __init__(self, cfg: RecordingConfig, station_id: str, logger_name: str = "ground_station",
                 live: LiveConfig | None = None) -> None:
        """Sinks: the MCAP file when `cfg.path` is set, the live server when `live.enabled`."""
        self.cfg = cfg
        self.station_id = station_id
        self.origin = geo_origin(cfg)
        self.stats = RecorderStats()
        self.mcap = McapSink(cfg, station_id, self.origin, self.stats) if cfg.enabled else None
        self.live = LiveSink(live, station_id) if live is not None and live.enabled else None
        self.sinks: list[Sink] = [s for s in (self.mcap, self.live) if s is not None]
        if not self.sinks:
            raise ValueError("recording.path is empty and live is off: nothing to record to")
        self._q = _BoundedQueue(cfg.queue_max_messages, int(cfg.queue_max_mb * 1024 * 1024))
        self._stats_lock = threading.Lock()
        self._closing = False
        self._thread: threading.Thread | None = None
        self._ctx = foxglove.Context()  # private: channels of two recorders in one process never mix
        self._channels: dict[str, object] = {}
        self._positions: dict[str, tuple[float, float, float]] = {}
        self._groups: dict[str, Group] = {}
        self._tracks: dict[str, deque[tuple[float, float, float]]] = {}
        self._handler = _LogHandler(self)
        self._logger = logging.getLogger(logger_name)
        self._write_failures_logged = False

    @classmethod
    def for_station(cls, cfg: StationConfig) -> "StationRecorder":
        return cls(cfg.recording, cfg.station_id, live=cfg.live)

    # -- lifetime ------------------------------------------------------------------------
    def start(self) -> "StationRecorder":
        """Open the sinks (OSError here, at start, if the file cannot be written; ConfigError if
        the live port cannot be bound) and start the writer thread and the log handler."""
        if self.cfg.origin_lat_deg is None:
            log.warning("recording: no origin_lat_deg/origin_lon_deg set; drones are drawn about ArduPilot SITL's home "
                        "(%.6f, %.6f), right for simulated runs only", self.origin.lat_deg, self.origin.lon_deg)
        opened: list[Sink] = []
        try:
            for sink in self.sinks:
                sink.open(self._ctx)
                opened.append(sink)
        except BaseException:
            for sink in opened:  # neither half-started: no file left open, no port left bound
                sink.close()
            raise
        if self.live is not None:
            self.stats.live = self.live.url
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        self._logger.addHandler(self._handler)
        log.info("recording to %s", " and ".join(s.describe() for s in self.sinks))
        return self

    @property
    def path(self) -> Path | None:
        return self.mcap.path if self.mcap is not None else None

    @property
    def current_file(self) -> Path | None:
        return self.mcap.current_file if self.mcap is not None else None

    def tap(self, transport) -> None:
        """Record every put on `keys.RECORDED` that this transport's session sees (its own too)."""
        for expr in keys.RECORDED:
            transport.subscribe(expr, self.offer_sample)

    def close(self, timeout_s: float = 10.0) -> bool:
        """Stop taking offers, write what is queued, close the file; True if done in time."""
        if self._thread is None:
            return True
        self._logger.removeHandler(self._handler)
        self._closing = True
        self._q.push(STOP, None, 0, force=True)
        self._thread.join(timeout_s)
        done = not self._thread.is_alive()
        if not done:
            log.error("recording: the writer did not finish within %.0f s; %s may be unreadable", timeout_s,
                      self.current_file or "the live view")
        self._thread = None
        return done

    # -- offers (any thread; never wait) ----------------------------------------------------
    def _offer(self, kind: str, data: object, nbytes: int) -> bool:
        if self._closing:
            return False
        ok = self._q.push(kind, data, nbytes)
        with self._stats_lock:
            self.stats.offered += 1
            self.stats.samples += kind == SAMPLE
            if not ok:
                first = "queue_full" not in self.stats.dropped
                self.stats.dropped["queue_full"] = self.stats.dropped.get("queue_full", 0) + 1
        if not ok and first:
            log.warning("recording: the writer's queue is full (%d items / %.0f MB); dropping and counting what comes "
                        "until it drains", self.cfg.queue_max_messages, self.cfg.queue_max_mb)
        return ok

    def offer_sample(self, key: str, payload: bytes) -> bool:
        return self._offer(SAMPLE, (key, payload), len(payload) + len(key))

    def offer_round(self, round_s: float, firemap: FireMap, plan: RoundPlan) -> bool:
        u8 = np.clip(np.rint(firemap.intensity * 255.0), 0, 255).astype(np.uint8)
        snap = RoundSnapshot(round_s, u8, firemap.origin_east_m, firemap.origin_north_m, firemap.cell_m,
                             list(plan.activities), {a: list(v) for a, v in plan.assignment.items()}, int(plan.violations.total))
        return self._offer(ROUND, snap, u8.nbytes + 256 * len(snap.activities))

    def offer_log(self, levelno: int, name: str, text: str, file: str = "", line: int = 0) -> bool:
        return self._offer(LOG, (levelno, name, text, file, line), len(text) + 64)

    @property
    def queued(self) -> int:
        return len(self._q)

    def dropped(self) -> int:
        with self._stats_lock:
            return sum(self.stats.dropped.values())

    # -- the writer thread ---------------------------------------------------------------
    def _run(self) -> None:
        while True:
            item = self._q.pop(0.5)
            if item is None:
                continue
            if item.kind == STOP:
                break
            self._handle(item)
            for sink in self.sinks:
                sink.after_item()
        for sink in self.sinks:
            sink.close()
        self.stats.live = None

    def _handle(self, item: _Item) -> None:
        if self.mcap is not None and not self.mcap.is_open:
            # a segment that could not be opened (full disk; retried on the size check, logged
            # by the sink): the item is not in the file, though the live view still gets it
            self._count_drop("write_failed")
            if self.live is None:
                return
        try:
            n = self._write(item)
            with self._stats_lock:
                self.stats.written += n
        except Exception as e:  # a bad item or a disk error: counted, never the end of the station
            self._count_drop("write_failed")
            if not self._write_failures_logged:
                self._write_failures_logged = True
                log.error("recording: writing a %s item failed (%r); further failures are only counted", item.kind, e)

    def _count_drop(self, why: str) -> None:
        with self._stats_lock:
            self.stats.dropped[why] = self.stats.dropped.get(why, 0) + 1

    def _write(self, item: _Item) -> int:
        if item.kind == SAMPLE:
            key, payload = item.data  # type: ignore[misc]
            return self._write_sample(key, payload, item.ns)
        if item.kind == ROUND:
            return self._write_round(item.data, item.ns)  # type: ignore[arg-type]
        levelno, name, text, file, line = item.data  # type: ignore[misc]
        self._log(levelno, name, text, item.ns, file, line)
        return 1

    def _channel(self, topic: str, make):
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = make()
        return ch

    @staticmethod
    def _emit(ch, build: Callable[[], object], ns: int) -> int:
        """Log `build()` on `ch` if a sink takes it (a file, a subscribed live client); else the
        message is not built at all. 1 if logged."""
        if not ch.has_sinks():
            return 0
        ch.log(build(), log_time=ns)
        return 1

    def _raw_channel(self, key: str):
        return self._channel(raw_topic(key), lambda: foxglove.Channel(
            raw_topic(key), message_encoding=RAW_ENCODING, context=self._ctx, metadata={KEY_METADATA: key},
            schema=foxglove.Schema(name=RAW_SCHEMA_NAME, encoding=RAW_SCHEMA_ENCODING, data=RAW_SCHEMA_TEXT)))

    def _log(self, levelno: int, name: str, text: str, ns: int, file: str = "", line: int = 0) -> None:
        ch = self._channel(TOPIC_LOG, lambda: LogChannel(TOPIC_LOG, context=self._ctx))
        ch.log(fx.log_message(levelno, name, text, ns, file, line), log_time=ns)

    def _write_sample(self, key: str, payload: bytes, ns: int) -> int:
        kind = keys.key_kind(key)
        raw_key = key
        msg = None
        if kind in ("report", "agent_status", "command", "trajectory", "policy", "detector", "report_batch", "status_batch"):
            try:
                msg = codec.decode(payload)
            except BadMessage:
                msg = None
        if kind == "trajectory":
            # one channel per agent: the episode/part suffix comes back from the payload at replay
            stem = key.rsplit("/", 2)[0]
            if isinstance(msg, TrajectoryBatch) and key == keys.agent_trajectory(keys.chunk(key, keys.AGENT_ID_CHUNK), msg.episode, msg.part):
                raw_key = f"{stem}/{TRAJECTORY_TEMPLATE}"
        self._raw_channel(raw_key).log(payload, log_time=ns)
        n = 1
        aid = keys.chunk(key, keys.AGENT_ID_CHUNK) if key.count("/") >= keys.AGENT_ID_CHUNK else ""
        if kind == "report" and isinstance(msg, SensorReport) and msg.agent_id == aid and self._finite_position(msg):
            n += self._fix(msg, ns)
        elif kind in ("report_batch", "status_batch") and isinstance(msg, (ReportBatch, StatusBatch)):
            # a host's batch (schema 1.8): each item of an agent under the key's host, as a single would be
            host = keys.chunk(key, keys.HOST_ID_CHUNK)
            if isinstance(msg, ReportBatch):
                n += sum(self._fix(r, ns) for r in msg.reports if hosted_by(r.agent_id, host) and self._finite_position(r))
            else:
                events = sorted({st.event for st in msg.statuses if hosted_by(st.agent_id, host)})
                self._log(logging.INFO, "agent", f"host {host}: {len(msg.statuses)} agent status(es): {'; '.join(events)}", ns)
                n += 1
        elif isinstance(msg, AgentStatus) and msg.agent_id == aid:
            self._log(logging.INFO, "agent", f"agent {aid}: {msg.event} (state {msg.state})", ns)
            n += 1
        elif isinstance(msg, AgentCommand):
            self._log(logging.WARNING, "command", f"command {msg.command.value} to {msg.agent_id}: {msg.reason}", ns)
            n += 1
        elif isinstance(msg, PolicyAnnouncement):
            m = msg.manifest
            self._log(logging.INFO, "policy", f"policy {m.group.key}/{m.activity_type.key} v{m.version} announced", ns)
            n += 1
        elif isinstance(msg, DetectorAnnouncement):
            self._log(logging.INFO, "detector", f"detector v{msg.manifest.version} announced", ns)
            n += 1
        elif kind == "report":
            with self._stats_lock:
                self.stats.not_converted += 1
        return n

    def _fix(self, msg: SensorReport, ns: int) -> int:
        """A report as its agent's LocationFix (if a sink takes it), and its track point; returns the messages written."""
        aid = msg.agent_id
        ch = self._channel(fix_topic(aid), lambda: LocationFixChannel(fix_topic(aid), context=self._ctx))
        n = self._emit(ch, lambda: fx.location_fix(msg, self.origin, ns), ns)
        pos = (msg.east_m, msg.north_m, msg.up_m)  # the scenes need it, whoever watches the fix
        self._positions[aid] = pos
        self._groups[aid] = msg.group
        self._tracks.setdefault(aid, deque(maxlen=self.cfg.track_points)).append(pos)
        return n

    @staticmethod
    def _finite_position(r: SensorReport) -> bool:
        return all(math.isfinite(v) for v in (r.east_m, r.north_m, r.up_m, r.vel_east_mps, r.vel_north_mps))

    def _write_round(self, snap: RoundSnapshot, ns: int) -> int:
        ctx = self._ctx
        grid = self._channel(TOPIC_FIRE_GRID, lambda: GridChannel(TOPIC_FIRE_GRID, context=ctx))
        n = self._emit(grid, lambda: fx.fire_grid(snap.intensity_u8, snap.origin_east_m, snap.origin_north_m,
                                                  snap.cell_m, ns), ns)
        geo_ch = self._channel(TOPIC_FIRE_MAP, lambda: GeoJsonChannel(TOPIC_FIRE_MAP, context=ctx))
        left_out = 0
        if geo_ch.has_sinks():
            geo, left_out = fx.fire_geojson(snap.intensity_u8, snap.origin_east_m, snap.origin_north_m, snap.cell_m,
                                            self.origin, self.cfg.fire_threshold, self.cfg.max_fire_polygons)
            geo_ch.log(geo, log_time=ns)
            n += 1
        plan = self._channel(TOPIC_PLAN, lambda: SceneUpdateChannel(TOPIC_PLAN, context=ctx))
        n += self._emit(plan, lambda: fx.plan_scene(snap.activities, snap.assignment, self._positions, ns), ns)
        drones = self._channel(TOPIC_DRONES, lambda: SceneUpdateChannel(TOPIC_DRONES, context=ctx))
        n += self._emit(drones, lambda: fx.drone_scene(self._tracks, self._groups, ns), ns)
        assigned = sum(1 for v in snap.assignment.values() if v)
        extra = f"; {left_out} burning cells not drawn on the map layer" if left_out else ""
        self._log(logging.INFO, "round", f"round {snap.round_s:.1f} s planned: {len(snap.activities)} activities, "
                                         f"{assigned} drones assigned, {snap.violations} violations{extra}", ns)
        return n + 1
