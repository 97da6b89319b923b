"""Staged rollout on the live station: a new version flies on its share of the line's agents
beside the served one, agents fly the version their signed assignment names, and the
candidate is promoted (announced) only if its live returns are not worse."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from edge_agent.policy.store import PolicyStore
from ground_station.config import StationConfig
from ground_station.phase2.bank import PolicyBank
from ground_station.phase2.rollout import PROMOTE, REJECT, WAIT, StagedCandidate, cohort, judge
from ground_station.station import Station
from shared import codec, keys
from shared.activities import ActivityType
from shared.clock import ManualClock
from shared.codec import pack_array
from shared.errors import PolicyRejected
from shared.groups import Group
from shared.messages import Assignment, PolicyBlob, SensorReport, TrajectoryBatch, header
from shared.observation import OBS_DIM
from shared.testing import example_messages
from shared.transport import Inbox
from tests.conftest import wait_until

G, A = Group.MEDIUM, ActivityType.FIGHT_EDGE
KEY = "medium/edge"


def _batch(aid: str, version: int, episode: int, reward: float, steps: int = 12) -> TrajectoryBatch:
    rng = np.random.default_rng(abs(hash((aid, episode))) % 2**32)
    obs = rng.uniform(0, 1, (steps + 1, OBS_DIM)).astype(np.float32)
    return TrajectoryBatch(**header(aid, 1, 300.0 * (episode + 1)), agent_id=aid, group=G, activity_type=A,
                           policy_version=version, episode=episode, part=0, final=True, obs=pack_array(obs),
                           actions=pack_array(rng.integers(0, 18, steps).astype(np.int64)),
                           logp=pack_array(np.full(steps, -2.9, np.float32)),
                           rewards=pack_array(np.full(steps, reward, np.float32)), terminated=False)


# -- the pieces ---------------------------------------------------------------------------
@pytest.mark.parametrize("n,share,expected", [(10, 0.2, 2), (7, 0.25, 2), (3, 0.2, 1), (40, 0.5, 20), (0, 0.3, 0)])
def test_cohort_keeps_the_share_it_was_given(n: int, share: float, expected: int) -> None:
    ids = [f"ag-{i:05d}" for i in range(n)]
    chosen = cohort(ids, KEY, 5, share)
    assert len(chosen) == expected and chosen <= set(ids)
    # the same agents round after round, whatever order they report in
    assert cohort(list(reversed(ids)), KEY, 5, share) == chosen


def test_cohort_members_stay_while_others_join_and_a_new_candidate_draws_anew() -> None:
    ids = [f"ag-{i:05d}" for i in range(100)]
    first = cohort(ids[:50], KEY, 5, 0.2)
    grown = cohort(ids, KEY, 5, 0.2)
    assert len(grown) == 20 and len(first & grown) >= 5  # ranks are per agent: most stay
    assert cohort(ids, KEY, 6, 0.2) != grown
    with pytest.raises(ValueError):
        cohort(ids, KEY, 5, 1.5)


def test_judge_promotes_only_when_not_worse_and_waits_for_data() -> None:
    st = StagedCandidate(KEY, incumbent=1, candidate=2)
    better = [_batch("ag-00001", 1, 0, 1.0), _batch("ag-00002", 2, 0, 2.0)]
    worse = [_batch("ag-00001", 1, 0, 1.0), _batch("ag-00002", 2, 0, 0.5)]
    assert judge(st, better, min_steps=12, max_episodes=3).verdict == PROMOTE
    assert judge(st, worse, min_steps=12, max_episodes=3).verdict == REJECT
    assert judge(st, better, min_steps=13, max_episodes=3).verdict == WAIT
    assert judge(StagedCandidate(KEY, 1, 2, episodes=2), better, min_steps=13, max_episodes=3).verdict == REJECT
    # other lines' and other versions' data do not count
    other = [msgspec.structs.replace(b, policy_version=7) for b in better]
    assert judge(st, other, min_steps=1, max_episodes=3).verdict == WAIT


# -- the agent side -----------------------------------------------------------------------
def test_store_holds_a_signed_newer_staged_version_beside_the_installed_one(seeded_bank, station_signer, trust) -> None:
    bank = PolicyBank(seeded_bank)
    v1 = bank.served(G, A)
    v2 = bank._republish(v1, {"test": "staged"})  # same actor as the next version: what matters is the version
    blob = PolicyBlob(**header("gs1", 1, 0.0), manifest=station_signer.sign(v2), onnx=v1.onnx)
    store = PolicyStore(trust=trust)
    store.install(station_signer.sign(v1.manifest), v1.onnx)
    assert store.install_staged(blob)
    assert store.runner(G, A).manifest.version == 1  # the installed one is untouched
    assert store.runner_at(G, A, 2).manifest.version == 2 and store.runner_at(G, A, 3) is None
    v3 = bank._republish(v1, {"test": "staged again"})
    with pytest.raises(PolicyRejected):  # unsigned
        store.install_staged(msgspec.structs.replace(blob, manifest=v3))
    assert store.runner_at(G, A, 3) is None
    with pytest.raises(PolicyRejected):  # not newer than the installed one
        store.install_staged(PolicyBlob(**header("gs1", 2, 0.0), manifest=station_signer.sign(v1.manifest), onnx=v1.onnx))
    # promotion installs it: the staged copy is then the installed one
    store.install(v2, v1.onnx)
    assert store.runner(G, A).manifest.version == 2 and store.runner_at(G, A, 2) is store.runner(G, A)


# -- the station over real Zenoh ----------------------------------------------------------
def _report(aid: str, round_s: float) -> SensorReport:
    r = example_messages()["report"]
    return msgspec.structs.replace(r, sender=aid, agent_id=aid, group=G, sent_s=round_s, activity_type=A,
                                   east_m=0.0, north_m=0.0, policy_version=1)


@pytest.mark.timeout(120)
def test_station_stages_a_new_version_on_its_share_and_promotes_it_on_live_returns(zenoh_pair, seeded_bank) -> None:
    st_t, ag_t = zenoh_pair
    cfg = StationConfig(bank_dir=str(seeded_bank), promotion="staged", rollout_share=0.25, rollout_min_steps=10,
                        min_transitions=8, round_timeout_s=0.5, episode_timeout_s=3.0, agent_expiry_s=600.0,
                        adopt_similar=False)
    st = Station(cfg, st_t, ManualClock())
    ids = [f"ag-{i:05d}" for i in range(8)]
    assigned = ag_t.inbox(keys.ALL_ASSIGNMENTS, Inbox())
    announced = ag_t.inbox(keys.ALL_POLICY_LATEST, Inbox())
    for aid in ids:
        ag_t.put(keys.agent_report(aid), codec.encode(_report(aid, 15.0)), keys.QOS_REPORT)
    assert wait_until(lambda: st.stats.planning_passes >= 1, 20.0, poll=st.step)

    # Episode 0 on the served v1: the update makes v2, staged, not announced, v1 still served.
    for aid in ids:
        b = _batch(aid, 1, 0, 1.0)
        ag_t.put(keys.agent_trajectory(aid, 0, 0), codec.encode(b), keys.QOS_TRAJECTORY)
    assert wait_until(lambda: 0 in st.stats.episodes_trained, 60.0, poll=st.step)
    assert st.bank.latest(G, A).manifest.version == 2 and st.bank.served(G, A).manifest.version == 1
    assert not [k for k, _ in announced.drain() if KEY in k]

    # The next round: exactly a quarter of the agents on the line are told to fly v2.
    assigned.drain()
    for aid in ids:
        ag_t.put(keys.agent_report(aid), codec.encode(_report(aid, 30.0)), keys.QOS_REPORT)
    got: dict[str, Assignment] = {}

    def collect() -> bool:
        st.step()
        for _, p in assigned.drain():
            a = codec.decode(p)
            if a.round_s == 30.0:
                got[a.agent_id] = a
        return len(got) == len(ids)

    assert wait_until(collect, 20.0)
    on_line = [a for a in got.values() if a.activities and a.activities[0].type == A]
    assert on_line, "the fire in the reports gives the medium drones edge activities"
    staged = {a.agent_id for a in on_line if a.policy_version == 2}
    assert len(staged) == int(np.floor(0.25 * len(on_line) + 0.5))
    assert all(a.policy_version == 0 for a in got.values() if a.agent_id not in staged)

    # Episode 1: the cohort's live returns beat the incumbent's -> v2 promoted and announced.
    assert staged
    for aid in ids:
        v = 2 if aid in staged else 1
        b = _batch(aid, v, 1, 2.0 if v == 2 else 1.0)
        ag_t.put(keys.agent_trajectory(aid, 1, 0), codec.encode(b), keys.QOS_TRAJECTORY)
    assert wait_until(lambda: 1 in st.stats.episodes_trained, 60.0, poll=st.step)
    verdicts = [r for r in st.stats.rollouts if r["policy"] == KEY]
    assert verdicts and verdicts[0]["verdict"] == PROMOTE and verdicts[0]["candidate"] == 2
    assert st.bank.served(G, A).manifest.version == 2
    assert wait_until(lambda: any(codec.decode(p).manifest.version == 2 for k, p in announced.drain() if KEY in k), 10.0)
    # ... and episode 1's own update is the next candidate, staged again.
    assert st.bank.latest(G, A).manifest.version == 3 and st.bank.served(G, A).manifest.version == 2


def test_agents_fly_and_record_the_version_their_assignment_names(seeded_bank, station_signer, trust) -> None:
    from edge_agent.runtime import AgentRuntime, RuntimeConfig
    from edge_agent.sensors import NullEnvironmentSensor, NullFireSensor
    from edge_agent.vehicle.simulated import SimulatedVehicleArray
    from shared.activities import Activity

    bank = PolicyBank(seeded_bank)
    v1 = bank.served(G, A)
    v2 = bank._republish(v1, {"test": "staged"})
    store = PolicyStore(trust=trust)
    store.install(v1.manifest, v1.onnx)
    store.install_staged(PolicyBlob(**header("gs1", 1, 0.0), manifest=station_signer.sign(v2), onnx=v1.onnx))
    n = 6
    groups = [G] * n
    rt = AgentRuntime([f"f-{i}" for i in range(n)], groups, SimulatedVehicleArray.from_groups(groups, np.zeros((n, 2))),
                      NullFireSensor(), NullEnvironmentSensor(), store, np.random.default_rng(0), RuntimeConfig())
    act = Activity(id="e1", type=A, target_east_m=10.0, target_north_m=0.0, radius_m=20.0, complexity=1.0,
                   min_group=Group.SMALL)
    for i in range(n):
        pv = 2 if i < 2 else (3 if i == 2 else 0)  # agent 2 is staged on a version it does not hold
        rt.on_assignment(Assignment(**header("gs1", i + 1, 0.0), agent_id=f"f-{i}", round_s=0.0, activities=[act],
                                    policy_version=pv))
    assert rt.missing_staged() == {(G, A, 3)}
    for k in range(3):
        rt.decide(5.0 * k)
    flown = {b.agent_id: b.policy_version for b in rt.end_episode(0, 15.0) if b.actions.shape[0]}
    assert flown == {"f-0": 2, "f-1": 2, "f-2": 1, "f-3": 1, "f-4": 1, "f-5": 1}
