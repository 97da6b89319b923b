"""Issue 12 item 1: a Pi installed from the example cannot fly. The example's marker, a
missing or shared id, no home and the example's fence each refuse a real vehicle, in one
line with exit 78 (not restarted by the unit); `id = "auto"` comes from the board serial."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from edge_agent.config import flight_refusals, load_agent_config
from edge_agent.hardware_id import auto_agent_id, hardware_serial
from shared.cliutil import EXIT_NOT_CONFIGURED
from shared.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "deploy" / "rpi" / "agent.example.toml"

CONFIGURED = """
[agent]
id = "ridge-3"
[vehicle]
backend = "mavsdk"
url = "serial:///dev/serial0:921600"
[home]
east_m = 120.0
north_m = -40.0
[geofence]
polygon_en_m = [[-500.0, -500.0], [900.0, -500.0], [900.0, 700.0], [-500.0, 700.0]]
"""


def test_serial_from_device_tree_then_cpuinfo(tmp_path: Path) -> None:
    dt, cpuinfo = tmp_path / "serial-number", tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nHardware\t: BCM2835\nRevision\t: c03111\nSerial\t\t: 10000000ABCDEF12\nModel\t: Raspberry Pi 4\n")
    assert hardware_serial([dt, cpuinfo]) == "10000000abcdef12"  # device tree missing: cpuinfo
    dt.write_bytes(b"6a1b2c3d4e5f6071\x00")
    assert auto_agent_id([dt, cpuinfo]) == "rpi-6a1b2c3d4e5f6071"


def test_no_usable_serial_is_a_config_error(tmp_path: Path) -> None:
    zeros = tmp_path / "serial-number"
    zeros.write_bytes(b"0000000000000000\x00")  # what VMs and some boards report: not unique
    (tmp_path / "cpuinfo").write_text("processor\t: 0\nmodel name\t: x86\n")
    with pytest.raises(ConfigError, match='`agent.id` = "auto": no hardware serial number'):
        auto_agent_id([zeros, tmp_path / "cpuinfo", tmp_path / "missing"])
    cfg = tmp_path / "agent.toml"
    cfg.write_text('[agent]\nid = "auto"\n')
    with pytest.raises(ConfigError, match="^agent.toml: `agent.id`"):
        load_agent_config(cfg, serial_sources=[zeros])


def test_the_example_as_installed_refuses_to_fly(tmp_path: Path) -> None:
    serial = tmp_path / "serial-number"
    serial.write_bytes(b"100000004a3b2c1d\x00")
    cfg = load_agent_config(EXAMPLE, serial_sources=[serial])
    reasons = flight_refusals(cfg)
    assert any("`example = true`" in r for r in reasons)
    assert any("`home.east_m`/`home.north_m` are not set" in r for r in reasons)
    assert any("`geofence.polygon_en_m` is the example's" in r for r in reasons)
    # the marker deleted but nothing else edited: still refused
    stripped = tmp_path / "agent.toml"
    stripped.write_text(EXAMPLE.read_text().replace("\nexample = true\n", "\n"))
    reasons = flight_refusals(load_agent_config(stripped, serial_sources=[serial]))
    assert len(reasons) == 2 and not any("example = true" in r for r in reasons)


@pytest.mark.parametrize("edit,needle", [
    (lambda t: t.replace('id = "ridge-3"', 'id = "drone-1"'), 'the example\'s "drone-1"'),
    (lambda t: t.replace('id = "ridge-3"\n', ""), "`agent.id` is not set"),
    (lambda t: t.replace("north_m = -40.0\n", ""), "`home.east_m`/`home.north_m` are not set"),
    (lambda t: "example = true\n" + t, "`example = true` is still set"),
])
def test_each_example_value_is_refused_alone(tmp_path: Path, edit, needle: str) -> None:
    p = tmp_path / "agent.toml"
    p.write_text(CONFIGURED)
    assert flight_refusals(load_agent_config(p)) == []
    p.write_text(edit(CONFIGURED))
    reasons = flight_refusals(load_agent_config(p))
    assert len(reasons) == 1 and needle in reasons[0], reasons


def test_a_simulated_vehicle_is_never_refused_and_gets_a_bench_id() -> None:
    cfg = load_agent_config(None, {"example": True})
    assert flight_refusals(cfg) == [] and cfg.agent.id == "sim-1"


def test_cli_refuses_in_one_line_with_exit_78_before_opening_anything(tmp_path: Path) -> None:
    p = tmp_path / "agent.toml"
    p.write_text(EXAMPLE.read_text().replace('id = "auto"', 'id = "bench-7"'))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "firefleet", "agent", "--config", str(p)], capture_output=True, text=True,
                       cwd=tmp_path, env=env, timeout=60)
    assert r.returncode == EXIT_NOT_CONFIGURED == 78, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert lines[0].startswith(f"firefleet agent: refusing to fly: {p} is not configured for this drone: `example = true`")
    assert "home.east_m" in lines[0] and "geofence.polygon_en_m" in lines[0]
