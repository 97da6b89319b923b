"""A drone id derived from the board's serial number, for `agent.id = "auto"`.

Every Pi installed from the same example config would otherwise share one id, and two
drones on one key (`agent/{id}/...`) overwrite each other's reports and take each other's
assignments. The serial is burnt into the SoC: the same board always gets the same id, so
the station's history of a drone survives a reinstall.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

from shared.errors import ConfigError

DEVICE_TREE_SERIAL = Path("/proc/device-tree/serial-number")
"""A NUL-terminated hex string on every Raspberry Pi kernel with a device tree (Pi 1 to 5)."""
CPUINFO = Path("/proc/cpuinfo")
"""Older and 32-bit kernels put it in a `Serial : 100000004a3b2c1d` line here instead."""
SERIAL_SOURCES: tuple[Path, ...] = (DEVICE_TREE_SERIAL, CPUINFO)

AUTO_ID = "auto"
ID_PREFIX = "rpi-"

_HEX = re.compile(r"^[0-9a-f]{8,16}$")
_CPUINFO_SERIAL = re.compile(r"^Serial\s*:\s*([0-9A-Fa-f]+)\s*$", re.MULTILINE)


def _parse(path: Path, text: str) -> str | None:
    if path.name == "cpuinfo":
        m = _CPUINFO_SERIAL.search(text)
        text = m.group(1) if m else ""
    serial = text.strip("\x00 \t\r\n").lower()
    # All zeros is what some boards and VMs report: not unique, so not an id.
    if not _HEX.match(serial) or not serial.strip("0"):
        return None
    return serial


def hardware_serial(sources: Sequence[Path] = SERIAL_SOURCES) -> str | None:
    """The first usable serial (lower-case hex) among `sources`, or None."""
    for path in sources:
        try:
            text = path.read_bytes().decode("ascii", "replace")
        except OSError:
            continue
        serial = _parse(path, text)
        if serial is not None:
            return serial
    return None


def auto_agent_id(sources: Sequence[Path] = SERIAL_SOURCES) -> str:
    """`rpi-<serial>` (at most 20 characters, a valid key chunk); ConfigError if there is none."""
    serial = hardware_serial(sources)
    if serial is None:
        where = ", ".join(str(p) for p in sources)
        raise ConfigError(f"`agent.id` = \"auto\": no hardware serial number in {where}; set a unique id instead")
    return ID_PREFIX + serial
