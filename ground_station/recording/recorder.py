"""`StationRecorder`: what flows through a station, to MCAP, off the station's threads.

Who calls what:
- Zenoh's threads: `offer_sample(key, payload)` for every put on `keys.RECORDED` (the
  recorder taps the station's own session, so the station's puts are seen too);
- the station's loop: `offer_round(...)` after each planned round (the fused map and the plan
  are station state, not on the wire);
- any thread that logs under `ground_station`: a logging handler, `offer_log`.
Every offer only appends to a bounded queue (messages and bytes) and returns: when it is
full the item is dropped and counted (`stats.dropped`), nothing ever waits for the disk. One
writer thread owns the MCAP file, the Foxglove channels and the per-drone state it derives
(last position, track), converts (`foxglove_msgs`) and writes. Log times come from one clock
read inside the queue's lock, so they never go back in the file, whatever thread offered.
Files are bounded: a segment is closed and the next begun past `max_file_mb`, and only the
newest `max_files` segments are kept. `close()` drains the queue and closes the file, so a
station stopped by SIGTERM leaves a readable recording.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import foxglove
import numpy as np
from foxglove.channels import GeoJsonChannel, GridChannel, LocationFixChannel, LogChannel, SceneUpdateChannel
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from ground_station.config import RecordingConfig
from ground_station.phase1.fusion import FireMap
from ground_station.phase1.planner import RoundPlan
from ground_station.recording import foxglove_msgs as fx
from ground_station.recording.format import (
    KEY_METADATA, RAW_ENCODING, RAW_SCHEMA_ENCODING, RAW_SCHEMA_NAME, RAW_SCHEMA_TEXT, TOPIC_DRONES, TOPIC_FIRE_GRID,
    TOPIC_FIRE_MAP, TOPIC_LOG, TOPIC_PLAN, TRAJECTORY_TEMPLATE, existing_segments, fix_topic, raw_topic, segment_path)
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

    def as_dict(self) -> dict:
        return {"offered": self.offered, "samples": self.samples, "written": self.written, "dropped": dict(self.dropped),
                "not_converted": self.not_converted, "files": list(self.files), "deleted": list(self.deleted)}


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
    def __init__(self, cfg: RecordingConfig, station_id: str, logger_name: str = "ground_station") -> None:
        if not cfg.enabled:
            raise ValueError("recording.path is empty: nothing to record to")
        self.cfg = cfg
        self.station_id = station_id
        self.path = Path(cfg.path)
        self.origin = geo_origin(cfg)
        self.stats = RecorderStats()
        self._q = _BoundedQueue(cfg.queue_max_messages, int(cfg.queue_max_mb * 1024 * 1024))
        self._stats_lock = threading.Lock()
        self._closing = False
        self._thread: threading.Thread | None = None
        self._ctx = foxglove.Context()  # private: channels of two recorders in one process never mix
        self._channels: dict[str, object] = {}
        self._writer = None
        self._segment = -1
        self._since_size_check = 0
        self._positions: dict[str, tuple[float, float, float]] = {}
        self._groups: dict[str, Group] = {}
        self._tracks: dict[str, deque[tuple[float, float, float]]] = {}
        self._handler = _LogHandler(self)
        self._logger = logging.getLogger(logger_name)
        self._write_failures_logged = False

    # -- lifetime ------------------------------------------------------------------------
    def start(self) -> "StationRecorder":
        """Open the first segment (OSError here, at start, if the path cannot be written) and
        start the writer thread and the log handler."""
        if self.cfg.origin_lat_deg is None:
            log.warning("recording: no origin_lat_deg/origin_lon_deg set; drones are drawn about ArduPilot SITL's home "
                        "(%.6f, %.6f), right for simulated runs only", self.origin.lat_deg, self.origin.lon_deg)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        old = existing_segments(self.path)
        if self.cfg.overwrite:
            for p in old.values():
                p.unlink(missing_ok=True)
            old = {}
        self._open_segment(max(old) + 1 if old else 0, old)
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        self._logger.addHandler(self._handler)
        log.info("recording to %s (segments of %.0f MB, the newest %d kept)", self.current_file, self.cfg.max_file_mb,
                 self.cfg.max_files)
        return self

    @property
    def current_file(self) -> Path:
        return segment_path(self.path, self._segment)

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
            log.error("recording: the writer did not finish within %.0f s; %s may be unreadable", timeout_s, self.current_file)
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
            try:
                n = self._write(item)
                with self._stats_lock:
                    self.stats.written += n
            except Exception as e:  # a bad item or a disk error: counted, never the end of the station
                with self._stats_lock:
                    self.stats.dropped["write_failed"] = self.stats.dropped.get("write_failed", 0) + 1
                if not self._write_failures_logged:
                    self._write_failures_logged = True
                    log.error("recording: writing a %s item failed (%r); further failures are only counted", item.kind, e)
            self._maybe_rotate()
        self._close_writer()

    def _write(self, item: _Item) -> int:
        if self._writer is None:  # a segment that could not be opened (full disk): retried on the size check
            raise OSError("no recording file is open")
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
        """A report as its agent's LocationFix, and its track point; returns the messages written."""
        aid = msg.agent_id
        self._channel(fix_topic(aid), lambda: LocationFixChannel(fix_topic(aid), context=self._ctx)).log(
            fx.location_fix(msg, self.origin, ns), log_time=ns)
        pos = (msg.east_m, msg.north_m, msg.up_m)
        self._positions[aid] = pos
        self._groups[aid] = msg.group
        self._tracks.setdefault(aid, deque(maxlen=self.cfg.track_points)).append(pos)
        return 1

    @staticmethod
    def _finite_position(r: SensorReport) -> bool:
        return all(math.isfinite(v) for v in (r.east_m, r.north_m, r.up_m, r.vel_east_mps, r.vel_north_mps))

    def _write_round(self, snap: RoundSnapshot, ns: int) -> int:
        ctx = self._ctx
        self._channel(TOPIC_FIRE_GRID, lambda: GridChannel(TOPIC_FIRE_GRID, context=ctx)).log(
            fx.fire_grid(snap.intensity_u8, snap.origin_east_m, snap.origin_north_m, snap.cell_m, ns), log_time=ns)
        geo, left_out = fx.fire_geojson(snap.intensity_u8, snap.origin_east_m, snap.origin_north_m, snap.cell_m, self.origin,
                                        self.cfg.fire_threshold, self.cfg.max_fire_polygons)
        self._channel(TOPIC_FIRE_MAP, lambda: GeoJsonChannel(TOPIC_FIRE_MAP, context=ctx)).log(geo, log_time=ns)
        self._channel(TOPIC_PLAN, lambda: SceneUpdateChannel(TOPIC_PLAN, context=ctx)).log(
            fx.plan_scene(snap.activities, snap.assignment, self._positions, ns), log_time=ns)
        self._channel(TOPIC_DRONES, lambda: SceneUpdateChannel(TOPIC_DRONES, context=ctx)).log(
            fx.drone_scene(self._tracks, self._groups, ns), log_time=ns)
        assigned = sum(1 for v in snap.assignment.values() if v)
        extra = f"; {left_out} burning cells not drawn on the map layer" if left_out else ""
        self._log(logging.INFO, "round", f"round {snap.round_s:.1f} s planned: {len(snap.activities)} activities, "
                                         f"{assigned} drones assigned, {snap.violations} violations{extra}", ns)
        return 5

    # -- files ---------------------------------------------------------------------------
    def _open_segment(self, index: int, existing: dict[int, Path]) -> None:
        path = segment_path(self.path, index)
        opts = MCAPWriteOptions(compression=MCAPCompression.Zstd, chunk_size=self.cfg.chunk_kb * 1024,
                                compression_threads=0)  # no zstd thread pool: a 2-core station has no core to spare
        self._writer = foxglove.open_mcap(path, allow_overwrite=True, context=self._ctx, writer_options=opts)
        self._segment = index
        self._since_size_check = 0
        self._writer.write_metadata("firefleet", {
            "station_id": self.station_id, "schema_version": ".".join(map(str, SCHEMA_VERSION)),
            "segment": str(index), "frame": "enu: metres east, north, up about the incident origin",
            "origin_lat_deg": repr(self.origin.lat_deg), "origin_lon_deg": repr(self.origin.lon_deg),
            "origin_amsl_m": repr(self.origin.amsl_m),
            "origin_configured": str(self.cfg.origin_lat_deg is not None).lower()})
        self.stats.files.append(str(path))
        existing = {**existing, index: path}
        for i in sorted(existing):
            if i <= index - self.cfg.max_files:  # bounded disk: only the newest max_files segments stay
                existing[i].unlink(missing_ok=True)
                self.stats.deleted.append(str(existing[i]))

    def _maybe_rotate(self) -> None:
        self._since_size_check += 1
        if self._since_size_check < 64:  # a stat() per item would cost more than the write
            return
        self._since_size_check = 0
        try:
            if self._writer is not None and self.current_file.stat().st_size < self.cfg.max_file_mb * 1024 * 1024:
                return
            self._close_writer()
            self._open_segment(self._segment + 1, existing_segments(self.path))
        except Exception as e:  # foxglove raises its own error types for I/O failures
            if not self._write_failures_logged:
                self._write_failures_logged = True
                log.error("recording: cannot open the next segment of %s (%s); retrying, what comes meanwhile is "
                          "counted as write_failed", self.path, e)

    def _close_writer(self) -> None:
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception as e:
                log.error("recording: closing %s failed: %r", self.current_file, e)
            self._writer = None
