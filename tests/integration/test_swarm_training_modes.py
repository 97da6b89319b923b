"""`SwarmConfig.training`: "wait" stops simulated time for each training, "overlap" flies on and
swaps versions mid-episode (sim/swarm.py, issue 10: the training wait was half the 3000-agent wall).

A real `Station` on its own thread and a `SwarmHost` over a loopback Zenoh pair. Each report round
of the host is slowed by a fixed wall-clock sleep, so an episode lasts long enough in wall time for
the station to train the previous one while it is flown: in "overlap" the swap then falls inside
the episode, in "wait" it never can.
"""

from __future__ import annotations

import time
from collections import defaultdict

import numpy as np
import pytest

from shared.messages import TrajectoryBatch
from shared.transport import ZenohTransport, loopback_pair_configs
from sim.scenario import ScenarioConfig, build_scenario
from sim.swarm import SwarmConfig, SwarmHost
from tests.conftest import swarm_test_station

ROUND_SLEEP_S = 0.4
ITERATIONS = 3


def _run(mode: str, bank, signer) -> tuple[SwarmHost, object, dict[int, list[TrajectoryBatch]], object]:
    st_c, sw_c = loopback_pair_configs()
    with ZenohTransport(st_c) as st_t, ZenohTransport(sw_c) as sw_t, swarm_test_station(bank, signer, st_t) as station:
        sc = build_scenario(ScenarioConfig(seed=3, grid_cells=64, cell_m=30.0, fire_units=0.3, hotspots=3))
        host = SwarmHost(sc, SwarmConfig(agents=12, iterations=ITERATIONS, episode_s=90.0, round_timeout_s=5.0,
                                         training_timeout_s=60.0, station_timeout_s=30.0, seed=3, training=mode,
                                         station_public_key=signer.public_hex), sw_t)
        uploads: dict[int, list[TrajectoryBatch]] = {}
        end_episode, report_round = host.runtime.end_episode, host._report_round

        def recorded(episode, now_s):
            uploads[episode] = end_episode(episode, now_s)
            return uploads[episode]

        def slowed(now_s, result):
            report_round(now_s, result)
            time.sleep(ROUND_SLEEP_S)

        host.runtime.end_episode = recorded  # type: ignore[method-assign]
        host._report_round = slowed  # type: ignore[method-assign]
        result = host.run()
    return host, result, uploads, station


def _versions_per_line(batches: list[TrajectoryBatch]) -> dict[tuple[str, str, str], set[int]]:
    """(agent, group, activity) -> the policy versions its segments of one episode were flown with."""
    out: dict[tuple[str, str, str], set[int]] = defaultdict(set)
    for b in batches:
        if b.actions.shape[0] > 0:
            out[(b.agent_id, b.group.key, b.activity_type.key)].add(int(b.policy_version))
    return out


@pytest.mark.timeout(240)
@pytest.mark.parametrize("mode", ["wait", "overlap"])
def test_every_episode_is_trained_and_only_overlap_swaps_versions_mid_episode(mode, seeded_bank, station_signer) -> None:
    host, result, uploads, station = _run(mode, seeded_bank, station_signer)
    assert result.late_trainings == 0 and result.late_policies == 0 and result.late_rounds == 0
    assert sorted(uploads) == host.episodes and len(host.episodes) == ITERATIONS
    # every uploaded episode's training was seen through, in order, the last one before the run ended
    assert host.trained == host.episodes
    assert set(host.episodes) <= set(station.stats.episodes_trained)
    # the run ends holding the versions trained on its last episode (always waited for)
    last = {u["policy"]: int(u["version"]) for u in station.stats.updates if u["episode"] == host.episodes[-1]}
    assert last and all(host.store.versions().get(k, 0) >= v for k, v in last.items()), (host.store.versions(), last)
    spans = {e: [v for v in _versions_per_line(uploads[e]).values() if len(v) > 1] for e in host.episodes}
    if mode == "wait":
        # time stopped for every training: an episode is flown on one version per line
        assert not any(spans.values()), spans
    else:
        # a later episode was flown partly on the version before the training and partly on the new one
        mixed = [v for e in host.episodes[1:] for v in spans[e]]
        assert mixed, {e: _versions_per_line(uploads[e]) for e in host.episodes}
        trained_versions = {int(u["version"]) for u in station.stats.updates}
        assert any(max(v) in trained_versions for v in mixed), (mixed, trained_versions)
        # the station learned from the mixed episodes too (each segment with its own version)
        assert host.episodes[1] in station.stats.episodes_trained
    assert np.isfinite(result.water_used_l) and result.water_used_l > 0


TRAIN_SLEEP_S = 2.0


@pytest.mark.timeout(240)
def test_overlap_waits_for_the_oldest_training_beyond_its_depth(seeded_bank, station_signer) -> None:
    """A station that trains slower than the fleet flies: with `overlap_depth` 1 the host never has
    more than one uploaded episode untrained when it flies on, so the station's queue stays short
    (without the bound it would hold every episode flown meanwhile)."""
    st_c, sw_c = loopback_pair_configs()
    with (ZenohTransport(st_c) as st_t, ZenohTransport(sw_c) as sw_t,
          swarm_test_station(seeded_bank, station_signer, st_t) as station):
        train = station.trainer._train  # looked up per job: patched before the first episode

        def slow_train(job):
            time.sleep(TRAIN_SLEEP_S)  # each episode trains longer than the host flies one
            return train(job)

        station.trainer._train = slow_train  # type: ignore[method-assign]
        sc = build_scenario(ScenarioConfig(seed=3, grid_cells=64, cell_m=30.0, fire_units=0.3, hotspots=3))
        host = SwarmHost(sc, SwarmConfig(agents=12, iterations=5, episode_s=30.0, round_timeout_s=5.0,
                                         training_timeout_s=60.0, station_timeout_s=30.0, seed=3,
                                         training="overlap", overlap_depth=1,
                                         station_public_key=station_signer.public_hex), sw_t)
        untrained: list[int] = []
        queued: list[int] = []
        train_round = host._train_round

        def watched(now_s, result, last=True):
            train_round(now_s, result, last)
            untrained.append(len(host._uploaded))
            queued.append(len(station.trainer.in_flight))

        host._train_round = watched  # type: ignore[method-assign]
        result = host.run()
    assert result.late_trainings == 0 and result.late_policies == 0
    assert host.trained == host.episodes and len(host.episodes) == 5
    # flying on after each upload (the last one waited for in full), never more than one behind
    assert untrained[:-1] and max(untrained[:-1]) == 1 and untrained[-1] == 0, untrained
    assert max(queued) <= 2, queued
