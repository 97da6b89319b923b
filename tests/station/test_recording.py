"""Issue 12 item 7: MCAP recordings of the station (Foxglove schemas + raw Zenoh payloads)
and `firefleet replay`.

Real components: a `Station` over real Zenoh sessions on 127.0.0.1 fed real reports, an
agent status and a trajectory upload; the file read back with the `mcap` reader and the
Foxglove messages decoded with protobuf from the file's own schemas; `firefleet replay` as a
subprocess onto a listening session; `firefleet ground` stopped by SIGTERM. Every wait is
bounded.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from ground_station.config import RecordingConfig, StationConfig, load_station_config
from ground_station.recording.format import RAW_PREFIX, existing_segments
from ground_station.recording.recorder import StationRecorder
from ground_station.station import Station
from shared import codec, keys
from shared.clock import ManualClock
from shared.errors import ConfigError
from shared.geo import GeoOrigin, enu_to_global
from shared.messages import AgentStatus, SensorReport
from shared.testing import example_messages
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port, loopback_pair_configs
from tests.conftest import wait_until

ROOT = Path(__file__).resolve().parents[2]
AGENTS = ("ag-00001", "ag-00002", "ag-00003")
ORIGIN = GeoOrigin(46.5, 7.25, 1200.0)
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]), "OMP_NUM_THREADS": "1"}


def _report(aid: str, sent_s: float, east: float) -> SensorReport:
    r = example_messages()["report"]
    return msgspec.structs.replace(r, sender=aid, agent_id=aid, sent_s=sent_s, east_m=east, north_m=-20.0 + sent_s)


def _read(path: Path) -> tuple[dict, list[tuple[str, str, int, bytes]]]:
    """(summary stats by topic, [(topic, schema name, log time, data)] in file order)."""
    out = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            out.append((channel.topic, schema.name if schema else "", message.log_time, bytes(message.data)))
    assert summary is not None and summary.statistics is not None, "no summary: the file was not closed"
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    return counts, out


def _protobuf_class(path: Path, name: str):
    """The message class of a Foxglove schema, built from the FileDescriptorSet in the file."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    with open(path, "rb") as f:
        schema = next(s for s in make_reader(f).get_summary().schemas.values() if s.name == name)
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


@pytest.fixture(scope="module")
def recording(tmp_path_factory, _seeded_bank_template):
    """A station that recorded two report rounds of three agents, an agent status and a
    trajectory upload; with what a second session saw on the recorded keys (the 'sent')."""
    tmp = tmp_path_factory.mktemp("recording")
    bank = tmp / "bank"
    shutil.copytree(_seeded_bank_template, bank)
    path = tmp / "station.mcap"
    cfg = StationConfig(bank_dir=str(bank), round_timeout_s=1.0, status_period_s=3600.0,
                        recording=RecordingConfig(path=str(path), origin_lat_deg=ORIGIN.lat_deg,
                                                  origin_lon_deg=ORIGIN.lon_deg, origin_amsl_m=ORIGIN.amsl_m))
    a_cfg, b_cfg = loopback_pair_configs()
    sent: Counter = Counter()
    lock = threading.Lock()

    def count(key: str, _payload: bytes) -> None:
        with lock:
            sent[key] += 1

    with ZenohTransport(a_cfg) as st_t, ZenohTransport(b_cfg) as ag_t:
        for expr in keys.RECORDED:
            ag_t.subscribe(expr, count)
        st = Station(cfg, st_t, ManualClock())
        time.sleep(0.3)
        reports = []
        for rnd in (0.0, 15.0):
            for i, aid in enumerate(AGENTS):
                rep = _report(aid, rnd, 100.0 * i)
                reports.append(rep)
                ag_t.put(keys.agent_report(aid), codec.encode(rep), keys.QOS_REPORT)
            # all three in the inbox before the loop looks: else the first round is planned
            # with the first reporter alone (it is the whole fleet the station knows)
            assert wait_until(lambda: len(st.reports_in) == len(AGENTS), 10.0)
            assert wait_until(lambda: st.stats.planning_passes == (1 if rnd == 0.0 else 2), 15.0, poll=st.step)
        status = msgspec.structs.replace(example_messages()["agent_status"], sender=AGENTS[0], agent_id=AGENTS[0], event="start")
        ag_t.put(keys.agent_status(AGENTS[0]), codec.encode(status), keys.QOS_STATUS)
        traj = msgspec.structs.replace(example_messages()["trajectory"], sender=AGENTS[1], agent_id=AGENTS[1], episode=4, part=0)
        ag_t.put(keys.agent_trajectory(AGENTS[1], 4, 0), codec.encode(traj), keys.QOS_TRAJECTORY)
        # Nothing else is put (the loop only runs when the test steps it): wait until both sides
        # saw the same number of puts (6 reports, 3 assignments and a status per round, the
        # agent status, the upload) and that stays so a moment.
        def settled() -> bool:
            with lock:
                n = sum(sent.values())
            return n >= 6 + 6 + 2 + 2 and st.recorder.stats.samples == n

        assert wait_until(settled, 15.0, poll=st.step), (sent, st.recorder.stats)
        time.sleep(0.5)
        assert settled()
        with lock:
            sent_now = Counter(sent)
        assert st.close(10.0)
        stats = st.recorder.stats
        fire = st.firemap.intensity.copy()
    return {"path": path, "sent": sent_now, "reports": reports, "stats": stats, "fire": fire, "tmp": tmp}


# -- what the file holds --------------------------------------------------------------------
@pytest.mark.timeout(120)
def test_the_recording_has_foxglove_channels_and_every_message_that_was_sent(recording) -> None:
    counts, msgs = _read(recording["path"])
    schemas = {topic: schema for topic, schema, _, _ in msgs}
    for aid in AGENTS:
        assert schemas[f"/drones/{aid}/fix"] == "foxglove.LocationFix"
        assert counts[f"/drones/{aid}/fix"] == 2  # one per report
    assert schemas["/fire/grid"] == "foxglove.Grid" and counts["/fire/grid"] == 2  # one per round
    assert schemas["/fire/geojson"] == "foxglove.GeoJSON" and counts["/fire/geojson"] == 2
    assert schemas["/plan/scene"] == schemas["/drones/scene"] == "foxglove.SceneUpdate"
    assert counts["/plan/scene"] == counts["/drones/scene"] == 2
    assert schemas["/station/log"] == "foxglove.Log"
    # raw payloads: per key exactly what the other session saw go by (reports, assignments,
    # status, the station's own status and announcements), nothing more, nothing less
    raw = Counter()
    for topic, _, _, _ in msgs:
        if topic.startswith(RAW_PREFIX):
            raw[topic[len(RAW_PREFIX):]] += 1
    sent = recording["sent"]
    traj_key = keys.agent_trajectory(AGENTS[1], 4, 0)
    assert sent[traj_key] == 1
    raw_traj = raw.pop(f"{traj_key.rsplit('/', 2)[0]}/{{episode}}/{{part}}")  # one channel per agent's uploads
    assert raw_traj == 1
    assert raw == Counter({k: v for k, v in sent.items() if k != traj_key})
    assert sum(1 for k in raw if keys.key_kind(k) == "assignment") == len(AGENTS)
    assert recording["stats"].dropped == {}
    # log times never go back, in file order
    times = [t for _, _, t, _ in msgs]
    assert times == sorted(times) and times[0] > 1e18  # nanoseconds since the epoch


@pytest.mark.timeout(120)
def test_location_fixes_are_the_reports_positions_about_the_configured_origin(recording) -> None:
    cls = _protobuf_class(recording["path"], "foxglove.LocationFix")
    _, msgs = _read(recording["path"])
    fixes = [cls.FromString(d) for topic, _, _, d in msgs if topic == f"/drones/{AGENTS[2]}/fix"]
    rep = [r for r in recording["reports"] if r.agent_id == AGENTS[2]]
    assert len(fixes) == len(rep) == 2
    for fix, r in zip(fixes, rep):
        lat, lon, alt = enu_to_global(r.east_m, r.north_m, r.up_m, ORIGIN)
        assert math.isclose(fix.latitude, lat, abs_tol=1e-9) and math.isclose(fix.longitude, lon, abs_tol=1e-9)
        assert math.isclose(fix.altitude, ORIGIN.amsl_m + r.up_m)
        assert fix.longitude > ORIGIN.lon_deg  # 200 m east of the origin
        meta = {kv.key: kv.value for kv in fix.metadata}
        assert meta["agent_id"] == AGENTS[2] and float(meta["water_l"]) == r.water_l


@pytest.mark.timeout(120)
def test_the_fire_grid_is_the_fused_map(recording) -> None:
    cls = _protobuf_class(recording["path"], "foxglove.Grid")
    _, msgs = _read(recording["path"])
    grid = cls.FromString([d for topic, _, _, d in msgs if topic == "/fire/grid"][-1])
    fire = recording["fire"]
    assert grid.column_count == fire.shape[1] and grid.row_stride == fire.shape[1]
    cells = np.frombuffer(grid.data, np.uint8).reshape(fire.shape)
    assert cells.any(), "the reports' fire patches are on the map"
    assert np.array_equal(cells > 0, np.rint(fire * 255) > 0)


# -- replay ---------------------------------------------------------------------------------
def _listen(port: int) -> tuple[ZenohTransport, Counter, threading.Lock]:
    got: Counter = Counter()
    lock = threading.Lock()
    t = ZenohTransport(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"])).open()

    def count(key: str, _payload: bytes) -> None:
        with lock:
            got[key] += 1

    for expr in keys.RECORDED:
        t.subscribe(expr, count)
    return t, got, lock


def _replay(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "firefleet", "replay", *args], capture_output=True, text=True,
                          env=ENV, cwd=ROOT, timeout=timeout)


@pytest.mark.timeout(120)
def test_replay_puts_every_recorded_message_on_its_original_key(recording) -> None:
    port = free_tcp_port()
    t, got, lock = _listen(port)
    try:
        r = _replay(str(recording["path"]), "--connect", f"tcp/127.0.0.1:{port}", "--speed", "20")
        assert r.returncode == 0, r.stderr
        expected = recording["sent"]
        assert wait_until(lambda: sum(got.values()) >= sum(expected.values()), 10.0)
        time.sleep(0.3)
        with lock:
            assert got == expected  # the same keys, the trajectory's episode/part too, the same counts
        assert f"replayed {sum(expected.values())} of" in r.stdout
    finally:
        t.close()


@pytest.mark.timeout(120)
def test_replay_of_a_truncated_or_foreign_file_is_one_line_and_publishes_nothing(recording, tmp_path) -> None:
    data = recording["path"].read_bytes()
    truncated = tmp_path / "cut.mcap"
    truncated.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "junk.mcap"
    garbage.write_bytes(b"not an mcap file at all" * 10)
    port = free_tcp_port()
    t, got, _ = _listen(port)
    try:
        for bad in (truncated, garbage):
            r = _replay(str(bad), "--connect", f"tcp/127.0.0.1:{port}", "--wait-s", "2")
            assert r.returncode == 2, (r.stdout, r.stderr)
            lines = r.stderr.strip().splitlines()
            assert len(lines) == 1 and str(bad) in lines[0] and "truncated or corrupt" in lines[0], r.stderr
        r = _replay(str(tmp_path / "missing.mcap"))
        assert r.returncode == 2 and "no such file" in r.stderr and len(r.stderr.strip().splitlines()) == 1
        time.sleep(0.3)
        assert sum(got.values()) == 0
    finally:
        t.close()


# -- bounds ---------------------------------------------------------------------------------
@pytest.mark.timeout(60)
def test_a_full_queue_drops_and_counts_without_waiting(tmp_path) -> None:
    rec = StationRecorder(RecordingConfig(path=str(tmp_path / "q.mcap"), queue_max_messages=5), "gs1")
    key = keys.agent_report(AGENTS[0])
    payload = codec.encode(_report(AGENTS[0], 0.0, 0.0))
    t0 = time.monotonic()
    accepted = [rec.offer_sample(key, payload) for _ in range(50)]  # no writer yet: the queue only fills
    assert time.monotonic() - t0 < 0.5
    assert accepted.count(True) == 5 and rec.stats.dropped == {"queue_full": 45}
    rec.start()
    assert rec.close(10.0)
    counts, _ = _read(tmp_path / "q.mcap")
    assert counts[RAW_PREFIX + key] == 5 and counts[f"/drones/{AGENTS[0]}/fix"] == 5


@pytest.mark.timeout(60)
def test_segments_rotate_and_only_the_newest_are_kept(tmp_path) -> None:
    path = tmp_path / "rot.mcap"
    path.write_bytes(b"an earlier run's file")  # never overwritten: the recording starts at the next segment
    rec = StationRecorder(RecordingConfig(path=str(path), max_file_mb=0.02, chunk_kb=4, max_files=2), "gs1").start()
    rng = np.random.default_rng(0)
    key = keys.agent_status(AGENTS[0])
    for _ in range(3000):  # ~600 kB of incompressible payloads: ~30 segments of 20 kB
        assert rec.offer_sample(key, rng.bytes(200))
        while rec.queued > 1000:
            time.sleep(0.01)
    assert rec.close(10.0)
    segs = existing_segments(path)
    assert len(segs) == 2 and 0 not in segs, sorted(segs)  # the earlier file was the oldest: deleted
    assert len(rec.stats.files) > 10 and len(rec.stats.deleted) == len(rec.stats.files) + 1 - 2
    for p in segs.values():
        assert p.stat().st_size < 0.02 * 1024 * 1024 + 3 * 4096 + 8192  # cap + one chunk + schema/summary
        counts, _ = _read(p)
        assert counts[RAW_PREFIX + key] > 0


def test_recording_config_is_checked_and_names_the_key(tmp_path) -> None:
    p = tmp_path / "s.toml"
    p.write_text('[recording]\npath = "r.mcap"\nmax_files = 3\norigin_lat_deg = 46.5\norigin_lon_deg = 7.25\n')
    cfg = load_station_config(p)
    assert cfg.recording.enabled and cfg.recording.max_files == 3
    assert not load_station_config(None).recording.enabled  # off by default
    for bad, word in (('[recording]\npaht = "r.mcap"\n', "paht"), ("[recording]\nmax_files = 0\n", "recording.max_files"),
                      ("[recording]\norigin_lat_deg = 46.5\n", "origin_lon_deg"), ("[recording]\nmax_file_mb = -1\n", "max_file_mb")):
        p.write_text(bad)
        with pytest.raises(ConfigError, match=word):
            load_station_config(p)


# -- the real service -----------------------------------------------------------------------
@pytest.mark.timeout(180)
def test_sigterm_leaves_a_readable_recording(tmp_path, seeded_bank) -> None:
    port = free_tcp_port()
    rec_path = tmp_path / "runs" / "station.mcap"
    cfg = tmp_path / "station.toml"
    cfg.write_text(f'status_period_s = 0.2\n[recording]\npath = "{rec_path}"\n')
    log_path = tmp_path / "station.log"
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen([sys.executable, "-m", "firefleet", "ground", "--listen", f"tcp/127.0.0.1:{port}",
                                 "--bank", str(seeded_bank), "--config", str(cfg)],
                                stdout=logf, stderr=subprocess.STDOUT, env=ENV, cwd=tmp_path)
    try:
        with ZenohTransport(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"])) as t:
            statuses = Counter()
            t.subscribe(keys.station_status("gs1"), lambda k, p: statuses.update([k]))
            assert wait_until(lambda: statuses[keys.station_status("gs1")] >= 3, 90.0), log_path.read_text()
            t.put(keys.agent_report(AGENTS[0]), codec.encode(_report(AGENTS[0], 0.0, 0.0)), keys.QOS_REPORT)
            time.sleep(1.0)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=60) == 0, log_path.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    counts, msgs = _read(rec_path)  # a summary and statistics: closed cleanly
    assert counts[RAW_PREFIX + keys.station_status("gs1")] >= 3
    assert counts[RAW_PREFIX + keys.agent_report(AGENTS[0])] == 1 and counts[f"/drones/{AGENTS[0]}/fix"] == 1
    logs = [d for topic, _, _, d in msgs if topic == "/station/log"]
    assert logs, "the station's log lines are recorded"


# -- the demo -------------------------------------------------------------------------------
@pytest.mark.timeout(600)
def test_the_demo_records_by_default(tmp_path) -> None:
    from firefleet.demo import build_parser, run_demo

    args = build_parser("test").parse_args(["--agents", "20", "--iterations", "1", "--episode-s", "60", "--grid-cells", "96",
                                            "--out", str(tmp_path), "--no-progress"])
    s = run_demo(args)
    path = tmp_path / "run.mcap"
    assert s["recording"]["files"] == [str(path)] and s["recording"]["dropped"] == {}
    counts, msgs = _read(path)
    fixes = {t: n for t, n in counts.items() if t.startswith("/drones/") and t.endswith("/fix")}
    assert len(fixes) == 20  # a LocationFix channel per drone
    for topic, n in fixes.items():
        aid = topic.split("/")[2]
        # every report drawn on the map: the swarm host sends them in its batches (schema 1.8)
        sent = counts.get(RAW_PREFIX + keys.agent_report(aid), 0) + counts.get(RAW_PREFIX + keys.host_reports("sw1"), 0)
        assert sent == n and counts.get(RAW_PREFIX + keys.host_reports("sw1"), 0) >= 1
    assert counts["/fire/grid"] == counts["/plan/scene"] >= 1
    assert sum(n for t, n in counts.items() if keys.key_kind(t[len(RAW_PREFIX):]) == "trajectory") >= 20
    times = [t for _, _, t, _ in msgs]
    assert times == sorted(times)
