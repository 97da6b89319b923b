"""Issue 8 item 8: every config and flag error of `ground`, `agent`, `swarm` and `demo` is one
line naming the key or flag, exit status 2, never a traceback; ranges are checked; an
endpoint in use or malformed is one line too. Real subprocesses of `python -m firefleet`."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from shared.signing import StationSigner

ROOT = Path(__file__).resolve().parents[2]


def _run(args: list[str], cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "firefleet", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd, env=env)


def _one_line(r: subprocess.CompletedProcess, needle: str, code: int = 2) -> None:
    err = r.stderr.strip()
    assert r.returncode == code, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr
    assert len(err.splitlines()) == 1, err
    assert needle in err, err


@pytest.fixture(scope="module")
def busy_port():
    """A port something else already listens on (127.0.0.1)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


@pytest.fixture(scope="module")
def pub_key(tmp_path_factory) -> str:
    return StationSigner.generate().public_hex


def _write(tmp: Path, name: str, text: str) -> str:
    p = tmp / name
    p.write_text(text)
    return str(p)


AGENT_CONFIGS = [
    ("[agent]\ntick_s = -0.1\n", "agent.tick_s"),
    ("[agent]\nreport_period_s = 0\n", "agent.report_period_s"),
    ("[vehicle]\ncall_timeout_s = 0\n", "vehicle.call_timeout_s"),
    ("[vehicle]\nconnect_timeout_s = -3\n", "vehicle.connect_timeout_s"),
    ("[zenoh]\nlease_ms = -1\n", "zenoh.lease_ms"),
    ("[failsafe]\nlink_hold_after_s = -5\n", "failsafe.link_hold_after_s"),
    ("[security]\nstation_public_key = \"/nope/station.pub\"\n", "security.station_public_key"),
    ("[security]\nmax_version_jump = 0\n", "security.max_version_jump"),
    ("[agent]\nidd = \"x\"\n", "agent.idd"),
]


@pytest.mark.timeout(300)
@pytest.mark.parametrize("text,key", AGENT_CONFIGS)
def test_agent_config_errors_are_one_line_naming_the_key(tmp_path: Path, text: str, key: str) -> None:
    _one_line(_run(["agent", "--config", _write(tmp_path, "agent.toml", text)], tmp_path), key)


@pytest.mark.timeout(300)
def test_agent_flag_and_endpoint_errors(tmp_path: Path, busy_port: int) -> None:
    _one_line(_run(["agent", "--episode-s", "0"], tmp_path), "--episode-s")
    _one_line(_run(["agent", "--duration-s", "-1"], tmp_path), "--duration-s")
    _one_line(_run(["agent", "--id", "Not An Id"], tmp_path), "agent.id")
    _one_line(_run(["agent", "--zenoh-config", str(tmp_path / "none.json5")], tmp_path), "zenoh.config_file")
    _one_line(_run(["agent", "--listen", f"tcp/127.0.0.1:{busy_port}", "--connect", "tcp/127.0.0.1:1"], tmp_path),
              "Address already in use")
    _one_line(_run(["agent", "--connect", "tcp127.0.0.1"], tmp_path), "tcp127.0.0.1")


@pytest.mark.timeout(300)
def test_ground_config_flag_and_endpoint_errors(tmp_path: Path, busy_port: int) -> None:
    bank = ["--bank", str(tmp_path / "bank")]
    _one_line(_run(["ground", "--map-size-m", "-4", *bank], tmp_path), "--map-size-m")
    _one_line(_run(["ground", "--log-level", "loud", *bank], tmp_path), "--log-level")
    for text, key in [("round_timeout_s = -1\n", "round_timeout_s"), ("status_period_s = 0\n", "status_period_s"),
                      ("episode_timeout_s = 0\n", "episode_timeout_s"), ("agent_expiry_s = -2\n", "agent_expiry_s"),
                      ("bank_dri = \"x\"\n", "bank_dri"), ("station_id = \"GS 1\"\n", "station_id")]:
        _one_line(_run(["ground", "--config", _write(tmp_path, "station.toml", text), *bank], tmp_path), key)
    _one_line(_run(["ground", "--signing-key", str(tmp_path / "none.key"), *bank], tmp_path), "none.key")
    _one_line(_run(["ground", "--zenoh-config", str(tmp_path / "none.json5"), *bank], tmp_path), "--zenoh-config")
    _one_line(_run(["ground", "--listen", f"tcp/127.0.0.1:{busy_port}", *bank], tmp_path), f"127.0.0.1:{busy_port}")
    _one_line(_run(["ground", "--listen", "bogus", *bank], tmp_path), "bogus")


@pytest.mark.timeout(300)
def test_swarm_flag_and_endpoint_errors(tmp_path: Path, pub_key: str) -> None:
    for flag, value in [("--agents", "-1"), ("--iterations", "0"), ("--episode-s", "-5"), ("--grid-cells", "0"),
                        ("--fire-units", "nan"), ("--station-timeout-s", "0")]:
        _one_line(_run(["swarm", flag, value, "--station-public-key", pub_key], tmp_path), flag)
    _one_line(_run(["swarm"], tmp_path), "--station-public-key")  # no runs/bank/keys/station.pub here
    _one_line(_run(["swarm", "--station-public-key", "/nope"], tmp_path), "--station-public-key")
    _one_line(_run(["swarm", "--station-public-key", pub_key, "--connect", "bogus"], tmp_path), "bogus")
    # no station at the endpoint: one line, exit 1, after the station timeout
    port = socket.socket()
    port.bind(("127.0.0.1", 0))
    free = port.getsockname()[1]
    port.close()
    r = _run(["swarm", "--agents", "3", "--grid-cells", "40", "--fire-units", "0.05", "--hotspots", "1",
              "--station-public-key", pub_key, "--connect", f"tcp/127.0.0.1:{free}", "--station-timeout-s", "1"], tmp_path)
    _one_line(r, "no ground station", code=1)


@pytest.mark.timeout(300)
def test_demo_flag_errors(tmp_path: Path) -> None:
    _one_line(_run(["demo", "--agents", "-3"], tmp_path), "--agents")
    _one_line(_run(["demo", "--episode-s", "0"], tmp_path), "--episode-s")
    _one_line(_run(["demo", "--iterations", "x"], tmp_path), "--iterations")
    (tmp_path / "file").write_text("")
    _one_line(_run(["demo", "--out", str(tmp_path / "file" / "sub")], tmp_path), "--out")
