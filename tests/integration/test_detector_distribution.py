"""The onboard fire detector shipped like a policy, over real Zenoh (loopback):

a Station serving a detector release directory, an EdgeAgent with a camera (rendered
frames in an image folder) and no local detector: it fetches v1 at start, its reports
carry the detector's hotspots, a tampered blob is rejected and counted while v1 stays, a
new v2 release in the directory is announced and hot-swapped in, bad releases on the
station's side are skipped with a warning, and the whole `firefleet agent` loop runs on it.
An agent started before the station gets the detector once the station appears, a
restarted agent starts from its cache, and an agent without a camera ignores releases.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import msgspec
import pytest

from edge_agent.agent import EdgeAgent
from edge_agent.config import decode_agent_config
from edge_agent.perception.fire_detector import DetectorFireSensor, DetectorRejected
from edge_agent.policy.store import PolicyStore
from ground_station.config import StationConfig
from ground_station.station import Station
from shared import codec, keys
from shared.clock import ManualClock
from shared.messages import AgentStatus, DetectorAnnouncement, DetectorBlob, SensorReport, header
from shared.transport import ZenohTransport, loopback_pair_configs
from tests.conftest import wait_until
from tests.detector_fixtures import (
    oracle_detector,
    release_manifest,
    rendered_frames,
    signed_release_manifest,
    write_release,
)

ALT_M = 120.0


class SteppingClock(ManualClock):
    """Simulated time that moves when the agent sleeps: the loop runs as fast as the CPU."""

    def sleep(self, seconds: float) -> None:
        self.advance(seconds)


@pytest.fixture(scope="module")
def frames(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, tuple[float, float]]:
    return rendered_frames(tmp_path_factory.mktemp("frames") / "cam", n=3, alt_m=ALT_M)


@pytest.mark.timeout(120)
def test_detector_is_fetched_verified_and_hot_swapped_over_zenoh(tmp_path: Path, seeded_bank: Path, frames, caplog,
                                                                  station_signer) -> None:
    caplog.set_level(logging.WARNING, logger="ground_station.detector.releases")
    folder, (east, north) = frames
    releases = tmp_path / "releases"
    v1_blob, v2_blob = oracle_detector(-5.0), oracle_detector(-4.0)
    write_release(releases, 1, v1_blob)
    cache = tmp_path / "detector-cache"

    st_cfg, ag_cfg = loopback_pair_configs()
    with ZenohTransport(st_cfg) as st_t, ZenohTransport(ag_cfg) as ag_t:
        station = Station(StationConfig(bank_dir=str(seeded_bank), detector_dir=str(releases), status_period_s=0.1,
                                        round_timeout_s=0.5), st_t, ManualClock())
        assert station.detectors is not None and station.detectors.latest.manifest.version == 1
        statuses = st_t.inbox(keys.agent_status("cam-1"))
        reports = st_t.inbox(keys.agent_report("cam-1"))
        stop = threading.Event()
        th = threading.Thread(target=station.run, args=(stop,), daemon=True)
        th.start()
        try:
            cfg = decode_agent_config({
                "agent": {"id": "cam-1", "group": "medium"},
                "vehicle": {"takeoff_alt_m": ALT_M},
                "home": {"east_m": east, "north_m": north},
                "camera": {"source": str(folder), "loop": True, "detector_cache_dir": str(cache)},
                "security": {"station_public_key": station_signer.public_hex},
            })
            agent = EdgeAgent(cfg, ag_t, SteppingClock(), PolicyStore())
            sensor = agent.runtime.fire_sensor
            assert isinstance(sensor, DetectorFireSensor) and sensor.detector is None
            link = agent.link

            # -- start-up: the latest release is fetched and verified, and cached ---------------
            assert link.fetch_detector_latest()
            assert agent.detectors.version == sensor.detector_version == 1
            assert (cache / "v00001" / "manifest.json").is_file()
            link.send_status("start")
            rep = agent.runtime.reports(0.0)[0]
            assert rep.detections, "the detector finds the rendered flames"
            assert rep.fire is not None and max(rep.fire.intensity.data) > 0
            assert not link.fetch_detector_latest()  # nothing newer: nothing installed

            # -- a tampered blob (a rogue peer announcing "v3") is rejected, counted; v1 stays --
            good = codec.decode(st_t.get(keys.detector_latest(), 5.0)[0][1])
            assert isinstance(good, DetectorBlob) and good.manifest.version == 1
            tampered = bytearray(good.onnx)
            tampered[len(tampered) // 2] ^= 0xFF
            bad = DetectorBlob(**header("rogue", 1, 0.0), manifest=msgspec.structs.replace(good.manifest, version=3),
                               onnx=bytes(tampered))
            st_t.queryable(keys.detector_blob(3), lambda k, p: [(keys.detector_blob(3), codec.encode(bad))])
            ann = DetectorAnnouncement(**header("rogue", 2, 0.0), manifest=bad.manifest)
            st_t.put(keys.detector_latest(), codec.encode(ann), keys.QOS_DETECTOR)
            st_t.put(keys.detector_latest(), b"\x93garbage", keys.QOS_DETECTOR)
            # the unsigned announcement is refused before anything is fetched
            assert wait_until(lambda: link.drops.snapshot().get("detector_announcement/unsigned") == 1, 10.0,
                              poll=link.poll)
            assert wait_until(lambda: link.drops.snapshot().get("detector_announcement/undecodable") == 1, 5.0,
                              poll=link.poll)
            assert link.drops.snapshot().get("detector_blob/bad_signature") is None
            # fetched anyway, the blob fails: its manifest is not the one the station signed
            assert not link.fetch_detector(keys.detector_blob(3))
            assert link.drops.snapshot().get("detector_blob/bad_signature") == 1
            # the station's signed manifest with other bytes fails on the hash
            forged = msgspec.structs.replace(good, onnx=bytes(tampered), manifest=station_signer.sign(
                msgspec.structs.replace(good.manifest, version=3)))
            with pytest.raises(DetectorRejected, match="sha256"):
                agent.detectors.install_blob(forged)
            assert agent.detectors.version == sensor.detector_version == 1 and agent.detectors.rejected == 2
            assert agent.detectors.refused == {"bad_signature": 1, "sha256": 1}
            assert not (cache / "v00003").exists()

            # -- a new release in the station's directory is announced and hot-swapped in --------
            write_release(releases, 2, v2_blob)
            assert wait_until(lambda: sensor.detector_version == 2, 10.0, poll=link.poll)
            assert sensor.swaps == 2 and sensor.detector.info.sha256 == release_manifest(v2_blob, 2)["sha256"]
            assert sorted(p.name for p in cache.iterdir()) == ["v00001", "v00002"]
            assert agent.runtime.reports(5.0)[0].detections

            def saw_detector_v2() -> bool:
                for _, payload in statuses.drain():
                    st = codec.decode_ingress(payload, AgentStatus)
                    if st.policy_versions.get("detector") == 2:
                        return True
                return False

            assert wait_until(saw_detector_v2, 5.0)

            # -- bad releases on the station's side are skipped with a warning, never served -----
            write_release(releases, 4, v2_blob, manifest=release_manifest(v2_blob, 4), graph=v2_blob[:-4] + b"evil")
            write_release(releases, 5, v1_blob, with_manifest=False)  # a copy still in progress
            assert wait_until(lambda: "v00004" in caplog.text and "sha256" in caplog.text and "v00005" in caplog.text, 5.0)
            assert th.is_alive()
            assert codec.decode(st_t.get(keys.detector_latest(), 5.0)[0][1]).manifest.version == 2
            assert st_t.get(keys.detector_blob(4), 2.0) == []
            assert codec.decode(ag_t.get(keys.detector_blob(1), 5.0)[0][1]).manifest.version == 1
            assert sensor.detector_version == 2 and link.drops.snapshot().get("detector_blob/bad_signature") == 1

            # -- the agent's own loop (what `firefleet agent` runs) reports the hotspots ----------
            reports.drain()
            agent.run(threading.Event(), duration_s=16.0)
            got = [codec.decode_ingress(p, SensorReport) for _, p in reports.drain()]
            assert got and all(r.detections for r in got)
            assert agent.camera_source is None  # closed on the way out
        finally:
            stop.set()
            th.join(timeout=10)


@pytest.mark.timeout(120)
def test_late_station_restarted_agent_and_camera_less_agent(tmp_path: Path, seeded_bank: Path, frames,
                                                              station_signer) -> None:
    folder, (east, north) = frames
    releases = tmp_path / "releases"
    write_release(releases, 1, oracle_detector())
    cache = tmp_path / "cache"
    v7 = oracle_detector(-3.0)
    write_release(cache, 7, v7, manifest=signed_release_manifest(v7, 7, station_signer))  # what an earlier run installed
    st_cfg, ag_cfg = loopback_pair_configs()
    base = {"home": {"east_m": east, "north_m": north}, "vehicle": {"takeoff_alt_m": ALT_M},
            "security": {"station_public_key": station_signer.public_hex}}
    with ZenohTransport(st_cfg) as st_t, ZenohTransport(ag_cfg) as ag_t:
        # an agent up before the station: nothing to fetch yet, then it gets v1 once the station is there
        early = EdgeAgent(decode_agent_config({**base, "agent": {"id": "early-1"}, "camera": {"source": str(folder)}}),
                          ag_t, SteppingClock(), PolicyStore())
        assert not early.link.fetch_detector_latest() and early.detectors.version == 0
        Station(StationConfig(bank_dir=str(seeded_bank), detector_dir=str(releases)), st_t, ManualClock())
        assert wait_until(lambda: early.detectors.version == 1, 10.0, poll=early.link.poll)
        early.close_camera()
        cam = EdgeAgent(decode_agent_config({**base, "agent": {"id": "cam-2"},
                                             "camera": {"source": str(folder), "detector_cache_dir": str(cache)}}),
                        ag_t, SteppingClock(), PolicyStore())
        assert cam.runtime.fire_sensor.detector_version == 7  # from the cache, before any station
        assert not cam.link.fetch_detector_latest()  # the station's v1 is older
        assert cam.runtime.fire_sensor.detector_version == 7
        cam.close_camera()

        blind = EdgeAgent(decode_agent_config({**base, "agent": {"id": "blind-1"}}), ag_t, SteppingClock(), PolicyStore())
        assert blind.detectors is None and not blind.link.fetch_detector_latest()
        st_t.put(keys.detector_latest(), b"\x93garbage", keys.QOS_DETECTOR)
        wait_until(lambda: False, 0.5, poll=blind.link.poll)  # give the garbage time to arrive
        assert blind.link.drops.total == 0  # not even subscribed
