"""Environment sensors: BME280 compensation against the datasheet, WIND conversion, composite."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge_agent.env_sensors import (
    CONFIG_VALUE,
    CTRL_HUM_VALUE,
    CTRL_MEAS_VALUE,
    REG_CONFIG,
    REG_CTRL_HUM,
    REG_CTRL_MEAS,
    Bme280Calibration,
    Bme280Sensor,
    CompositeEnvironmentSensor,
    MavlinkWindSource,
    SensorError,
    ThermoHygro,
    compensate,
    compensate_humidity,
    compensate_pressure,
    compensate_temperature,
    wind_from_to_en,
)
from edge_agent.policy.store import PolicyStore
from edge_agent.runtime import AgentRuntime
from edge_agent.sensors import NullFireSensor
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from shared.clock import ManualClock
from shared.groups import Group

from tests.bme280_fixtures import CALIB_00, CALIB_26, DATA, FakeI2CBus


def ref_double(adc_t: int, adc_p: int, adc_h: int, c: Bme280Calibration) -> tuple[float, float, float]:
    """The datasheet's double-precision compensation (BME280 datasheet section 8.1), written
    out independently of the integer code under test."""
    var1 = (adc_t / 16384.0 - c.dig_T1 / 1024.0) * c.dig_T2
    var2 = ((adc_t / 131072.0 - c.dig_T1 / 8192.0) * (adc_t / 131072.0 - c.dig_T1 / 8192.0)) * c.dig_T3
    t_fine = int(var1 + var2)
    t = (var1 + var2) / 5120.0
    var1 = t_fine / 2.0 - 64000.0
    var2 = var1 * var1 * c.dig_P6 / 32768.0
    var2 = var2 + var1 * c.dig_P5 * 2.0
    var2 = var2 / 4.0 + c.dig_P4 * 65536.0
    var1 = (c.dig_P3 * var1 * var1 / 524288.0 + c.dig_P2 * var1) / 524288.0
    var1 = (1.0 + var1 / 32768.0) * c.dig_P1
    p = 1048576.0 - adc_p
    p = (p - var2 / 4096.0) * 6250.0 / var1
    var1 = c.dig_P9 * p * p / 2147483648.0
    var2 = p * c.dig_P8 / 32768.0
    p = p + (var1 + var2 + c.dig_P7) / 16.0
    h = t_fine - 76800.0
    h = (adc_h - (c.dig_H4 * 64.0 + c.dig_H5 / 16384.0 * h)) * (
        c.dig_H2 / 65536.0 * (1.0 + c.dig_H6 / 67108864.0 * h * (1.0 + c.dig_H3 / 67108864.0 * h)))
    h = h * (1.0 - c.dig_H1 * h / 524288.0)
    return t, p, min(max(h, 0.0), 100.0)


def _raw(adc_p: int, adc_t: int, adc_h: int) -> bytes:
    return bytes([adc_p >> 12, (adc_p >> 4) & 0xFF, (adc_p & 0xF) << 4,
                  adc_t >> 12, (adc_t >> 4) & 0xFF, (adc_t & 0xF) << 4, adc_h >> 8, adc_h & 0xFF])


# --- BME280 -------------------------------------------------------------------------------------
def test_calibration_registers_decode_to_the_datasheet_values() -> None:
    c = Bme280Calibration.from_registers(CALIB_00, CALIB_26)
    assert (c.dig_T1, c.dig_T2, c.dig_T3) == (27504, 26435, -1000)
    assert (c.dig_P1, c.dig_P2, c.dig_P3, c.dig_P4, c.dig_P5, c.dig_P6, c.dig_P7, c.dig_P8, c.dig_P9) == (
        36477, -10685, 3024, 2855, 140, -7, 15500, -14600, 6000)
    assert (c.dig_H1, c.dig_H2, c.dig_H3, c.dig_H4, c.dig_H5, c.dig_H6) == (75, 362, 0, 315, 50, 30)


def test_negative_h4_h5_share_register_e5_correctly() -> None:
    h4, h5 = -349, -30  # signed 12-bit values; 0xE5 holds H4[3:0] low and H5[3:0] high
    calib26 = bytes([0x6B, 0x01, 0x00, (h4 >> 4) & 0xFF, ((h5 & 0xF) << 4) | (h4 & 0xF), (h5 >> 4) & 0xFF, 0xE2])
    c = Bme280Calibration.from_registers(CALIB_00, calib26)
    assert (c.dig_H2, c.dig_H4, c.dig_H5, c.dig_H6) == (363, -349, -30, -30)


def test_datasheet_worked_example_through_the_fake_bus() -> None:
    bus = FakeI2CBus()
    s = Bme280Sensor(bus)
    c = s.calibration
    t_fine, t_centi = compensate_temperature(519888, c)
    assert (t_fine, t_centi) == (128422, 2508)
    assert compensate_pressure(415148, t_fine, c) == 25767233
    assert compensate_humidity(32768, t_fine, c) == 71319
    r = s.sample()
    assert r.temperature_c == pytest.approx(25.08)
    assert r.pressure_pa == pytest.approx(100653.27, abs=0.05)  # the datasheet's figure
    assert r.humidity_pct == pytest.approx(71319 / 1024)
    # the sensor was put in normal mode with x1 oversampling; ctrl_hum before ctrl_meas
    assert bus.writes == [(REG_CTRL_MEAS, 0), (REG_CTRL_HUM, CTRL_HUM_VALUE), (REG_CONFIG, CONFIG_VALUE),
                          (REG_CTRL_MEAS, CTRL_MEAS_VALUE)]
    reading = s.read(np.zeros((1, 2)))
    assert reading.temperature_c.shape == (1,) and np.isnan(reading.wind_en_mps).all()


def test_reference_vectors_at_cold_and_at_the_extremes() -> None:
    c = Bme280Calibration.from_registers(CALIB_00, CALIB_26)
    t_fine, t = compensate_temperature(409600, c)
    assert (t_fine, t) == (-49208, -961)
    assert compensate_pressure(415148, t_fine, c) == 24415055
    assert compensate_humidity(32768, t_fine, c) == 68674
    t_fine, t = compensate_temperature(0xFFFFF, c)
    assert (t_fine, t) == (960246, 18755)
    assert compensate_pressure(0, t_fine, c) == 55536661
    assert compensate_humidity(0xFFFF, t_fine, c) == 102400  # the routine's own 100 % clamp
    assert compensate_humidity(0, t_fine, c) == 0


@settings(max_examples=200, deadline=None)
@given(adc_t=st.integers(430_000, 560_000), adc_p=st.integers(250_000, 500_000), adc_h=st.integers(20_000, 40_000))
def test_integer_code_agrees_with_the_datasheet_double_code(adc_t: int, adc_p: int, adc_h: int) -> None:
    c = Bme280Calibration.from_registers(CALIB_00, CALIB_26)
    r = compensate(_raw(adc_p, adc_t, adc_h), c)
    t, p, h = ref_double(adc_t, adc_p, adc_h, c)
    assert r.temperature_c == pytest.approx(t, abs=0.01)
    assert r.pressure_pa == pytest.approx(p, abs=1.0)  # 0.01 hPa; the sensor's accuracy is 100 Pa
    assert r.humidity_pct == pytest.approx(h, abs=0.05)


def test_reset_values_mean_no_reading_yet() -> None:
    c = Bme280Calibration.from_registers(CALIB_00, CALIB_26)
    r = compensate(bytes([0x80, 0, 0, 0x80, 0, 0, 0x80, 0]), c)
    assert math.isnan(r.temperature_c) and math.isnan(r.humidity_pct) and math.isnan(r.pressure_pa)
    with pytest.raises(SensorError):
        compensate(b"\x00" * 7, c)


def test_wrong_chip_absent_chip_and_bus_failure_are_sensor_errors() -> None:
    with pytest.raises(SensorError, match="not a BME280"):
        Bme280Sensor(FakeI2CBus(chip_id=0x58))  # a BMP280: no humidity
    with pytest.raises(SensorError, match="no BME280"):
        Bme280Sensor(FakeI2CBus(address=0x77), address=0x76)
    bus = FakeI2CBus()
    s = Bme280Sensor(bus)
    bus.fail = True
    with pytest.raises(SensorError, match="read failed"):
        s.sample()


def test_open_imports_smbus2_lazily() -> None:
    try:
        import smbus2  # noqa: F401
    except ImportError:
        with pytest.raises(SensorError, match="smbus2"):
            Bme280Sensor.open(1)
    else:
        pytest.skip("smbus2 is installed; opening a real bus is a hardware test")


# --- WIND ---------------------------------------------------------------------------------------
def test_wind_from_direction_becomes_the_vector_the_air_moves_towards() -> None:
    np.testing.assert_allclose(wind_from_to_en(0.0, 5.0), [0.0, -5.0], atol=1e-12)  # from N -> towards S
    np.testing.assert_allclose(wind_from_to_en(90.0, 5.0), [-5.0, 0.0], atol=1e-12)  # from E -> towards W
    np.testing.assert_allclose(wind_from_to_en(-135.0, math.sqrt(2)), [1.0, 1.0], atol=1e-12)  # from SW -> NE
    np.testing.assert_allclose(wind_from_to_en(225.0, math.sqrt(2)), [1.0, 1.0], atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(north=st.floats(-30, 30), east=st.floats(-30, 30))
def test_ardupilot_wind_message_round_trips_to_its_ned_vector(north: float, east: float) -> None:
    # ArduPilot: direction = degrees(atan2(-wind.y, -wind.x)), speed = |wind| (x north, y east)
    direction = math.degrees(math.atan2(-east, -north))
    speed = math.hypot(north, east)
    np.testing.assert_allclose(wind_from_to_en(direction, speed), [east, north], atol=1e-9)


def test_wind_source_takes_pymavlink_wind_and_goes_stale() -> None:
    from pymavlink.dialects.v20 import ardupilotmega as apm

    clock = ManualClock()
    src = MavlinkWindSource(clock, max_age_s=5.0)
    assert np.isnan(src.wind_en_mps()).all()  # nothing received yet
    assert src.feed(apm.MAVLink_wind_message(direction=-90.0, speed=4.0, speed_z=0.0))  # from W
    np.testing.assert_allclose(src.wind_en_mps(), [4.0, 0.0], atol=1e-6)
    assert not src.feed(apm.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))  # not WIND: ignored
    assert not src.feed({"speed": 3.0})  # no direction
    assert not src.feed({"direction": float("nan"), "speed": 3.0})
    assert src.rejected == 2
    clock.advance(4.0)
    assert src.on_wind(180.0, 2.0)  # a MAVSDK MavlinkDirect JSON shape works too
    np.testing.assert_allclose(src.read(np.zeros((1, 2))).wind_en_mps, [[0.0, 2.0]], atol=1e-9)
    clock.advance(5.5)
    assert src.latest() is None and np.isnan(src.wind_en_mps()).all()


# --- composite ----------------------------------------------------------------------------------
class FixedWind:
    def __init__(self, en: tuple[float, float]) -> None:
        self.en = np.array(en)

    def wind_en_mps(self) -> np.ndarray:
        return self.en


class FlakyThermo:
    def __init__(self) -> None:
        self.fail = False

    def sample(self) -> ThermoHygro:
        if self.fail:
            raise SensorError("i2c gone")
        return ThermoHygro(31.5, 18.0, 100000.0)


def test_composite_combines_sources_and_survives_a_failing_one() -> None:
    thermo = FlakyThermo()
    env = CompositeEnvironmentSensor(thermo, FixedWind((3.0, -1.0)))
    r = env.read(np.zeros((1, 2)))
    assert r.wind_en_mps.shape == (1, 2) and r.temperature_c.shape == (1,) and r.humidity_pct.shape == (1,)
    np.testing.assert_allclose(r.wind_en_mps, [[3.0, -1.0]])
    assert (r.temperature_c[0], r.humidity_pct[0]) == (31.5, 18.0)
    thermo.fail = True
    r = env.read(np.zeros((1, 2)))
    assert np.isnan(r.temperature_c).all() and np.isnan(r.humidity_pct).all()
    np.testing.assert_allclose(r.wind_en_mps, [[3.0, -1.0]])
    r = CompositeEnvironmentSensor(None, None).read(np.zeros((1, 2)))
    assert np.isnan(r.wind_en_mps).all()


def test_runtime_reports_the_bme280_and_ardupilot_wind() -> None:
    """The composite in the real runtime: the report carries the BME280's numbers and the
    WIND message's direction and speed (the runtime converts the vector back)."""
    clock = ManualClock()
    wind = MavlinkWindSource(clock)
    wind.on_wind(-60.0, 6.0)  # ArduPilot's -180..180 range
    env = CompositeEnvironmentSensor(Bme280Sensor(FakeI2CBus()), wind)
    v = SimulatedVehicleArray.from_groups([Group.MEDIUM], np.zeros((1, 2)))
    rt = AgentRuntime(["d1"], [Group.MEDIUM], v, NullFireSensor(), env, PolicyStore(), np.random.default_rng(0))
    (rep,) = rt.reports(0.0)
    assert rep.temperature_c == pytest.approx(25.08)
    assert rep.humidity_pct == pytest.approx(71319 / 1024)
    assert rep.wind_speed_mps == pytest.approx(6.0)
    assert rep.wind_from_deg == pytest.approx(300.0)
