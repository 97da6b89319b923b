"""Issue 8 item 1: every ingress is validated against its key and bounded.

Codec checks (ids, caps, domains) for every agent message kind, the bounded inbox, and the
station over real Zenoh on 127.0.0.1: it drops what does not match its key, survives a
round that raises, does not wait for a ghost more than one round, and expires agents that
stop reporting.
"""

from __future__ import annotations

import time

import msgspec
import numpy as np
import pytest

from ground_station.config import StationConfig
from ground_station.station import Station
from shared import codec, keys, limits
from shared.clock import ManualClock
from shared.errors import BadMessage
from shared.messages import AgentStatus, SensorReport, TrajectoryBatch
from shared.testing import example_messages
from shared.transport import Inbox
from tests.conftest import wait_until


def _report(aid: str, sent_s: float = 0.0, **over) -> SensorReport:
    r = example_messages()["report"]
    return msgspec.structs.replace(r, sender=aid, agent_id=aid, sent_s=sent_s, **over)


def _reason(data: bytes, kind: type, key_id: str) -> str:
    with pytest.raises(BadMessage) as e:
        codec.decode_ingress(data, kind, sender_in_key=key_id)
    return e.value.reason


# -- codec ----------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["report", "trajectory", "agent_status"])
def test_agent_id_in_payload_must_equal_the_key_for_every_agent_kind(kind: str) -> None:
    msg = example_messages()[kind]
    assert codec.decode_ingress(codec.encode(msg), type(msg), sender_in_key="sw1-00001") == msg
    # the header names the key's agent, the payload another (a bit-flipped agent_id)
    flipped = msgspec.structs.replace(msg, agent_id="sw1-0000\x01")
    assert _reason(codec.encode(flipped), type(msg), "sw1-00001") == codec.SENDER_MISMATCH
    other = msgspec.structs.replace(msg, agent_id="sw1-00002")
    assert _reason(codec.encode(other), type(msg), "sw1-00001") == codec.SENDER_MISMATCH
    # an invalid id in the key itself (a wildcard-free but illegal chunk)
    bad = msgspec.structs.replace(msg, sender="SW1", agent_id="SW1")
    assert _reason(codec.encode(bad), type(msg), "SW1") == codec.BAD_ID


def test_agent_id_in_an_addressed_message_must_equal_the_key() -> None:
    a = example_messages()["assignment"]  # for sw1-00001, from gs1
    assert codec.decode_ingress(codec.encode(a), type(a), agent_in_key="sw1-00001") == a
    with pytest.raises(BadMessage, match=codec.SENDER_MISMATCH):
        codec.decode_ingress(codec.encode(a), type(a), agent_in_key="sw1-00002")


def test_payload_caps_are_checked_before_decoding() -> None:
    big = b"\x00" * (limits.MAX_PAYLOAD_BYTES["report"] + 1)
    assert _reason(big, SensorReport, "sw1-00001") == codec.TOO_LARGE


def test_fire_patch_and_detections_are_capped() -> None:
    side = int(np.sqrt(limits.MAX_FIRE_PATCH_CELLS)) + 1
    r = example_messages()["report"]
    patch = msgspec.structs.replace(r.fire, intensity=codec.pack_array(np.zeros((side, side), np.uint8)))
    assert _reason(codec.encode(msgspec.structs.replace(r, fire=patch)), SensorReport, "sw1-00001") == codec.TOO_LARGE
    many = msgspec.structs.replace(r, detections=r.detections * (limits.MAX_DETECTIONS + 1))
    assert _reason(codec.encode(many), SensorReport, "sw1-00001") == codec.TOO_LARGE
    nan = msgspec.structs.replace(r, east_m=float("nan"))
    assert _reason(codec.encode(nan), SensorReport, "sw1-00001") == codec.BAD_VALUE


def test_trajectory_transitions_are_capped() -> None:
    t = example_messages()["trajectory"]
    n = limits.MAX_TRAJECTORY_TRANSITIONS + 1
    big = msgspec.structs.replace(t, actions=codec.pack_array(np.zeros(n, np.int64)),
                                  logp=codec.pack_array(np.zeros(n, np.float32)),
                                  rewards=codec.pack_array(np.zeros(n, np.float32)),
                                  obs=codec.pack_array(np.zeros((n + 1, 2), np.float32)))
    assert _reason(codec.encode(big), TrajectoryBatch, "sw1-00001") == codec.TOO_LARGE
    assert _reason(codec.encode(msgspec.structs.replace(t, episode=-1)), TrajectoryBatch, "sw1-00001") == codec.BAD_VALUE


def test_status_maps_are_capped() -> None:
    s = example_messages()["agent_status"]
    big = msgspec.structs.replace(s, policy_versions={f"k{i}": i for i in range(limits.MAX_POLICY_VERSIONS_ENTRIES + 1)})
    assert _reason(codec.encode(big), AgentStatus, "sw1-00001") == codec.TOO_LARGE


# -- bounded inbox --------------------------------------------------------------------------
def test_inbox_drop_oldest_keeps_the_newest_and_counts() -> None:
    seen: list[str] = []
    box = Inbox(max_messages=3, policy="drop_oldest", on_drop=seen.append)
    for i in range(5):
        box.push(f"k{i}", b"x")
    assert [k for k, _ in box.drain()] == ["k2", "k3", "k4"]
    assert box.dropped == 2 and seen == ["k0", "k1"]


def test_inbox_drop_newest_keeps_the_oldest_and_bounds_bytes() -> None:
    box = Inbox(max_bytes=10, policy="drop_newest")
    box.push("a", b"12345")
    box.push("b", b"12345")
    box.push("c", b"1")  # would make 11 bytes
    box.push("d", b"x" * 11)  # larger than the bound on its own
    assert [k for k, _ in box.drain()] == ["a", "b"]
    assert box.dropped == 2 and box.queued_bytes == 0
    with pytest.raises(ValueError):
        Inbox(policy="drop_random")


# -- the station over real Zenoh ------------------------------------------------------------
@pytest.fixture
def station(zenoh_pair, seeded_bank):
    st_t, ag_t = zenoh_pair
    st = Station(StationConfig(bank_dir=str(seeded_bank), round_timeout_s=1.0, agent_expiry_s=60.0), st_t, ManualClock())
    assert st.reports_in.max_messages == limits.REPORT_INBOX_MAX_MESSAGES
    assert st.traj_in.max_bytes == limits.TRAJECTORY_INBOX_MAX_BYTES
    return st, ag_t


def _put_report(t, rep: SensorReport, key_id: str | None = None) -> None:
    t.put(keys.agent_report(key_id or rep.agent_id), codec.encode(rep), keys.QOS_REPORT)


@pytest.mark.timeout(60)
def test_station_drops_a_report_whose_agent_id_is_not_the_keys_and_keeps_planning(station) -> None:
    st, t = station
    _put_report(t, msgspec.structs.replace(_report("ag-00001"), agent_id="ag-0000\x31x"), "ag-00001")  # flipped bits
    _put_report(t, msgspec.structs.replace(_report("ag-00001"), agent_id="AG 1"), "ag-00001")
    assert wait_until(lambda: st.drops.snapshot().get("report/sender_mismatch", 0) == 2, 10.0, poll=st.step)
    assert st.fleet == {}
    _put_report(t, _report("ag-00001", 15.0))
    assert wait_until(lambda: st.stats.planning_passes == 1, 10.0, poll=st.step)
    assert set(st.fleet) == {"ag-00001"}


@pytest.mark.timeout(60)
def test_a_round_that_raises_is_counted_and_skipped_and_the_next_is_planned(station, monkeypatch) -> None:
    st, t = station
    real = st.distributor.assign
    calls = {"n": 0}

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("solver blew up")
        return real(*a, **k)

    monkeypatch.setattr(st.distributor, "assign", flaky)
    _put_report(t, _report("ag-00001", 0.0))
    assert wait_until(lambda: st.stats.rounds_failed == 1, 10.0, poll=st.step)
    assert st.drops.snapshot().get("round/failed") == 1
    _put_report(t, _report("ag-00001", 15.0))
    assert wait_until(lambda: st.stats.planning_passes == 1, 10.0, poll=st.step)
    assert st._round_s == 15.0


@pytest.mark.timeout(60)
def test_a_ghost_id_delays_no_plan(station) -> None:
    """Plans keep the station's period (`phase1.periodic`): nothing waits for an agent that
    went quiet; it is planned with its last report until that is stale or it expires."""
    st, t = station
    for aid in ("ag-00001", "ag-00002", "ghost-1"):
        _put_report(t, _report(aid, 0.0))
    assert wait_until(lambda: st.stats.planning_passes >= 1 and len(st.fleet) == 3, 10.0, poll=st.step)
    waits = []
    for r in (15.0, 30.0, 45.0):  # the ghost never reports again
        t0, n = time.monotonic(), st.stats.planning_passes
        for aid in ("ag-00001", "ag-00002"):
            _put_report(t, _report(aid, r))
        assert wait_until(lambda: st._round_s == r, 10.0, poll=st.step)  # planned with this round's reports
        assert st.stats.planning_passes > n
        waits.append(time.monotonic() - t0)
    assert max(waits) < st.cfg.plan_period_s + 1.0, waits  # a period at most (+ slack on a loaded machine)
    assert st.planner.counters.rounds_released_incomplete == 0  # host-less agents are never held
    assert "ghost-1" in st.fleet  # it is still planned with until it expires


@pytest.mark.timeout(60)
def test_silent_agents_expire_from_the_fleet(zenoh_pair, seeded_bank) -> None:
    st_t, ag_t = zenoh_pair
    st = Station(StationConfig(bank_dir=str(seeded_bank), agent_expiry_s=0.3, status_period_s=0.05), st_t, ManualClock())
    _put_report(ag_t, _report("ghost-1", 0.0))
    assert wait_until(lambda: "ghost-1" in st.fleet, 10.0, poll=st.step)
    assert wait_until(lambda: "ghost-1" not in st.fleet, 5.0, poll=st.step)
    assert st.stats.agents_expired == 1 and st.known_agents() == set()


@pytest.mark.timeout(60)
def test_an_agent_cannot_flood_an_episode(station) -> None:
    st, t = station
    _put_report(t, _report("sw1-00001", 0.0))
    assert wait_until(lambda: "sw1-00001" in st.fleet, 10.0, poll=st.step)
    traj = example_messages()["trajectory"]
    n = limits.MAX_TRAJECTORY_TRANSITIONS
    big = msgspec.structs.replace(traj, final=False, actions=codec.pack_array(np.zeros(n, np.int64)),
                                  logp=codec.pack_array(np.zeros(n, np.float32)),
                                  rewards=codec.pack_array(np.zeros(n, np.float32)),
                                  obs=codec.pack_array(np.zeros((n + 1, traj.obs.shape[1]), np.float32)))
    parts = limits.MAX_TRANSITIONS_PER_AGENT_EPISODE // n + 1
    for part in range(parts):
        t.put(keys.agent_trajectory("sw1-00001", 0, part), codec.encode(msgspec.structs.replace(big, part=part)),
              keys.QOS_TRAJECTORY)
    assert wait_until(lambda: st.drops.snapshot().get("trajectory/too_large", 0) >= 1, 15.0, poll=st.step)
    ep = st._episodes[0]
    assert ep.transitions["sw1-00001"] <= limits.MAX_TRANSITIONS_PER_AGENT_EPISODE
    # a part whose key does not say its episode/part is refused
    t.put(keys.agent_trajectory("sw1-00001", 5, 0), codec.encode(traj), keys.QOS_TRAJECTORY)
    assert wait_until(lambda: st.drops.snapshot().get("trajectory/sender_mismatch", 0) == 1, 10.0, poll=st.step)


@pytest.mark.timeout(60)
def test_a_flood_on_an_agents_key_is_bounded_and_counted(zenoh_pair) -> None:
    """The agent side's inboxes are bounded too: the freshest samples stay, the evicted ones are
    counted as "<kind>/inbox_full" drops (here commands, before the agent's loop drains them)."""
    from edge_agent.link import AgentLink
    from edge_agent.policy.store import PolicyStore
    from edge_agent.runtime import AgentRuntime
    from edge_agent.sensors import NullEnvironmentSensor, NullFireSensor
    from edge_agent.vehicle.simulated import SimulatedVehicleArray
    from shared.groups import Group

    station, agent = zenoh_pair
    v = SimulatedVehicleArray.from_groups([Group.MEDIUM], np.zeros((1, 2)))
    rt = AgentRuntime(["cmd-00001"], [Group.MEDIUM], v, NullFireSensor(), NullEnvironmentSensor(), PolicyStore(),
                      np.random.default_rng(0))
    link = AgentLink(agent, rt, PolicyStore(), clock=ManualClock(), inbox_max_messages=8)
    time.sleep(0.5)  # the subscriber reaches the other session
    for i in range(50):
        station.put(keys.agent_command("cmd-00001"), b"flood %02d" % i, keys.QOS_COMMAND)
    assert wait_until(lambda: link.commands_in.received == 50, 10.0)
    assert link.commands_in.high_water == 8
    assert link.drops.snapshot() == {f"agent_command/{codec.INBOX_FULL}": 42}
    assert [p for _, p in link.commands_in.drain()] == [b"flood %02d" % i for i in range(42, 50)]
