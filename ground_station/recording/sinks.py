"""Where the recorder's channels go: an MCAP file (`McapSink`) or a live server (`live.LiveSink`).

The recorder logs every message once, to channels of its own `foxglove.Context`; foxglove-sdk
hands each one to every sink attached to that context. So the recording and the live view
carry the same channels built by the same code (`recorder`, `foxglove_msgs`), and a sink only
says where they go and how it opens, rotates and closes. Every method but `open` runs on the
recorder's writer thread, so a sink never needs a lock of its own.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from ground_station.config import RecordingConfig
from ground_station.recording.format import existing_segments, segment_path
from shared.geo import GeoOrigin
from shared.version import SCHEMA_VERSION

if TYPE_CHECKING:
    from ground_station.recording.recorder import RecorderStats

log = logging.getLogger(__name__)


class Sink(Protocol):
    def open(self, ctx: foxglove.Context) -> None:
        """Attach to `ctx` (at start, the caller's thread); raises if it cannot (OSError, ConfigError)."""

    def after_item(self) -> None:
        """After each item the writer logged (an MCAP file checks its size here)."""

    def close(self) -> None:
        """After the last item; bounded in time."""

    def describe(self) -> str:
        """Where the channels go, for the log."""


class McapSink:
    """Segments of an MCAP file: `STEM.mcap`, `STEM.1.mcap`, ...; each closed and the next begun
    past `max_file_mb`, only the newest `max_files` kept (`format.segment_path`)."""

    def __init__(self, cfg: RecordingConfig, station_id: str, origin: GeoOrigin, stats: "RecorderStats") -> None:
        self.cfg = cfg
        self.station_id = station_id
        self.origin = origin
        self.stats = stats
        """The recorder's: `files` and `deleted` are this sink's."""
        self.path = Path(cfg.path)
        self._ctx: foxglove.Context | None = None
        self._writer = None
        self._segment = -1
        self._since_size_check = 0
        self._failures_logged = False

    @property
    def current_file(self) -> Path:
        return segment_path(self.path, self._segment)

    @property
    def is_open(self) -> bool:
        """False while a segment could not be opened (a full disk): what comes is not in the file."""
        return self._writer is not None

    def describe(self) -> str:
        return f"{self.current_file} (segments of {self.cfg.max_file_mb:.0f} MB, the newest {self.cfg.max_files} kept)"

    def open(self, ctx: foxglove.Context) -> None:
        """The first segment; OSError here, at start, if the path cannot be written."""
        self._ctx = ctx
        self.path.parent.mkdir(parents=True, exist_ok=True)
        old = existing_segments(self.path)
        if self.cfg.overwrite:
            for p in old.values():
                p.unlink(missing_ok=True)
            old = {}
        self._open_segment(max(old) + 1 if old else 0, old)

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

    def after_item(self) -> None:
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
            if not self._failures_logged:
                self._failures_logged = True
                log.error("recording: cannot open the next segment of %s (%s); retrying, what comes meanwhile is "
                          "counted as write_failed", self.path, e)

    def close(self) -> None:
        self._close_writer()

    def _close_writer(self) -> None:
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception as e:
                log.error("recording: closing %s failed: %r", self.current_file, e)
            self._writer = None
