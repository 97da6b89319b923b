"""Shared fixtures: real Zenoh sessions on 127.0.0.1 (free port, multicast scouting off)."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator

import pytest

from shared.transport import ZenohTransport, loopback_pair_configs


def pytest_configure(config: pytest.Config) -> None:
    """Stations built by tests (and their subprocesses) keep their seed cache in a temporary
    directory, never in the user's ~/.cache (ground_station.phase2.seed_cache)."""
    import os
    import tempfile

    os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="firefleet-test-cache-")


@pytest.fixture
def zenoh_pair() -> Iterator[tuple[ZenohTransport, ZenohTransport]]:
    """(listening side, connecting side), both open; closed after the test."""
    a_cfg, b_cfg = loopback_pair_configs()
    with ZenohTransport(a_cfg) as a, ZenohTransport(b_cfg) as b:
        yield a, b


@pytest.fixture
def station_and_agent(zenoh_pair, seeded_bank, trust):
    """A `Station` (seeded bank, 0.5 s round timeout, manual clock) on its own thread, and the
    `AgentLink` of two simulated agents (SMALL, LARGE) on the other end of a loopback Zenoh pair:
    yields (station, link, station transport, agent transport). Imports are local: the edge-only
    suite loads this file without the ground station's extras."""
    import threading

    import numpy as np

    from edge_agent.link import AgentLink
    from edge_agent.policy.store import PolicyStore
    from edge_agent.runtime import AgentRuntime
    from edge_agent.sensors import NullEnvironmentSensor, NullFireSensor
    from edge_agent.vehicle.simulated import SimulatedVehicleArray
    from ground_station.config import StationConfig
    from ground_station.station import Station
    from shared.clock import ManualClock
    from shared.groups import Group

    st_t, ag_t = zenoh_pair
    station = Station(StationConfig(bank_dir=str(seeded_bank), round_timeout_s=0.5), st_t, ManualClock())
    stop = threading.Event()
    th = threading.Thread(target=station.run, args=(stop,), daemon=True)
    th.start()
    ids = ["ag-00001", "ag-00002"]
    groups = [Group.SMALL, Group.LARGE]
    vehicles = SimulatedVehicleArray.from_groups(groups, np.array([[100.0, 100.0], [200.0, 100.0]]))
    store = PolicyStore(trust=trust)
    rt = AgentRuntime(ids, groups, vehicles, NullFireSensor(), NullEnvironmentSensor(), store, np.random.default_rng(0))
    link = AgentLink(ag_t, rt, store, id_prefix="ag-")
    yield station, link, st_t, ag_t
    stop.set()
    th.join(timeout=10)

def _has_marl_extra() -> bool:
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in ("benchmarl", "torchrl", "mpe2"))


needs_marl = pytest.mark.skipif(not _has_marl_extra(), reason="the `marl` extra (benchmarl, torchrl, mpe2) is not installed: "
                                "pip install torch==2.13.0 -e '.[marl]'")
"""Tests of the MARL baselines (BenchMARL) skip, saying so, where the `marl` extra is missing."""


def wait_until(cond: Callable[[], bool], timeout_s: float = 10.0, poll: Callable[[], None] | None = None) -> bool:
    """Poll `cond` until true or the wall-clock timeout passes (tests only)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if poll is not None:
            poll()
        if cond():
            return True
        time.sleep(0.01)
    return False


@pytest.fixture(scope="session")
def _station_key_dir(tmp_path_factory: pytest.TempPathFactory):
    """The station key pair every test station signs with (no torch: edge tests craft signed
    messages with it too)."""
    from shared.signing import load_or_create_signer

    key_dir = tmp_path_factory.mktemp("station-keys") / "keys"
    load_or_create_signer(key_dir)
    return key_dir


@pytest.fixture(scope="session")
def _seeded_bank_template(tmp_path_factory: pytest.TempPathFactory, _station_key_dir):
    """A policy bank seeded once per test session, with a briefly trained seed actor (the real
    seed's behaviour cloning takes tens of seconds; tests of the plumbing do not need it)."""
    import shutil

    from ground_station.phase2.bank import PolicyBank
    from ground_station.phase2.seed import seed_actor

    root = tmp_path_factory.mktemp("bank-template") / "bank"
    PolicyBank(root).ensure_seeded(lambda: seed_actor(seed=0, steps=50), created_s=0.0)
    shutil.copytree(_station_key_dir, root / "keys")  # every copy signs with the same station key
    return root


@pytest.fixture(scope="session")
def station_signer(_station_key_dir):
    """The signing key of every station on a `seeded_bank` copy (for tests that craft messages)."""
    from shared.signing import StationSigner

    return StationSigner.from_file(_station_key_dir / "station.key")


@pytest.fixture(scope="session")
def trust(station_signer):
    """What an agent configured with that station's public key trusts."""
    from shared.signing import StationTrust

    return StationTrust([station_signer.public_key])


@pytest.fixture
def seeded_bank(_seeded_bank_template, tmp_path):
    """A fresh copy of a seeded bank directory for one test (what `Station` would seed itself)."""
    import shutil

    dst = tmp_path / "bank"
    shutil.copytree(_seeded_bank_template, dst)
    return dst


@contextlib.contextmanager
def swarm_test_station(bank, signer, transport: ZenohTransport) -> Iterator:
    """A real `Station` on its own thread, configured for the small swarm-host tests (a 64-cell
    map of 30 m, short round and status periods, every transition trained); stopped and joined
    on exit."""
    import threading

    from ground_station.config import StationConfig
    from ground_station.station import Station
    from shared.clock import WallClock

    station = Station(StationConfig(bank_dir=str(bank), map_size_m=64 * 30.0, map_cell_m=30.0, round_timeout_s=2.0,
                                    status_period_s=0.2, min_transitions=1, plan_period_s=0.1),
                      transport, WallClock(), signer=signer)
    stop = threading.Event()
    loop = threading.Thread(target=station.run, args=(stop,), daemon=True)
    loop.start()
    try:
        yield station
    finally:
        stop.set()
        loop.join(timeout=20)
