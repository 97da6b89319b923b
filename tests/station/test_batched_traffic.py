"""Batched traffic (issue 10 item 2), over real Zenoh on 127.0.0.1: a swarm host speaks for its
agents with one message per report round and gets one signed assignment batch back; forged,
mixed, oversized, wrongly signed and replayed batches are refused and counted without losing
the valid parts where that is safe; a real drone beside it still speaks for itself."""

from __future__ import annotations

from collections import Counter

import msgspec
import numpy as np
import pytest

from edge_agent.link import AgentLink
from edge_agent.policy.store import PolicyStore
from edge_agent.runtime import AgentRuntime
from edge_agent.sensors import NullEnvironmentSensor, NullFireSensor
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from ground_station.config import StationConfig
from ground_station.station import Station
from shared import codec, keys, limits
from shared.activities import Activity, ActivityType
from shared.clock import ManualClock
from shared.groups import Group
from shared.messages import Assignment, AssignmentBatch, ReportBatch, header
from shared.signing import StationSigner
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port
from tests.conftest import wait_until

pytestmark = pytest.mark.timeout(120)


class _Net:
    def __init__(self) -> None:
        self.ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.st_t = ZenohTransport(TransportConfig(listen=[self.ep])).open()
        self.sessions = [self.st_t]

    def session(self) -> ZenohTransport:
        t = ZenohTransport(TransportConfig(connect=[self.ep])).open()
        self.sessions.append(t)
        return t

    def close(self) -> None:
        for t in reversed(self.sessions):
            t.close()


@pytest.fixture
def net():
    n = _Net()
    yield n
    n.close()


class _CountingTransport:
    """The host's transport, counting its puts per key kind (what goes on the wire)."""

    def __init__(self, t: ZenohTransport) -> None:
        self._t = t
        self.puts: Counter[str] = Counter()

    def put(self, key: str, payload: bytes, qos) -> None:
        self.puts[keys.key_kind(key)] += 1
        self._t.put(key, payload, qos)

    def __getattr__(self, name: str):
        return getattr(self._t, name)


def _link(t, ids: list[str], trust, prefix: str | None = None) -> AgentLink:
    groups = [Group.SMALL] * len(ids)
    vehicles = SimulatedVehicleArray.from_groups(groups, np.array([[100.0 + 50 * i, 100.0] for i in range(len(ids))]))
    store = PolicyStore(trust=trust)
    rt = AgentRuntime(ids, groups, vehicles, NullFireSensor(), NullEnvironmentSensor(), store, np.random.default_rng(0))
    return AgentLink(t, rt, store, id_prefix=prefix, clock=ManualClock())


def _station(net: _Net, bank, clock: ManualClock) -> Station:
    cfg = StationConfig(bank_dir=str(bank), plan_period_s=1.0, round_timeout_s=3.0, status_period_s=0.05)
    return Station(cfg, net.st_t, ManualClock(), plan_clock=clock)


def _connected(st: Station, *links: AgentLink) -> bool:
    st.step()
    for link in links:
        link.poll()
    return all(link.latest_station is not None for link in links)


def _activity(east: float) -> Activity:
    return Activity(id=f"h-{int(east)}", type=ActivityType.FIGHT_HOTSPOT, target_east_m=east, target_north_m=500.0,
                    radius_m=40.0, complexity=1.0, min_group=Group.SMALL, required_agents=1, points_en_m=[])


def _batch(signer: StationSigner, host: str, items: list[Assignment], seq: int = 1) -> bytes:
    return codec.encode(signer.sign(AssignmentBatch(**header("gs1", seq, 1.0), host_id=host, assignments=items)))


def _assignment(aid: str, round_s: float, east: float = 900.0) -> Assignment:
    return Assignment(**header("gs1", 1, 1.0), agent_id=aid, round_s=round_s, activities=[_activity(east)])


def test_a_swarm_host_sends_one_message_per_round_and_gets_one_batch_back_beside_a_drone(
        net: _Net, seeded_bank, trust) -> None:
    clock = ManualClock(0.5)
    st = _station(net, seeded_bank, clock)
    ids = [f"hb-{i:05d}" for i in range(40)]
    host_t = _CountingTransport(net.session())
    swarm = _link(host_t, ids, trust, prefix="hb")
    drone_t = _CountingTransport(net.session())
    drone = _link(drone_t, ["d7"], trust)
    asg_batches = host_t.inbox(keys.host_assignments("hb"))  # a second subscriber on the host's session
    assert wait_until(lambda: _connected(st, swarm, drone), 10.0)
    assert swarm.batching and not drone.batching  # a 1.8 station; a drone speaks for itself
    swarm.poll()
    host_t.puts.clear()  # its answer to the station's first status is out: count from here
    drone_t.puts.clear()
    coalesced = swarm.status_events_coalesced
    swarm.send_status("start")
    swarm.send_status("policy small/edge v1")  # two events before the flush: one batch
    drone.send_status("start")
    swarm.poll()
    assert host_t.puts["status_batch"] == 1 and host_t.puts["agent_status"] == 0 and swarm.status_events_coalesced == coalesced + 1
    assert drone_t.puts["agent_status"] == 1
    assert wait_until(lambda: st.known_agents() == {*ids, "d7"}, 10.0, poll=st.step)

    swarm.send_reports(15.0)
    drone.send_reports(7.0)
    assert host_t.puts["report_batch"] == 1 and host_t.puts["report"] == 0  # 40 reports, one put
    assert drone_t.puts["report"] == 1 and drone_t.puts["report_batch"] == 0
    assert wait_until(lambda: len(st.fleet) == 41, 10.0, poll=st.step)
    clock.set(1.0)
    assert wait_until(lambda: st.stats.planning_passes == 1, 10.0, poll=st.step)
    assert st.stats.assignment_batches_sent == 1  # the batch answered with a batch, the single with a single
    assert wait_until(lambda: (swarm.poll(), drone.poll(), bool(np.all(swarm.rt.last_round_s == 15.0))
                               and drone.rt.last_round_s[0] == 7.0)[2], 10.0)
    assert swarm.assignments_received == 40 and drone.assignments_received == 1
    assert len(asg_batches) == 1 and isinstance(codec.decode(asg_batches.drain()[0][1]), AssignmentBatch)
    assert swarm.drops.total == 0 and drone.drops.total == 0 and st.drops.total == 0
    assert st.close(10.0)


def test_a_mixed_or_forged_report_batch_is_refused_item_by_item_or_whole(net: _Net, seeded_bank, trust) -> None:
    clock = ManualClock(0.5)
    st = _station(net, seeded_bank, clock)
    ids = [f"hm-{i:05d}" for i in range(4)]
    host_t = net.session()
    swarm = _link(host_t, ids, trust, prefix="hm")
    assert wait_until(lambda: _connected(st, swarm), 10.0)
    reps = swarm.rt.reports(15.0)
    foreign = msgspec.structs.replace(reps[0], sender="zz-00001", agent_id="zz-00001")  # another host's agent
    lying = msgspec.structs.replace(reps[1], sender="hm-00002")  # header of another agent
    nan = msgspec.structs.replace(reps[3], east_m=float("nan"))
    mixed = ReportBatch(**header("hm", 1, 15.0), host_id="hm", reports=[foreign, lying, reps[2], nan, reps[0]])
    host_t.put(keys.host_reports("hm"), codec.encode(mixed), keys.QOS_REPORT)
    assert wait_until(lambda: set(st.fleet) == {ids[0], ids[2]}, 10.0, poll=st.step)  # the valid parts kept
    drops = st.drops.snapshot()
    assert drops["report/wrong_host"] == 1 and drops["report/sender_mismatch"] == 1 and drops["report/bad_value"] == 1
    # refused whole: another host's key, an oversized batch, a body that does not decode
    other = ReportBatch(**header("hm", 2, 30.0), host_id="hm", reports=[reps[2]])
    host_t.put(keys.host_reports("hx"), codec.encode(other), keys.QOS_REPORT)
    huge = ReportBatch(**header("hm", 3, 30.0), host_id="hm",
                       reports=[msgspec.structs.replace(reps[2], fire=None)] * (limits.MAX_BATCH_ITEMS + 1))
    host_t.put(keys.host_reports("hm"), codec.encode(huge), keys.QOS_REPORT)
    host_t.put(keys.host_reports("hm"), codec.encode(other)[:-7], keys.QOS_REPORT)
    assert wait_until(lambda: sum(v for k, v in st.drops.snapshot().items() if k.startswith("report_batch/")) == 3,
                      10.0, poll=st.step)
    drops = st.drops.snapshot()
    assert drops["report_batch/sender_mismatch"] == 1 and drops["report_batch/too_large"] == 1
    assert drops["report_batch/undecodable"] == 1
    assert st.fleet[ids[2]].sent_s == 15.0  # nothing of the refused batches came in
    assert st.close(10.0)


def test_an_assignment_batch_moves_agents_only_when_the_station_signed_it_and_never_back(
        net: _Net, station_signer, trust) -> None:
    ids = [f"ha-{i:05d}" for i in range(3)]
    swarm = _link(net.session(), ids, trust, prefix="ha")
    rt = swarm.rt
    forger = StationSigner.generate()
    good = [_assignment(a, 15.0) for a in ids]

    def deliver(payload: bytes) -> None:
        swarm.assignment_batches_in.push(keys.host_assignments("ha"), payload)
        swarm.poll()

    deliver(_batch(forger, "ha", good))  # another key
    tampered = msgspec.msgpack.decode(_batch(station_signer, "ha", good))
    tampered["assignments"][1]["activities"][0]["target_east_m"] = 4000.0  # moved after signing
    deliver(msgspec.msgpack.encode(tampered))
    unsigned = codec.encode(AssignmentBatch(**header("gs1", 1, 1.0), host_id="ha", assignments=good))
    deliver(unsigned)
    deliver(_batch(station_signer, "hz", good))  # signed, but for another host, on this host's key
    assert swarm.assignments_received == 0 and not rt.has_activity.any()
    drops = swarm.drops.snapshot()
    assert drops["assignment_batch/bad_signature"] == 2 and drops["assignment_batch/unsigned"] == 1
    assert drops["assignment_batch/sender_mismatch"] == 1
    # a signed batch with one item for another host's agent: that item refused, the rest flown
    deliver(_batch(station_signer, "ha", good + [_assignment("zz-00001", 15.0)]))
    assert swarm.assignments_received == 3 and rt.has_activity.all()
    assert np.allclose(rt.target_en[:, 0], 900.0), swarm.drops.snapshot()
    assert swarm.drops.snapshot()["assignment/wrong_host"] == 1, swarm.drops.snapshot()
    # a newer round, then the old batch replayed: refused per agent, the newer targets stay
    deliver(_batch(station_signer, "ha", [_assignment(a, 30.0, east=1200.0) for a in ids], seq=2))
    deliver(_batch(station_signer, "ha", good))
    assert swarm.drops.snapshot()["assignment/replayed"] == 3
    assert np.allclose(rt.target_en[:, 0], 1200.0) and np.all(rt.last_round_s == 30.0)
