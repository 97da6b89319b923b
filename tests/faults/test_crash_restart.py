"""Issue 8 item 6: crash and restart lose nothing (docs/reliability.md, "Crash and restart").

Real components only: Zenoh sessions on tcp/127.0.0.1, the station as a `firefleet ground`
subprocess where kill -9 is the point, the bank writer killed mid-write in a subprocess.
Every wait is bounded; every process is killed at the end.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest

from edge_agent.failsafe import FailsafeAction
from edge_agent.link import AgentLink
from edge_agent.policy.store import PolicyStore
from edge_agent.retention import RetentionConfig, TrajectoryRetention
from edge_agent.runtime import AgentRuntime
from edge_agent.sensors import NullEnvironmentSensor, NullFireSensor
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from ground_station.config import StationConfig
from ground_station.episode_ledger import LEDGER_FILE, EpisodeLedger
from ground_station.phase2.bank import MANIFEST_FILE, PolicyBank
from ground_station.station import Station
from shared import codec, keys
from shared.activities import ActivityType
from shared.clock import ManualClock
from shared.groups import Group
from shared.messages import StationStatus
from shared.signing import StationTrust
from shared.testing import example_messages
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port
from sim.scenario import ScenarioConfig, build_scenario
from sim.swarm import SwarmConfig, SwarmHost, SwarmResult
from tests.conftest import wait_until

ROOT = Path(__file__).resolve().parents[2]
GRID_CELLS = 64
CELL_M = 30.0


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
            "OMP_NUM_THREADS": "1"}


class _Ground:
    """`python -m firefleet ground` in a subprocess on one bank and port; log to a file."""

    def __init__(self, tmp: Path, bank: Path, port: int) -> None:
        self.tmp, self.bank, self.port = tmp, bank, port
        self.cfg = tmp / "station.toml"
        self.cfg.write_text(
            f"map_size_m = {GRID_CELLS * CELL_M}\nmap_cell_m = {CELL_M}\nround_timeout_s = 2.0\n"
            "episode_timeout_s = 20.0\nstatus_period_s = 0.2\nmin_transitions = 1\n")
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self) -> None:
        self.starts += 1
        with open(self.tmp / f"station-{self.starts}.log", "wb") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "firefleet", "ground", "--listen", f"tcp/127.0.0.1:{self.port}",
                 "--bank", str(self.bank), "--config", str(self.cfg), "--log-level", "INFO"],
                stdout=log, stderr=subprocess.STDOUT, env=_env(), cwd=self.tmp)

    def kill9(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def log(self, n: int) -> str:
        return (self.tmp / f"station-{n}.log").read_text(errors="replace")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def _version_dirs(bank: Path) -> set[Path]:
    return {p for p in bank.glob("*/*/v*") if p.is_dir()}


def _swarm(port: int, pub_hex: str, agents: int, iterations: int, seed: int) -> tuple[SwarmHost, ZenohTransport]:
    sc = build_scenario(ScenarioConfig(seed=seed, grid_cells=GRID_CELLS, cell_m=CELL_M, fire_units=0.3, hotspots=3))
    t = ZenohTransport(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"])).open()
    cfg = SwarmConfig(agents=agents, iterations=iterations, episode_s=30.0, round_timeout_s=3.0,
                      training_timeout_s=45.0, station_timeout_s=40.0, seed=seed, station_public_key=pub_hex)
    return SwarmHost(sc, cfg, t), t


def _status(t: ZenohTransport, timeout_s: float = 10.0) -> StationStatus:
    got: list[StationStatus] = []

    def ask() -> bool:
        for _, payload in t.get(keys.station_status("gs1"), timeout_s=1.0):
            got.append(codec.decode_ingress(payload, StationStatus))
        return bool(got)

    assert wait_until(ask, timeout_s)
    return got[-1]


def _assert_bank_intact(bank_dir: Path) -> PolicyBank:
    """Every version directory with a manifest hash-verifies; the ones without are never served."""
    bank = PolicyBank(bank_dir)
    for d in _version_dirs(bank_dir):
        g, a = Group.parse(d.parent.parent.name), {x.key: x for x in ActivityType}[d.parent.name]
        entry = bank.get(g, a, int(d.name[1:]))
        if (d / MANIFEST_FILE).is_file():
            assert entry is not None, f"{d} has a manifest but does not verify"
        else:
            assert entry is None
    for g in Group:
        for a in ActivityType:
            served = bank.served(g, a)
            assert served is not None and (served.path / MANIFEST_FILE).is_file()
    return bank


# -- kill -9 of the station mid-training ------------------------------------------------------
@pytest.mark.timeout(240)
def test_kill_9_mid_training_restart_retrains_the_resent_episode_and_a_new_swarm_never_reuses_a_number(
        tmp_path: Path, seeded_bank: Path, station_signer) -> None:
    port = free_tcp_port()
    ground = _Ground(tmp_path, seeded_bank, port)
    before = _version_dirs(seeded_bank)
    ground.start()
    host, sw_t = _swarm(port, station_signer.public_hex, agents=12, iterations=2, seed=3)
    out: dict[str, SwarmResult | BaseException] = {}

    def fly() -> None:
        try:
            out["result"] = host.run()
        except BaseException as e:  # noqa: BLE001 - handed to the test thread
            out["result"] = e

    swarm = threading.Thread(target=fly, daemon=True)
    try:
        swarm.start()
        # The first new version directory: the station is training episode 1's first policy
        # (maybe still writing it). Kill it right there.
        assert wait_until(lambda: len(_version_dirs(seeded_bank)) > len(before) or not swarm.is_alive(), 150.0), \
            ground.log(1)[-3000:]
        assert swarm.is_alive(), out
        ground.kill9()
        killed_episode = host.episodes[-1]
        assigned_at_kill = host.link.assignments_received
        ledger = EpisodeLedger.load(seeded_bank)
        assert killed_episode not in ledger.trained, "killed too late: the episode was already acknowledged"
        time.sleep(1.0)  # the swarm notices it gone
        ground.start()
        swarm.join(timeout=150)
        assert not swarm.is_alive(), ground.log(2)[-3000:]
        res = out["result"]
        assert isinstance(res, SwarmResult), res
        # the swarm noticed the new station and re-sent instead of waiting out its 45 s timeout
        assert res.late_trainings == 0 and res.station_restarts >= 1 and res.episodes_lost == 0, res
        assert host.link.retained.stats.resent_batches >= 12
        assert host.link.retained.episodes == []  # everything acknowledged, nothing kept
        assert host.link.assignments_received > assigned_at_kill  # the new station steers them
        assert host.link.drops.snapshot().get("assignment/replayed", 0) == 0
        status = _status(sw_t)
        first_run = list(host.episodes)
        assert set(first_run) <= set(status.episodes_trained)
        bank = _assert_bank_intact(seeded_bank)
        # the interrupted episode updated each policy once, not once per station incarnation
        for g in Group:
            for a in ActivityType:
                eps = [e.manifest.trained_on_episode for e in bank.all_versions(g, a)]
                assert eps.count(killed_episode) <= 1, (g, a, eps)
        sw_t.close()

        # a restarted swarm (a new process would be the same: it starts from nothing)
        host2, sw_t2 = _swarm(port, station_signer.public_hex, agents=12, iterations=1, seed=4)
        res2 = host2.run()
        assert res2.late_trainings == 0, res2
        assert host2.episodes[0] >= status.next_episode > max(first_run)
        assert not set(host2.episodes) & set(first_run)
        final = _status(sw_t2)
        assert len(final.episodes_trained) == len(set(final.episodes_trained))
        assert set(host2.episodes) <= set(final.episodes_trained)
        sw_t2.close()
    finally:
        ground.stop()
        swarm.join(timeout=5)
    _assert_bank_intact(seeded_bank)


# -- an episode nobody re-sends is marked lost ---------------------------------------------------
@pytest.mark.timeout(120)
def test_an_episode_open_at_a_crash_and_never_resent_is_marked_lost(zenoh_pair, seeded_bank: Path) -> None:
    st_t, ag_t = zenoh_pair
    led = EpisodeLedger.load(seeded_bank)
    led.opened(41)  # what a station killed while episode 41 was arriving leaves behind
    station = Station(StationConfig(bank_dir=str(seeded_bank), episode_timeout_s=1.0, status_period_s=0.1),
                      st_t, ManualClock())
    assert station.status().next_episode == 42 and 41 not in station.stats.episodes_lost
    assert wait_until(lambda: 41 in station.stats.episodes_lost, 15.0, poll=station.step)
    assert 41 in EpisodeLedger.load(seeded_bank).lost  # on disk before any status said so
    assert 41 in station.status().episodes_lost
    # its trajectories are refused from now on, like a trained episode's
    traj = msgspec.structs.replace(example_messages()["trajectory"], episode=41)
    station._on_alive(keys.host_alive("sw1"), True)
    station.presence.heard("sw1-00001", "sw1")  # known, as from its status
    ag_t.put(keys.agent_trajectory("sw1-00001", 41, 0), codec.encode(traj), keys.QOS_TRAJECTORY)
    assert wait_until(lambda: station.drops.snapshot().get("trajectory/stale", 0) == 1, 10.0, poll=station.step)


# -- agent side: retention bounds, re-send, de-duplication ---------------------------------------
def test_retention_keeps_unacknowledged_episodes_within_its_bounds() -> None:
    r = TrajectoryRetention(RetentionConfig(max_episodes=3, max_bytes=1000))
    for e in range(4):
        assert r.keep(e, [(f"k/{e}/0", b"x" * 100), (f"k/{e}/1", b"y" * 100)])
    assert r.episodes == [1, 2, 3] and r.bytes == 600  # by count: the oldest went
    assert r.stats.dropped_episodes == 1 and r.stats.dropped_bytes == 200
    assert r.keep(4, [("k/4/0", b"z" * 700)])
    assert r.episodes == [3, 4] and r.bytes == 900  # by bytes too: oldest first, whole episodes
    assert not r.keep(5, [("k/5/0", b"w" * 1001)])  # alone over the bound: not kept at all
    assert r.episodes == [3, 4] and r.stats.dropped_episodes == 4
    assert r.acknowledge([3, 99]) == 1 and r.episodes == [4] and r.bytes == 700
    assert r.unacknowledged() == [("k/4/0", b"z" * 700)]
    with pytest.raises(ValueError):
        RetentionConfig(max_episodes=0)


def _agent(t: ZenohTransport, trust: StationTrust, ids: list[str]) -> AgentLink:
    groups = [Group.SMALL] * len(ids)
    vehicles = SimulatedVehicleArray.from_groups(groups, np.array([[100.0 + 50 * i, 100.0] for i in range(len(ids))]))
    store = PolicyStore(trust=trust)
    rt = AgentRuntime(ids, groups, vehicles, NullFireSensor(), NullEnvironmentSensor(), store, np.random.default_rng(0))
    return AgentLink(t, rt, store, id_prefix="ag-", clock=ManualClock())


@pytest.mark.timeout(120)
def test_agents_resend_to_a_restarted_station_which_trains_each_part_once(seeded_bank: Path, trust) -> None:
    """A station that dies after receiving an episode and a new one on the same bank and port:
    the agent link re-sends on the new boot id, the new station de-duplicates a second copy,
    trains the episode and acknowledges it; the link then keeps nothing. The agents hold while
    the station is gone and fly their policy again once it is back."""
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    cfg = StationConfig(bank_dir=str(seeded_bank), status_period_s=0.1, episode_timeout_s=30.0, min_transitions=1)
    ids = ["ag-00001", "ag-00002"]
    with ZenohTransport(TransportConfig(connect=[ep])) as ag_t:
        link = _agent(ag_t, trust, ids)
        rt = link.rt
        with ZenohTransport(TransportConfig(listen=[ep])) as st_t:
            first = Station(cfg, st_t, ManualClock())
            assert wait_until(lambda: link.latest_station is not None and first.known_agents() >= set(ids), 15.0,
                              poll=lambda: (first.step(), link.poll()))
            link.fetch_all_latest()
            asg = example_messages()["assignment"]
            for aid in ids:  # work to record (the null fire sensor gives the planner nothing to assign)
                assert rt.on_assignment(msgspec.structs.replace(asg, agent_id=aid, sender="gs1", round_s=0.0))
            for k in range(4):
                rt.decide(float(5 * k))
            first_boot = link.latest_station.boot_id
            n = link.send_trajectories(7, 20.0)
            assert n >= 2 and link.retained.episodes == [7]
            # received but not trained: the process "dies" before its loop gets to it
            assert wait_until(lambda: len(first.traj_in) >= n, 10.0)
        assert wait_until(lambda: not link.station_present, 10.0, poll=link.poll)
        rt.station_present, rt.station_last_seen_s = link.station_present, link.station_last_seen_s
        rt.decide(25.0)
        assert np.all(rt.failsafe_actions == FailsafeAction.HOLD)  # no station: hold (then RTL later)
        with ZenohTransport(TransportConfig(listen=[ep])) as st_t:
            second = Station(cfg, st_t, ManualClock())
            assert second.boot_id != first_boot
            assert wait_until(lambda: link.station_restarts == 1, 15.0, poll=lambda: (second.step(), link.poll()))
            assert link.retained.stats.resent_batches == n
            link.resend_unacknowledged()  # a second copy (a link flap): dropped part by part
            assert wait_until(lambda: 7 in second.stats.episodes_trained, 30.0, poll=lambda: (second.step(), link.poll()))
            drops = second.drops.snapshot
            assert wait_until(lambda: drops().get("trajectory/duplicate", 0) + drops().get("trajectory/stale", 0) == n,
                              10.0, poll=lambda: (second.step(), link.poll()))
            assert wait_until(lambda: link.retained.episodes == [], 10.0, poll=lambda: (second.step(), link.poll()))
            rt.station_present, rt.station_last_seen_s = link.station_present, link.station_last_seen_s
            rt.decide(30.0)
            assert not np.any(rt.failsafe_actions == FailsafeAction.HOLD)  # resumed
            link.send_reports(30.0)
            assert wait_until(lambda: bool(np.all(rt.last_round_s >= 30.0)), 15.0,
                              poll=lambda: (second.step(), link.poll()))
    updated = [e for g in Group for a in ActivityType for e in PolicyBank(seeded_bank).all_versions(g, a)
               if e.manifest.trained_on_episode == 7]
    assert updated, "episode 7 trained no policy"
    assert len({(e.manifest.group, e.manifest.activity_type) for e in updated}) == len(updated)  # once per policy


@pytest.mark.timeout(60)
def test_a_duplicate_part_is_dropped_and_counted(zenoh_pair, seeded_bank: Path) -> None:
    st_t, ag_t = zenoh_pair
    station = Station(StationConfig(bank_dir=str(seeded_bank)), st_t, ManualClock())
    station._on_alive(keys.host_alive("sw1"), True)
    for aid in ("sw1-00001", "sw1-00002"):  # the second so the episode stays open
        station.presence.heard(aid, "sw1")
    traj = msgspec.structs.replace(example_messages()["trajectory"], final=False)
    for _ in range(3):
        ag_t.put(keys.agent_trajectory("sw1-00001", 0, 0), codec.encode(traj), keys.QOS_TRAJECTORY)
    assert wait_until(lambda: station.drops.snapshot().get("trajectory/duplicate", 0) == 2, 10.0, poll=station.step)
    assert len(station._episodes[0].batches) == 1 and station._episodes[0].transitions["sw1-00001"] == 2
    assert 0 in EpisodeLedger.load(seeded_bank).open  # opened on disk with its first part


def test_a_restarted_swarm_or_agent_skips_episode_numbers_the_station_closed(trust) -> None:
    class _NoTransport:
        def inbox(self, *a, **k): return None  # noqa: E704
        def declare_alive(self, *a): pass  # noqa: E704
        def watch_alive(self, *a): pass  # noqa: E704

    link = _agent(_NoTransport(), trust, ["ag-00001"])  # type: ignore[arg-type]
    assert link.usable_episode(0) == 0  # no station heard: keep counting
    link.latest_station = msgspec.structs.replace(example_messages()["station_status"], episodes_trained=[0, 1, 2],
                                                  episodes_lost=[3], next_episode=5)
    assert [link.usable_episode(e) for e in (0, 3, 4, 5, 9)] == [5, 5, 4, 5, 9]


# -- kill -9 mid-write of the bank --------------------------------------------------------------
WRITER = """
import sys
from pathlib import Path
from ground_station.phase2.bank import PolicyBank, restore
from shared.activities import ActivityType
from shared.groups import Group
bank = PolicyBank(Path(sys.argv[1]))
g, a = Group.SMALL, ActivityType.FIGHT_EDGE
base = bank.latest(g, a)
actor, critic, opt = restore(bank.load_state(base))
for i in range(1000):
    m = bank.add(g, a, actor, critic, opt, base.onnx, parent_version=base.manifest.version, algorithm="ppo",
                 trained_on_episode=i, created_s=float(i))
    print("stored", m.version, flush=True)
"""


@pytest.mark.timeout(120)
def test_kill_9_mid_bank_write_leaves_only_verified_versions_and_leftovers_are_ignored(
        tmp_path: Path, seeded_bank: Path, zenoh_pair, caplog) -> None:
    rng = random.Random(int(time.time()))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(seeded_bank)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=_env(), text=True)
    try:
        stored = 0
        deadline = time.monotonic() + 60
        while stored < 3 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line, proc.stderr.read()[-2000:]
            stored += line.startswith("stored")
        time.sleep(rng.uniform(0.0, 0.05))  # somewhere inside a later add()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    _assert_bank_intact(seeded_bank)
    # what a kill inside add() leaves, made certain: a version dir without a manifest, and an
    # old temporary file of an unfinished atomic write
    edge = seeded_bank / "small" / ActivityType.FIGHT_EDGE.key
    newest = max(int(p.name[1:]) for p in edge.glob("v*"))
    partial = edge / f"v{newest + 1:05d}"
    partial.mkdir()
    (partial / "policy.onnx").write_bytes(b"half an onnx")
    tmp = partial / f".{MANIFEST_FILE}.{'ab' * 16}.tmp"
    tmp.write_bytes(b'{"group": ')
    os.utime(tmp, (time.time() - 60, time.time() - 60))
    st_t, _ = zenoh_pair
    with caplog.at_level("WARNING"):
        station = Station(StationConfig(bank_dir=str(seeded_bank)), st_t, ManualClock())
    assert not tmp.exists()
    assert "interrupted write" in caplog.text and str(partial.name) in caplog.text
    served = station.bank.served(Group.SMALL, ActivityType.FIGHT_EDGE)
    assert served is not None
    complete = max(int(p.name[1:]) for p in edge.glob("v*") if (p / MANIFEST_FILE).is_file())
    assert served.manifest.version == complete
    assert partial.is_dir()  # left for inspection; its number is never given to other bytes
    # no ledger yet: episode numbers still start above what the bank's versions were trained on
    assert not (seeded_bank / LEDGER_FILE).exists()
    assert station.status().next_episode == station.bank.highest_trained_episode() + 1 >= stored


def test_a_restarted_agent_still_refuses_a_replayed_command(tmp_path: Path, station_signer, trust) -> None:
    from shared.messages import AgentCommand, CommandKind, header
    from tests.faults.fuzzkit import FakeTransport

    seq_file = tmp_path / "policies" / "command_seq.json"

    def boot() -> AgentLink:
        groups = [Group.MEDIUM]
        rt = AgentRuntime(["ag-00001"], groups, SimulatedVehicleArray.from_groups(groups, np.zeros((1, 2))),
                          NullFireSensor(), NullEnvironmentSensor(), PolicyStore(trust=trust), np.random.default_rng(0))
        return AgentLink(FakeTransport(), rt, rt.store, command_seq_path=seq_file)  # type: ignore[arg-type]

    cmd = station_signer.sign(AgentCommand(**header("gs1", 5_000, 0.0), agent_id="ag-00001", command=CommandKind.HOLD,
                                           reason="smoke"))
    key = keys.agent_command("ag-00001")
    first = boot()
    first._on_command(key, codec.encode(cmd))
    assert first.commands_received == 1 and seq_file.exists()
    again = boot()  # the drone reboots; the same signed bytes come again
    again._on_command(key, codec.encode(cmd))
    assert again.commands_received == 0 and again.drops.snapshot() == {"command/replayed": 1}
    newer = station_signer.sign(msgspec.structs.replace(cmd, seq=5_001, signature=""))
    again._on_command(key, codec.encode(newer))
    assert again.commands_received == 1
    seq_file.write_text("not json")  # unreadable: memory only, with a warning, never a crash
    assert boot().commands_received == 0
