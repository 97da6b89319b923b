"""Issue 8 item 2: training never blocks ingest and planning.

Real components throughout: a seeded policy bank on disk, the real learner with PPO, the
station on two real Zenoh sessions on 127.0.0.1. The update's duration is made known by
the real time budget (`update_max_seconds`) on an episode larger than that budget allows.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import onnxruntime as ort
import pytest

from ground_station.config import StationConfig, load_station_config
from ground_station.phase2.bank import PolicyBank
from ground_station.phase2.budget import Deadline, UpdateBudget, trim_oldest
from ground_station.phase2.learner import SharedLearner
from ground_station.phase2.ppo import PPOConfig, Segment
from ground_station.station import Station
from shared import codec, keys
from shared.action import N_ACTIONS
from shared.activities import ActivityType
from shared.clock import ManualClock
from shared.errors import ConfigError
from shared.groups import Group
from shared.messages import PolicyAnnouncement, SensorReport, TrajectoryBatch, header
from shared.observation import OBS_DIM
from shared.testing import example_messages
from shared.transport import ZenohTransport
from tests.conftest import wait_until

G, A = Group.SMALL, ActivityType.FIGHT_EDGE


def _batch(aid: str, episode: int, steps: int, seed: int, part: int = 0, sent_s: float = 300.0,
           final: bool = True) -> TrajectoryBatch:
    rng = np.random.default_rng(seed)
    return TrajectoryBatch(
        **header(aid, 1 + part, sent_s), agent_id=aid, group=G, activity_type=A, policy_version=1,
        episode=episode, part=part, final=final,
        obs=codec.pack_array(rng.uniform(-1, 1, (steps + 1, OBS_DIM)).astype(np.float32)),
        actions=codec.pack_array(rng.integers(0, N_ACTIONS, steps).astype(np.int64)),
        logp=codec.pack_array(np.full(steps, -np.log(N_ACTIONS), np.float32)),
        rewards=codec.pack_array(rng.normal(float(seed % 7), 1.0, steps).astype(np.float32)), terminated=False)


def _report(aid: str, sent_s: float) -> SensorReport:
    r = example_messages()["report"]
    return msgspec.structs.replace(r, sender=aid, agent_id=aid, sent_s=sent_s)


# -- the budget -------------------------------------------------------------------------------
def _seg(steps: int, agent: str, terminated: bool = False) -> Segment:
    obs = np.arange((steps + 1) * 2, dtype=np.float32).reshape(steps + 1, 2)
    return Segment(obs, np.arange(steps, dtype=np.int64), np.zeros(steps, np.float32), np.ones(steps, np.float32),
                   terminated, agent_id=agent)


def test_trim_keeps_the_newest_transitions_and_cuts_the_crossing_segment_at_its_tail() -> None:
    segs = [_seg(10, "a"), _seg(10, "b", terminated=True), _seg(10, "c")]
    kept, idx, dropped = trim_oldest(segs, order=[2.0, 3.0, 1.0], max_transitions=15)  # newest: b, then a, then c
    assert idx == [0, 1] and dropped == 15
    a, b = kept
    assert b is segs[1] and a.steps == 5 and a.obs.shape == (6, 2)
    np.testing.assert_array_equal(a.obs, segs[0].obs[-6:])  # the last 5 steps and the observation after them
    np.testing.assert_array_equal(a.actions, segs[0].actions[-5:])
    assert trim_oldest(segs, [0, 1, 2], None) == (segs, [0, 1, 2], 0)
    with pytest.raises(ValueError):
        UpdateBudget(max_transitions=0)
    with pytest.raises(ValueError):
        UpdateBudget(max_seconds=float("inf"))


def test_deadline_expires_on_time_or_when_told() -> None:
    now = [0.0]
    d = Deadline(1.0, clock=lambda: now[0])
    assert not d.expired()
    now[0] = 1.0
    assert d.expired() and d.hit
    stop = threading.Event()
    d = Deadline(None, also=stop.is_set)
    assert not d.expired()
    stop.set()
    assert d.expired()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("algorithm", ["ppo", "a2c", "dqn"])
def test_the_time_budget_stops_an_update_early_and_still_stores_a_valid_version(seeded_bank: Path, algorithm: str) -> None:
    bank = PolicyBank(seeded_bank)
    batches = [_batch(f"ag-{i:05d}", 1, 2000, seed=i) for i in range(8)]  # 16 000 transitions
    from ground_station.phase2.a2c import A2CConfig
    from ground_station.phase2.dqn import DQNConfig

    # Every algorithm is given far more work than 0.5 s holds: DQN's default 250 gradient steps
    # can end inside 0.5 s on a fast core, which made this test depend on the machine.
    learner = SharedLearner(bank, PPOConfig(update_epochs=50), algorithm=algorithm, a2c_cfg=A2CConfig(update_epochs=50),
                            dqn_cfg=DQNConfig(gradient_steps=100_000),
                            budget=UpdateBudget(max_transitions=12_000, max_seconds=0.5))
    t0 = time.monotonic()
    result = learner.update(G, A, batches, episode=1, now_s=1.0)
    took = time.monotonic() - t0
    assert result.manifest is not None and result.manifest.version == 2
    assert result.stats["data/deadline_stop"] == 1.0
    # 50 epochs of 12 000 rows (or 100 000 DQN steps) take minutes here; the budget ended them after 0.5 s
    # (validation, export and the bank write come on top).
    assert took < 20.0
    assert result.dropped_transitions == 4000 and result.stats["budget/dropped_transitions"] == 4000.0
    assert result.stats["merge/segments"] == 6.0  # 12 000 of the 16 000 transitions: six whole batches
    entry = bank.get(G, A, 2)  # intact on disk: the bank checks the sha256 against the manifest
    assert entry is not None and entry.manifest.sha256 == result.manifest.sha256
    sess = ort.InferenceSession(entry.onnx, providers=["CPUExecutionProvider"])
    logits = sess.run(None, {"obs": np.zeros((1, OBS_DIM), np.float32)})[0]
    assert logits.shape == (1, N_ACTIONS) and np.isfinite(logits).all()
    assert "actor" in bank.load_state(entry)


def test_station_budget_keys_are_range_checked(tmp_path: Path) -> None:
    p = tmp_path / "station.toml"
    for text, name in [("update_max_seconds = 0.0", "update_max_seconds"), ("update_max_transitions = 0", "update_max_transitions"),
                       ("train_queue_max = 0", "train_queue_max"), ("train_threads = 0", "train_threads"),
                       ("update_max_seconds = nan", "update_max_seconds")]:
        p.write_text(text + "\n")
        with pytest.raises(ConfigError, match=name) as e:
            load_station_config(p)
        assert "\n" not in str(e.value)
    p.write_text("update_max_seconds = 2.5\nupdate_max_transitions = 1000\n")
    cfg = load_station_config(p)
    assert (cfg.update_max_seconds, cfg.update_max_transitions) == (2.5, 1000)


# -- the station over real Zenoh -------------------------------------------------------------
AGENTS = [f"ag-{i:05d}" for i in range(8)]
TRAIN_S = 3.0
"""The update's time budget (the planning-while-training test does not rely on reaching it)."""


def _station(seeded_bank: Path, st_t: ZenohTransport, **over) -> Station:
    cfg = StationConfig(bank_dir=str(seeded_bank), plan_period_s=0.1, update_max_seconds=TRAIN_S, **over)
    return Station(cfg, st_t, ManualClock())


def _send_round(ag_t: ZenohTransport, sent_s: float) -> None:
    for aid in AGENTS:
        ag_t.put(keys.agent_report(aid), codec.encode(_report(aid, sent_s)), keys.QOS_REPORT)


def _send_episode(ag_t: ZenohTransport, episode: int, steps: int = 4000, parts: int = 1) -> None:
    for i, aid in enumerate(AGENTS):
        for part in range(parts):
            b = _batch(aid, episode, steps, seed=100 * i + part, part=part, final=part == parts - 1)
            ag_t.put(keys.agent_trajectory(aid, episode, part), codec.encode(b), keys.QOS_TRAJECTORY)


@pytest.mark.timeout(180)
@pytest.mark.parametrize("train_process", [False, True], ids=["thread", "process"])
def test_rounds_are_planned_while_an_episode_trains_and_the_version_is_announced_after(zenoh_pair, seeded_bank: Path,
                                                                                       train_process: bool) -> None:
    """With the worker on a thread or in its own process (`train_process`, phase2.worker_process:
    the version is written by the other process's bank and read back by the station's)."""
    st_t, ag_t = zenoh_pair
    # No transition or step cap: 8 agents x 4 parts x 2000 = 64 000 transitions (each agent under
    # limits.MAX_TRANSITIONS_PER_AGENT_EPISODE, so the final parts arrive and the episode is due at
    # once). 4 x 4000 was sent before: the cap dropped each agent's last two parts, and the episode
    # was only handed over at episode_timeout_s, 30 s, as long as the wait below. The batches'
    # uniform log-probabilities are far from the seeded policy's, so PPO stops at its first
    # minibatch on KL: the update's length is the critic's warm-up over the merged 32 000, ~2-4 s
    # here, which may or may not reach TRAIN_S; so what ended it is not asserted here (the budget's
    # deadline is, in test_the_time_budget_stops_an_update_early_and_still_stores_a_valid_version).
    st = _station(seeded_bank, st_t, update_max_transitions=1_000_000, update_max_minibatches=1_000_000,
                  train_process=train_process)
    assert (st.learner is None) == train_process
    announcements = ag_t.inbox(keys.policy_latest(G, A))
    stop = threading.Event()
    loop = threading.Thread(target=st.run, args=(stop,), name="station-under-test", daemon=True)
    loop.start()
    try:
        _send_round(ag_t, 15.0)
        assert wait_until(lambda: st.stats.planning_passes >= 1 and set(st.fleet) == set(AGENTS), 15.0)
        _send_episode(ag_t, 0, steps=2000, parts=4)
        assert wait_until(lambda: st.trainer.busy_since is not None, 30.0), "the episode never started training"
        planned_at_start = st.stats.planning_passes
        sent_s, planned_while_training = 30.0, []
        deadline = time.monotonic() + 60.0
        # A report round every 0.3 s while the update runs: each must be planned during it.
        while st.trainer.busy_since is not None and time.monotonic() < deadline:
            _send_round(ag_t, sent_s)
            sent_s += 15.0
            time.sleep(0.3)
            if st.trainer.busy_since is not None:
                planned_while_training.append(st.stats.planning_passes)
        assert planned_while_training and planned_while_training[-1] >= planned_at_start + 3, planned_while_training
        assert wait_until(lambda: 0 in st.stats.episodes_trained, 60.0)
        assert st.stats.episodes_trained == [0] and st.stats.updates_failed == 0
        (update,) = st.stats.updates
        assert update["version"] == 2 and update["data/transitions"] > 0
        assert wait_until(lambda: len(announcements) > 0, 10.0)
        ann = codec.decode_ingress(announcements.drain()[-1][1], PolicyAnnouncement)
        assert ann.manifest.version == 2 and st.bank.served(G, A).manifest.version == 2
    finally:
        stop.set()
        loop.join(20.0)
    assert not loop.is_alive() and not st.trainer.alive


@pytest.mark.timeout(120)
def test_a_late_part_of_an_episode_in_training_is_not_trained_twice(zenoh_pair, seeded_bank: Path) -> None:
    st_t, ag_t = zenoh_pair
    st = _station(seeded_bank, st_t)
    _send_round(ag_t, 15.0)
    assert wait_until(lambda: st.stats.planning_passes >= 1, 15.0, poll=st.step)
    _send_episode(ag_t, 0)
    assert wait_until(lambda: 0 in st.trainer.in_flight, 30.0, poll=st.step)
    late = _batch(AGENTS[0], 0, 50, seed=99, part=1)
    ag_t.put(keys.agent_trajectory(AGENTS[0], 0, 1), codec.encode(late), keys.QOS_TRAJECTORY)
    assert wait_until(lambda: st.drops.snapshot().get("trajectory/stale", 0) == 1, 15.0, poll=st.step)
    assert 0 not in st._episodes
    assert wait_until(lambda: 0 in st.stats.episodes_trained, 60.0, poll=st.step)
    assert st.stats.episodes_trained == [0] and len(st.stats.updates) == 1
    assert st.close(20.0)


@pytest.mark.timeout(120)
def test_a_failing_update_is_counted_and_the_episode_is_done_with(zenoh_pair, seeded_bank: Path) -> None:
    st_t, ag_t = zenoh_pair
    st = _station(seeded_bank, st_t)
    # A real failure: v1's training state is unreadable (its ONNX is intact, so v1 is still
    # served), so the update cannot restore the networks and raises StateUnreadable.
    (seeded_bank / G.key / A.key / "v00001" / "state.pt").write_bytes(b"not a torch file")
    _send_round(ag_t, 15.0)
    assert wait_until(lambda: st.stats.planning_passes >= 1, 15.0, poll=st.step)
    _send_episode(ag_t, 0, steps=100)
    assert wait_until(lambda: 0 in st.stats.episodes_trained, 60.0, poll=st.step)
    assert st.stats.updates_failed == 1 and st.stats.updates == []
    assert st.drops.snapshot().get("episode/failed") == 1
    assert st.bank.served(G, A).manifest.version == 1
    # the loop goes on: the next round is planned
    n = st.stats.planning_passes
    _send_round(ag_t, 30.0)
    assert wait_until(lambda: st.stats.planning_passes > n and st.fleet[AGENTS[-1]].sent_s == 30.0, 15.0, poll=st.step)
    assert st.close(20.0)


@pytest.mark.timeout(120)
def test_stopping_the_station_joins_the_worker_mid_update(zenoh_pair, seeded_bank: Path) -> None:
    st_t, ag_t = zenoh_pair
    st = _station(seeded_bank, st_t, update_max_transitions=32_000)
    st.learner.budget = UpdateBudget(32_000, 600.0)  # an update that would run for minutes
    stop = threading.Event()
    loop = threading.Thread(target=st.run, args=(stop,), name="station-under-test", daemon=True)
    loop.start()
    try:
        _send_round(ag_t, 15.0)
        assert wait_until(lambda: st.stats.planning_passes >= 1, 15.0)
        _send_episode(ag_t, 0)
        assert wait_until(lambda: st.trainer.busy_since is not None, 30.0)
        time.sleep(0.5)
    finally:
        t0 = time.monotonic()
        stop.set()
        loop.join(30.0)
    assert not loop.is_alive() and not st.trainer.alive
    assert time.monotonic() - t0 < 15.0  # the update ended at its next minibatch, not after its 600 s


@pytest.mark.timeout(180)
def test_the_training_process_pipe_keeps_no_episode_after_sending_it(seeded_bank: Path) -> None:
    """multiprocessing.Queue's feeder thread references the last item it pickled until the next
    one; the worker follows each episode with a small item, so the station does not hold an
    episode's pickle (tens of MiB at 3000 agents) until the next episode."""
    import tracemalloc

    from ground_station.phase2.worker import TrainingJob
    from ground_station.phase2.worker_process import ProcessTrainingWorker

    worker = ProcessTrainingWorker(StationConfig(bank_dir=str(seeded_bank), train_process=True, update_max_seconds=1.0))
    batches = [_batch(aid, 0, 2000, seed=i) for i, aid in enumerate(AGENTS)]
    job = TrainingJob(episode=0, groups=[(G, A, batches)], now_s=300.0)
    pickled_mib = sum(len(msgspec.msgpack.encode(b)) for b in batches) / 2**20
    tracemalloc.start()
    try:
        assert worker.submit(job)
        outcomes: list = []
        assert wait_until(lambda: bool(outcomes.extend(worker.collect()) or outcomes), timeout_s=120)
        held = sum(s.size for s in tracemalloc.take_snapshot().statistics("filename")
                   if "multiprocessing" in s.traceback[0].filename)
    finally:
        tracemalloc.stop()
        worker.stop()
    assert outcomes[0].episode == 0 and outcomes[0].error is None
    assert pickled_mib > 2  # the episode is big enough to see
    assert held < 0.25 * pickled_mib * 2**20, f"{held / 2**20:.1f} MiB still held by multiprocessing (the episode: {pickled_mib:.1f} MiB)"
