"""One fire, many hosts (issue 10 item 4), over a real Zenoh router on 127.0.0.1: a simulation world
(`sim.world_server`) and swarm hosts (`sim.world_link`, `sim.swarm.SwarmHost`) as clients of it.
Replicas must stay bit-identical (digests every round, the arrays at the end), water one host drops
must land on every other host's replica, a vanished host must not stop the others, and a whole run
with a station and two swarm hosts must fly both hosts' agents over the same fire."""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from firefleet.router import router_config
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port
from sim.lockstep import Drops, fire_digest, scenario_config
from sim.scenario import ScenarioConfig, build_scenario
from sim.sensors import SimulatedFireSensor
from sim.swarm import SwarmConfig, SwarmHost, SwarmResult
from sim.world_link import WorldLink, WorldLost
from sim.world_server import WorldResult, WorldServer, WorldServerConfig

pytestmark = pytest.mark.timeout(180)

SCENARIO = ScenarioConfig(seed=5, grid_cells=60, fire_units=0.2, hotspots=3)


class _Net:
    """A router on a free loopback port and client sessions of it."""

    def __init__(self) -> None:
        self.ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.router = ZenohTransport(router_config([self.ep])).open()
        self.sessions: list[ZenohTransport] = []

    def client(self) -> ZenohTransport:
        t = ZenohTransport(TransportConfig(mode="client", connect=[self.ep])).open()
        self.sessions.append(t)
        return t

    def close(self) -> None:
        for t in reversed(self.sessions):
            t.close()
        self.router.close()


@pytest.fixture
def net() -> Iterator[_Net]:
    n = _Net()
    yield n
    n.close()


class _Thread(threading.Thread):
    """A thread that keeps what its target returned or raised."""

    def __init__(self, target: Callable[[], object], name: str) -> None:
        super().__init__(name=name, daemon=True)
        self._target_fn = target
        self.value: object = None
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self.value = self._target_fn()
        except BaseException as e:  # handed to the test's thread
            self.error = e

    def result(self, timeout_s: float = 120.0) -> object:
        self.join(timeout_s)
        assert not self.is_alive(), f"{self.name} did not finish in {timeout_s} s"
        if self.error is not None:
            raise self.error
        return self.value


def _world(net: _Net, hosts: int, episode_s: float, report_period_s: float = 5.0, scenario_cfg: ScenarioConfig = SCENARIO,
           pace_clock=None, **kw) -> tuple[WorldServer, _Thread, threading.Event]:
    scenario = build_scenario(scenario_cfg)
    cfg = WorldServerConfig(hosts=hosts, iterations=1, episode_s=episode_s, report_period_s=report_period_s,
                            join_timeout_s=30.0, **kw)
    server = WorldServer(scenario, cfg, net.client(), pace_clock=pace_clock)
    stop = threading.Event()
    th = _Thread(lambda: server.run(stop), "world")
    th.start()
    return server, th, stop


def _burning_cells_en(fire, n: int) -> np.ndarray:
    r, c = np.nonzero(fire.intensity > 0.3)
    order = np.argsort(r * 1000 + c)[:n]
    return fire.origin_en_m + np.stack([(c[order] + 0.5) * fire.cell_m, (r[order] + 0.5) * fire.cell_m], axis=1)


@pytest.mark.parametrize("fire_model", ["grid", "rothermel"])
def test_water_from_one_host_lands_on_every_replica_and_the_replicas_stay_identical(net: _Net, fire_model: str) -> None:
    """The grid fire draws random numbers every step (same seed, same state: same draws); the
    Rothermel fire spreads deterministically and wets a disc: both must stay identical."""
    sc = dataclasses.replace(SCENARIO, fire_model=fire_model, grid_cells=48 if fire_model == "rothermel" else 60)
    server, world_t, _ = _world(net, hosts=2, episode_s=20.0, scenario_cfg=sc)
    targets = _burning_cells_en(build_scenario(sc).fire, 3)

    def host(hid: str, sprays: bool) -> tuple[object, WorldLink]:
        link = WorldLink(net.client(), hid, agents=3, join_timeout_s=30.0, world_timeout_s=30.0)
        ann = link.join()
        fire = build_scenario(scenario_config(ann.scenario)).fire
        for k in range(ann.steps):
            litres = np.full(3, 20.0) if sprays and k < 5 else np.zeros(3)
            link.step(k, fire, Drops.of_vehicles(targets, litres))
        return fire, link

    ta = _Thread(lambda: host("ha", True), "host-a")
    tb = _Thread(lambda: host("hb", False), "host-b")
    ta.start()
    tb.start()
    fire_a, link_a = ta.result()
    fire_b, link_b = tb.result()
    res = world_t.result()
    assert isinstance(res, WorldResult)
    assert res.hosts == ["ha", "hb"] and res.gone == [] and res.steps == 20
    # digests compared every report round (steps 0, 5, 10, 15), every host equal to the world
    assert sorted(res.digests) == [0, 5, 10, 15]
    for step, row in res.digests.items():
        assert set(row) == {"world", "ha", "hb"} and len(set(row.values())) == 1, (step, row)
    assert res.divergences == 0 and link_a.divergences == 0 and link_b.divergences == 0
    # the replicas are the world's fire, bit for bit, and every drone senses the same patch on each
    world_fire = server.sc.fire
    for f in (fire_a, fire_b):
        assert fire_digest(f) == fire_digest(world_fire)
        for name, arr in world_fire.snapshot().items():
            np.testing.assert_array_equal(f.snapshot()[name], arr, err_msg=name)
    probe = np.concatenate([targets, targets + 200.0])
    a_sees = SimulatedFireSensor(fire_a).sense(probe).patch
    np.testing.assert_array_equal(a_sees, SimulatedFireSensor(fire_b).sense(probe).patch)
    np.testing.assert_array_equal(a_sees, SimulatedFireSensor(world_fire).sense(probe).patch)
    # host A's water reduced the intensity on host B's replica where it fell (B sprayed nothing),
    # against the same fire stepped without any water
    alone = build_scenario(sc).fire
    for _ in range(20):
        alone.step(1.0)
    rows, cols = fire_b.cells_of(targets)
    assert res.water_l == pytest.approx(5 * 3 * 20.0)
    assert (fire_b.intensity[rows, cols] < alone.intensity[rows, cols]).all(), (
        fire_b.intensity[rows, cols], alone.intensity[rows, cols])


def test_a_replica_that_drifts_is_caught_by_the_next_digest(net: _Net, caplog: pytest.LogCaptureFixture) -> None:
    """A host whose replica differs from the world's (here: one cell changed behind the lockstep's
    back) is counted as diverged at the next report round, by the world and by the host, loudly."""
    server, world_t, _ = _world(net, hosts=2, episode_s=12.0)

    def host(hid: str, drift_at: int | None) -> WorldLink:
        link = WorldLink(net.client(), hid, agents=1, join_timeout_s=30.0, world_timeout_s=30.0)
        ann = link.join()
        fire = build_scenario(SCENARIO).fire
        for k in range(ann.steps):
            if k == drift_at:
                fire.s.intensity[0, 0] += 0.5
            link.step(k, fire, Drops.empty())
        return link

    ta = _Thread(lambda: host("ha", None), "host-a")
    tb = _Thread(lambda: host("hb", 7), "host-b")
    ta.start()
    tb.start()
    link_a, link_b = ta.result(), tb.result()
    res = world_t.result()
    # digest steps 0, 5, 10: hb drifted at 7, so only step 10 differs, for hb only
    assert [s for s, row in sorted(res.digests.items()) if row["hb"] != row["world"]] == [10]
    assert all(row["ha"] == row["world"] for row in res.digests.values())
    assert res.divergences == 1 and link_b.divergences == 1 and link_a.divergences == 0
    assert any("DIVERGENCE at step 10" in r.getMessage() and r.levelname == "ERROR" for r in caplog.records)


class _PaceClock:
    """A clock that moves only when the world sleeps on it (what a realtime world waits for)."""

    def __init__(self) -> None:
        self.t = 100.0
        self.sleeps: list[float] = []

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.t += seconds


def test_a_realtime_world_paces_every_step_to_its_clock(net: _Net) -> None:
    """`--realtime` (a real drone in the run): step k+1 starts no earlier than k+1 fire steps after the
    first on the pace clock; here the clock moves only by the world's own waits, so it waits one
    whole fire step after every step."""
    clock = _PaceClock()
    server, world_t, _ = _world(net, hosts=1, episode_s=6.0, realtime=True, pace_clock=clock)
    link = WorldLink(net.client(), "ha", agents=1, join_timeout_s=30.0, world_timeout_s=30.0)
    ann = link.join()
    assert ann.realtime
    fire = build_scenario(SCENARIO).fire
    for k in range(ann.steps):
        link.step(k, fire, Drops.empty())
    assert world_t.result().steps == 6
    assert clock.sleeps == pytest.approx([1.0] * 6) and clock.t == pytest.approx(106.0)


def test_the_world_goes_on_without_a_host_that_vanishes_and_refuses_a_late_joiner(net: _Net) -> None:
    server, world_t, _ = _world(net, hosts=2, episode_s=12.0, host_timeout_s=60.0)

    def host(hid: str, quit_after: int | None) -> int:
        t = net.client()
        link = WorldLink(t, hid, agents=1, join_timeout_s=30.0, world_timeout_s=30.0)
        ann = link.join()
        fire = build_scenario(SCENARIO).fire
        for k in range(ann.steps):
            if quit_after is not None and k == quit_after:
                t.close()  # the process dies: its liveliness token goes
                return k
            link.step(k, fire, Drops.empty())
        return ann.steps

    ta = _Thread(lambda: host("ha", None), "host-a")
    tb = _Thread(lambda: host("hb", 4), "host-b")
    ta.start()
    tb.start()
    assert tb.result() == 4
    assert ta.result() == 12  # host A flew the whole run without B
    res = world_t.result()
    assert res.gone == ["hb"] and res.steps == 12 and res.divergences == 0
    # a host that comes after the start is told so in one line, not left waiting
    late = WorldLink(net.client(), "hc", agents=1, join_timeout_s=10.0)
    _, th, _ = _world(net, hosts=1, episode_s=30.0)
    early = WorldLink(net.client(), "hd", agents=1, join_timeout_s=30.0)
    early.join()
    with pytest.raises(WorldLost, match="started without host hc"):
        late.join()
    fire = build_scenario(SCENARIO).fire
    for k in range(early.announcement.steps):
        early.step(k, fire, Drops.empty())
    assert th.result().steps == 30


def test_a_station_a_world_and_two_swarm_hosts_fly_over_one_fire(net: _Net, seeded_bank, station_signer,
                                                                  caplog: pytest.LogCaptureFixture) -> None:
    """The whole run through the router: each host's agents sense the world's fire, both hosts'
    water lands on it, and the station plans and trains both hosts' agents as one fleet.

    And issue 10 item 6's "100 % of active agents on the latest policy after each training" with
    two hosts: the episode trains the lines flown by several drones (min_transitions 7: more than
    one drone's 6 decisions) and leaves the others their seed; a line flown while nothing had
    learned is then adopted from the most similar learned one (phase2.similarity). Every new
    version, trained or adopted, must be served and held by both hosts before they build their
    next round's reports: each agent's first report after the training names the version its
    line serves (before the fix the adopted line came with the next plan, after those reports)."""
    import logging

    from ground_station.config import StationConfig
    from ground_station.station import Station
    from shared.clock import WallClock

    station = Station(StationConfig(bank_dir=str(seeded_bank), map_size_m=SCENARIO.grid_cells * SCENARIO.cell_m,
                                    map_cell_m=SCENARIO.cell_m, plan_period_s=0.1, seed=1, min_transitions=7),
                      net.client(), WallClock())
    seeds = station.bank.served_versions()
    plan_rounds: list[float] = []  # each plan's newest report time: its world round
    flown: dict[float, dict] = {}  # report time -> agent -> (line, version) its planned report flies
    take = station.planner.take

    def spy(now_s: float):
        inp = take(now_s)
        if inp is not None:
            plan_rounds.append(inp.round_s)
            for aid, r in inp.reports.items():
                if r.activity_type is not None:
                    flown.setdefault(r.sent_s, {})[aid] = (f"{r.group.key}/{r.activity_type.key}", r.policy_version)
        return inp

    station.planner.take = spy  # type: ignore[method-assign]
    stop = threading.Event()
    st_thread = threading.Thread(target=station.run, args=(stop,), name="station", daemon=True)
    st_thread.start()
    caplog.set_level(logging.INFO, logger="ground_station.phase2.similarity")
    try:
        # drones staged on the fire's edge, so they spray within the short episode
        server, world_t, _ = _world(net, hosts=2, episode_s=30.0, report_period_s=15.0,
                                    scenario_cfg=dataclasses.replace(SCENARIO, staging_ring_m=0.0))

        def host(hid: str, seed: int, reward: str) -> tuple[SwarmHost, SwarmResult]:
            t = net.client()
            link = WorldLink(t, hid, agents=4, join_timeout_s=30.0, world_timeout_s=60.0)
            ann = link.join()
            cfg = SwarmConfig(agents=4, id_prefix=hid, iterations=ann.iterations, episode_s=ann.episode_s, seed=seed, reward=reward,
                              station_public_key=station_signer.public_hex, training_timeout_s=60.0)
            h = SwarmHost(build_scenario(scenario_config(ann.scenario)), cfg, t, world=link)
            return h, h.run()

        ta = _Thread(lambda: host("ha", 1, "onboard"), "host-a")
        tb = _Thread(lambda: host("hb", 2, "threat"), "host-b")  # the simulator's credit works on a replica too
        ta.start()
        tb.start()
        host_a, res_a = ta.result(150.0)
        host_b, res_b = tb.result(150.0)
        res = world_t.result()
    finally:
        stop.set()
        st_thread.join(timeout=30)
    assert res.hosts == ["ha", "hb"] and res.gone == [] and res.divergences == 0
    assert sorted(res.digests) == [0, 15]
    for step, row in res.digests.items():
        assert set(row) == {"world", "ha", "hb"} and len(set(row.values())) == 1, (step, row)
    world_fire = server.sc.fire
    assert fire_digest(host_a.sc.fire) == fire_digest(host_b.sc.fire) == fire_digest(world_fire)
    # each host's agents sense, where they are, exactly the world's fire there
    for h in (host_a, host_b):
        pos = h.vehicles.pos_en
        np.testing.assert_array_equal(SimulatedFireSensor(h.sc.fire).sense(pos).patch,
                                      SimulatedFireSensor(world_fire).sense(pos).patch)
    # every litre both hosts sprayed reached the world (and so every replica)
    assert res_a.water_used_l + res_b.water_used_l > 0
    assert res.water_l == pytest.approx(res_a.water_used_l + res_b.water_used_l)
    # the station planned both hosts' agents and trained their shared episode
    for r in (res_a, res_b):
        assert r.assignments_received > 0 and r.late_trainings == 0 and r.sim_seconds == 30.0
    assert station.stats.episodes_trained == [host_a.episodes[0]] and host_a.episodes == host_b.episodes
    # both hosts' rounds at one world time go into one plan (issue 10 item 3): after the first
    # (the hosts have no cadence yet, so nothing is held for a peer) one plan per world round
    c = station.planner.counters
    world_rounds = sorted(set(plan_rounds))
    assert c.rounds_planned == 2 * len(world_rounds) and c.planning_passes <= len(world_rounds) + 1
    assert all(plan_rounds.count(t) == 1 for t in world_rounds[1:]), plan_rounds
    # the latest policies from the first round after the training (the hosts' last, at 30 s)
    served = station.bank.served_versions()
    assert any(served[k] > v for k, v in seeds.items()), (seeds, served)  # the episode trained lines
    assert any("new activity line" in r.getMessage() for r in caplog.records)  # and a line was adopted
    first_after = flown[30.0]
    assert {a[:2] for a in first_after} == {"ha", "hb"}
    behind = {aid: (line, v, served[line]) for aid, (line, v) in first_after.items() if v != served[line]}
    assert not behind, behind  # agent: (its line, the version it reported, the version served)
    assert station.status().agents_on_latest_policy == len(first_after)
    for h, r in ((host_a, res_a), (host_b, res_b)):
        assert r.late_policies == 0
        assert all(h.store.versions().get(line, 0) == served[line] for line, _ in first_after.values())


def _cli(args: list[str], timeout: float = 60.0):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "firefleet", *args], capture_output=True, text=True, timeout=timeout,
                          env=env)


def test_the_commands_stop_with_one_line_when_nobody_comes(net: _Net, tmp_path) -> None:
    """`firefleet sim world` with no host, `firefleet swarm --world` with no world, `firefleet router`
    on a taken endpoint: one line each, no traceback, bounded."""
    from shared.signing import StationSigner

    world = _cli(["sim", "world", "--connect", net.ep, "--hosts", "2", "--join-timeout-s", "1", "--grid-cells", "40"])
    swarm = _cli(["swarm", "--world", "--connect", net.ep, "--prefix", "ha", "--agents", "2", "--world-timeout-s", "1",
                  "--station-public-key", StationSigner.generate().public_hex])
    router = _cli(["router", "--listen", net.ep])
    for r, code, needle in ((world, 1, "0 of 2 swarm hosts joined within 1 s"),
                            (swarm, 1, "no simulation world started with host ha within 1 s"),
                            (router, 2, "cannot open the Zenoh session")):
        err = r.stderr.strip().splitlines()
        assert r.returncode == code and "Traceback" not in r.stderr, (r.returncode, r.stderr[-1500:])
        assert len([line for line in err if needle in line]) == 1 and needle in err[-1], err
