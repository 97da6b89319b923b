"""Where frames come from, behind one small protocol, and the camera model that places pixels
on the ground.

`CameraSource.read()` returns the next `Frame` (uint8 RGB, a timestamp, and the pose where
the source knows it) or None when no frame arrived in time / the source is exhausted. The
agent never blocks on a camera longer than the source's timeout: a drone whose camera
stalls keeps flying and reports no fire until frames come back.

Sources here: `OpenCVCamera` (a V4L2 device index or path, a GStreamer pipeline string or a
URL), `Picamera2Source` in `picamera2_source` (the Pi's CSI camera through libcamera),
`ImageFolderSource`, `VideoFileSource` and `McapImageSource` (foxglove.CompressedImage /
foxglove.RawImage channels of an MCAP recording; the `mcap` package is imported lazily,
since the edge extra does not ship it). The simulated source lives in `sim.camera`
(`SimulatedCameraSource`): the agent only defines the protocol.

Camera model (`NadirPinholeCamera`): an ideal pinhole looking straight down from `alt_m`
above flat ground (a gimbal holds it nadir). Pixel centres sit at integer coordinates,
u to the right, v down; the principal point is the image centre ((W-1)/2, (H-1)/2); the
focal length f = (W/2) / tan(fov/2), so the ground footprint is 2 * alt * tan(fov/2)
wide. `yaw_deg` is the compass heading of the image's top edge (clockwise from north):
at yaw 0 the image top is north and its right edge east.
"""

from __future__ import annotations

import base64
import json
import logging
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from shared.errors import FirefleetError

log = logging.getLogger(__name__)


class CameraError(FirefleetError):
    """A camera source cannot be opened or read."""

    default_message = "camera error"


# ---------------------------------------------------------------------------------------
# Camera model
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraPose:
    """Where the camera is: east/north of the local frame (m), height above ground (m), heading."""

    east_m: float
    north_m: float
    alt_m: float
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class NadirPinholeCamera:
    """An ideal nadir pinhole camera over flat ground (see the module docstring)."""

    width_px: int = 384
    height_px: int = 384
    fov_deg: float = 70.0
    """Horizontal field of view."""

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"image size must be positive, got {self.width_px}x{self.height_px}")
        if not 0.0 < self.fov_deg < 179.0:
            raise ValueError(f"fov_deg must be in (0, 179), got {self.fov_deg}")

    @property
    def focal_px(self) -> float:
        return (self.width_px / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def principal_point(self) -> tuple[float, float]:
        return (self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0

    def gsd_m(self, alt_m: float) -> float:
        """Ground sampling distance: metres of ground per pixel at this height."""
        return alt_m / self.focal_px

    def footprint_m(self, alt_m: float) -> tuple[float, float]:
        """(width, height) of the ground the image covers: 2 * alt * tan(fov/2) across."""
        g = self.gsd_m(alt_m)
        return self.width_px * g, self.height_px * g

    def affine(self, pose: CameraPose) -> np.ndarray:
        """2x3 matrix A with [east, north] = A @ [u, v, 1] (a nadir camera maps affinely)."""
        if not pose.alt_m > 0:
            raise ValueError(f"camera altitude must be > 0, got {pose.alt_m}")
        g = self.gsd_m(pose.alt_m)
        cx, cy = self.principal_point
        psi = math.radians(pose.yaw_deg)
        c, s = math.cos(psi), math.sin(psi)
        # right = (cos, -sin), forward (image up) = (sin, cos) in (east, north).
        # east  = e0 + g*(u-cx)*c + g*(cy-v)*s ; north = n0 - g*(u-cx)*s + g*(cy-v)*c
        return np.array([
            [g * c, -g * s, pose.east_m - g * cx * c + g * cy * s],
            [-g * s, -g * c, pose.north_m + g * cx * s + g * cy * c],
        ])

    def pixel_to_ground(self, u, v, pose: CameraPose) -> tuple[np.ndarray, np.ndarray]:
        """(east, north) in metres of pixel coordinates (u, v); arrays broadcast."""
        a = self.affine(pose)
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        return a[0, 0] * u + a[0, 1] * v + a[0, 2], a[1, 0] * u + a[1, 1] * v + a[1, 2]

    def ground_to_pixel(self, east, north, pose: CameraPose) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) pixel coordinates of ground points; may fall outside the image."""
        if not pose.alt_m > 0:
            raise ValueError(f"camera altitude must be > 0, got {pose.alt_m}")
        f = self.focal_px
        cx, cy = self.principal_point
        psi = math.radians(pose.yaw_deg)
        c, s = math.cos(psi), math.sin(psi)
        de = np.asarray(east, dtype=np.float64) - pose.east_m
        dn = np.asarray(north, dtype=np.float64) - pose.north_m
        right = de * c - dn * s
        forward = de * s + dn * c
        k = f / pose.alt_m
        return cx + right * k, cy - forward * k


# ---------------------------------------------------------------------------------------
# Frames and the source protocol
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Frame:
    """One camera frame: (H, W, 3) uint8 RGB, capture time, and the pose if the source knows it."""

    rgb: np.ndarray
    t_s: float
    pose: CameraPose | None = None
    index: int = 0


class CameraSource(Protocol):
    def read(self) -> Frame | None:
        """The next frame, or None if none arrived in time or the source is exhausted."""
        ...

    def close(self) -> None: ...


class _Closing:
    """Context-manager support for the concrete sources."""

    def close(self) -> None:  # pragma: no cover - overridden
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _bgr_to_rgb(img: np.ndarray) -> np.ndarray:
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class OpenCVCamera(_Closing):
    """A live camera through cv2.VideoCapture: a V4L2/CSI device index, a device path, or a
    GStreamer pipeline string (anything containing '!', e.g. a libcamerasrc pipeline ending
    in appsink).

    A background thread grabs continuously and keeps only the newest frame: `read()` then
    returns the latest image (never a stale queued one) and waits at most `read_timeout_s`
    for a fresh frame, returning None on timeout -- cv2's own read() can block for seconds
    on a wedged USB/CSI camera, and the agent loop must not.
    """

    def __init__(
        self,
        device: int | str = 0,
        width: int | None = None,
        height: int | None = None,
        fps: float | None = None,
        read_timeout_s: float = 1.0,
        open_timeout_s: float = 5.0,
    ) -> None:
        self.device = device
        self.read_timeout_s = float(read_timeout_s)
        if isinstance(device, str) and "!" in device:
            api = cv2.CAP_GSTREAMER
        elif isinstance(device, int) or (isinstance(device, str) and device.startswith("/dev/video")):
            api = cv2.CAP_V4L2
        else:
            api = cv2.CAP_ANY
        self._cap = cv2.VideoCapture(device, api)
        if not self._cap.isOpened():
            raise CameraError(f"cannot open camera {device!r}")
        for prop, val in ((cv2.CAP_PROP_FRAME_WIDTH, width), (cv2.CAP_PROP_FRAME_HEIGHT, height), (cv2.CAP_PROP_FPS, fps)):
            if val is not None:
                self._cap.set(prop, float(val))
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._seq = 0
        self._delivered = 0
        self._stop = threading.Event()
        self._timeouts = 0
        self._thread = threading.Thread(target=self._grab_loop, name=f"camera-{device}", daemon=True)
        self._thread.start()
        with self._cond:
            if not self._cond.wait_for(lambda: self._seq > 0 or self._stop.is_set(), timeout=open_timeout_s):
                log.warning("camera %r: no frame within %.1f s of opening", device, open_timeout_s)

    def _grab_loop(self) -> None:
        while not self._stop.is_set():
            ok, img = self._cap.read()
            if not ok or img is None:
                time.sleep(0.01)  # device hiccup: retry without spinning a core
                continue
            frame = Frame(_bgr_to_rgb(img), time.monotonic(), None, self._seq)
            with self._cond:
                self._latest = frame
                self._seq += 1
                self._cond.notify_all()

    def read(self) -> Frame | None:
        with self._cond:
            fresh = self._cond.wait_for(lambda: self._seq > self._delivered, timeout=self.read_timeout_s)
            if not fresh:
                self._timeouts += 1
                if self._timeouts == 1 or self._timeouts % 100 == 0:
                    log.warning("camera %r: no new frame within %.2f s (%d timeouts)", self.device, self.read_timeout_s,
                                self._timeouts)
                return None
            self._delivered = self._seq
            return self._latest

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._cap.release()


_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


class ImageFolderSource(_Closing):
    """Images of a folder in name order; `fps` sets the timestamps; `loop` restarts at the end."""

    def __init__(self, folder: str | Path, fps: float = 1.0, loop: bool = False) -> None:
        self.folder = Path(folder)
        self.paths = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
        if not self.paths:
            raise CameraError(f"no images in {self.folder}")
        self.fps = float(fps)
        self.loop = loop
        self._i = 0

    def read(self) -> Frame | None:
        for _ in range(len(self.paths)):  # bounded: a folder of unreadable files ends, not spins
            if self._i >= len(self.paths):
                if not self.loop:
                    return None
                self._i = 0
            i = self._i
            self._i += 1
            img = cv2.imread(str(self.paths[i]), cv2.IMREAD_UNCHANGED)
            if img is None:
                log.warning("skipping unreadable image %s", self.paths[i])
                continue
            if img.dtype != np.uint8:  # 16-bit PNG/TIFF: keep the top byte
                img = (img >> 8).astype(np.uint8)
            return Frame(_bgr_to_rgb(img), i / self.fps, None, i)
        return None


class VideoFileSource(_Closing):
    """Frames of a video file (anything cv2 can decode); timestamps from the container."""

    def __init__(self, path: str | Path, loop: bool = False) -> None:
        self.path = Path(path)
        self.loop = loop
        self._cap = cv2.VideoCapture(str(self.path))
        if not self._cap.isOpened():
            raise CameraError(f"cannot open video {self.path}")
        self._i = 0

    def read(self) -> Frame | None:
        ok, img = self._cap.read()
        if not ok and self.loop and self._i > 0:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, img = self._cap.read()
        if not ok or img is None:
            return None
        t = float(self._cap.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0
        frame = Frame(_bgr_to_rgb(img), t, None, self._i)
        self._i += 1
        return frame

    def close(self) -> None:
        self._cap.release()


# ---------------------------------------------------------------------------------------
# MCAP
# ---------------------------------------------------------------------------------------

_MCAP_SCHEMAS = ("foxglove.CompressedImage", "foxglove.RawImage")


def _pb_fields(buf: bytes) -> dict[int, list]:
    """A minimal protobuf wire-format reader: field number -> values (varints as int,
    length-delimited as bytes). Enough for the two foxglove image messages, so the edge
    install needs no protobuf runtime or generated classes."""
    out: dict[int, list] = {}
    i, n = 0, len(buf)

    def varint() -> int:
        nonlocal i
        shift = result = 0
        while True:
            if i >= n:
                raise ValueError("truncated varint")
            b = buf[i]
            i += 1
            result |= (b & 0x7F) << shift
            if not b & 0x80:
                return result
            shift += 7

    while i < n:
        key = varint()
        field, wire = key >> 3, key & 7
        if wire == 0:
            val: object = varint()
        elif wire == 2:
            ln = varint()
            val = bytes(buf[i : i + ln])
            i += ln
        elif wire == 1:
            val = bytes(buf[i : i + 8])
            i += 8
        elif wire == 5:
            val = bytes(buf[i : i + 4])
            i += 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        out.setdefault(field, []).append(val)
    return out


def _pb_timestamp(raw: bytes | None) -> float | None:
    if not raw:
        return None
    f = _pb_fields(raw)
    return float(f.get(1, [0])[0]) + float(f.get(2, [0])[0]) * 1e-9


def _decode_raw(width: int, height: int, encoding: str, step: int, data: bytes) -> np.ndarray:
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3}.get(encoding)
    if channels is None:
        raise ValueError(f"unsupported raw image encoding {encoding!r}")
    step = step or width * channels
    arr = np.frombuffer(data, np.uint8)[: height * step].reshape(height, step)[:, : width * channels]
    img = arr.reshape(height, width, channels) if channels > 1 else arr.reshape(height, width)
    if encoding in ("rgb8",):
        return np.ascontiguousarray(img)
    if encoding == "rgba8":
        return cv2.cvtColor(img, cv2.COLOR_RGBA2RGB)
    return _bgr_to_rgb(np.ascontiguousarray(img))


class McapImageSource(_Closing):
    """Image messages of an MCAP recording, in log-time order.

    Reads channels whose schema is foxglove.CompressedImage (JPEG/PNG/WebP bytes) or
    foxglove.RawImage, encoded as protobuf or JSON (the two encodings Foxglove writes).
    `topics` restricts the channels read; `t_s` is the message's own timestamp, else log time.
    """

    def __init__(self, path: str | Path, topics: list[str] | None = None) -> None:
        try:
            from mcap.reader import make_reader  # lazy: not part of the edge extra
        except ImportError as e:  # pragma: no cover - depends on the install
            raise CameraError("McapImageSource needs the `mcap` package (pip install mcap)") from e
        self.path = Path(path)
        self._fh = open(self.path, "rb")
        self._reader = make_reader(self._fh)
        self._topics = topics
        self._it: Iterator | None = None
        self._i = 0
        self.skipped = 0

    def _messages(self) -> Iterator:
        for schema, channel, message in self._reader.iter_messages(topics=self._topics, log_time_order=True):
            if schema is None or schema.name not in _MCAP_SCHEMAS:
                continue
            yield schema, channel, message

    def read(self) -> Frame | None:
        if self._it is None:
            self._it = self._messages()
        for schema, channel, message in self._it:
            try:
                rgb, t = self._decode(schema.name, channel.message_encoding, message.data)
            except (ValueError, KeyError, cv2.error) as e:
                self.skipped += 1
                if self.skipped == 1:
                    log.warning("mcap %s: skipping undecodable image on %s: %s", self.path.name, channel.topic, e)
                continue
            frame = Frame(rgb, t if t is not None else message.log_time * 1e-9, None, self._i)
            self._i += 1
            return frame
        return None

    @staticmethod
    def _decode(schema: str, encoding: str, data: bytes) -> tuple[np.ndarray, float | None]:
        if encoding == "json":
            d = json.loads(data)
            ts = d.get("timestamp")
            t = float(ts.get("sec", 0)) + float(ts.get("nsec", 0)) * 1e-9 if isinstance(ts, dict) else None
            payload = base64.b64decode(d.get("data", ""))
            if schema == "foxglove.CompressedImage":
                return _imdecode(payload), t
            return _decode_raw(int(d["width"]), int(d["height"]), str(d["encoding"]), int(d.get("step", 0)), payload), t
        if encoding == "protobuf":
            f = _pb_fields(data)
            t = _pb_timestamp(f.get(1, [None])[0])
            if schema == "foxglove.CompressedImage":  # timestamp=1, data=2, format=3, frame_id=4
                return _imdecode(f.get(2, [b""])[0]), t
            # RawImage: timestamp=1, width=2, height=3, encoding=4, step=5, data=6, frame_id=7
            return _decode_raw(int(f[2][0]), int(f[3][0]), f[4][0].decode(), int(f.get(5, [0])[0]), f[6][0]), t
        raise ValueError(f"unsupported message encoding {encoding!r}")

    def close(self) -> None:
        self._fh.close()


def _imdecode(payload: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("image bytes do not decode")
    return _bgr_to_rgb(img)


# ---------------------------------------------------------------------------------------
# From a config string
# ---------------------------------------------------------------------------------------


def open_camera_source(source: str, *, width_px: int = 0, height_px: int = 0, read_timeout_s: float = 1.0,
                       loop: bool = False) -> CameraSource:
    """The source a config's `camera.source` names (see `edge_agent.config.CameraSection`).

    "picamera2" (or "picamera2:N") is the Pi camera through Picamera2; an integer is a device
    index; "/dev/video*", a GStreamer pipeline (contains "!") or a URL ("scheme://") is opened
    live with OpenCV; an existing directory is an image folder;
    a ".mcap" file a recording; any other existing file a video. Raises CameraError when
    the source cannot be opened (a typo in a path is not a live camera)."""
    s = source.strip()
    if not s:
        raise CameraError("no camera source given")
    from edge_agent.perception.picamera2_source import Picamera2Settings, Picamera2Source, parse_picamera2_source

    camera_num = parse_picamera2_source(s)
    if camera_num is not None:  # before paths: "picamera2" is a reserved name, not a file
        return Picamera2Source(Picamera2Settings(camera_num, width_px or None, height_px or None, read_timeout_s))
    live = dict(width=width_px or None, height=height_px or None, read_timeout_s=read_timeout_s)
    if s.isdigit():
        return OpenCVCamera(int(s), **live)
    if "!" in s or s.startswith("/dev/video") or "://" in s:
        return OpenCVCamera(s, **live)
    path = Path(s).expanduser()
    if path.is_dir():
        return ImageFolderSource(path, loop=loop)
    if path.is_file():
        if path.suffix.lower() == ".mcap":
            return McapImageSource(path)
        return VideoFileSource(path, loop=loop)
    raise CameraError(f"camera source {source!r}: no such device, directory or file")
