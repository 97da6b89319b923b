"""`firefleet agent check --config FILE`: the config and the hardware it names, before flight.

One line per check on stdout: `OK name: ...`, `WARN name: ...` (works, but look at it) or
`FAIL name: ...` with what to do; exit 1 if anything failed, else 0. Every check takes its
paths and endpoints from the config (and injectable system paths), so tests run it on tmp
files, a pty, a loopback listener and a missing path.

Checked: the config decodes and is fit to fly (`flight_refusals`); the MAVLink link (a serial
device exists, is a character device, opens read/write, is not the Pi's Bluetooth UART nor
the serial console; a UDP/TCP URL parses); the radio fallback's device and signing key; the
camera opens and gives a frame (or which backend is missing: OpenCV, GStreamer, Picamera2);
the `[sensors]` BME280 answers on its I2C bus and address and gives a reading; the
station/router endpoints accept a TCP connection.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import socket
import stat
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edge_agent.config import (
    AgentConfig,
    CameraSection,
    RadioSection,
    SensorsSection,
    flight_refusals,
    load_agent_config,
)
from edge_agent.env_sensors import Bme280Sensor, SensorError
from edge_agent.hardware_id import SERIAL_SOURCES
from edge_agent.startup import serial_device_of
from shared.cliutil import OneLineParser, positive_float
from shared.errors import ConfigError

PI_UART_HINT = "on a Pi 4 enable_uart=1 and dtoverlay=disable-bt, or use /dev/serial0"
_NET_URL = re.compile(r"^(?P<scheme>udpin|udpout|udp|tcpin|tcpout|tcp)://(?P<host>\[[^\]]*\]|[^:/]*):(?P<port>\d+)$")
_ENDPOINT = re.compile(r"^(?P<proto>[a-z0-9]+)/(?P<host>\[[^\]]+\]|[^:\[\]]+):(?P<port>\d+)$")


@dataclass(frozen=True)
class CheckResult:
    name: str
    status: str
    """OK | WARN | FAIL"""
    detail: str

    @property
    def failed(self) -> bool:
        return self.status == "FAIL"

    def line(self) -> str:
        return f"{self.status} {self.name}: {self.detail}"


def ok(name: str, detail: str) -> CheckResult:
    return CheckResult(name, "OK", detail)


def warn(name: str, detail: str) -> CheckResult:
    return CheckResult(name, "WARN", detail)


def failed(name: str, detail: str) -> CheckResult:
    return CheckResult(name, "FAIL", detail)


@dataclass(frozen=True)
class System:
    """The system paths the checks read; tests point them into a tmp directory."""

    serial1: Path = Path("/dev/serial1")
    """On a Pi 3/4 with Bluetooth on, the Bluetooth UART (serial0 is the GPIO 14/15 one)."""
    cmdline: Path = Path("/proc/cmdline")
    """The kernel command line: `console=serial0,115200` while the serial console is on."""
    serial_sources: Sequence[Path] = field(default=SERIAL_SOURCES)
    dev: Path = Path("/dev")
    """Where /dev/i2c-N is looked for."""
    smbus: Callable[[int], Any] | None = None
    """Opens I2C bus N (default smbus2.SMBus); tests pass a fake bus."""


def _same_device(a: str, b: Path) -> bool:
    try:
        return os.path.exists(b) and os.path.realpath(a) == os.path.realpath(b)
    except OSError:
        return False


def check_serial_device(name: str, device: str, system: System = System()) -> CheckResult:
    """The device exists, is a tty-like character device, opens read/write, and is neither
    the Bluetooth UART nor the kernel's serial console."""
    if not os.path.exists(device):
        if re.search(r"/tty(AMA|S)\d+$|/serial\d$", device):
            hint = PI_UART_HINT
        elif re.search(r"/tty(ACM|USB)\d+$", device):
            hint = "is the flight controller powered and its USB cable plugged in?"
        else:
            hint = "check the path"
        return failed(name, f"{device} does not exist ({hint})")
    try:
        mode = os.stat(device).st_mode
    except OSError as e:
        return failed(name, f"{device}: {e.strerror or e}")
    if not stat.S_ISCHR(mode):
        return failed(name, f"{device} is not a character device (a serial port is one)")
    if not os.access(device, os.R_OK | os.W_OK):
        return failed(name, f"{device} is not readable and writable by uid {os.getuid()} (the service user needs "
                            "group dialout)")
    try:
        # O_NONBLOCK: a modem-control line must not block the open; O_NOCTTY: never our terminal.
        fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as e:
        return failed(name, f"{device} cannot be opened read/write: {e.strerror or e}")
    os.close(fd)
    if _same_device(device, system.serial1):
        return failed(name, f"{device} is {system.serial1}, the Bluetooth UART on this Pi ({PI_UART_HINT})")
    try:
        cmdline = system.cmdline.read_text()
    except OSError:
        cmdline = ""
    for console in re.findall(r"\bconsole=([^,\s]+)", cmdline):
        if _same_device(device, Path("/dev") / console) or Path(device).name == console:
            return failed(name, f"{device} carries the kernel's serial console (console={console} in {system.cmdline}): "
                                "raspi-config nonint do_serial_cons 1")
    return ok(name, f"{device} opens read/write")


def check_vehicle(cfg: AgentConfig, system: System = System()) -> CheckResult:
    v = cfg.vehicle
    if v.backend == "simulated":
        return ok("vehicle", "simulated backend (no flight controller)")
    device = serial_device_of(v.url)
    if device is not None:
        if not re.search(r":\d+$", v.url[v.url.index("://") + 3:]):
            return failed("serial", f"{v.url}: no baud rate (serial:///dev/serial0:921600; MAVSDK refuses it without)")
        return check_serial_device("serial", device, system)
    m = _NET_URL.match(v.url)
    if m is None:
        return failed("vehicle", f"vehicle.url {v.url!r} is neither serial://DEVICE:BAUD nor udpin/udpout/tcpin/tcpout://HOST:PORT")
    if not 0 < int(m.group("port")) < 65536:
        return failed("vehicle", f"vehicle.url {v.url!r}: port out of range")
    return ok("vehicle", f"{v.url} parses ({m.group('scheme')} {m.group('host') or '*'} port {m.group('port')})")


def check_radio(r: RadioSection, system: System = System()) -> list[CheckResult]:
    if not r.enabled:
        return []
    out: list[CheckResult] = []
    if r.url.startswith("/dev/"):
        out.append(check_serial_device("radio", r.url.split(",")[0], system))
    else:
        out.append(ok("radio", f"{r.url} (pymavlink endpoint, not probed)"))
    try:
        key = r.signing_secret()
    except ConfigError as e:
        out.append(failed("radio", str(e)))
    else:
        out.append(ok("radio", "signing key loaded") if key else warn("radio", "no signing key: frames go unsigned"))
    return out


def check_camera(c: CameraSection) -> CheckResult:
    if not c.enabled:
        return ok("camera", "none configured (the drone flies without fire sensing)")
    try:
        import cv2
    except ImportError as e:
        return failed("camera", f"OpenCV is missing ({e}): pip install opencv-python-headless (the [edge] extra)")
    if "!" in c.source and not re.search(r"GStreamer:\s*YES", cv2.getBuildInformation()):
        return failed("camera", "the source is a GStreamer pipeline but this OpenCV has no GStreamer backend "
                                "(the PyPI wheel has none: use the distribution's python3-opencv, or a V4L2 device)")
    from edge_agent.perception.camera_sources import CameraError, open_camera_source

    try:
        src = open_camera_source(c.source, width_px=c.width_px, height_px=c.height_px,
                                 read_timeout_s=max(c.read_timeout_s, 2.0), loop=c.loop)
    except (CameraError, ImportError) as e:
        return failed("camera", str(e))
    try:
        frame = src.read()
    except CameraError as e:
        return failed("camera", f"{c.source!r} opened but cannot be read: {e}")
    finally:
        src.close()
    if frame is None:
        return failed("camera", f"{c.source!r} opened but gave no frame")
    image = getattr(frame, "rgb", None)
    shape = "x".join(str(n) for n in getattr(image, "shape", ())[:2][::-1])
    return ok("camera", f"{c.source!r} gives frames{f' ({shape})' if shape else ''}")


BME280_SETTLE_S = 0.05
"""The first conversion after configuring takes under 10 ms at x1 oversampling (datasheet 9.1)."""


def check_sensors(s: SensorsSection, system: System = System()) -> list[CheckResult]:
    """The BME280 opens and reads; ArduPilot's WIND is only named (the agent requests it on connect)."""
    if not s.enabled:
        return [ok("sensors", "none configured (reports carry no temperature/humidity, and calm wind)")]
    out: list[CheckResult] = []
    if s.bme280 is not None:
        b = s.bme280
        try:
            sensor = Bme280Sensor.open(b.bus, b.address, dev_dir=system.dev, smbus=system.smbus)
        except SensorError as e:
            out.append(failed("bme280", str(e)))
        else:
            try:
                time.sleep(BME280_SETTLE_S)
                r = sensor.sample()
            except SensorError as e:
                out.append(failed("bme280", str(e)))
            else:
                where = f"{system.dev / f'i2c-{b.bus}'} 0x{b.address:02x}"
                if math.isnan(r.temperature_c):
                    out.append(warn("bme280", f"{where} answers as a BME280 but has no conversion yet"))
                else:
                    out.append(ok("bme280", f"{where}: {r.temperature_c:.1f} degC, {r.humidity_pct:.0f} %RH, "
                                            f"{r.pressure_pa / 100:.1f} hPa"))
            finally:
                sensor.close()
    if s.wind == "ardupilot":  # the config refuses it without the mavsdk backend
        out.append(ok("wind", "ArduPilot's WIND estimate, requested at 1 Hz on connect (not probed here; near zero "
                              "on a copter without EK3_DRAG_BCOEF_X/Y tuned or an airspeed sensor)"))
    return out


def probe_tcp(host: str, port: int, timeout_s: float) -> str | None:
    """None if a TCP connection opens within `timeout_s`, else why not."""
    try:
        with socket.create_connection((host.strip("[]"), port), timeout=timeout_s):
            return None
    except socket.timeout:
        return f"no answer within {timeout_s:.1f} s"
    except OSError as e:
        return e.strerror or str(e)


def check_zenoh(cfg: AgentConfig, timeout_s: float = 2.0) -> list[CheckResult]:
    z = cfg.zenoh
    out: list[CheckResult] = []
    if z.config_file and not Path(z.config_file).is_file():
        out.append(failed("zenoh", f"zenoh.config_file {z.config_file}: no such file"))
    if not z.connect:
        out.append(ok("zenoh", "no connect endpoints" + (f" (listens on {', '.join(z.listen)})" if z.listen else "")
                      + (f"; those in {z.config_file} are not probed" if z.config_file else "")))
    for endpoint in z.connect:
        bare = re.split(r"[?#]", endpoint, maxsplit=1)[0]  # Zenoh endpoint metadata and config
        m = _ENDPOINT.match(bare)
        if m is None:
            out.append(failed("zenoh", f"{endpoint} is not PROTO/HOST:PORT (e.g. tcp/192.168.10.1:7447)"))
            continue
        proto, host, port = m.group("proto"), m.group("host"), int(m.group("port"))
        if proto not in ("tcp", "tls", "ws"):
            out.append(warn("zenoh", f"{endpoint}: {proto} is not probed (only TCP-based endpoints are)"))
            continue
        why = probe_tcp(host, port, timeout_s)
        if why is None:
            out.append(ok("zenoh", f"{endpoint} accepts TCP connections"))
        else:
            out.append(failed("zenoh", f"{endpoint} unreachable: {why} (is the router/station up, the address right?)"))
    return out


def check_security(cfg: AgentConfig) -> CheckResult:
    trust = cfg.security.trust()
    if not trust.enabled:
        return warn("security", "no station public key: nothing from the network will be accepted (failsafes only)")
    return ok("security", "station public key configured")


def run_checks(config: Path, *, system: System = System(), timeout_s: float = 2.0) -> list[CheckResult]:
    """Every check for `config`, in order; a config that does not decode stops there."""
    try:
        cfg = load_agent_config(config, serial_sources=system.serial_sources)
    except ConfigError as e:
        return [failed("config", str(e))]
    out = [ok("config", f"{config} decodes; agent id {cfg.agent.id or '(none)'}, {cfg.vehicle.backend} vehicle")]
    out += [failed("config", reason) for reason in flight_refusals(cfg)]
    out.append(check_vehicle(cfg, system))
    out += check_radio(cfg.radio, system)
    out.append(check_camera(cfg.camera))
    out += check_sensors(cfg.sensors, system)
    out += check_zenoh(cfg, timeout_s)
    out.append(check_security(cfg))
    return out


def build_parser(prog: str = "firefleet agent check") -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=(
        "Check an agent config and the hardware it names: one OK/WARN/FAIL line each; exit 1 on any FAIL."))
    p.add_argument("--config", type=Path, required=True, help="agent TOML config, e.g. /etc/firefleet/agent.toml")
    p.add_argument("--timeout-s", type=positive_float, default=2.0, help="TCP connect timeout per endpoint (default 2)")
    return p


def main(argv: list[str] | None = None, prog: str = "firefleet agent check") -> int:
    args = build_parser(prog).parse_args(argv)
    results = run_checks(args.config, timeout_s=args.timeout_s)
    for r in results:
        print(r.line(), flush=True)
    return 1 if any(r.failed for r in results) else 0
