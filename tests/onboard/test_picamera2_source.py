"""Issue 12 item 4: the Pi camera through Picamera2.

picamera2 is a Debian package (python3-picamera2) that cannot be installed here, so these
tests inject `FakePicamera2Module` through sys.modules: a stand-in for the library at the
boundary the source uses (global_camera_info, the constructor, create_video_configuration,
configure, start, capture_array, stop, close). Its frames are laid out as Picamera2's
"RGB888" is, [B, G, R] in memory (Picamera2 manual, "Image formats"), so a source that
forgot the conversion would hand the detector red and blue swapped.
"""

from __future__ import annotations

import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest

from edge_agent.config import CameraSection
from edge_agent.perception.camera_sources import CameraError, open_camera_source
from edge_agent.perception.picamera2_source import Picamera2Source, parse_picamera2_source
from edge_agent.preflight import check_camera

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "deploy" / "rpi" / "agent.example.toml"

B, G, R = 10, 20, 200  # a red scene: in RGB888 memory order that is [B, G, R] = [10, 20, 200]


class FakePicamera2:
    """Fake of picamera2.Picamera2 (not the library): records its calls, serves BGR frames."""

    cameras: list[dict] = [{"Model": "imx708", "Num": 0, "Id": "/base/soc/i2c0mux/i2c@1/imx708@1a"}]
    instances: list["FakePicamera2"] = []
    fail_after: int | None = None
    """Captures after this many raise (a camera unplugged mid-flight)."""

    @staticmethod
    def global_camera_info() -> list[dict]:
        return list(FakePicamera2.cameras)

    def __init__(self, camera_num: int = 0) -> None:
        self.camera_num = camera_num
        self.calls: list[str] = []
        self.config: dict | None = None
        self.captures = 0
        self.started = self.closed = False
        FakePicamera2.instances.append(self)

    def create_video_configuration(self, main: dict | None = None, **kwargs) -> dict:
        self.calls.append("create_video_configuration")
        self.requested_main = dict(main or {})
        main = dict(main or {})
        main.setdefault("size", (1280, 720))  # Picamera2's default video size
        return {"use_case": "video", "main": main, **kwargs}

    def configure(self, config: dict) -> None:
        self.calls.append("configure")
        self.config = config

    def start(self) -> None:
        self.calls.append("start")
        self.started = True

    def capture_array(self, name: str = "main") -> np.ndarray:
        assert self.started and name == "main"
        time.sleep(0.005)  # a frame period, so the grab thread does not spin
        if FakePicamera2.fail_after is not None and self.captures >= FakePicamera2.fail_after:
            raise RuntimeError("Camera frontend has timed out!")
        self.captures += 1
        assert self.config is not None and self.config["main"]["format"] == "RGB888"
        w, h = self.config["main"]["size"]
        frame = np.empty((h, w, 3), np.uint8)
        frame[:] = (B, G, R)
        frame[0, 0] = (255, 0, 0)  # one pure-blue pixel at the top left
        return frame

    def stop(self) -> None:
        self.calls.append("stop")
        self.started = False

    def close(self) -> None:
        self.calls.append("close")
        self.closed = True


@pytest.fixture
def fake_picamera2(monkeypatch):
    FakePicamera2.instances = []
    FakePicamera2.fail_after = None
    FakePicamera2.cameras = [{"Model": "imx708", "Num": 0, "Id": "/base/soc/i2c0mux/i2c@1/imx708@1a"}]
    module = types.ModuleType("picamera2")  # FakePicamera2Module
    module.Picamera2 = FakePicamera2
    monkeypatch.setitem(sys.modules, "picamera2", module)
    return FakePicamera2


def test_picamera2_source_gives_rgb_frames_at_the_requested_size(fake_picamera2) -> None:
    src = open_camera_source(" picamera2 ", width_px=64, height_px=48, read_timeout_s=1.0)
    try:
        assert isinstance(src, Picamera2Source)
        (cam,) = fake_picamera2.instances
        assert cam.camera_num == 0
        assert cam.config["main"] == {"format": "RGB888", "size": (64, 48)}
        assert cam.calls[:3] == ["create_video_configuration", "configure", "start"]
        f1 = src.read()
        assert f1 is not None and f1.rgb.shape == (48, 64, 3) and f1.rgb.dtype == np.uint8
        assert tuple(f1.rgb[10, 10]) == (R, G, B)  # memory [B, G, R] became RGB
        assert tuple(f1.rgb[0, 0]) == (0, 0, 255)  # the blue pixel stays blue
        f2 = src.read()
        assert f2 is not None and f2.index > f1.index and f2.t_s >= f1.t_s  # a newer frame, never the same
    finally:
        src.close()
    assert cam.calls[-2:] == ["stop", "close"] and cam.closed
    src.close()  # twice is harmless
    assert cam.calls.count("close") == 1


def test_default_size_and_camera_number(fake_picamera2) -> None:
    fake_picamera2.cameras = fake_picamera2.cameras + [{"Model": "imx219", "Num": 1, "Id": "/base/.../imx219@10"}]
    with open_camera_source("picamera2:1") as src:
        (cam,) = fake_picamera2.instances
        assert cam.camera_num == 1 and cam.requested_main == {"format": "RGB888"}  # no size: the camera's own
        assert src.read().rgb.shape == (720, 1280, 3)  # Picamera2's own default
    assert parse_picamera2_source("picamera2") == 0 and parse_picamera2_source("/dev/video0") is None
    assert parse_picamera2_source("picamera2x") is None
    with pytest.raises(CameraError, match="camera number after picamera2"):
        open_camera_source("picamera2:first")
    with pytest.raises(CameraError, match=r"no camera 2 \(libcamera sees 2: imx708, imx219\)"):
        open_camera_source("picamera2:2")


def test_no_camera_attached_is_one_line(fake_picamera2) -> None:
    fake_picamera2.cameras = []
    with pytest.raises(CameraError) as e:
        open_camera_source("picamera2")
    msg = str(e.value)
    assert "no camera 0 (libcamera sees 0: none)" in msg and "ribbon cable" in msg and "\n" not in msg
    assert fake_picamera2.instances == []  # never constructed: Picamera2(0) would raise IndexError


def test_a_camera_that_stops_mid_flight_gives_none_not_a_stall(fake_picamera2) -> None:
    fake_picamera2.fail_after = 2
    src = open_camera_source("picamera2", read_timeout_s=0.2)
    try:
        frames = [src.read() for _ in range(4)]
        assert frames[0] is not None
        assert frames[-1] is None  # the two good frames were delivered; then timeouts, not exceptions
        t0 = time.monotonic()
        assert src.read() is None and time.monotonic() - t0 < 1.0
        assert src.capture_errors >= 1
    finally:
        src.close()


def test_missing_picamera2_module_says_what_to_install(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "picamera2", None)  # import picamera2 -> ImportError
    with pytest.raises(CameraError) as e:
        open_camera_source("picamera2")
    msg = str(e.value)
    assert "python3-picamera2" in msg and "--system-site-packages" in msg and "\n" not in msg
    r = check_camera(CameraSection(source="picamera2"))
    assert r.failed and r.line().startswith('FAIL camera: camera source "picamera2": the picamera2 module is missing')
    assert "sudo apt install python3-picamera2" in r.line()


def test_picamera2_beside_numpy_2_says_how_to_fix(monkeypatch) -> None:
    # What Debian's python3-simplejpeg (built for numpy 1.x) raises under the venv's numpy 2.
    class Broken(types.ModuleType):
        def __getattr__(self, name: str):
            raise ValueError("numpy.dtype size changed, may indicate binary incompatibility")

    monkeypatch.setitem(sys.modules, "picamera2", Broken("picamera2"))
    with pytest.raises(CameraError, match=r"does not import beside this venv's numpy .*`picamera` extra"):
        open_camera_source("picamera2")


def test_agent_check_line_for_the_pi_camera(fake_picamera2) -> None:
    r = check_camera(CameraSection(source="picamera2", width_px=64, height_px=48))
    assert r.line() == "OK camera: 'picamera2' gives frames (64x48)"
    assert fake_picamera2.instances[0].closed  # the check does not hold the camera


def test_the_example_names_the_pi_camera_not_a_pipeline_that_cannot_open() -> None:
    text = EXAMPLE.read_text()
    assert "libcamerasrc" not in text
    assert 'source = "picamera2"' in text  # shown (commented) for the Pi camera


def test_the_thread_is_gone_after_close(fake_picamera2) -> None:
    before = {t.name for t in threading.enumerate()}
    src = open_camera_source("picamera2")
    assert "camera-picamera2:0" in {t.name for t in threading.enumerate()} - before
    src.close()
    assert "camera-picamera2:0" not in {t.name for t in threading.enumerate()}
