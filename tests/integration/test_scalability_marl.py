"""The scalability experiment's MARL fleets (Figure 8): the fire world on the tiles scenario
(`firefleet.marl.scenario_env`), the ladder's measured stops, and a CI-sized MAPPO run."""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from firefleet.experiments import scalability
from firefleet.experiments.cli import main
from tests.conftest import needs_marl
from firefleet.experiments.scalability import (FleetStops, Prepared, ScaleFleet, ScaleResult, hotspot_tiles)
from shared.critic_state import STATE_DIM
from sim.scenario import HELD_OUT_SEED_BASE

pytestmark = pytest.mark.timeout(600)


TILES = "firefleet.experiments.scalability:hotspot_tiles"


def test_the_scenario_env_flies_the_tiles_with_sim_envs_interface() -> None:
    from pettingzoo.test import parallel_api_test

    from firefleet.marl.envs import FACTORIES, make
    from firefleet.marl.scenario_env import scenario_env
    from sim.env import parallel_env

    kw = {"scenario": TILES, "scenario_kwargs": {"n_agents": 4, "fu_per_agent": 0.01}, "agents": 4, "max_cycles": 6}
    env = scenario_env(**kw)
    obs, infos = env.reset(seed=3)
    # the episode's fire is the tiles scenario of that seed, cell for cell
    assert np.array_equal(env.world.fire.burning(), hotspot_tiles(4, 3, 0.01).fire.burning())
    assert env.world.fire.burning().shape[0] == hotspot_tiles(4, 3, 0.01).config.grid_cells
    ref = parallel_env(agents=4, grid_cells=40, max_cycles=6)
    assert env.possible_agents == ref.possible_agents
    assert env.observation_space(env.possible_agents[0]) == ref.observation_space(ref.possible_agents[0])
    assert env.state().shape == (4 * STATE_DIM,)
    first = env.fire_seed
    env.reset()  # a fresh training fire, never a held-out one
    assert env.fire_seed != first and 0 <= env.fire_seed < HELD_OUT_SEED_BASE
    parallel_api_test(scenario_env(**kw), num_cycles=6)
    # BenchMARL's factory: the same env with each agent's critic row beside its observation
    wrapped = make(FACTORIES["firefleet_scenario"], **kw)
    o, _ = wrapped.reset(seed=3)
    a0 = wrapped.possible_agents[0]
    assert np.array_equal(o[a0]["obs"], obs[a0]) and o[a0]["critic"].shape == (STATE_DIM,)


def _fake_fleet(stop_at: int, calls: list[int]) -> ScaleFleet:
    def prepare(n: int) -> Prepared:
        calls.append(n)
        if n >= stop_at:
            raise FleetStops(f"refused at {n}")
        return Prepared(frames=7, return_before=0.0, return_after=1.0)

    def fight(sc, agents: int, steps: int, seed: int) -> ScaleResult:
        return ScaleResult(0.01 * agents, 0.0, 0.0, 10.0 * agents, 0.0, 0.02 * agents)

    return ScaleFleet(fight, prepare=prepare)


def test_a_fleet_that_cannot_prepare_a_size_stops_the_ladder_there(tmp_path: Path, monkeypatch) -> None:
    calls: list[int] = []
    monkeypatch.setitem(scalability.FLEETS, "mappo", lambda args, bank, ladder: _fake_fleet(10, calls))
    assert main(["scalability", "--fleets", "mappo", "--agents", "5", "10", "20", "--steps", "10", "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader(open(tmp_path / "scalability.csv")))
    assert calls == [5, 10]  # never asked for 20 once 10 failed
    assert [r["status"] for r in rows] == ["ran", "not run: refused at 10", "not run: mappo stopped at 10 agents (the row above)"]
    assert rows[0]["train_frames"] == "7" and float(rows[0]["fought_sampled_fu"]) == pytest.approx(0.1)
    md = (tmp_path / "scalability.md").read_text()
    assert "| mappo | 10 | — | not run: refused at 10 |" in md


def test_without_benchmarl_a_marl_fleet_is_a_one_line_error(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "benchmarl", None)  # import benchmarl -> ImportError
    assert main(["scalability", "--quick", "--fleets", "mappo", "--agents", "5", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "BenchMARL" in err and ".[marl]" in err and len(err.strip().splitlines()) == 1


@needs_marl
def test_the_qmix_mixer_size_is_counted_and_limits_the_ladder() -> None:
    from torchrl.modules import QMixer

    built = sum(p.numel() for p in QMixer((STATE_DIM * 7,), 32, 7, "cpu").parameters())
    assert scalability.qmix_mixer_params(7, STATE_DIM, 32) == built
    need = [scalability.QMIX_COPIES * 4 * scalability.qmix_mixer_params(n, STATE_DIM, 32) for n in (5, 25, 100)]
    fits, why = scalability.qmix_limit([5, 25, 100], 32, need[1] + 1)
    assert fits == 25 and "at 100 agents" in why and "GiB" in why
    assert scalability.qmix_limit([5, 25], 32, need[1] + 1) == (None, "")


@needs_marl
def test_quick_mappo_trains_flies_and_stops_on_its_measured_cost(tmp_path: Path) -> None:
    out = tmp_path / "s"
    # a budget no training meets: 5 and 6 agents train (a fit needs two sizes), 10 is predicted over it
    assert main(["scalability", "--quick", "--fleets", "mappo", "--agents", "5", "6", "10", "--steps", "60",
                 "--marl-budget-s", "0.001", "--out", str(out)]) == 0
    rows = list(csv.DictReader(open(out / "scalability.csv")))
    assert [(r["agents"], r["status"][:7]) for r in rows] == [("5", "ran"), ("6", "ran"), ("10", "not run")]
    r = rows[0]
    assert int(r["train_frames"]) == 24 and float(r["train_wall_s"]) > 0
    assert float(r["fought_fu"]) >= 0 and float(r["water_l"]) >= 0 and float(r["fought_sampled_fu"]) >= 0
    assert math.isfinite(float(r["return_before"])) and math.isfinite(float(r["return_after"]))
    assert float(r["burning_end_fu"]) + float(r["fought_fu"]) + float(r["burnt_out_fu"]) > 0  # the fires were there
    assert "measured s per training frame" in rows[2]["status"] and "at 5, " in rows[2]["status"] and "at 6 agents" in rows[2]["status"]
    assert (out / "marl" / "mappo_5").is_dir()
    md = (out / "scalability.md").read_text()
    assert "| mappo | 5 | 1 |" in md and "firefleet.marl.scenario_env" in md
    fits = {f["fleet"]: f for f in csv.DictReader(open(out / "scalability_fit.csv"))}
    assert set(fits) == {"mappo", "mappo (sampled actions)"} and math.isfinite(float(fits["mappo (sampled actions)"]["slope"]))
    assert "- `mappo (sampled actions)`: slope" in md


@needs_marl
def test_an_allocation_the_machine_refuses_stops_a_marl_fleet_with_its_message(tmp_path: Path, monkeypatch) -> None:
    import firefleet.marl.bench as bench

    def refused(*a, **k):  # what torch raises when the kernel refuses an allocation
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: can't allocate memory: "
                           "you tried to allocate 31680000000 bytes. Error code 12 (Cannot allocate memory)")

    monkeypatch.setattr(bench, "train_arm", refused)
    assert main(["scalability", "--quick", "--fleets", "qmix", "--agents", "5", "10", "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader(open(tmp_path / "scalability.csv")))
    assert rows[0]["status"].startswith("not run: out of memory training qmix at 5 agents, measured: can't allocate memory: "
                                        "you tried to allocate 31680000000 bytes")
    assert "replay buffer holds 60000 transitions" in rows[0]["status"]  # 5000 episodes of the quick 12 steps
    assert rows[1]["status"] == "not run: qmix stopped at 5 agents (the row above)"


def test_the_section_is_rebuilt_from_earlier_runs_rows_a_fleet_from_its_last_run(tmp_path: Path, monkeypatch) -> None:
    calls: list[int] = []
    monkeypatch.setitem(scalability.FLEETS, "mappo", lambda args, bank, ladder: _fake_fleet(10, calls))
    monkeypatch.setitem(scalability.FLEETS, "qmix", lambda args, bank, ladder: _fake_fleet(99, calls))
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["scalability", "--fleets", "mappo", "qmix", "--agents", "5", "10", "--steps", "10", "--out", str(a)]) == 0
    assert main(["scalability", "--fleets", "mappo", "--agents", "5", "--steps", "10", "--out", str(b)]) == 0
    calls.clear()
    out = tmp_path / "c"
    assert main(["scalability", "--rows", str(a / "scalability.csv"), str(b / "scalability.csv"), "--steps", "10",
                 "--out", str(out)]) == 0
    assert calls == []  # nothing flown
    rows = list(csv.DictReader(open(out / "scalability.csv")))
    # mappo from b (its last run: 5 agents only), qmix from a (5 and 10)
    assert [(r["fleet"], r["agents"], r["status"]) for r in rows] == [("qmix", "5", "ran"), ("qmix", "10", "ran"),
                                                                        ("mappo", "5", "ran")]
    md = (out / "scalability.md").read_text()
    assert f"- `qmix`: `{a / 'scalability.csv'}`: Wall time" in md and f"- `mappo`: `{b / 'scalability.csv'}`: Wall time" in md
    assert "--fleets mappo --agents 5 --steps 10" in md and "This section: Wall time" in md
    bad = tmp_path / "bad.csv"
    bad.write_text("fleet,agents\nmappo,five\n")
    assert main(["scalability", "--rows", str(bad), "--out", str(out)]) == 2
