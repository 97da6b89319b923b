"""Issue 12 item 2: `firefleet agent check` on real files, a pty as the serial port, a
loopback listener as the router, and paths that do not exist."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import numpy as np
import pytest

from edge_agent.preflight import System, check_serial_device, main, run_checks
from shared.transport import free_tcp_port


@pytest.fixture
def pty_path():
    master, slave = os.openpty()
    yield os.ttyname(slave)
    os.close(slave)
    os.close(master)


@pytest.fixture
def listener():
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


def system(tmp_path: Path, cmdline: str = "console=tty1 root=PARTUUID=abc rootwait\n") -> System:
    (tmp_path / "cmdline").write_text(cmdline)
    serial = tmp_path / "serial-number"
    serial.write_bytes(b"10000000deadbeef\x00")
    return System(serial1=tmp_path / "serial1", cmdline=tmp_path / "cmdline", serial_sources=(serial,))


def config(tmp_path: Path, url: str, connect: list[str], camera: str = "", extra: str = "") -> Path:
    p = tmp_path / "agent.toml"
    p.write_text(f"""{extra}
[agent]
id = "auto"
[vehicle]
backend = "mavsdk"
url = "{url}"
[home]
east_m = 10.0
north_m = 20.0
[geofence]
polygon_en_m = [[-100.0, -100.0], [300.0, -100.0], [300.0, 300.0], [-100.0, 300.0]]
[zenoh]
connect = {connect!r}
[camera]
source = "{camera}"
""".replace("'", '"'))
    return p


def lines(results) -> list[str]:
    return [r.line() for r in results]


def test_all_present_passes(tmp_path: Path, pty_path: str, listener: int) -> None:
    import cv2

    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "0001.png"), np.full((48, 64, 3), 90, np.uint8))
    out = lines(run_checks(config(tmp_path, f"serial://{pty_path}:921600", [f"tcp/127.0.0.1:{listener}"], str(frames)),
                           system=system(tmp_path)))
    assert out[0].startswith("OK config:") and "agent id rpi-10000000deadbeef" in out[0]
    assert f"OK serial: {pty_path} opens read/write" in out
    assert "OK camera: " + repr(str(frames)) + " gives frames (64x48)" in out
    assert f"OK zenoh: tcp/127.0.0.1:{listener} accepts TCP connections" in out
    assert not [line for line in out if line.startswith("FAIL")], out


def test_missing_uart_router_down_and_missing_camera_each_fail_with_what_to_do(tmp_path: Path, capsys) -> None:
    dead = free_tcp_port()
    missing_uart = tmp_path / "dev" / "ttyAMA0"
    p = config(tmp_path, f"serial://{missing_uart}:921600", [f"tcp/127.0.0.1:{dead}"], str(tmp_path / "no-camera"),
               extra="example = true")
    out = lines(run_checks(p, system=system(tmp_path), timeout_s=1.0))
    assert (f"FAIL serial: {missing_uart} does not exist (on a Pi 4 enable_uart=1 and dtoverlay=disable-bt, "
            "or use /dev/serial0)") in out
    assert any(line.startswith(f"FAIL zenoh: tcp/127.0.0.1:{dead} unreachable: ") for line in out), out
    assert any(line.startswith("FAIL camera: camera source") and "no such device" in line for line in out), out
    assert any(line.startswith("FAIL config: `example = true` is still set") for line in out), out
    # the command (real system paths, so an explicit id): one line per check on stdout, exit 1
    p.write_text(p.read_text().replace('id = "auto"', 'id = "d9"'))
    assert main(["--config", str(p), "--timeout-s", "1"]) == 1
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith(f"OK config: {p} decodes; agent id d9")
    assert f"FAIL serial: {missing_uart} does not exist" in "\n".join(printed)
    assert f"FAIL zenoh: tcp/127.0.0.1:{dead} unreachable" in "\n".join(printed)


def test_a_plain_file_the_bluetooth_uart_and_the_serial_console_are_refused(tmp_path: Path, pty_path: str) -> None:
    plain = tmp_path / "ttyS0"
    plain.write_text("")
    sysp = system(tmp_path)
    assert check_serial_device("serial", str(plain), sysp).line() == \
        f"FAIL serial: {plain} is not a character device (a serial port is one)"
    (tmp_path / "serial1").symlink_to(pty_path)  # this pty plays the Pi 4's Bluetooth UART
    r = check_serial_device("serial", pty_path, sysp)
    assert r.failed and "the Bluetooth UART on this Pi" in r.detail
    (tmp_path / "serial1").unlink()
    console = system(tmp_path, cmdline=f"console={Path(pty_path).name},115200 console=tty1 root=/dev/mmcblk0p2\n")
    r = check_serial_device("serial", pty_path, console)
    assert r.failed and "serial console" in r.detail and "raspi-config nonint do_serial_cons 1" in r.detail


def test_network_vehicle_urls_parse_and_a_bad_one_fails(tmp_path: Path, listener: int) -> None:
    for url, good in [("udpin://0.0.0.0:14550", True), ("tcpout://127.0.0.1:5760", True),
                      ("serial:///dev/serial0", False), ("udp:127.0.0.1:14550", False)]:
        out = run_checks(config(tmp_path, url, [f"tcp/127.0.0.1:{listener}"]), system=system(tmp_path))
        vehicle = [r for r in out if r.name in ("vehicle", "serial")]
        assert len(vehicle) == 1 and vehicle[0].failed is (not good), (url, vehicle)


def test_a_config_that_does_not_decode_is_one_fail_line(tmp_path: Path) -> None:
    p = tmp_path / "agent.toml"
    p.write_text("[vehicle]\nulr = 'x'\n")
    assert lines(run_checks(p, system=system(tmp_path))) == ["FAIL config: agent.toml: unknown key `vehicle.ulr`"]
