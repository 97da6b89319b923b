"""Issue 12 item 3: the sd_notify protocol against a socket the test binds, and the agent
process sending READY=1, WATCHDOG=1 and STOPPING=1 to it as systemd would see them."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from shared.sd_notify import SystemdNotifier

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def notify_socket(tmp_path: Path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(5.0)
    yield path, s
    s.close()


def received(s: socket.socket) -> list[str]:
    out = []
    s.settimeout(0.2)
    try:
        while True:
            out.append(s.recv(4096).decode())
    except (TimeoutError, socket.timeout):
        return out


def test_ready_status_and_a_rate_limited_watchdog(notify_socket) -> None:
    path, s = notify_socket
    now = [100.0]
    n = SystemdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"}, monotonic=lambda: now[0])
    assert n.watchdog_interval_s == 2.0
    assert n.ready("flying")
    assert s.recv(4096) == b"READY=1\nSTATUS=flying"
    sent = []
    for i in range(30):  # 3 s of a 10 Hz loop: pings every 1 s (half the interval)
        now[0] = 100.0 + i / 10
        sent.append(n.watchdog())
    assert sum(sent) == 3 and sent[0] and sent[10] and sent[20]
    assert received(s) == ["WATCHDOG=1"] * 3


def test_abstract_socket_and_no_watchdog_for_another_pid() -> None:
    name = f"firefleet-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(b"\0" + name.encode())
    s.settimeout(5.0)
    try:
        n = SystemdNotifier({"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"})
        assert n.watchdog_interval_s is None and not n.watchdog()  # the pings are pid 1's to send, not ours
        assert n.stopping() and s.recv(4096) == b"STOPPING=1"
    finally:
        s.close()


def test_outside_systemd_nothing_is_sent_and_a_dead_socket_does_not_raise(tmp_path: Path) -> None:
    assert not SystemdNotifier({}).ready()
    n = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert not n.ready() and n.failures == 1


@pytest.mark.timeout(90)
def test_the_agent_process_notifies_ready_watchdog_and_stopping(tmp_path: Path, notify_socket) -> None:
    path, s = notify_socket
    cfg = tmp_path / "agent.toml"
    cfg.write_text('[agent]\nid = "notify-1"\nduration_s = 3.0\ntick_s = 0.05\n'
                   '[vehicle]\nbackend = "simulated"\n[zenoh]\nconnect = []\n')
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"}
    env.pop("WATCHDOG_PID", None)
    r = subprocess.run([sys.executable, "-m", "firefleet", "agent", "--config", str(cfg)], capture_output=True,
                       text=True, cwd=tmp_path, env=env, timeout=80)
    assert r.returncode == 0, r.stderr[-2000:]
    msgs = received(s)
    assert msgs[0].startswith("READY=1\nSTATUS=agent notify-1 starting")
    # 3 s of loop at a 1 s watchdog: a ping every 0.5 s, none of them missed by much
    assert 4 <= msgs.count("WATCHDOG=1") <= 8, msgs
    assert msgs[-1].startswith("STOPPING=1")
