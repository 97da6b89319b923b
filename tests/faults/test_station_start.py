"""Issue 12 item 6: `firefleet ground` on a fresh bank serves at once and seeds in the
background; SIGTERM while it seeds ends it cleanly and leaves a bank that loads.

Real components: the station as a subprocess (`python -m firefleet ground`), a real agent
link and verified policy store on tcp/127.0.0.1. Every wait is bounded; the process is
killed at the end whatever happens.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from edge_agent.link import AgentLink
from edge_agent.policy.store import PolicyStore
from edge_agent.runtime import AgentRuntime
from edge_agent.sensors import NullEnvironmentSensor, NullFireSensor
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from ground_station.phase2.bank import PolicyBank
from ground_station.phase2.seed import seed_actor
from shared.activities import ActivityType
from shared.clock import ManualClock
from shared.groups import Group
from shared.signing import StationTrust, load_public_key
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port
from tests.conftest import wait_until

ROOT = Path(__file__).resolve().parents[2]
LINES = {f"{g.key}/{a.key}" for g in Group for a in ActivityType}


class _Ground:
    def __init__(self, tmp: Path, name: str, seed_steps: int) -> None:
        self.tmp, self.port = tmp, free_tcp_port()
        self.bank, self.log_path = tmp / f"bank-{name}", tmp / f"station-{name}.log"
        cfg = tmp / f"station-{name}.toml"
        cfg.write_text(f"status_period_s = 0.2\nseed_steps = {seed_steps}\nseed_cache_dir = \"{tmp / 'seed-cache'}\"\n")
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
               "OMP_NUM_THREADS": "1"}
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "firefleet", "ground", "--listen", f"tcp/127.0.0.1:{self.port}",
                 "--bank", str(self.bank), "--config", str(cfg)],
                stdout=log, stderr=subprocess.STDOUT, env=env, cwd=tmp)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


@pytest.fixture
def grounds() -> Iterator[list[_Ground]]:
    started: list[_Ground] = []
    yield started
    for g in started:
        g.kill()


def _agent(port: int, pub_file: Path) -> tuple[AgentLink, PolicyStore, ZenohTransport]:
    t = ZenohTransport(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"])).open()
    store = PolicyStore(trust=StationTrust([load_public_key(str(pub_file))]))
    groups = [Group.SMALL]
    rt = AgentRuntime(["ag-1"], groups, SimulatedVehicleArray.from_groups(groups, np.zeros((1, 2))),
                      NullFireSensor(), NullEnvironmentSensor(), store, np.random.default_rng(0))
    return AgentLink(t, rt, store, clock=ManualClock()), store, t


@pytest.mark.timeout(240)
def test_station_serves_while_seeding_and_sigterm_stops_it_cleanly(tmp_path: Path, grounds: list[_Ground]) -> None:
    # So many steps that seeding is certainly still running when the signal comes.
    g = _Ground(tmp_path, "long", seed_steps=5_000_000)
    grounds.append(g)
    assert wait_until(lambda: (g.bank / "keys" / "station.pub").is_file() or g.proc.poll() is not None, 120)
    link, store, t = _agent(g.port, g.bank / "keys" / "station.pub")
    with t:
        # Present and reporting status before any policy exists: the agent does not fail safe.
        assert wait_until(lambda: link.station_present and link.latest_station is not None, 60, poll=link.poll), g.log()
        assert link.latest_station.policy_versions == {} and store.versions() == {}
        assert "seeding them in the background" in g.log()
        g.proc.send_signal(signal.SIGTERM)
        assert g.proc.wait(timeout=60) == 0, g.log()
    log = g.log()
    assert "seeding stopped" in log and "Traceback" not in log
    bank = PolicyBank(g.bank)
    assert bank.versions() == {} and bank.recover().incomplete == []
    cache = tmp_path / "seed-cache"
    assert not cache.exists() or not any(cache.iterdir())  # nothing half-trained was cached
    # The bank is usable: seeding it later works as on any fresh bank.
    assert set(bank.ensure_seeded(lambda: seed_actor(seed=0, steps=5), created_s=0.0)) == LINES


@pytest.mark.timeout(240)
def test_seed_policies_are_announced_signed_and_a_second_bank_comes_from_the_cache(
        tmp_path: Path, grounds: list[_Ground]) -> None:
    first = _Ground(tmp_path, "first", seed_steps=30)
    grounds.append(first)
    assert wait_until(lambda: (first.bank / "keys" / "station.pub").is_file() or first.proc.poll() is not None, 120)
    link, store, t = _agent(first.port, first.bank / "keys" / "station.pub")
    with t:
        assert wait_until(lambda: link.station_present, 60, poll=link.poll), first.log()
        # The agent installs every seed policy from the announcements: signature and sha256 checked.
        assert wait_until(lambda: set(store.versions()) == LINES, 120, poll=link.poll), first.log()
        assert store.versions() == {k: 1 for k in LINES} and store.rejected == 0
        assert link.latest_station is not None
    first.proc.send_signal(signal.SIGTERM)
    assert first.proc.wait(timeout=60) == 0
    assert "seed actor cached in" in first.log()

    second = _Ground(tmp_path, "second", seed_steps=30)
    grounds.append(second)
    assert wait_until(lambda: "policy bank seeded" in second.log() or second.proc.poll() is not None, 120), second.log()
    second.proc.send_signal(signal.SIGTERM)
    assert second.proc.wait(timeout=60) == 0
    assert "seed actor from the cache" in second.log()
    a, b = PolicyBank(first.bank), PolicyBank(second.bank)
    assert {a.latest(g_, x).onnx for g_ in Group for x in ActivityType} == \
        {b.latest(g_, x).onnx for g_ in Group for x in ActivityType}
