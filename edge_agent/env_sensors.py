"""Real environment sensors behind the `EnvironmentSensor` protocol (edge_agent.sensors).

* `Bme280Sensor`: temperature, humidity and pressure from a Bosch BME280 on I2C. The
  compensation is the datasheet's own integer code (BST-BME280-DS002 section 4.2.3), so
  the numbers match Bosch's reference driver bit for bit. Bus access goes through any
  object with smbus2's `read_i2c_block_data` / `write_byte_data`; `Bme280Sensor.open`
  imports smbus2 lazily, so this module imports on a machine without it or the hardware.
* `MavlinkWindSource`: ArduPilot's own wind estimate from the MAVLink WIND message
  (ardupilotmega dialect), converted from "direction the wind comes from" to the ENU vector
  the air moves towards (what `EnvironmentReading.wind_en_mps` holds).
* `CompositeEnvironmentSensor`: one temperature/humidity source plus one wind source make
  the reading of a real drone (N = 1; every row gets the same values).

The simulator's environment sensor lives in `sim.sensors` and is not repeated here.
"""

from __future__ import annotations

import logging
import math
import os
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from edge_agent.sensors import EnvironmentReading
from shared.clock import Clock
from shared.errors import FirefleetError

log = logging.getLogger(__name__)


class SensorError(FirefleetError):
    """A sensor is absent, answers with the wrong identity, or its bus failed."""

    default_message = "sensor error"


@dataclass(frozen=True)
class ThermoHygro:
    temperature_c: float
    humidity_pct: float
    pressure_pa: float = math.nan


class ThermoHygroSource(Protocol):
    def sample(self) -> ThermoHygro: ...


class WindSource(Protocol):
    def wind_en_mps(self) -> np.ndarray:
        """(2,) east/north m/s the air moves towards; NaN when unknown."""


# -- BME280 -------------------------------------------------------------------------------------
BME280_ADDRESSES = (0x76, 0x77)  # SDO to GND / to VDDIO
BME280_CHIP_ID = 0x60
BMP280_CHIP_ID = 0x58
REG_CALIB_00 = 0x88  # 0x88..0xA1: T1..T3, P1..P9, (0xA0 unused), H1
REG_CHIP_ID = 0xD0
REG_CALIB_26 = 0xE1  # 0xE1..0xE7: H2..H6
REG_CTRL_HUM = 0xF2
REG_CTRL_MEAS = 0xF4
REG_CONFIG = 0xF5
REG_DATA = 0xF7  # 0xF7..0xFE: press msb/lsb/xlsb, temp msb/lsb/xlsb, hum msb/lsb

# Oversampling x1 everywhere, normal mode, 1000 ms standby, filter off: the datasheet's
# "weather monitoring" settings (section 3.5.1) but in normal mode, so a read never has to
# wait for a conversion (the agent's loop must not sleep on a sensor).
CTRL_HUM_VALUE = 0x01
CTRL_MEAS_VALUE = (0b001 << 5) | (0b001 << 2) | 0b11
CONFIG_VALUE = 0b101 << 5

# What the data registers hold before the first conversion (and for a skipped measurement)
ADC_T_SKIPPED = 0x80000
ADC_P_SKIPPED = 0x80000
ADC_H_SKIPPED = 0x8000


class I2CBus(Protocol):
    """The two smbus2.SMBus methods the driver uses."""

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]: ...

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None: ...


def _u16(b: bytes, i: int) -> int:
    return b[i] | (b[i + 1] << 8)


def _s16(b: bytes, i: int) -> int:
    v = _u16(b, i)
    return v - 0x10000 if v & 0x8000 else v


def _s8(v: int) -> int:
    return v - 0x100 if v & 0x80 else v


def _div_trunc(a: int, b: int) -> int:
    """C integer division (truncates towards zero); Python's // floors."""
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b >= 0) else -q


@dataclass(frozen=True)
class Bme280Calibration:
    dig_T1: int
    dig_T2: int
    dig_T3: int
    dig_P1: int
    dig_P2: int
    dig_P3: int
    dig_P4: int
    dig_P5: int
    dig_P6: int
    dig_P7: int
    dig_P8: int
    dig_P9: int
    dig_H1: int
    dig_H2: int
    dig_H3: int
    dig_H4: int
    dig_H5: int
    dig_H6: int

    @classmethod
    def from_registers(cls, calib00: bytes, calib26: bytes) -> "Bme280Calibration":
        """From the 26 bytes at 0x88..0xA1 and the 7 bytes at 0xE1..0xE7 (datasheet table 16)."""
        a, h = bytes(calib00), bytes(calib26)
        if len(a) != 26 or len(h) != 7:
            raise SensorError(f"calibration blocks of {len(a)} and {len(h)} bytes (expected 26 and 7)")
        return cls(
            dig_T1=_u16(a, 0), dig_T2=_s16(a, 2), dig_T3=_s16(a, 4),
            dig_P1=_u16(a, 6), dig_P2=_s16(a, 8), dig_P3=_s16(a, 10), dig_P4=_s16(a, 12),
            dig_P5=_s16(a, 14), dig_P6=_s16(a, 16), dig_P7=_s16(a, 18), dig_P8=_s16(a, 20),
            dig_P9=_s16(a, 22), dig_H1=a[25],
            dig_H2=_s16(h, 0), dig_H3=h[2],
            # H4 and H5 are signed 12-bit values sharing register 0xE5 (H4 low nibble, H5 high)
            dig_H4=(_s8(h[3]) << 4) | (h[4] & 0x0F),
            dig_H5=(_s8(h[5]) << 4) | (h[4] >> 4),
            dig_H6=_s8(h[6]),
        )


def compensate_temperature(adc_t: int, c: Bme280Calibration) -> tuple[int, int]:
    """(t_fine, temperature in 0.01 degC): BME280_compensate_T_int32."""
    var1 = (((adc_t >> 3) - (c.dig_T1 << 1)) * c.dig_T2) >> 11
    var2 = (((((adc_t >> 4) - c.dig_T1) * ((adc_t >> 4) - c.dig_T1)) >> 12) * c.dig_T3) >> 14
    t_fine = var1 + var2
    return t_fine, (t_fine * 5 + 128) >> 8


def compensate_pressure(adc_p: int, t_fine: int, c: Bme280Calibration) -> int:
    """Pressure in Pa as Q24.8 (divide by 256): BME280_compensate_P_int64; 0 if undefined."""
    var1 = t_fine - 128000
    var2 = var1 * var1 * c.dig_P6
    var2 = var2 + ((var1 * c.dig_P5) << 17)
    var2 = var2 + (c.dig_P4 << 35)
    var1 = ((var1 * var1 * c.dig_P3) >> 8) + ((var1 * c.dig_P2) << 12)
    var1 = (((1 << 47) + var1) * c.dig_P1) >> 33
    if var1 == 0:
        return 0  # avoids a division by zero, as the reference code does
    p = 1048576 - adc_p
    p = _div_trunc(((p << 31) - var2) * 3125, var1)
    var1 = (c.dig_P9 * (p >> 13) * (p >> 13)) >> 25
    var2 = (c.dig_P8 * p) >> 19
    return ((p + var1 + var2) >> 8) + (c.dig_P7 << 4)


def compensate_humidity(adc_h: int, t_fine: int, c: Bme280Calibration) -> int:
    """Relative humidity in %RH as Q22.10 (divide by 1024): bme280_compensate_H_int32."""
    v = t_fine - 76800
    v = ((((adc_h << 14) - (c.dig_H4 << 20) - (c.dig_H5 * v)) + 16384) >> 15) * (
        ((((((v * c.dig_H6) >> 10) * (((v * c.dig_H3) >> 11) + 32768)) >> 10) + 2097152) * c.dig_H2 + 8192) >> 14)
    v = v - (((((v >> 15) * (v >> 15)) >> 7) * c.dig_H1) >> 4)
    v = min(max(v, 0), 419430400)
    return v >> 12


def compensate(raw: bytes, c: Bme280Calibration) -> ThermoHygro:
    """Temperature, humidity and pressure from the 8 data bytes at 0xF7..0xFE."""
    if len(raw) != 8:
        raise SensorError(f"{len(raw)} data bytes (expected 8)")
    adc_p = (raw[0] << 12) | (raw[1] << 4) | (raw[2] >> 4)
    adc_t = (raw[3] << 12) | (raw[4] << 4) | (raw[5] >> 4)
    adc_h = (raw[6] << 8) | raw[7]
    # All three at their reset values: no conversion has finished since power-on. Each one
    # alone is a legal reading (0x80000 is about 27 degC), so only the triple is rejected.
    if (adc_p, adc_t, adc_h) == (ADC_P_SKIPPED, ADC_T_SKIPPED, ADC_H_SKIPPED):
        return ThermoHygro(math.nan, math.nan, math.nan)
    t_fine, t_centi = compensate_temperature(adc_t, c)
    pressure = compensate_pressure(adc_p, t_fine, c) / 256.0
    humidity = compensate_humidity(adc_h, t_fine, c) / 1024.0
    return ThermoHygro(t_centi / 100.0, humidity, pressure if pressure > 0 else math.nan)


class Bme280Sensor:
    """A BME280 on I2C; `sample()` for the composite, `read()` as an EnvironmentSensor."""

    def __init__(self, bus: I2CBus, address: int = 0x76, configure: bool = True) -> None:
        self.bus, self.address = bus, address
        try:
            chip = bus.read_i2c_block_data(address, REG_CHIP_ID, 1)[0]
        except OSError as e:
            # smbus2 raises errno 121 (Remote I/O error) when nothing acknowledges the address
            other = " or ".join(f"0x{a:02x}" for a in BME280_ADDRESSES if a != address)
            raise SensorError(f"no BME280 answers at I2C 0x{address:02x}: {e} (check the wiring, or the address: "
                              f"{other or 'none'} is the other one; `i2cdetect -y BUS` lists what answers)") from None
        if chip != BME280_CHIP_ID:
            # 0x58 is a BMP280: same pinout and address, but no humidity sensor
            what = " (a BMP280: no humidity sensor)" if chip == BMP280_CHIP_ID else ""
            raise SensorError(f"chip id 0x{chip:02x} at 0x{address:02x} is not a BME280 (0x60){what}")
        self.calibration = Bme280Calibration.from_registers(
            bytes(bus.read_i2c_block_data(address, REG_CALIB_00, 26)),
            bytes(bus.read_i2c_block_data(address, REG_CALIB_26, 7)),
        )
        if configure:
            # sleep first: in normal mode a write to config may be ignored (datasheet 5.4.6);
            # ctrl_hum only takes effect after a write to ctrl_meas (5.4.3): order matters
            bus.write_byte_data(address, REG_CTRL_MEAS, 0x00)
            bus.write_byte_data(address, REG_CTRL_HUM, CTRL_HUM_VALUE)
            bus.write_byte_data(address, REG_CONFIG, CONFIG_VALUE)
            bus.write_byte_data(address, REG_CTRL_MEAS, CTRL_MEAS_VALUE)

    @classmethod
    def open(cls, bus_number: int = 1, address: int = 0x76, *, dev_dir: Path = Path("/dev"),
             smbus: Callable[[int], Any] | None = None) -> "Bme280Sensor":
        """The sensor on /dev/i2c-{bus_number} (1 on a Raspberry Pi's GPIO header).

        Every way this fails is one SensorError line saying what to do: no such bus (I2C
        off, or the wrong bus number), no permission (the i2c group), nothing or something
        else at the address. `smbus` makes the bus object (default smbus2.SMBus)."""
        node = dev_dir / f"i2c-{bus_number}"
        if not node.exists():
            raise SensorError(f"{node} does not exist: I2C is off (sudo raspi-config nonint do_i2c 0, or "
                              f"dtparam=i2c_arm=on in /boot/firmware/config.txt, then reboot) or bus {bus_number} "
                              "is the wrong one (ls /dev/i2c-*)")
        if smbus is None:
            try:
                from smbus2 import SMBus
            except ImportError as e:
                raise SensorError("the BME280 needs the smbus2 package (pip install smbus2)") from e
            smbus = SMBus
        try:
            bus = smbus(bus_number)
        except PermissionError as e:
            raise SensorError(f"{node}: {e.strerror} (uid {os.getuid()}; the service user needs group i2c)") from None
        except OSError as e:
            raise SensorError(f"{node} cannot be opened: {e.strerror or e}") from None
        try:
            return cls(bus, address)
        except BaseException:
            close = getattr(bus, "close", None)
            if close is not None:
                close()
            raise

    def close(self) -> None:
        close = getattr(self.bus, "close", None)
        if close is not None:
            close()

    def sample(self) -> ThermoHygro:
        # one burst read of all data registers, so the three values belong to one conversion
        try:
            raw = bytes(self.bus.read_i2c_block_data(self.address, REG_DATA, 8))
        except OSError as e:
            raise SensorError(f"BME280 read failed: {e}") from None
        return compensate(raw, self.calibration)

    def read(self, pos_en_m: np.ndarray) -> EnvironmentReading:
        s = self.sample()
        n = len(pos_en_m)
        return EnvironmentReading(np.full((n, 2), np.nan), np.full(n, s.temperature_c), np.full(n, s.humidity_pct))


# -- ArduPilot's wind estimate --------------------------------------------------------------------
def wind_from_to_en(direction_from_deg: float, speed_mps: float) -> np.ndarray:
    """(east, north) m/s the air moves towards, from the direction it comes from (deg
    clockwise from north) and its speed: a wind *from* the north blows *towards* the south."""
    th = math.radians(direction_from_deg)
    return np.array([-speed_mps * math.sin(th), -speed_mps * math.cos(th)])


@dataclass(frozen=True)
class WindSample:
    direction_from_deg: float
    speed_mps: float
    speed_z_mps: float
    received_s: float


class MavlinkWindSource:
    """The latest MAVLink WIND estimate, stale after `max_age_s` of the injected clock.

    Feed it every WIND message: a pymavlink message (`get_type() == "WIND"`), or a mapping
    with the message's fields (MAVSDK MavlinkDirect delivers JSON). `feed` may be called
    from another thread (a MAVSDK callback); reads take the lock too.

    ArduPilot sends WIND in the EXTRA3 stream (SRn_EXTRA3) or on MAV_CMD_SET_MESSAGE_INTERVAL
    for id 168. `direction` is where the wind comes from, -180..180 (its code is
    degrees(atan2(-wind.y, -wind.x)) of the NED wind vector); `speed` is the estimate's
    magnitude. On a copter the estimate is only meaningful with EKF3 drag fusion tuned
    (EK3_DRAG_BCOEF_X/Y) or an airspeed sensor; otherwise it stays near zero.
    """

    def __init__(self, clock: Clock, max_age_s: float = 10.0) -> None:
        self.clock, self.max_age_s = clock, max_age_s
        self._lock = threading.Lock()
        self._latest: WindSample | None = None
        self.rejected = 0

    def feed(self, msg: Any) -> bool:
        """Take one WIND message; False (and counted) for anything unusable."""
        try:
            if isinstance(msg, Mapping):
                d, s, z = msg["direction"], msg["speed"], msg.get("speed_z", 0.0)
            else:
                if hasattr(msg, "get_type") and msg.get_type() != "WIND":
                    return False
                d, s, z = msg.direction, msg.speed, getattr(msg, "speed_z", 0.0)
            d, s, z = float(d), float(s), float(z)
        except (KeyError, AttributeError, TypeError, ValueError):
            self.rejected += 1
            return False
        if not (math.isfinite(d) and math.isfinite(s)) or s < 0:
            self.rejected += 1
            return False
        with self._lock:
            self._latest = WindSample(d, s, z, self.clock.now())
        return True

    def on_wind(self, direction_from_deg: float, speed_mps: float, speed_z_mps: float = 0.0) -> bool:
        return self.feed({"direction": direction_from_deg, "speed": speed_mps, "speed_z": speed_z_mps})

    def latest(self) -> WindSample | None:
        with self._lock:
            w = self._latest
        if w is None or self.clock.now() - w.received_s > self.max_age_s:
            return None
        return w

    def wind_en_mps(self) -> np.ndarray:
        w = self.latest()
        if w is None:
            return np.full(2, np.nan)
        return wind_from_to_en(w.direction_from_deg, w.speed_mps)

    def read(self, pos_en_m: np.ndarray) -> EnvironmentReading:
        n = len(pos_en_m)
        return EnvironmentReading(np.repeat(self.wind_en_mps()[None, :], n, axis=0), np.full(n, np.nan),
                                  np.full(n, np.nan))


# -- composite --------------------------------------------------------------------------------------
class CompositeEnvironmentSensor:
    """A drone's EnvironmentSensor: temperature/humidity from one source, wind from another.

    A failing source gives NaN for its fields (the runtime already treats NaN wind as calm,
    and NaN temperature/humidity as unknown), logged once per failure streak: a flaky I2C
    wire must not stop the agent.
    """

    def __init__(self, thermo: ThermoHygroSource | None, wind: WindSource | None) -> None:
        self.thermo, self.wind = thermo, wind
        self._thermo_failing = False

    def read(self, pos_en_m: np.ndarray) -> EnvironmentReading:
        n = len(pos_en_m)
        t = h = math.nan
        if self.thermo is not None:
            try:
                s = self.thermo.sample()
                t, h = s.temperature_c, s.humidity_pct
                self._thermo_failing = False
            except (SensorError, OSError) as e:
                if not self._thermo_failing:
                    log.warning("temperature/humidity unavailable: %s", e)
                self._thermo_failing = True
        w = self.wind.wind_en_mps() if self.wind is not None else np.full(2, np.nan)
        return EnvironmentReading(np.repeat(np.asarray(w, dtype=np.float64).reshape(1, 2), n, axis=0),
                                  np.full(n, t), np.full(n, h))
