"""Issue 12 items 1 and 3: the agent's unit and install script. systemd-analyze verifies the
unit and scores its hardening where it is installed (skipped cleanly where not); the rest
reads the files for what must hold: no permanent start limit, no restart of a config the
operator must fix, notify + watchdog, devices closed but the UART/camera/I2C, and an install
that never starts a vehicle."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "deploy" / "rpi" / "firefleet-agent.service"
INSTALL = ROOT / "deploy" / "rpi" / "install.sh"
MAX_EXPOSURE = 2.0
"""systemd-analyze security's score (0 best, 10 worst); 1.7 measured with systemd 252."""


def directives(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        if line and not line.startswith(("#", "[")) and "=" in line:
            k, v = line.split("=", 1)
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def test_unit_restarts_forever_with_backoff_but_not_an_unfixable_config() -> None:
    d = directives(UNIT.read_text())
    assert d["StartLimitIntervalSec"] == ["0"]
    assert d["Restart"] == ["on-failure"] and set(d["RestartPreventExitStatus"][0].split()) == {"2", "78"}
    assert int(d["RestartSec"][0]) >= 1 and "RestartSteps" in d and "RestartMaxDelaySec" in d
    assert d["Type"] == ["notify"] and 10 <= int(d["WatchdogSec"][0]) <= 60
    assert d["ConditionPathExists"] == ["/etc/firefleet/agent.toml"]
    # the agent's own stop (safe action, up to 15 s) fits in the stop timeout
    assert int(d["TimeoutStopSec"][0]) >= 25


def test_unit_hardening_and_devices() -> None:
    d = directives(UNIT.read_text())
    for key in ("ProtectKernelTunables", "ProtectKernelModules", "ProtectKernelLogs", "ProtectControlGroups",
                "LockPersonality", "NoNewPrivileges", "MemoryDenyWriteExecute"):
        assert d[key] == ["yes"], key
    assert d["CapabilityBoundingSet"] == [""]
    assert d["RestrictAddressFamilies"] == ["AF_UNIX AF_INET AF_INET6 AF_NETLINK"]
    assert d["DevicePolicy"] == ["closed"] and "@system-service" in d["SystemCallFilter"]
    allowed = {v.split()[0] for v in d["DeviceAllow"]}
    assert {"char-ttyAMA", "char-ttyS", "char-ttyUSB", "char-ttyACM", "char-video4linux", "char-media",
            "char-dma_heap", "char-i2c"} <= allowed


def _analyzable_unit(tmp_path: Path) -> Path:
    # verify checks that ExecStart exists: the venv is not installed here, so point it at true(1).
    unit = tmp_path / UNIT.name
    unit.write_text(re.sub(r"(?m)^ExecStart=.*$", f"ExecStart={shutil.which('true')}", UNIT.read_text()))
    return unit


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
@pytest.mark.timeout(60)
def test_systemd_analyze_verify_and_security(tmp_path: Path) -> None:
    unit = _analyzable_unit(tmp_path)
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    # systemd < 254 does not know the backoff keys: a warning, never an error (they are ignored).
    unknown = set(re.findall(r"Unknown key '?(\w+)'? in section", r.stderr))
    assert unknown <= {"RestartSteps", "RestartMaxDelaySec"}, r.stderr
    r = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(unit)], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0, r.stderr
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout)
    assert m and float(m.group(1)) <= MAX_EXPOSURE, r.stdout[-1500:]


def test_install_never_starts_the_agent_and_keeps_the_example_apart() -> None:
    text = re.sub(r"(?ms)<<(\w+)\n.*?^\1$", "", INSTALL.read_text())  # here-documents: text it prints
    # commands only: no comments, no quoted strings (the next steps it prints name `systemctl start`)
    code = [re.sub(r'"[^"]*"', '""', line.split("#", 1)[0]) for line in text.splitlines()]
    verbs = {m.group(1) for line in code for m in re.finditer(r"\bsystemctl\s+(?:--\S+\s+)*(\S+)", line)}
    assert verbs == {"daemon-reload", "enable", "is-active"}, verbs
    assert not any("--now" in line for line in code)
    body = INSTALL.read_text()
    assert 'agent.example.toml" "$ETC/agent.example.toml"' in body
    assert not re.search(r'agent\.example\.toml"\s+"\$ETC/agent\.toml"', body)


@pytest.mark.parametrize("version,accepted", [((3, 10), False), ((3, 11), True), ((3, 12), True), ((3, 13), True),
                                              ((3, 14), False)])
def test_install_accepts_python_3_11_to_3_13(version: tuple[int, int], accepted: bool) -> None:
    m = re.search(r"python3 -c '(import sys; sys\.exit\(0 if .*? else 1\))'", INSTALL.read_text())
    assert m, "the version check moved"
    # the script's own expression, with the interpreter's version replaced
    expr = m.group(1).replace("sys.version_info[:2]", repr(version))
    r = subprocess.run(["python3", "-c", expr], timeout=30)
    assert (r.returncode == 0) is accepted


def test_install_gives_the_agent_the_pi_camera_and_i2c() -> None:
    """Issue 12 item 4: the venv sees python3-picamera2 (a Debian package), the user is in i2c."""
    body = INSTALL.read_text()
    assert 'python3 -m venv --system-site-packages "$VENV"' in body
    # an existing venv made without the flag is switched over, not left blind to picamera2
    assert "grep -qx 'include-system-site-packages = true' \"$VENV/pyvenv.cfg\"" in body
    assert "groups=dialout,video,i2c" in body and "groupadd --system i2c" in body
    assert 'extras=edge,picamera' in body and 'pip install --quiet "$SRC[$extras]"' in body
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert re.search(r'(?m)^picamera = \[\n  "simplejpeg==[0-9.]+",\n\]', pyproject)
