"""Issue 10 item 3 (and issue 9 item 5): a station that keeps its period.

The planner alone (`phase1.periodic`, clock values passed in), then the station over real
Zenoh sessions on 127.0.0.1 with its planning clock injected (a `ManualClock` the test
advances), so "on the period" is checked exactly, not raced against the wall clock:
drones on clocks seconds apart are planned at the boundary, together, never late; each
period plans once; a late report lands in the next plan; a swarm host's round is planned
whole, once; status and plans keep flowing while a (deliberately held) update trains, and
a full training queue is a counted, logged wait.
"""

from __future__ import annotations

import logging
import threading

import msgspec
import numpy as np
import pytest

from edge_agent.link import AgentLink
from edge_agent.policy.store import PolicyStore
from edge_agent.runtime import AgentRuntime
from edge_agent.sensors import NullEnvironmentSensor, NullFireSensor
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from ground_station.config import StationConfig
from ground_station.phase1.periodic import PeriodicConfig, PeriodicPlanner
from ground_station.station import Station
from shared import codec, keys
from shared.clock import ManualClock
from shared.groups import Group
from shared.messages import Assignment, SensorReport, StationStatus
from shared.testing import example_messages
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port
from tests.conftest import wait_until
from tests.station.test_training_worker import _batch

pytestmark = pytest.mark.timeout(120)


def _report(aid: str, sent_s: float, host: str = "") -> SensorReport:
    r = example_messages()["report"]
    return msgspec.structs.replace(r, sender=aid, agent_id=aid, sent_s=sent_s, host_id=host, fire=None)


# -- the planner alone ----------------------------------------------------------------------
def test_drones_on_their_own_clocks_are_planned_on_the_period_once_each_period() -> None:
    p = PeriodicPlanner(PeriodicConfig(period_s=1.0))
    clocks = {"d1": 12.25, "d2": 1007.9, "d3": 55.0}  # each drone's own clock, seconds apart
    p.offer(_report("d1", clocks["d1"]), "d1", 0.2)
    assert p.next_boundary == 1.0 and not p.due(0.9)
    p.offer(_report("d2", clocks["d2"]), "d2", 0.5)
    p.offer(_report("d3", clocks["d3"]), "d3", 0.95)
    assert p.take(0.99) is None  # complete or not, nothing is planned before the boundary
    plan = p.take(1.0)
    assert plan is not None and sorted(plan.reports) == ["d1", "d2", "d3"]
    assert {a: r.sent_s for a, r in plan.reports.items()} == clocks and plan.round_s == 1007.9
    assert p.take(1.5) is None  # one plan per period, and nothing new anyway
    p.offer(_report("d1", clocks["d1"] + 15.0), "d1", 1.2)
    assert p.take(1.5) is None  # news, but this period has had its plan
    plan2 = p.take(2.0)
    assert plan2 is not None and plan2.new_agents == 1 and plan2.reports["d1"].sent_s == 27.25
    assert plan2.reports["d2"].sent_s == 1007.9  # the others are planned with their latest
    # a station that fell behind plans once, then keeps the grid
    p.offer(_report("d2", 1022.9), "d2", 2.1)
    assert p.take(5.7) is not None and p.next_boundary == 6.0
    assert p.counters.planning_passes == 3 and p.counters.late_reports == 0


def test_a_report_of_a_round_already_planned_is_late_and_lands_in_the_next_plan() -> None:
    p = PeriodicPlanner(PeriodicConfig(period_s=1.0))
    p.offer(_report("d1", 30.0), "d1", 0.0)
    assert p.take(0.0) is not None
    p.offer(_report("d1", 30.0), "d1", 0.3)  # the same round again (a re-send): late
    assert p.counters.late_reports == 1
    plan = p.take(1.0)
    assert plan is not None and plan.new_agents == 1 and p.counters.rounds_planned == 1


def test_stale_reports_are_left_out_of_the_plan() -> None:
    p = PeriodicPlanner(PeriodicConfig(period_s=1.0, fresh_s=30.0))
    p.offer(_report("old", 0.0), "old", 0.0)
    p.offer(_report("new", 0.0), "new", 0.0)
    assert p.take(0.0) is not None
    p.offer(_report("new", 40.0), "new", 40.0)
    plan = p.take(40.0)
    assert plan is not None and list(plan.reports) == ["new"] and plan.stale == ["old"]
    assert p.counters.stale_last_plan == 1


def test_a_hosts_round_is_held_until_whole_and_a_missing_member_delays_it_once() -> None:
    members = {"sw": {"sw-00000", "sw-00001", "sw-00002"}}
    p = PeriodicPlanner(PeriodicConfig(period_s=0.5, hold_s=3.0), members=lambda h: members.get(h, set()))
    for aid in ("sw-00000", "sw-00001"):
        p.offer(_report(aid, 15.0, "sw"), "sw", 0.1)
    assert p.take(0.5) is None and p.counters.rounds_held == 1  # two of three: held
    p.offer(_report("sw-00002", 15.0, "sw"), "sw", 0.7)
    plan = p.take(0.7)  # the period's boundary has passed and the round is whole: planned now
    assert plan is not None and len(plan.reports) == 3 and p.counters.rounds_planned == 1
    # the next round comes without sw-00002: held for hold_s, then planned without it
    for aid in ("sw-00000", "sw-00001"):
        p.offer(_report(aid, 30.0, "sw"), "sw", 2.0)
    assert p.take(4.9) is None
    plan = p.take(5.0)
    assert plan is not None and plan.reports["sw-00002"].sent_s == 15.0
    assert p.lagging == {"sw-00002"} and p.counters.rounds_released_incomplete == 1
    # it lags: the round after does not wait for it
    for aid in ("sw-00000", "sw-00001"):
        p.offer(_report(aid, 45.0, "sw"), "sw", 6.0)
    assert p.take(6.0) is not None
    assert p.counters.planning_passes == 3 and p.counters.rounds_planned == 3


def _two_hosts(hold_s: float = 3.0) -> tuple[PeriodicPlanner, dict[str, set[str]]]:
    members = {h: {f"{h}-0", f"{h}-1"} for h in ("ha", "hb")}
    p = PeriodicPlanner(PeriodicConfig(period_s=0.1, hold_s=hold_s), members=lambda h: members.get(h, set()))
    return p, members


def _host_round(p: PeriodicPlanner, host: str, t: float, now_s: float) -> None:
    for i in range(2):
        p.offer(_report(f"{host}-{i}", t, host), host, now_s)


def _lockstep_start(p: PeriodicPlanner) -> None:
    """Rounds 0 and 15 of both hosts, each planned (the first rounds give the hosts their cadence)."""
    for t, now in ((0.0, 0.0), (15.0, 1.0)):
        _host_round(p, "ha", t, now)
        _host_round(p, "hb", t, now)
        assert p.take(now) is not None


def test_two_lockstep_hosts_at_the_same_round_arriving_apart_get_one_plan() -> None:
    p, _ = _two_hosts()
    _lockstep_start(p)
    passes = p.counters.planning_passes
    _host_round(p, "ha", 30.0, 2.0)  # ha's round 30 is whole; hb, in step at 15, has not sent 30
    assert p.take(2.0) is None and p.take(2.5) is None and p.counters.rounds_held == 2
    _host_round(p, "hb", 30.0, 2.6)  # 0.6 s later on the planning clock
    plan = p.take(2.6)
    assert plan is not None and {r.sent_s for r in plan.reports.values()} == {30.0} and len(plan.reports) == 4
    assert plan.new_agents == 4 and p.counters.planning_passes == passes + 1
    assert p.counters.rounds_planned == 6 and p.counters.rounds_released_without_peers == 0
    # the next episode's clock starts again at 0: its first round has no cadence, its second waits
    _host_round(p, "ha", 0.0, 3.0)
    assert p.take(3.0) is not None
    _host_round(p, "hb", 0.0, 3.05)
    assert p.take(3.1) is not None
    _host_round(p, "ha", 15.0, 4.0)
    assert p.take(4.0) is None
    _host_round(p, "hb", 15.0, 4.4)
    plan = p.take(4.4)
    assert plan is not None and {r.sent_s for r in plan.reports.values()} == {15.0}


def test_a_host_lagging_beyond_the_bound_is_planned_next_and_not_waited_for_until_in_step() -> None:
    p, _ = _two_hosts()
    _lockstep_start(p)
    _host_round(p, "ha", 30.0, 2.0)
    assert p.take(4.9) is None  # held at most hold_s since its round's first report
    plan = p.take(5.0)
    assert plan is not None and plan.reports["hb-0"].sent_s == 15.0 and plan.reports["ha-0"].sent_s == 30.0
    assert p.counters.rounds_released_without_peers == 1
    _host_round(p, "hb", 30.0, 5.5)  # hb's round 30, late: the next plan has it
    plan = p.take(5.5)
    assert plan is not None and plan.new_agents == 2 and plan.reports["hb-0"].sent_s == 30.0
    # hb was waited out: ha's next round goes at once, not after another hold
    _host_round(p, "ha", 45.0, 6.0)
    assert p.take(6.0) is not None
    # hb sends round 60 before ha (a round no plan has had: in step again); its whole round
    # waits for ha, in step at 45, and both go into one plan
    _host_round(p, "hb", 45.0, 6.5)
    assert p.take(6.5) is not None
    _host_round(p, "hb", 60.0, 7.0)
    assert p.take(7.0) is None
    _host_round(p, "ha", 60.0, 7.2)
    plan = p.take(7.2)
    assert plan is not None and {r.sent_s for r in plan.reports.values()} == {60.0}
    # and ha waits for hb again
    _host_round(p, "ha", 75.0, 8.0)
    assert p.take(8.0) is None
    _host_round(p, "hb", 75.0, 8.3)
    plan = p.take(8.3)
    assert plan is not None and {r.sent_s for r in plan.reports.values()} == {75.0}
    assert p.counters.rounds_released_without_peers == 1


def test_a_host_that_stopped_holds_no_one_and_unrelated_clocks_or_drones_are_never_held() -> None:
    p, members = _two_hosts()
    _lockstep_start(p)
    members.pop("hb")  # its liveliness token went (the station's members() is empty for it)
    _host_round(p, "ha", 30.0, 2.0)
    assert p.take(2.0) is not None and p.counters.rounds_held == 0
    # a drone (its own host) beside the swarm host is never held, and holds no one
    p.offer(_report("d1", 1000.0, "d1"), "d1", 2.1)
    _host_round(p, "ha", 45.0, 2.2)
    plan = p.take(2.2)
    assert plan is not None and "d1" in plan.reports and plan.reports["ha-0"].sent_s == 45.0
    # a second swarm host on its own clock (not in step: its newest round is nowhere near 60)
    members["hc"] = {"hc-0", "hc-1"}
    _host_round(p, "hc", 5000.0, 2.3)
    assert p.take(2.3) is not None
    _host_round(p, "ha", 60.0, 2.4)
    assert p.take(2.4) is not None and p.counters.rounds_held == 0


def test_simulated_time_on_the_report_period_plans_every_round_at_its_tick() -> None:
    """What `firefleet.world.World` does: reports at t = 0, 15, 30 (its simulated clock), one
    plan at each, at once."""
    p = PeriodicPlanner(PeriodicConfig(period_s=15.0))
    for t in (0.0, 15.0, 30.0):
        for aid in ("a", "b"):
            p.offer(_report(aid, t), aid, t)
        plan = p.take(t)
        assert plan is not None and plan.round_s == t and len(plan.reports) == 2
    assert p.counters.planning_passes == 3


# -- the station over real Zenoh ----------------------------------------------------------------
class _Net:
    def __init__(self) -> None:
        self.ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.st_t = ZenohTransport(TransportConfig(listen=[self.ep])).open()
        self.ag_t = ZenohTransport(TransportConfig(connect=[self.ep])).open()

    def close(self) -> None:
        self.ag_t.close()
        self.st_t.close()


@pytest.fixture
def net():
    n = _Net()
    yield n
    n.close()


def _station(net: _Net, bank, clock: ManualClock, **over) -> Station:
    cfg = StationConfig(bank_dir=str(bank), plan_period_s=1.0, round_timeout_s=3.0, status_period_s=0.05, **over)
    return Station(cfg, net.st_t, ManualClock(), plan_clock=clock)


class _Assignments:
    """Every assignment the agents' session hears: agent -> the round_s of its latest."""

    def __init__(self, t: ZenohTransport) -> None:
        self.inbox = t.inbox(f"{keys.ROOT}/agent/*/assignment")
        self.got: dict[str, float] = {}

    def __call__(self) -> dict[str, float]:
        for _, payload in self.inbox.drain():
            a = codec.decode(payload)
            assert isinstance(a, Assignment)
            self.got[a.agent_id] = a.round_s
        return self.got


def test_station_plans_drones_on_offset_clocks_at_the_boundary_and_late_news_next(net: _Net, seeded_bank) -> None:
    clock = ManualClock(0.2)
    st = _station(net, seeded_bank, clock)
    heard = _Assignments(net.ag_t)
    own = {"dr-00001": 12.25, "dr-00002": 1007.9, "dr-00003": 55.0}
    for aid, t in own.items():
        net.ag_t.put(keys.agent_report(aid), codec.encode(_report(aid, t)), keys.QOS_REPORT)
    assert wait_until(lambda: set(st.fleet) == set(own), 10.0, poll=st.step)
    for _ in range(20):
        st.step()
    assert st.stats.planning_passes == 0  # all three reported: still no plan before the boundary
    clock.set(1.0)
    st.step()
    assert st.stats.planning_passes == 1 and st.planner.counters.rounds_planned == 3
    assert wait_until(lambda: heard() == own, 10.0)  # each answers its drone's report, on its own clock
    # a report after the plan goes into the next one, not into a second plan of this period
    net.ag_t.put(keys.agent_report("dr-00001"), codec.encode(_report("dr-00001", 27.25)), keys.QOS_REPORT)
    assert wait_until(lambda: st.fleet["dr-00001"].sent_s == 27.25, 10.0, poll=st.step)
    clock.set(1.9)
    for _ in range(10):
        st.step()
    assert st.stats.planning_passes == 1
    clock.set(2.0)
    st.step()
    assert st.stats.planning_passes == 2
    assert wait_until(lambda: heard() == {**own, "dr-00001": 27.25}, 10.0)
    assert st.planner.counters.late_reports == 0 and st.stats.rounds_failed == 0
    st.publish_status()
    status = codec.decode(st._last_status)
    assert isinstance(status, StationStatus)
    assert (status.planning_passes, status.rounds_planned, status.late_reports) == (2, 4, 0)
    assert st.close(10.0)


def _swarm_host(t: ZenohTransport, ids: list[str], prefix: str, trust) -> AgentLink:
    groups = [Group.SMALL] * len(ids)
    vehicles = SimulatedVehicleArray.from_groups(groups, np.array([[100.0 + 50 * i, 100.0] for i in range(len(ids))]))
    store = PolicyStore(trust=trust)
    rt = AgentRuntime(ids, groups, vehicles, NullFireSensor(), NullEnvironmentSensor(), store, np.random.default_rng(0))
    return AgentLink(t, rt, store, id_prefix=prefix, clock=ManualClock())


def _put(link: AgentLink, now_s: float, only: set[str] | None = None) -> None:
    for r in link.rt.reports(now_s):
        if only is None or r.agent_id in only:
            link.t.put(keys.agent_report(r.agent_id), codec.encode(r), keys.QOS_REPORT)


def test_a_swarm_hosts_round_is_planned_whole_once_and_its_late_report_next(net: _Net, seeded_bank, trust) -> None:
    clock = ManualClock(0.5)
    st = _station(net, seeded_bank, clock)
    ids = [f"hp-{i:05d}" for i in range(5)]
    link = _swarm_host(net.ag_t, ids, "hp", trust)
    assert wait_until(lambda: st.presence.members.get("hp") == set(ids), 10.0,
                      poll=lambda: (st.step(), link.poll(), link.send_status("start")))
    _put(link, 15.0, only=set(ids[:3]))
    assert wait_until(lambda: len(st.fleet) == 3, 10.0, poll=st.step)
    clock.set(1.0)
    st.step()
    assert st.stats.planning_passes == 0 and st.planner.counters.rounds_held >= 1  # 3 of 5: held
    _put(link, 15.0, only=set(ids[3:]))
    assert wait_until(lambda: st.stats.planning_passes == 1, 10.0, poll=st.step)  # whole: planned at once
    assert st.planner.counters.rounds_planned == 1
    assert wait_until(lambda: (link.poll(), bool(np.all(link.rt.last_round_s == 15.0)))[1], 10.0)
    # round 30 without hp-00004: held round_timeout_s (3 s of the planning clock), then planned
    _put(link, 30.0, only=set(ids[:4]))
    assert wait_until(lambda: st.fleet[ids[3]].sent_s == 30.0, 10.0, poll=st.step)
    clock.set(3.9)
    st.step()
    assert st.stats.planning_passes == 1
    clock.set(4.1)
    st.step()
    assert st.stats.planning_passes == 2 and st.planner.lagging == {ids[4]}
    assert st.waited_for() == set(ids[:4])
    # its report of round 30 comes late: counted, planned in the next period, not re-planning round 30
    _put(link, 30.0, only={ids[4]})
    assert wait_until(lambda: st.planner.counters.late_reports == 1, 10.0, poll=st.step)
    assert st.stats.planning_passes == 2
    clock.set(5.0)
    st.step()
    assert st.stats.planning_passes == 3 and st.planner.counters.rounds_planned == 2
    assert wait_until(lambda: (link.poll(), bool(np.all(link.rt.last_round_s == 30.0)))[1], 10.0)
    assert st.close(10.0)


def test_status_and_plans_flow_while_an_update_trains_and_a_full_queue_is_a_counted_wait(
        net: _Net, seeded_bank, caplog) -> None:
    clock = ManualClock(0.0)
    st = _station(net, seeded_bank, clock, train_queue_max=1, min_transitions=8, episode_timeout_s=0.01)
    release = threading.Event()
    started = threading.Event()
    real_update = st.learner.update

    def held_update(*a, **k):  # deliberately slow: trains only when the test says so
        started.set()
        assert release.wait(60.0)
        return real_update(*a, **k)

    st.learner.update = held_update  # type: ignore[method-assign]
    statuses = net.ag_t.inbox(keys.station_status(st.cfg.station_id))
    stop = threading.Event()
    loop = threading.Thread(target=st.run, args=(stop,), name="station-under-test", daemon=True)
    loop.start()
    aid = "tr-00001"
    try:
        net.ag_t.put(keys.agent_report(aid), codec.encode(_report(aid, 0.0)), keys.QOS_REPORT)
        assert wait_until(lambda: st.stats.planning_passes == 1, 10.0)
        def send(episode: int) -> None:
            b = _batch(aid, episode, 50, seed=episode)
            net.ag_t.put(keys.agent_trajectory(aid, episode, 0), codec.encode(b), keys.QOS_TRAJECTORY)

        with caplog.at_level(logging.WARNING, logger="ground_station.station"):
            # 0 trains (held); only then 1 and 2, so 1 waits in the queue and 2 finds it full (sent
            # together, 1 could find episode 0 still in the queue, not yet taken by the worker)
            send(0)
            assert started.wait(30.0)
            send(1)
            send(2)
            assert wait_until(lambda: st.drops.snapshot().get("episode/queue_full", 0) == 1, 10.0)
        assert "training queue is full" in caplog.text
        assert st.trainer.busy_since is not None and 2 in st._episodes  # kept open, not lost
        # the update is running: plans and statuses keep coming
        statuses.drain()
        for k in range(1, 6):
            net.ag_t.put(keys.agent_report(aid), codec.encode(_report(aid, 15.0 * k)), keys.QOS_REPORT)
            clock.set(float(k))
            assert wait_until(lambda: st.stats.planning_passes == 1 + k, 10.0)
        assert wait_until(lambda: len(statuses) >= 5, 10.0)
        last = codec.decode_ingress(statuses.drain()[-1][1], StationStatus)
        assert last.training_in_flight == 2 and last.planning_passes >= 6 and last.episodes_trained == []
        assert st.trainer.busy_since is not None and st.cycles.summary()["training"]["steps"] >= 5
        release.set()
        assert wait_until(lambda: st.stats.episodes_trained == [0, 1, 2], 60.0)
        assert st.drops.snapshot().get("episode/queue_full", 0) == 1  # once per episode, not per step
    finally:
        release.set()
        stop.set()
        loop.join(20.0)
    assert not loop.is_alive()
