"""AgentConfig: unknown keys and bad values are errors naming the key, the deploy example
decodes, CLI flags override keys, and the embedded defaults run an agent out of the box."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from edge_agent.agent import EdgeAgent
from edge_agent.cli import build_parser, overrides_from_args, transport_config
from edge_agent.config import AgentConfig, decode_agent_config, load_agent_config
from edge_agent.failsafe import FailsafeAction
from edge_agent.policy.store import PolicyStore
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from shared.clock import ManualClock
from shared.errors import ConfigError
from shared.groups import Group
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "deploy" / "rpi" / "agent.example.toml"


def write(tmp_path: Path, text: str, name: str = "agent.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("text,key", [
    ("[vehicle]\nulr = 'udpin://0.0.0.0:14550'\n", "vehicle.ulr"),
    ("colour = 'red'\n", "colour"),
    ("[geofence]\npolygon = [[0, 0], [1, 0], [1, 1]]\n", "geofence.polygon"),
    ("[failsafes]\nlink_rtl_after_s = 5\n", "failsafes"),
])
def test_unknown_key_is_an_error_naming_it(tmp_path: Path, text: str, key: str) -> None:
    with pytest.raises(ConfigError) as e:
        load_agent_config(write(tmp_path, text))
    assert str(e.value) == f"agent.toml: unknown key `{key}`"


@pytest.mark.parametrize("text,needle", [
    ("[vehicle]\ntakeoff_alt_m = 'high'\n", "`vehicle.takeoff_alt_m`: Expected `float`"),
    ("[vehicle]\nbackend = 'px4'\n", "`vehicle.backend`: Invalid enum value 'px4'"),
    ("[agent]\nid = 'Drone 1'\n", "invalid agent id 'Drone 1'"),
    ("[agent]\ngroup = 'huge'\n", "unknown capability group 'huge'"),
    ("[home]\neast_m = 9000.0\n", "`home` (9000.0, 0.0) is outside the geofence polygon"),
    ("[vehicle]\ntakeoff_alt_m = 150.0\n", "`vehicle.takeoff_alt_m` 150.0 is outside the geofence altitudes"),
    ("[geofence]\npolygon_en_m = [[0, 0], [1, 1]]\n", "at least 3 (east, north) vertices"),
    ("[failsafe]\nlink_hold_after_s = 30.0\nlink_rtl_after_s = 10.0\n", "link_rtl_after_s must be >= link_hold_after_s"),
    ("[agent\n", "not valid TOML"),
])
def test_bad_values_are_errors_naming_the_key(tmp_path: Path, text: str, needle: str) -> None:
    with pytest.raises(ConfigError, match="^agent.toml: ") as e:
        load_agent_config(write(tmp_path, text))
    assert needle in str(e.value)


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read agent config"):
        load_agent_config(tmp_path / "nope.toml")


def test_deploy_example_decodes_and_sets_every_key(tmp_path: Path) -> None:
    serial = write(tmp_path, "100000004a3b2c1d\x00", "serial-number")
    cfg = load_agent_config(EXAMPLE, serial_sources=[serial])
    assert cfg.agent.id == "rpi-100000004a3b2c1d"  # id = "auto"
    assert cfg.vehicle.backend == "mavsdk" and cfg.vehicle.url == "serial:///dev/serial0:921600"
    assert cfg.example
    assert cfg.agent.policy_cache_dir == "/var/lib/firefleet/policies"
    assert cfg.zenoh.connect == ["tcp/192.168.10.1:7447"] and cfg.zenoh.lease_ms == 4000
    assert len(cfg.geofence.polygon_en_m) == 4
    # Fully commented: every key the schema has appears in the example (set or commented out).
    text = EXAMPLE.read_text()
    assert "\nexample = true\n" in text
    for section in AgentConfig.__struct_fields__:
        if section == "example":
            continue
        assert f"[{section}]" in text, section
        for key in getattr(cfg, section).__struct_fields__:
            assert f"\n{key} = " in text or f"\n# {key} = " in text, f"{section}.{key} is not in the example"


def test_defaults_and_cli_overrides() -> None:
    d = load_agent_config()
    assert d == decode_agent_config({}) and d.vehicle.backend == "simulated" and d.group == Group.MEDIUM
    args = build_parser().parse_args(["--id", "d7", "--group", "small", "--vehicle", "mavsdk", "--vehicle-url", "udpin://0.0.0.0:14551",
                                      "--connect", "tcp/10.0.0.1:7447", "--home", "100", "-50", "--episode-s", "60"])
    cfg = load_agent_config(EXAMPLE, overrides_from_args(args))
    assert (cfg.agent.id, cfg.group, cfg.vehicle.backend, cfg.vehicle.url) == ("d7", Group.SMALL, "mavsdk", "udpin://0.0.0.0:14551")
    assert cfg.home_en_m == (100.0, -50.0) and cfg.agent.episode_s == 60.0
    assert cfg.agent.policy_cache_dir == "/var/lib/firefleet/policies"  # not given: the file's value stands
    t = transport_config(cfg)
    assert t.connect == ["tcp/10.0.0.1:7447"] and t.lease_ms == 4000 and t.config_file is None


def test_cli_reports_a_bad_config_and_exits_2(tmp_path: Path) -> None:
    p = write(tmp_path, "[vehicle]\nulr = 'x'\n")
    r = subprocess.run([sys.executable, "-m", "firefleet.cli", "agent", "--config", str(p)], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)
    assert r.returncode == 2
    assert "agent.toml: unknown key `vehicle.ulr`" in r.stderr


class SteppingClock(ManualClock):
    """Simulated time that moves when the agent sleeps: the loop runs as fast as the CPU."""

    def sleep(self, seconds: float) -> None:
        self.advance(seconds)


@pytest.mark.timeout(60)
def test_embedded_defaults_run_an_agent(tmp_path: Path) -> None:
    """Defaults only (plus a free port): the agent reports, and without a station it holds,
    then returns home after link_rtl_after_s, on its own clock."""
    cfg = load_agent_config(None, {"zenoh": {"connect": [], "listen": [f"tcp/127.0.0.1:{free_tcp_port()}"]}})
    clock = SteppingClock()
    with ZenohTransport(transport_config(cfg)) as t:
        agent = EdgeAgent(cfg, t, clock, PolicyStore())
        assert isinstance(agent.vehicles, SimulatedVehicleArray)
        agent.vehicles.pos_en[0] = (200.0, 0.0)  # somewhere to come home from
        events: list[tuple[float, str]] = []
        send = agent.link.send_status
        agent.link.send_status = lambda e: (events.append((clock.now(), e)), send(e))[1]  # type: ignore[method-assign]
        reports = []
        send_reports = agent.link.send_reports
        agent.link.send_reports = lambda now: reports.append(send_reports(now))  # type: ignore[method-assign]
        agent.run(threading.Event(), duration_s=80.0)
        assert [e for _, e in events] == ["start", "failsafe link_hold", "failsafe link_rtl"]
        assert events[1][0] < 1.0 and 60.0 <= events[2][0] <= 65.0
        assert agent.failsafe_action == FailsafeAction.RTL
        assert agent.runtime.steps >= 16 and sum(reports) >= 5
        assert agent.vehicles.pos_en[0, 0] < 200.0  # flying home
        assert np.allclose(agent.vehicles.alt, cfg.vehicle.takeoff_alt_m)


def test_transport_config_roundtrip() -> None:
    cfg = decode_agent_config({"zenoh": {"mode": "client", "config_file": "/etc/z.json5", "listen": ["tcp/0.0.0.0:7448"]}})
    assert transport_config(cfg) == TransportConfig(mode="client", listen=["tcp/0.0.0.0:7448"], connect=["tcp/127.0.0.1:7447"],
                                                    config_file="/etc/z.json5")
