"""`SwarmConfig.assignments`: which decision first flies a round's plan (sim/swarm.py).

"at_report" waits for round t's assignments before the decision at t; "next_decision" flies the
decision at t on the plan of the round before (as the edge agent does: it reports and decides in
the same tick) and waits for round t's only before the decision at t + decision period. A real
`Station` on its own thread and a `SwarmHost` over a loopback Zenoh pair; every decision records
which rounds its agents' assignments came from.
"""

from __future__ import annotations


import numpy as np
import pytest

from shared.transport import ZenohTransport, loopback_pair_configs
from sim.scenario import ScenarioConfig, build_scenario
from sim.swarm import SwarmConfig, SwarmHost
from tests.conftest import swarm_test_station

EPISODE_S = 60.0


def _decisions(mode: str, bank, signer) -> tuple[list[tuple[float, float, float]], object]:
    """(decision time, oldest and newest round any agent's assignment is from) per decision."""
    st_c, sw_c = loopback_pair_configs()
    with ZenohTransport(st_c) as st_t, ZenohTransport(sw_c) as sw_t, swarm_test_station(bank, signer, st_t):
        sc = build_scenario(ScenarioConfig(seed=3, grid_cells=64, cell_m=30.0, fire_units=0.3, hotspots=3))
        host = SwarmHost(sc, SwarmConfig(agents=12, iterations=1, episode_s=EPISODE_S, round_timeout_s=5.0,
                                         training_timeout_s=60.0, station_timeout_s=30.0, seed=3,
                                         assignments=mode, station_public_key=signer.public_hex), sw_t)
        seen: list[tuple[float, float, float]] = []
        decide = host.runtime.decide

        def recorded(now_s):
            rounds = host.runtime.last_round_s
            seen.append((now_s, float(rounds.min()), float(rounds.max())))
            return decide(now_s)

        host.runtime.decide = recorded  # type: ignore[method-assign]
        result = host.run()
    return seen, result


@pytest.mark.timeout(180)
@pytest.mark.parametrize("mode", ["at_report", "next_decision"])
def test_a_rounds_plan_is_first_flown_at_the_report_or_at_the_next_decision(mode, seeded_bank, station_signer) -> None:
    seen, result = _decisions(mode, seeded_bank, station_signer)
    assert result.late_rounds == 0 and result.assignments_received > 0
    cfg = SwarmConfig()
    report, period = cfg.report_period_s, cfg.decision_period_s
    times = [t for t, _, _ in seen]
    assert times == list(np.arange(0.0, EPISODE_S, period)), times
    for t, oldest, newest in seen:
        last_report = report * np.floor(t / report + 1e-9)
        if mode == "at_report":
            # every agent flies the plan of the round reported at or just before this decision
            assert oldest == newest == last_report, (t, oldest, newest)
        elif t == last_report:
            # the decision at a report instant still flies the round before (none before the first)
            assert newest < t, (t, oldest, newest)
            assert t == 0.0 or oldest == newest == t - report, (t, oldest, newest)
        else:
            assert oldest == newest == last_report, (t, oldest, newest)
