"""Presence per host process (issue 10), over real Zenoh on 127.0.0.1: one liveliness token per
swarm host (or drone), agents known from their statuses and reports, all of a host's agents
gone with its token, an agent silent while its host reports dropped after the staleness
timeout in the host's clock, and reports claiming another host counted drops."""

from __future__ import annotations

import time

import msgspec
import numpy as np
import pytest

from edge_agent.link import AgentLink
from edge_agent.policy.store import PolicyStore
from edge_agent.runtime import AgentRuntime
from edge_agent.sensors import NullEnvironmentSensor, NullFireSensor
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from ground_station.config import StationConfig
from ground_station.presence import HostPresence
from ground_station.station import Station
from shared import codec, keys
from shared.clock import ManualClock
from shared.groups import Group
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port
from tests.conftest import wait_until

pytestmark = pytest.mark.timeout(90)
GONE_WITHIN_S = 5.0
"""'Within a few seconds': a closed session's token goes in milliseconds on loopback."""


def _host(t: ZenohTransport, ids: list[str], prefix: str, trust) -> AgentLink:
    groups = [Group.SMALL] * len(ids)
    vehicles = SimulatedVehicleArray.from_groups(groups, np.array([[100.0 + 50 * i, 100.0] for i in range(len(ids))]))
    store = PolicyStore(trust=trust)
    rt = AgentRuntime(ids, groups, vehicles, NullFireSensor(), NullEnvironmentSensor(), store, np.random.default_rng(0))
    return AgentLink(t, rt, store, id_prefix=prefix, clock=ManualClock())


def _put_reports(link: AgentLink, now_s: float, only: set[str] | None = None) -> None:
    for r in link.rt.reports(now_s):
        if only is None or r.agent_id in only:
            link.t.put(keys.agent_report(r.agent_id), codec.encode(r), keys.QOS_REPORT)


class _Net:
    def __init__(self) -> None:
        self.ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.st_t = ZenohTransport(TransportConfig(listen=[self.ep])).open()

    def host_session(self) -> ZenohTransport:
        return ZenohTransport(TransportConfig(connect=[self.ep])).open()


@pytest.fixture
def net():
    n = _Net()
    yield n
    n.st_t.close()


def test_a_host_is_one_token_and_its_agents_join_then_leave_with_it(net: _Net, seeded_bank, trust) -> None:
    st = Station(StationConfig(bank_dir=str(seeded_bank), status_period_s=0.05), net.st_t, ManualClock())
    ids = [f"hx-{i:05d}" for i in range(5)]
    host_t = net.host_session()
    try:
        link = _host(host_t, ids, "hx", trust)
        assert link.host_id == "hx"
        # one token for five agents: the station's session holds the host's and its own, nothing per agent
        assert wait_until(lambda: st.presence.hosts_alive == {"hx"}, GONE_WITHIN_S, poll=st.step)
        tokens = sorted(net.st_t.alive_now(f"{keys.ROOT}/**"))
        assert tokens == sorted([keys.host_alive("hx"), keys.station_alive(st.cfg.station_id)])
        assert st.known_agents() == set()  # a token alone names no agent
        _put_reports(link, 15.0)
        assert wait_until(lambda: set(st.fleet) == set(ids), 10.0, poll=st.step)
        assert st.known_agents() == set(ids) and st.presence.members == {"hx": set(ids)}
        assert all(st.fleet[a].host_id == "hx" for a in ids)
    finally:
        host_t.close()
    assert wait_until(lambda: st.known_agents() == set(), GONE_WITHIN_S, poll=st.step)
    assert st.fleet == {} and st.stats.agents_departed == len(ids) and st.stats.agents_expired == 0
    # a report of the gone host still in flight is refused, not a ghost back in the fleet
    late = next(r for r in link.rt.reports(30.0) if r.agent_id == ids[0])
    st.reports_in.push(keys.agent_report(ids[0]), codec.encode(late))
    assert wait_until(lambda: st.drops.snapshot().get("report/host_absent", 0) == 1, 5.0, poll=st.step)
    assert ids[0] not in st.fleet


def test_statuses_name_a_hosts_agents_before_they_report(net: _Net, seeded_bank, trust) -> None:
    """What a restarted station relies on: the link answers a station's first status with its
    agents' statuses, so an episode waits for all of them before any report comes."""
    st = Station(StationConfig(bank_dir=str(seeded_bank), status_period_s=0.05), net.st_t, ManualClock())
    ids = [f"hs-{i:05d}" for i in range(3)]
    host_t = net.host_session()
    try:
        link = _host(host_t, ids, "hs", trust)
        assert wait_until(lambda: st.known_agents() == set(ids), 10.0, poll=lambda: (st.step(), link.poll()))
        assert st.fleet == {}  # known and waited for, not planned with: no report yet
        assert st.waited_for() == set(ids)
    finally:
        host_t.close()


def test_an_agent_silent_while_its_host_reports_is_dropped_after_the_staleness_timeout(net: _Net, seeded_bank, trust) -> None:
    stale_s = 30.0  # two report periods of the host's clock
    st = Station(StationConfig(bank_dir=str(seeded_bank), status_period_s=0.05, agent_expiry_s=stale_s,
                               round_timeout_s=0.5), net.st_t, ManualClock())
    ids = [f"hq-{i:05d}" for i in range(3)]
    quiet = ids[2]
    host_t = net.host_session()
    try:
        link = _host(host_t, ids, "hq", trust)
        _put_reports(link, 0.0)
        assert wait_until(lambda: set(st.fleet) == set(ids), 10.0, poll=st.step)
        # The host stands still (a swarm waiting for training): wall time passes, its clock does
        # not, nobody is stale although the wall-clock timeout would long be over for a drone.
        st.presence.stale_s = 0.2
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            st.step()
        assert set(st.fleet) == set(ids) and st.stats.agents_expired == 0
        st.presence.stale_s = stale_s
        _put_reports(link, 15.0, only=set(ids) - {quiet})
        assert wait_until(lambda: st.presence.host_of(ids[0]) is not None and st._round_s >= 15.0, 10.0, poll=st.step)
        st._expire_silent()
        assert quiet in st.fleet  # 15 s of the host's clock: not yet
        _put_reports(link, 30.0, only=set(ids) - {quiet})
        assert wait_until(lambda: quiet not in st.known_agents(), 10.0, poll=st.step)
        assert st.stats.agents_expired == 1 and set(st.fleet) == set(ids) - {quiet}
        assert st.presence.hosts_alive == {"hq"}  # its host lives on
    finally:
        host_t.close()


def test_a_report_claiming_another_host_or_another_key_is_a_counted_drop(net: _Net, seeded_bank, trust) -> None:
    st = Station(StationConfig(bank_dir=str(seeded_bank), status_period_s=0.05), net.st_t, ManualClock())
    host_t = net.host_session()
    try:
        link = _host(host_t, ["hw-00001", "hw-00002"], "hw", trust)
        assert wait_until(lambda: st.presence.hosts_alive == {"hw"}, GONE_WITHIN_S, poll=st.step)
        rep = link.rt.reports(15.0)[0]
        other = msgspec.structs.replace(rep, host_id="d9")  # a host that cannot speak for hw-00001
        host_t.put(keys.agent_report(rep.agent_id), codec.encode(other), keys.QOS_REPORT)
        wrong_key = msgspec.structs.replace(rep, agent_id="hw-00002")  # on hw-00001's key
        host_t.put(keys.agent_report(rep.agent_id), codec.encode(wrong_key), keys.QOS_REPORT)
        host_t.put(keys.agent_report(rep.agent_id), codec.encode(rep), keys.QOS_REPORT)  # the good one arrives
        assert wait_until(lambda: rep.agent_id in st.fleet, 10.0, poll=st.step)
        drops = st.drops.snapshot()
        assert drops.get("report/wrong_host") == 1 and drops.get("report/sender_mismatch") == 1
        assert set(st.fleet) == {rep.agent_id}
    finally:
        host_t.close()


def test_a_link_refuses_a_host_id_that_cannot_speak_for_its_agents(trust) -> None:
    class _NoTransport:
        def inbox(self, *a, **k): return None  # noqa: E704
        def declare_alive(self, *a): pass  # noqa: E704
        def watch_alive(self, *a): pass  # noqa: E704

    with pytest.raises(ValueError, match="not a prefix"):
        _host(_NoTransport(), ["ab-00001", "zz-00002"], "ab", trust)  # type: ignore[arg-type]


def test_a_drone_is_its_own_host_and_goes_stale_on_the_wall_clock() -> None:
    wall = [0.0]
    p = HostPresence(stale_s=45.0, wall=lambda: wall[0])
    p.on_token(keys.host_alive("d1"), True)
    p.heard("d1", "d1", host_s=1000.0)
    assert p.knows("d1")
    wall[0] = 44.0
    assert p.stale() == []
    wall[0] = 46.0  # three report periods without one: its reports stopped, its token lives
    assert p.stale() == ["d1"]
    p.on_token(keys.host_alive("d1"), False)
    assert p.departed() == ["d1"] and not p.knows("d1") and p.recently_gone("d1")
