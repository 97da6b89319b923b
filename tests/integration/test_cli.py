"""CLI smoke tests: every command explains its options; configs are checked for typos."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from ground_station.config import load_station_config
from shared.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("cmd,expect", [
    ([], "commands:"),
    (["ground", "--help"], "--bank"),
    (["swarm", "--help"], "--agents"),
    (["demo", "--help"], "--iterations"),
    (["agent", "--help"], "--vehicle"),
    (["sim", "--help"], "vehicle"),
    (["sim", "vehicle", "--help"], "--listen"),
    (["deploy", "--help"], "wheelhouse"),
    (["deploy", "wheelhouse", "--help"], "--platform"),
    (["experiment", "--help"], "containment"),
    (["experiment", "containment", "--help"], "--records"),
])
def test_every_command_explains_itself(cmd: list[str], expect: str) -> None:
    r = subprocess.run([sys.executable, "-m", "firefleet", *cmd], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert expect in r.stdout


def test_unknown_command_is_an_error() -> None:
    r = subprocess.run([sys.executable, "-m", "firefleet", "launch"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "unknown command 'launch'" in r.stderr


def test_station_example_config_parses_and_typos_are_named(tmp_path: Path) -> None:
    cfg = load_station_config(ROOT / "deploy" / "ground" / "station.example.toml")
    assert cfg.merge == "weighted" and cfg.kappa == 1
    bad = tmp_path / "station.toml"
    bad.write_text('merge = "weighted"\nbank_dri = "/tmp/x"\n')
    with pytest.raises(ConfigError, match="bank_dri"):
        load_station_config(bad)
    bad.write_text('kappa = "two"\n')
    with pytest.raises(ConfigError, match="kappa"):
        load_station_config(bad)
    bad.write_text('merge = "bestest"\n')
    with pytest.raises(ConfigError, match="merge"):
        load_station_config(bad)
