"""The benchmarks' quick modes run and write their figures (the figures are not asserted:
speed targets are measured, recorded in docs/benchmarks.md, never timed in tests)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(300)
def test_agent_benchmark_quick_mode(tmp_path: Path) -> None:
    out = tmp_path / "agent.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_agent.py"), "--quick", "--out", str(out)],
                   check=True, cwd=ROOT, timeout=280, capture_output=True)
    res = json.loads(out.read_text())
    assert res["agents"] == 300 and res["reports"] == 300
    assert res["decide_ms_per_step"] > 0 and res["onnx_batched_ms"] > 0


@pytest.mark.timeout(300)
def test_training_loop_benchmark_quick_mode(tmp_path: Path) -> None:
    out = tmp_path / "training_loop.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_training_loop.py"), "--quick", "--out", str(out)],
                   check=True, cwd=ROOT, timeout=280, capture_output=True)
    res = json.loads(out.read_text())
    assert res["agents"] == 60 and res["thread"]["updates"] > 0
    for phase in ("idle", "thread", "process"):
        assert res[phase]["rounds"] == 4 and res[phase]["latency_ms_max"] < 30_000  # every round was planned


@pytest.mark.timeout(300)
def test_matcher_benchmark_small_run(tmp_path: Path) -> None:
    out = tmp_path / "matcher.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_matcher.py"), "--agents", "200", "--activities", "20",
                    "--rounds", "3", "--out", str(out)], check=True, cwd=ROOT, timeout=280, capture_output=True)
    res = json.loads(out.read_text())
    assert res["agents"] == 200 and res["rounds"] == 3 and 0 < res["median_ms"] <= res["max_ms"]


@pytest.mark.timeout(200)
def test_presence_benchmark_small_run(tmp_path: Path) -> None:
    """300 agents on one host are one liveliness token (the old way: 300), and every put arrives."""
    out = tmp_path / "presence.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_presence.py"), "--new", "300", "--old", "300",
                    "--puts", "200", "--out", str(out)], check=True, cwd=ROOT, timeout=180, capture_output=True)
    cases = {c["way"]: c for c in json.loads(out.read_text())["cases"]}
    assert cases["new"]["tokens_seen_by_station"] == 1 and cases["old"]["tokens_seen_by_station"] == 300
    assert cases["new"]["received"] == cases["old"]["received"] == 200
    assert cases["new"]["put_us_median"] > 0


@pytest.mark.timeout(200)
def test_ingest_benchmark_quick_mode(tmp_path: Path) -> None:
    """300 reports, single and batched, through the station's ingest; one signed batch of assignments."""
    out = tmp_path / "ingest.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_ingest.py"), "--quick", "--out", str(out)],
                   check=True, cwd=ROOT, timeout=180, capture_output=True)
    res = json.loads(out.read_text())
    assert res["agents"] == 300 and res["batch_bytes"] > 300 * 500
    # timings are figures, not assertions: only that each was measured (a loaded machine can
    # make the decode+fuse median exceed the whole-ingest median, measured apart)
    assert res["batch_decode_fuse_ms"] > 0 and res["batch_ms"] > 0 and res["sign_batch_ms"] > 0


@pytest.mark.timeout(300)
def test_assign_benchmark_quick_mode(tmp_path: Path) -> None:
    """Every registered distributor on 25 and 300 agents: timed, checker-clean, never better than exact."""
    out = tmp_path / "assign.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_assign.py"), "--quick", "--out", str(out)],
                   check=True, cwd=ROOT, timeout=280, capture_output=True)
    res = json.loads(out.read_text())
    assert [s["agents"] for s in res["sizes"]] == [25, 300] and res["cycles"] == 3
    for s in res["sizes"]:
        assert {"exact", "lsap", "astar", "rules"} <= set(s["distributors"])
        for name, d in s["distributors"].items():
            assert 0 < d["median_ms"] <= d["max_ms"], name
            assert d["violations"] == 0 and d["unstaffed_max"] <= 0, name
            assert d["gap_pct_median"] >= -1e-6, name  # the exact optimum is the floor
        assert s["distributors"]["exact"]["gap_pct_max"] == 0.0


@pytest.mark.timeout(300)
@pytest.mark.parametrize("station", ["thread", "process"])
def test_swarm_benchmark_quick_mode(tmp_path: Path, station: str) -> None:
    """A 60-agent swarm host against a live station over loopback Zenoh, 2 episodes: every
    report round planned once, both episodes trained, every figure written -- with the station
    on a thread of the run's process or in its own (`--station process`, the station's figures
    sent back from there)."""
    out = tmp_path / "swarm.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_swarm.py"), "--quick", "--station", station,
                    "--out", str(out)], check=True, cwd=ROOT, timeout=280, capture_output=True)
    res = json.loads(out.read_text())
    (r,) = res["runs"]
    assert r["agents"] == 60 and r["hosts"] == 1 and r["sim_s"] == 120.0 and r["station"] == station
    assert (r["station_peak_rss_mb"] is None) == (station == "thread") and r["cpu_s"] > 0
    assert r["report_rounds"] == 9 and r["planning_passes"] == r["report_rounds"] and r["passes_per_round"] == 1.0
    assert r["episodes_trained"] == 2 and len(r["per_iteration"]) == 2 and r["swarm_late_rounds"] == 0
    assert r["sim_s_per_wall_s"] > 0 and r["decision_steps_per_s"] > 0 and r["station_msgs_per_s"]["received"] > 0
    assert r["cycle_ms"]["idle"]["steps"] > 0 and r["peak_rss_mb"] > 0
    # Every active agent reports the served version in the first round after each training
    # (issue 10 item 6): the host waits for the trained versions before its next round.
    shares = [s["share"] for s in r["on_latest_after_training"]]
    assert shares == [1.0, 1.0], r["on_latest_after_training"]
    assert r["inboxes"]["station/report_batches"]["received"] >= 9 and r["inboxes"]["station/report_batches"]["dropped"] == 0
    assert set(r["host_wall_s"]) >= {"round_wait", "train_wait", "decide", "fire_step", "fly_and_spray", "other"}


@pytest.mark.timeout(200)
def test_swarm_benchmark_two_hosts_through_a_router(tmp_path: Path) -> None:
    """60 agents split over two swarm hosts on one world's fire through a router, 2 short
    episodes: both hosts' agents planned and trained as one fleet, replicas never diverged,
    every figure written (and the distributor asked for is the station's)."""
    out = tmp_path / "swarm2.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_swarm.py"), "--agents", "60", "--hosts", "2",
                    "--iterations", "2", "--episode-s", "30", "--grid-cells", "100", "--distributor", "exact",
                    "--timeout-s", "170", "--out", str(out)], check=True, cwd=ROOT, timeout=190, capture_output=True)
    (r,) = json.loads(out.read_text())["runs"]
    assert r["agents"] == 60 and r["hosts"] == 2 and r["agents_per_host"] == [30, 30] and r["distributor"] == "exact"
    assert r["sim_s"] == 60.0 and r["episodes_trained"] == 2 and r["swarm_late_rounds"] == 0
    assert all(n > 0 for n in r["assignments_received_per_host"])  # both hosts' agents were planned
    assert r["world"]["hosts"] == ["ha", "hb"] and r["world"]["divergences"] == 0 and r["world"]["gone"] == []
    assert r["world"]["steps"] == 60 and r["world"]["digest_rounds"] > 0
    assert r["report_rounds"] > 0 and r["planning_passes"] > 0 and r["passes_per_round"] > 0
    assert r["sim_s_per_wall_s"] > 0 and r["decision_steps_per_s"] > 0 and r["station_msgs_per_s"]["received"] > 0
    assert r["host_msgs_per_s"]["put"] > 0 and r["peak_rss_mb"] > 0 and len(r["host_wall_s_per_host"]) == 2
    for parts in r["host_wall_s_per_host"]:
        assert set(parts) >= {"round_wait", "train_wait", "decide", "world_send", "world_wait", "fire_step", "other"}
    # Every active agent reports the served version in the first round after each training
    # (issue 10 item 6): the host waits for the trained versions before its next round.
    shares = [s["share"] for s in r["on_latest_after_training"]]
    assert shares == [1.0, 1.0], r["on_latest_after_training"]
    for box in ("host/assignment_batches", "host1/assignment_batches"):
        assert r["inboxes"][box]["received"] > 0 and r["inboxes"][box]["dropped"] == 0


def test_swarm_benchmark_refuses_an_unknown_distributor() -> None:
    p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_swarm.py"), "--distributor", "nope"],
                       cwd=ROOT, timeout=60, capture_output=True, text=True)
    assert p.returncode == 2 and "--distributor" in p.stderr and "lsap" in p.stderr


def test_the_soaks_rss_floor_ignores_an_episodes_sawtooth_and_sees_a_leak() -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from rss_floor import floor_growth_pct, floors
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    t = [i * 0.5 for i in range(240)]
    ends = [10.0 * k for k in range(12)]  # an episode ends every 10 s; its peak grows with the workload
    sawtooth = [(s, 400.0 + (20.0 + s / 2) * ((s % 10.0) / 10.0)) for s in t]
    assert floors(sawtooth, ends) == [400.0] * 12 and floor_growth_pct(sawtooth, ends) == 0.0
    leak = [(s, mb + 0.25 * s) for s, mb in sawtooth]  # the same, plus 0.25 MiB per second
    assert floor_growth_pct(leak, ends) == pytest.approx(100 * 0.25 * 110 / 400.0, abs=0.01)  # rounded to 0.01 %
    assert floor_growth_pct(leak, ends[:1]) is None


def test_a_processs_heap_release_line_is_read_back_per_process(caplog: pytest.LogCaptureFixture) -> None:
    """What `release_free_heap(who)` logs is what the soak benchmark reads: per process, in order."""
    import logging

    from shared.heap import release_free_heap, resident_mib

    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from rss_floor import at_release
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    if resident_mib() is None:
        pytest.skip("no /proc/self/status here")
    with caplog.at_level(logging.INFO, logger="shared.heap"):
        release_free_heap("station gs1")
        ballast = bytearray(64 * 2**20)  # 64 MiB, written: resident until freed
        ballast[:: 4096] = b"\x01" * len(ballast[:: 4096])
        release_free_heap("swarm host s1")
        release_free_heap("station gs1")
    got = at_release("\n".join(f"2026-12-18 INFO x {r.name}: {r.getMessage()}" for r in caplog.records))
    assert set(got) == {"station gs1", "swarm host s1"}
    st = got["station gs1"]
    assert len(st["rss_mb"]) == len(st["anon_mb"]) == 2
    assert st["anon_mb"][1] - st["anon_mb"][0] > 50  # the 64 MiB still held at the second release
    assert st["growth_pct"] == pytest.approx(100 * (st["rss_mb"][1] - st["rss_mb"][0]) / st["rss_mb"][0], abs=0.01)
    assert got["swarm host s1"]["growth_pct"] is None  # one release: no growth to state
    del ballast
