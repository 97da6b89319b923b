"""Issue 12 item 8: the live view, the recording's channels on a Foxglove WebSocket server.

Real components on loopback: a `Station` over real Zenoh sessions fed real reports, serving
`[live]` on a free port (and recording, to compare the two); a WebSocket client on a plain
socket (`foxglove_ws`, RFC 6455 with the `foxglove.sdk.v1` subprotocol) that subscribes as
channels are advertised and decodes the frames with protobuf from the advertised schemas;
`firefleet ground --live` as a subprocess stopped by SIGTERM; the demo with `--live`. Every
wait is bounded.
"""

from __future__ import annotations

import base64
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from ground_station.config import LiveConfig, RecordingConfig, StationConfig, load_station_config
from ground_station.recording.recorder import StationRecorder
from ground_station.station import Station
from shared import codec, keys
from shared.clock import ManualClock
from shared.errors import ConfigError
from shared.geo import GeoOrigin, enu_to_global
from shared.messages import SensorReport
from shared.testing import example_messages
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port, loopback_pair_configs
from tests.conftest import wait_until
from tests.station.foxglove_ws import FoxgloveWsClient, LiveCollector

ROOT = Path(__file__).resolve().parents[2]
AGENTS = ("ag-00001", "ag-00002", "ag-00003")
ORIGIN = GeoOrigin(46.5, 7.25, 1200.0)
ENV = {"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def _report(aid: str, sent_s: float, east: float) -> SensorReport:
    r = example_messages()["report"]
    return msgspec.structs.replace(r, sender=aid, agent_id=aid, sent_s=sent_s, east_m=east, north_m=-20.0 + sent_s)


def _decoder(channel: dict):
    """The protobuf class of an advertised channel, from the FileDescriptorSet it carries."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf", channel
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"])).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def _file_topics(path: Path) -> set[str]:
    with open(path, "rb") as f:
        return {c.topic for c in make_reader(f).get_summary().channels.values()}


@pytest.mark.timeout(120)
def test_a_live_client_receives_the_drones_positions_and_the_fused_fire_map(tmp_path, seeded_bank) -> None:
    path = tmp_path / "station.mcap"
    cfg = StationConfig(bank_dir=str(seeded_bank), round_timeout_s=1.0, status_period_s=3600.0,
                        recording=RecordingConfig(path=str(path), origin_lat_deg=ORIGIN.lat_deg,
                                                  origin_lon_deg=ORIGIN.lon_deg, origin_amsl_m=ORIGIN.amsl_m),
                        live=LiveConfig(enabled=True, port=0))
    a_cfg, b_cfg = loopback_pair_configs()
    watched = {f"/drones/{AGENTS[0]}/fix", "/fire/grid"}
    with ZenohTransport(a_cfg) as st_t, ZenohTransport(b_cfg) as ag_t:
        st = Station(cfg, st_t, ManualClock())
        live = st.recorder.live
        assert live is not None and live.port and live.url == f"ws://127.0.0.1:{live.port}"
        client = LiveCollector("127.0.0.1", live.port, watched.__contains__)
        try:
            time.sleep(0.3)
            sent: list[SensorReport] = []
            for rnd in (0.0, 15.0, 30.0):
                for i, aid in enumerate(AGENTS):
                    rep = _report(aid, rnd, 100.0 * i)
                    sent.append(rep)
                    ag_t.put(keys.agent_report(aid), codec.encode(rep), keys.QOS_REPORT)
                assert wait_until(lambda: len(st.reports_in) == len(AGENTS), 10.0)
                n = {0.0: 1, 15.0: 2, 30.0: 3}[rnd]
                assert wait_until(lambda: st.stats.planning_passes == n, 15.0, poll=st.step)
                # the channels are made by the first round: subscribed (as advertised) before the next
                assert wait_until(lambda: set(client.topics()) == watched, 10.0), (client.advertised.keys(), client.error)
            assert wait_until(lambda: len(client.messages("/fire/grid")) >= 2, 10.0), client.error
            assert wait_until(lambda: len(client.messages(f"/drones/{AGENTS[0]}/fix")) >= 2, 10.0), "\n".join(map(str, client.ops))
            fire = st.firemap.intensity.copy()
            advertised = set(client.advertised)
        finally:
            client.close()
            assert st.close(10.0)
    assert client.server_info is not None and client.server_info["name"] == "firefleet station gs1"
    assert client.client.subprotocol == "foxglove.sdk.v1"

    fix_cls = _decoder(client.by_topic[f"/drones/{AGENTS[0]}/fix"].channel)
    fixes = [fix_cls.FromString(m.payload) for m in client.messages(f"/drones/{AGENTS[0]}/fix")]
    mine = {r.sent_s: r for r in sent if r.agent_id == AGENTS[0]}
    for fix in fixes:
        r = mine[float({kv.key: kv.value for kv in fix.metadata}["sent_s"])]
        lat, lon, _ = enu_to_global(r.east_m, r.north_m, r.up_m, ORIGIN)
        assert math.isclose(fix.latitude, lat, abs_tol=1e-9) and math.isclose(fix.longitude, lon, abs_tol=1e-9)
        assert abs(fix.latitude - ORIGIN.lat_deg) < 0.01 and abs(fix.longitude - ORIGIN.lon_deg) < 0.01

    grid_cls = _decoder(client.by_topic["/fire/grid"].channel)
    grid = grid_cls.FromString(client.messages("/fire/grid")[-1].payload)
    assert grid.column_count == fire.shape[1] and len(grid.data) == fire.size  # the fused map's dimensions
    cells = np.frombuffer(grid.data, np.uint8).reshape(fire.shape)
    assert cells.any() and np.array_equal(cells, np.clip(np.rint(fire * 255), 0, 255).astype(np.uint8))
    # one source of truth: the live view advertises what the file holds
    assert advertised == _file_topics(path)


@pytest.mark.timeout(60)
def test_a_client_that_stops_reading_never_holds_up_the_recorder(tmp_path) -> None:
    """foxglove-sdk keeps `message_backlog` messages per client and drops the oldest: the writer
    never waits for the socket, and closing is bounded even though the client never reads."""
    rec = StationRecorder(RecordingConfig(), "gs1", live=LiveConfig(enabled=True, port=0, message_backlog=8)).start()
    key = keys.agent_status(AGENTS[0])
    rng = np.random.default_rng(0)
    rec.offer_sample(key, rng.bytes(100))  # makes the channel, so the client can subscribe to it
    stalled = FoxgloveWsClient("127.0.0.1", rec.live.port)
    stalled.recv()  # serverInfo
    cid = next(ch["id"] for ch in json.loads(stalled.recv())["channels"] if ch["topic"] == f"/zenoh/{key}")
    stalled.send_json({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": cid}]})
    time.sleep(0.3)
    n, t0 = 400, time.monotonic()
    for _ in range(n):  # 40 MB: far past the socket buffers and the backlog
        assert rec.offer_sample(key, rng.bytes(100_000))
        while rec.queued > 50:
            time.sleep(0.005)
    assert wait_until(lambda: rec.queued == 0, 20.0)
    assert time.monotonic() - t0 < 30.0
    t1 = time.monotonic()
    assert rec.close(10.0) and time.monotonic() - t1 < 8.0
    assert rec.stats.dropped == {} and rec.stats.samples == n + 1
    got = 0
    stalled.sock.settimeout(1.0)
    try:
        while True:
            m = stalled.recv()
            got += not isinstance(m, str)
    except (OSError, ConnectionError):
        pass
    stalled.close()
    assert 0 < got < n, got  # the oldest were dropped for it, not queued without bound


def test_live_config_is_checked_and_the_flags_override_the_file(tmp_path) -> None:
    p = tmp_path / "s.toml"
    p.write_text('[live]\nenabled = false\nport = 9000\nmessage_backlog = 64\n')
    cfg = load_station_config(p, {"live": {"enabled": True, "host": None, "port": None}})
    assert cfg.live == LiveConfig(enabled=True, host="127.0.0.1", port=9000, message_backlog=64)
    assert load_station_config(p, {"live": {"enabled": None, "host": "::1", "port": 0}}).live.port == 0
    assert not load_station_config(None).live.enabled and load_station_config(None).live.host == "127.0.0.1"
    for bad, word in (("[live]\nprot = 1\n", "prot"), ("[live]\nport = 70000\n", "live.port"),
                      ("[live]\nmessage_backlog = 0\n", "live.message_backlog"), ('[live]\nhost = ""\n', "live.host")):
        p.write_text(bad)
        with pytest.raises(ConfigError, match=word):
            load_station_config(p)


@pytest.mark.timeout(60)
def test_a_taken_live_port_is_one_error_that_names_it() -> None:
    port = free_tcp_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
        rec = StationRecorder(RecordingConfig(), "gs1", live=LiveConfig(enabled=True, port=port))
        with pytest.raises(ConfigError, match=f"127.0.0.1:{port}.*--live-port"):
            rec.start()


# -- the real service -----------------------------------------------------------------------
@pytest.mark.timeout(180)
def test_ground_live_serves_until_sigterm(tmp_path, seeded_bank) -> None:
    zport, lport = free_tcp_port(), free_tcp_port()
    err = tmp_path / "station.log"
    with open(err, "wb") as logf:
        proc = subprocess.Popen([sys.executable, "-m", "firefleet", "ground", "--listen", f"tcp/127.0.0.1:{zport}",
                                 "--bank", str(seeded_bank), "--live", "--live-port", str(lport)],
                                stdout=logf, stderr=subprocess.STDOUT, env={**os.environ, **ENV}, cwd=tmp_path)
    try:
        client = LiveCollector("127.0.0.1", lport, lambda topic: topic == "/station/log", connect_timeout_s=90.0)
        try:
            with ZenohTransport(TransportConfig(connect=[f"tcp/127.0.0.1:{zport}"])) as t:
                assert wait_until(lambda: "/station/log" in client.advertised, 60.0), (client.error, err.read_text())
                time.sleep(0.3)  # subscribed
                t.put(keys.agent_report(AGENTS[0]), codec.encode(_report(AGENTS[0], 0.0, 0.0)), keys.QOS_REPORT)
                assert wait_until(lambda: f"/drones/{AGENTS[0]}/fix" in client.advertised, 30.0), err.read_text()
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=60) == 0, err.read_text()
            assert wait_until(lambda: client.error is not None, 10.0)  # the server closed the connection
        finally:
            client.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert f"live view: ws://127.0.0.1:{lport}" in err.read_text()
    assert client.server_info is not None and client.server_info["name"] == "firefleet station gs1"
    with pytest.raises(OSError):  # nothing listens there any more
        FoxgloveWsClient("127.0.0.1", lport, timeout_s=2.0)


# -- the demo -------------------------------------------------------------------------------
@pytest.mark.timeout(600)
def test_the_demo_serves_its_run_live(tmp_path) -> None:
    from firefleet.demo import build_parser, run_demo

    port = free_tcp_port()
    args = build_parser("test").parse_args(["--agents", "6", "--iterations", "1", "--episode-s", "60", "--grid-cells", "96",
                                            "--out", str(tmp_path), "--no-progress", "--no-record",
                                            "--live", "--live-port", str(port)])
    box: dict = {}
    thread = threading.Thread(target=lambda: box.update(summary=run_demo(args)), daemon=True)
    thread.start()
    client = LiveCollector("127.0.0.1", port, lambda t: t == "/fire/grid" or t.endswith("/fix"), connect_timeout_s=120.0)
    try:
        thread.join(540)
        assert not thread.is_alive() and "summary" in box
    finally:
        client.close()
    s = box["summary"]
    assert s["recording"]["files"] == [] and s["recording"]["live"] is None  # served, then stopped
    fixes = [t for t in client.topics() if t.endswith("/fix")]
    assert len(fixes) == 6 and any(client.messages(t) for t in fixes)
    grids = client.messages("/fire/grid")
    assert grids, client.advertised.keys()
    grid = _decoder(client.by_topic["/fire/grid"].channel).FromString(grids[-1].payload)
    assert grid.column_count == 96 and len(grid.data) == 96 * 96
