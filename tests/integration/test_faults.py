"""Bad input over real Zenoh: a malformed payload on every subscribed key is dropped and
counted (by key kind and reason) while the station and the agents keep serving."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge_agent.link import AgentLink
from edge_agent.policy.store import PolicyStore
from edge_agent.runtime import AgentRuntime
from edge_agent.sensors import NullEnvironmentSensor, NullFireSensor
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from ground_station.config import StationConfig
from ground_station.station import Station
from shared import codec, keys
from shared.clock import ManualClock
from shared.groups import Group
from shared.testing import example_messages
from tests.conftest import wait_until

GARBAGE = b"\x93\x01\x02not-a-message"


@pytest.mark.timeout(120)
def test_station_drops_and_counts_malformed_payloads_and_keeps_serving(station_and_agent) -> None:
    station, link, st_t, ag_t = station_and_agent
    report = example_messages()["report"]
    # garbage on the report key, a report whose sender is not the key's agent, and garbage trajectories
    ag_t.put(keys.agent_report("ag-00001"), GARBAGE, keys.QOS_REPORT)
    ag_t.put(keys.agent_report("ag-00002"), codec.encode(report), keys.QOS_REPORT)  # sender sw1-00001
    ag_t.put(keys.agent_trajectory("ag-00001", 0, 0), GARBAGE, keys.QOS_TRAJECTORY)
    # a well-formed trajectory from an agent the station has never heard of
    traj = example_messages()["trajectory"]
    ag_t.put(keys.agent_trajectory("sw1-00001", 0, 0), codec.encode(traj), keys.QOS_TRAJECTORY)
    assert wait_until(lambda: station.drops.total >= 4, 10.0)
    drops = station.drops.snapshot()
    assert drops.get("report/undecodable") == 1
    assert drops.get("report/sender_mismatch") == 1
    assert drops.get("trajectory/undecodable") == 1
    assert drops.get("trajectory/unknown_agent") == 1
    # still serving: valid reports get assignments, policies are served
    assert wait_until(lambda: link.fetch_all_latest() >= 0 and len(link.store.versions()) == 6, 30.0)  # refetch: a reply can miss the timeout under load
    link.send_reports(0.0)
    assert wait_until(lambda: link.assignments_received >= 2, 10.0, poll=link.poll)
    assert station.stats.planning_passes >= 1


@pytest.mark.timeout(120)
def test_agent_drops_and_counts_malformed_payloads_and_keeps_working(station_and_agent) -> None:
    station, link, st_t, ag_t = station_and_agent
    st_t.put(keys.agent_assignment("ag-00001"), GARBAGE, keys.QOS_ASSIGNMENT)
    # an assignment on agent 1's key that names agent 2
    wrong = example_messages()["assignment"]
    st_t.put(keys.agent_assignment("ag-00001"), codec.encode(wrong), keys.QOS_ASSIGNMENT)
    st_t.put(keys.policy_latest(Group.SMALL, wrong.activities[0].type), GARBAGE, keys.QOS_POLICY)
    st_t.put(keys.station_status("gs9"), GARBAGE, keys.QOS_STATUS)
    assert wait_until(lambda: link.drops.total >= 4, 10.0, poll=link.poll)
    d = link.drops.snapshot()
    assert d.get("assignment/undecodable") == 1
    assert d.get("assignment/sender_mismatch") == 1
    assert d.get("policy_announcement/undecodable") == 1
    assert d.get("station_status/undecodable") == 1
    # still working: a policy fetch and a real round trip succeed
    assert wait_until(lambda: link.fetch_all_latest() >= 0 and len(link.store.versions()) == 6, 30.0)  # refetch: a reply can miss the timeout under load
    link.send_reports(0.0)
    assert wait_until(lambda: link.assignments_received >= 2, 10.0, poll=link.poll)


@pytest.mark.timeout(120)
def test_tampered_policy_blob_is_rejected_and_previous_kept(station_and_agent, trust) -> None:
    station, link, st_t, ag_t = station_and_agent
    assert wait_until(lambda: link.fetch_all_latest() >= 0 and len(link.store.versions()) == 6, 30.0)  # refetch: a reply can miss the timeout under load
    blob = codec.decode(ag_t.get(keys.policy_blob(Group.SMALL, next(iter(_acts())), 1), 5.0)[0][1])
    bad = type(blob)(**{**{f: getattr(blob, f) for f in blob.__struct_fields__},
                        "manifest": type(blob.manifest)(**{**{f: getattr(blob.manifest, f) for f in blob.manifest.__struct_fields__}, "version": 99}),
                        "onnx": blob.onnx[:-8] + b"tampered"})
    store = PolicyStore(trust=trust)
    from shared.errors import PolicyRejected

    with pytest.raises(PolicyRejected, match="bad_signature"):  # the signed manifest said v1
        store.install_blob(bad)
    only_bytes = type(blob)(**{**{f: getattr(blob, f) for f in blob.__struct_fields__}, "onnx": blob.onnx[:-8] + b"tampered"})
    with pytest.raises(PolicyRejected, match="sha256"):  # genuine signed manifest, other bytes
        store.install_blob(only_bytes)
    assert store.versions() == {} and store.refused == {"bad_signature": 1, "sha256": 1}
    assert link.store.version(Group.SMALL, next(iter(_acts()))) == 1


def _acts():
    from shared.activities import ActivityType

    return list(ActivityType)


@pytest.mark.timeout(120)
def test_policy_bank_survives_a_station_restart(seeded_bank: Path) -> None:
    from shared.messages import PolicyBlob
    from shared.transport import ZenohTransport, loopback_pair_configs

    cfg = StationConfig(bank_dir=str(seeded_bank))
    traj = example_messages()["trajectory"]
    st_cfg, ag_cfg = loopback_pair_configs()
    with ZenohTransport(st_cfg) as t:
        first = Station(cfg, t, ManualClock())
        result = first.learner.update(traj.group, traj.activity_type, [traj] * 4, episode=0, now_s=1.0)
        assert result.manifest is not None and result.manifest.version == 2
        before = first.bank.versions()
    # the station process is gone; a new one on the same bank serves what the old one made
    st_cfg, ag_cfg = loopback_pair_configs()
    with ZenohTransport(st_cfg) as t, ZenohTransport(ag_cfg) as client:
        second = Station(cfg, t, ManualClock())
        assert second.bank.versions() == before
        got: list = []
        assert wait_until(lambda: bool(got.extend(client.get(keys.policy_latest(traj.group, traj.activity_type), 2.0)) or got), 10.0)
        replies = got
        blob = codec.decode_ingress(replies[0][1], PolicyBlob)
        assert blob.manifest.version == 2 and blob.manifest.sha256 == result.manifest.sha256


@pytest.mark.timeout(120)
def test_departed_agents_leave_the_fleet(seeded_bank: Path) -> None:
    """An agent whose liveliness token disappears (link closed, process killed) stops holding up rounds."""
    from shared.transport import ZenohTransport, loopback_pair_configs

    st_cfg, ag_cfg = loopback_pair_configs()
    with ZenohTransport(st_cfg) as st_t:
        station = Station(StationConfig(bank_dir=str(seeded_bank)), st_t, ManualClock())
        with ZenohTransport(ag_cfg) as ag_t:
            rt = AgentRuntime(["dp-00001"], [Group.MEDIUM], SimulatedVehicleArray.from_groups([Group.MEDIUM], np.zeros((1, 2))),
                              NullFireSensor(), NullEnvironmentSensor(), PolicyStore(), np.random.default_rng(0))
            link = AgentLink(ag_t, rt, PolicyStore())
            link.send_reports(0.0)
            assert wait_until(lambda: "dp-00001" in station.fleet, 10.0, poll=station.step)
        assert wait_until(lambda: "dp-00001" not in station.fleet, 15.0, poll=station.step)
        assert station.known_agents() == set()
