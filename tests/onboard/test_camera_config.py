"""The agent's [camera] section: keys and values are checked (errors name the key), the
source string picks the right camera source, an EdgeAgent with a camera and a local
detector directory senses fire and reports it, and the DetectorStore verifies, caches
and hot-swaps detectors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_agent.agent import EdgeAgent
from edge_agent.cli import build_parser, overrides_from_args
from edge_agent.config import CameraSection, decode_agent_config, load_agent_config
from edge_agent.perception.camera_sources import (
    CameraError,
    ImageFolderSource,
    McapImageSource,
    VideoFileSource,
    open_camera_source,
)
from edge_agent.perception.detector_store import DetectorStore
from edge_agent.perception.fire_detector import DetectorFireSensor, DetectorRejected, FireDetector
from edge_agent.policy.store import PolicyStore
from edge_agent.sensors import NullFireSensor
from shared.clock import ManualClock
from shared.detector import manifest_from_release, release_from_manifest
from shared.errors import ConfigError
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port
from tests.detector_fixtures import oracle_detector, red_square_frames, release_manifest, write_release

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "deploy" / "rpi" / "agent.example.toml"


def test_camera_section_defaults_decode_and_errors_name_the_key(tmp_path: Path) -> None:
    d = decode_agent_config({})
    assert d.camera == CameraSection() and not d.camera.enabled and d.camera.source == ""
    p = tmp_path / "agent.toml"
    p.write_text('[camera]\nsource = "/dev/video0"\nfov_deg = 66.0\nwidth_px = 1280\nheight_px = 960\n'
                 'read_timeout_s = 0.25\ndetector_dir = "/opt/det"\ndetector_cache_dir = "/var/lib/x"\nyaw_deg = 90.0\n')
    c = load_agent_config(p).camera
    assert (c.source, c.fov_deg, c.width_px, c.height_px, c.read_timeout_s, c.detector_dir, c.detector_cache_dir,
            c.yaw_deg, c.enabled) == ("/dev/video0", 66.0, 1280, 960, 0.25, "/opt/det", "/var/lib/x", 90.0, True)
    for text, needle in [
        ("[camera]\nfov = 60.0\n", "agent.toml: unknown key `camera.fov`"),
        ("[camera]\nfov_deg = 200.0\n", "agent.toml: `camera.fov_deg`: fov_deg must be in (0, 179)"),
        ("[camera]\nread_timeout_s = 0.0\n", "agent.toml: `camera.read_timeout_s`: read_timeout_s must be > 0"),
        ("[camera]\nwidth_px = -1\n", "agent.toml: `camera`: width_px and height_px must be >= 0"),
        ("[camera]\nsource = 0\n", "agent.toml: `camera.source`: Expected `str`"),
    ]:
        p.write_text(text)
        with pytest.raises(ConfigError) as e:
            load_agent_config(p)
        assert needle in str(e.value), str(e.value)


def test_the_deploy_example_documents_the_camera_and_flags_override_it(tmp_path: Path) -> None:
    serial = tmp_path / "serial-number"  # the example's id = "auto" needs a board serial
    serial.write_bytes(b"100000004a3b2c1d\x00")
    cfg = load_agent_config(EXAMPLE, serial_sources=[serial])
    assert cfg.camera.source == "" and cfg.camera.detector_cache_dir == "/var/lib/firefleet/detector"
    assert 'source = "picamera2"' in EXAMPLE.read_text()  # the Pi camera is shown
    args = build_parser().parse_args(["--camera", "/dev/video2", "--detector-dir", "/opt/det"])
    c = load_agent_config(EXAMPLE, overrides_from_args(args), serial_sources=[serial]).camera
    assert (c.source, c.detector_dir, c.detector_cache_dir) == ("/dev/video2", "/opt/det", "/var/lib/firefleet/detector")


def test_the_source_string_picks_the_camera_source(tmp_path: Path) -> None:
    folder = red_square_frames(tmp_path / "imgs", 2)
    src = open_camera_source(str(folder), loop=True)
    assert isinstance(src, ImageFolderSource) and src.loop
    assert all(src.read() is not None for _ in range(3))  # loops
    video = tmp_path / "flight.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (64, 48))
    for _ in range(3):
        w.write(np.full((48, 64, 3), 120, np.uint8))
    w.release()
    v = open_camera_source(str(video))
    assert isinstance(v, VideoFileSource) and v.read().rgb.shape == (48, 64, 3)
    v.close()
    # mcap is not in the edge extra (the source imports it lazily): the edge-only suite stops here.
    Writer = pytest.importorskip("mcap.writer").Writer

    rec = tmp_path / "flight.mcap"
    with open(rec, "wb") as fh:
        mw = Writer(fh)
        mw.start()
        mw.finish()
    m = open_camera_source(str(rec))
    assert isinstance(m, McapImageSource) and m.read() is None
    m.close()
    for bad in ("", str(tmp_path / "nope"), "/nonexistent/cam.png"):
        with pytest.raises(CameraError):
            open_camera_source(bad)


def _agent(cfg_raw: dict) -> tuple[EdgeAgent, ZenohTransport]:
    cfg = decode_agent_config({"vehicle": {"takeoff_alt_m": 100.0}, **cfg_raw})
    t = ZenohTransport(TransportConfig(listen=[f"tcp/127.0.0.1:{free_tcp_port()}"])).open()
    try:
        return EdgeAgent(cfg, t, ManualClock(), PolicyStore()), t
    except BaseException:
        t.close()
        raise


@pytest.mark.timeout(60)
def test_an_agent_with_a_camera_and_a_local_detector_reports_fire(tmp_path: Path) -> None:
    rel = tmp_path / "rel"
    write_release(rel, 1, oracle_detector(-5.0))
    write_release(rel, 2, oracle_detector(-4.0))
    folder = red_square_frames(tmp_path / "imgs", 2)
    agent, t = _agent({"camera": {"source": str(folder), "detector_dir": str(rel), "loop": True}})
    try:
        sensor = agent.runtime.fire_sensor
        assert isinstance(sensor, DetectorFireSensor) and sensor.detector_version == 2
        assert agent.detectors is not None and agent.detectors.pinned
        assert not agent.link.fetch_detector_latest()  # pinned: the station is not asked
        rep = agent.runtime.reports(0.0)[0]
        assert len(rep.detections) == 1
        d = rep.detections[0]
        # the red square is centred in the frame: below the drone at home (0, 0), 100 m up
        assert abs(d.east_m) < 3.0 and abs(d.north_m) < 3.0 and d.area_m2 > 100.0
        # on the ground (altitude 0) the camera sees nothing, and nothing breaks
        agent.vehicles.alt[0] = 0.0
        assert not agent.runtime.fire_sensor.sense(agent.vehicles.pos_en).patch.any()
        assert sensor.frames_grounded == 1 and sensor.last_detections == []
    finally:
        agent.close_camera()
        t.close()
    plain, t = _agent({})
    try:
        assert isinstance(plain.runtime.fire_sensor, NullFireSensor) and plain.detectors is None
    finally:
        t.close()


def test_a_local_detector_dir_without_a_verified_release_is_an_error(tmp_path: Path) -> None:
    folder = red_square_frames(tmp_path / "imgs", 1)
    blob = oracle_detector()
    write_release(tmp_path / "rel", 1, blob, graph=blob[:-1] + b"x")
    with pytest.raises(DetectorRejected):
        _agent({"camera": {"source": str(folder), "detector_dir": str(tmp_path / "rel")}})


def test_detector_store_verifies_caches_and_hot_swaps(tmp_path: Path) -> None:
    swapped: list[int] = []
    cache = tmp_path / "cache"
    store = DetectorStore(cache, on_swap=lambda d: swapped.append(d.version), keep=2)
    assert store.version == 0
    blobs = {v: oracle_detector(-6.0 + v) for v in (1, 2, 3)}
    mans = {v: manifest_from_release(release_manifest(b, v)) for v, b in blobs.items()}
    assert store.install(mans[1], blobs[1]) and swapped == [1]
    assert not store.install(mans[1], blobs[1])  # not newer
    cases = [
        ("sha256", dict(sha256="0" * 64)),
        ("size", dict(size_bytes=1)),
        ("kind", dict(kind="policy")),
        ("input_size", dict(input_size_px=(256, 256))),
        ("input_format", dict(color_order="BGR")),
        ("output_stride", dict(output_stride=8)),
        ("preprocessing", dict(mean_rgb=[0.5, 0.5, 0.5])),
        ("io_names", dict(output_names=["prob", "intensity"])),
    ]
    import msgspec

    for reason, change in cases:
        bad = msgspec.structs.replace(mans[2], **change)
        with pytest.raises(DetectorRejected) as e:
            store.install(bad, blobs[2])
        assert e.value.reason == reason, (reason, str(e.value))
    assert store.version == 1 and store.rejected == len(cases) and swapped == [1]
    assert store.install(mans[2], blobs[2]) and store.install(mans[3], blobs[3]) and swapped == [1, 2, 3]
    assert sorted(p.name for p in cache.iterdir()) == ["v00002", "v00003"]  # the newest two are kept
    # the cache is a release directory: its manifest is the trainer's layout, and a new store starts from it
    man = json.loads((cache / "v00003" / "manifest.json").read_text())
    assert manifest_from_release(man) == mans[3] and release_from_manifest(mans[3]) == man
    again = DetectorStore(cache)
    assert again.version == 3 and isinstance(again.detector, FireDetector)
