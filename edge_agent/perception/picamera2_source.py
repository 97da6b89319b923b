"""The Raspberry Pi camera through Picamera2 (libcamera): `camera.source = "picamera2"`.

Why a source of its own: a CSI camera on a Pi is a libcamera device. Its /dev/video* nodes
are the ISP's, not frames OpenCV's V4L2 backend can read, and the aarch64
`opencv-python-headless` wheel has no GStreamer, so a `libcamerasrc` pipeline cannot open
either. Picamera2 is Raspberry Pi's own Python binding; it ships as the Debian package
`python3-picamera2` (not from PyPI: it needs the distribution's libcamera bindings), which a
venv sees only when made with `--system-site-packages` (deploy/rpi/install.sh does).

`picamera2` is imported when the source opens, never at module import: every other install
(the simulator, CI, a USB camera drone) runs without it, and a missing module is one
`CameraError` line saying what to install.

Colour: the main stream is configured as "RGB888", which the Picamera2 manual (section
"Image formats") defines as 24 bits per pixel *ordered [B, G, R]* in memory -- the order
OpenCV calls BGR. `Frame.rgb` is RGB, so each frame is converted exactly as the OpenCV
sources convert theirs.

Like `OpenCVCamera`, a background thread captures continuously and keeps only the newest
frame; `read()` waits at most `read_timeout_s` for one it has not returned yet.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from edge_agent.perception.camera_sources import CameraError, Frame, _bgr_to_rgb, _Closing

log = logging.getLogger(__name__)

PICAMERA2_SOURCE = "picamera2"
"""The `camera.source` value naming the Pi camera; "picamera2:N" picks camera N (a Pi 5 has two connectors)."""
PICAMERA2_FORMAT = "RGB888"
"""Picamera2's name for [B, G, R] bytes per pixel (its manual, "Image formats")."""
INSTALL_HINT = ("sudo apt install python3-picamera2, and make the agent's venv with --system-site-packages "
                "(deploy/rpi/install.sh does; deploy/README.md, \"The Pi camera\")")


def parse_picamera2_source(source: str) -> int | None:
    """The camera number of a "picamera2" / "picamera2:N" source; None for any other source."""
    s = source.strip()
    if s == PICAMERA2_SOURCE:
        return 0
    head, sep, num = s.partition(":")
    if head != PICAMERA2_SOURCE or not sep:
        return None
    if not num.isdigit():
        raise CameraError(f"camera source {source!r}: the camera number after picamera2: must be 0, 1, ...")
    return int(num)


def import_picamera2() -> Any:
    """The `picamera2.Picamera2` class, or a one-line CameraError saying what to install."""
    try:
        from picamera2 import Picamera2
    except ImportError as e:
        raise CameraError(f"camera source \"picamera2\": the picamera2 module is missing ({e}): {INSTALL_HINT}") from None
    except ValueError as e:
        # Debian's python3-simplejpeg (imported by picamera2) is built against the distribution's
        # numpy 1.x; beside the venv's numpy 2 it fails with "numpy.dtype size changed".
        raise CameraError(f"camera source \"picamera2\": picamera2 does not import beside this venv's numpy ({e}): "
                          "pip install the `picamera` extra into the venv (simplejpeg built for numpy 2; "
                          "install.sh does)") from None
    return Picamera2


@dataclass(frozen=True)
class Picamera2Settings:
    camera_num: int = 0
    width: int | None = None
    height: int | None = None
    read_timeout_s: float = 1.0
    open_timeout_s: float = 5.0


class Picamera2Source(_Closing):
    """Frames of a libcamera camera through Picamera2 (see the module docstring).

    `picamera2_cls` is the Picamera2 class; None imports it (tests pass a fake)."""

    def __init__(self, settings: Picamera2Settings = Picamera2Settings(), picamera2_cls: Any = None) -> None:
        self.settings = settings
        cls = import_picamera2() if picamera2_cls is None else picamera2_cls
        n = settings.camera_num
        self.name = f"picamera2:{n}"
        try:
            cameras = list(cls.global_camera_info())
        except Exception as e:  # libcamera's camera manager could not start
            raise CameraError(f"{self.name}: libcamera cannot list cameras: {e}") from None
        if n >= len(cameras):
            seen = ", ".join(str(c.get("Model", "?")) for c in cameras) or "none"
            raise CameraError(f"{self.name}: no camera {n} (libcamera sees {len(cameras)}: {seen}); is the ribbon "
                              "cable seated and camera_auto_detect=1 in /boot/firmware/config.txt?")
        try:
            self._cam = cls(n)
        except Exception as e:  # RuntimeError: the camera is busy (another process) or failed to open
            raise CameraError(f"{self.name}: cannot open the camera: {e} (another process using it?)") from None
        try:
            main: dict[str, Any] = {"format": PICAMERA2_FORMAT}
            if settings.width and settings.height:
                main["size"] = (int(settings.width), int(settings.height))
            # The video configuration: continuous frames from a few buffers (the still one
            # is full-resolution and slow); libcamera may round the size to what the ISP can do.
            self._cam.configure(self._cam.create_video_configuration(main=main))
            self._cam.start()
        except Exception as e:
            self._cam.close()
            raise CameraError(f"{self.name}: cannot start the camera: {e}") from None
        self.read_timeout_s = float(settings.read_timeout_s)
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._seq = 0
        self._delivered = 0
        self._timeouts = 0
        self.capture_errors = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._grab_loop, name=f"camera-{self.name}", daemon=True)
        self._thread.start()
        with self._cond:
            if not self._cond.wait_for(lambda: self._seq > 0, timeout=settings.open_timeout_s):
                log.warning("%s: no frame within %.1f s of opening", self.name, settings.open_timeout_s)

    def _grab_loop(self) -> None:
        while not self._stop.is_set():
            try:
                img = self._cam.capture_array("main")
                rgb = self._to_rgb(img)
            except Exception as e:  # a camera that went away, or a frame of the wrong shape
                self.capture_errors += 1
                if self.capture_errors == 1 or self.capture_errors % 100 == 0:
                    log.warning("%s: capture failed (%d so far): %s", self.name, self.capture_errors, e)
                self._stop.wait(0.1)  # retry without spinning a core
                continue
            with self._cond:
                self._latest = Frame(rgb, time.monotonic(), None, self._seq)
                self._seq += 1
                self._cond.notify_all()

    @staticmethod
    def _to_rgb(img: Any) -> np.ndarray:
        a = np.asarray(img)
        if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
            raise CameraError(f"expected an (H, W, 3) uint8 {PICAMERA2_FORMAT} array, got {a.dtype} {a.shape}")
        return _bgr_to_rgb(np.ascontiguousarray(a))  # [B, G, R] in memory -> RGB

    def read(self) -> Frame | None:
        with self._cond:
            if not self._cond.wait_for(lambda: self._seq > self._delivered, timeout=self.read_timeout_s):
                self._timeouts += 1
                if self._timeouts == 1 or self._timeouts % 100 == 0:
                    log.warning("%s: no new frame within %.2f s (%d timeouts)", self.name, self.read_timeout_s,
                                self._timeouts)
                return None
            self._delivered = self._seq
            return self._latest

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        # A capture returns within a frame period; then the camera can be stopped under it.
        self._thread.join(timeout=2.0)
        try:
            self._cam.stop()
        finally:
            self._cam.close()
