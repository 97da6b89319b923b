"""Issue 12 item 4: `[sensors]` turns on the BME280 and ArduPilot's WIND estimate.

The I2C side runs on `FakeI2CBus` (tests/bme280_fixtures.py: the register map smbus2 would
read) where a bus must answer, and on the real smbus2 and the real /dev where it must not
(no /dev/i2c-99 exists on any machine this runs on). WIND runs end to end: the MAVLink
emulator sends it, MAVSDK's MavlinkDirect decodes it, the configured wind source holds it.
"""

from __future__ import annotations

import asyncio
import importlib.util
import logging
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from edge_agent.agent import EdgeAgent, build_environment_sensors, make_vehicle
from edge_agent.cli import main as agent_main
from edge_agent.config import Bme280Section, SensorsSection, decode_agent_config, load_agent_config
from edge_agent.env_sensors import Bme280Sensor, CompositeEnvironmentSensor, MavlinkWindSource, SensorError
from edge_agent.policy.store import PolicyStore
from edge_agent.preflight import System, check_sensors, run_checks
from edge_agent.sensors import NullEnvironmentSensor
from shared.clock import ManualClock, WallClock
from shared.errors import ConfigError
from shared.groups import Group
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port
from tests.bme280_fixtures import FakeI2CBus

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "deploy" / "rpi" / "agent.example.toml"
NO_BUS = 99
"""No machine here has /dev/i2c-99."""


def i2c_dev(tmp_path: Path, *buses: int) -> Path:
    dev = tmp_path / "dev"
    dev.mkdir(exist_ok=True)
    for n in buses:
        (dev / f"i2c-{n}").touch()
    return dev


class BusFactory:
    """smbus2.SMBus's constructor over fake buses: bus number -> FakeI2CBus (or an error)."""

    def __init__(self, buses: dict[int, FakeI2CBus | OSError]) -> None:
        self.buses = buses
        self.opened: list[int] = []

    def __call__(self, n: int) -> FakeI2CBus:
        self.opened.append(n)
        b = self.buses[n]
        if isinstance(b, OSError):
            raise b
        return b


# --- config ---------------------------------------------------------------------------------------
def test_sensors_section_decodes_from_toml_and_defaults_off(tmp_path: Path) -> None:
    assert decode_agent_config({}).sensors == SensorsSection() and not SensorsSection().enabled
    p = tmp_path / "agent.toml"
    p.write_text('[vehicle]\nbackend = "mavsdk"\n[sensors]\nbme280 = { bus = 3, address = 0x77 }\n'
                 'wind = "ardupilot"\nwind_max_age_s = 5.0\n')
    s = load_agent_config(p).sensors
    assert s.bme280 == Bme280Section(bus=3, address=0x77) and s.wind == "ardupilot" and s.wind_max_age_s == 5.0
    for text, needle in [
        ("[sensors]\nbme = { bus = 1 }\n", "agent.toml: unknown key `sensors.bme`"),
        ("[sensors]\nbme280 = { bus = 1, adress = 0x76 }\n", "agent.toml: unknown key `sensors.bme280.adress`"),
        ("[sensors]\nbme280 = { address = 0x40 }\n",
         "agent.toml: `sensors.bme280.address`: address must be 0x76 or 0x77 (a BME280 answers only there), got 0x40"),
        ("[sensors]\nbme280 = { bus = -1 }\n", "agent.toml: `sensors.bme280.bus`: bus must be >= 0"),
        ("[sensors]\nwind = true\n", "agent.toml: `sensors.wind`: Expected `str`"),
        ("[sensors]\nwind_max_age_s = 0.0\n", "`sensors.wind_max_age_s`: wind_max_age_s must be a finite number > 0"),
        ('[sensors]\nwind = "ardupilot"\n', '`sensors.wind = "ardupilot"` needs `vehicle.backend = "mavsdk"`'),
    ]:
        p.write_text(text)
        with pytest.raises(ConfigError) as e:
            load_agent_config(p)
        assert needle in str(e.value), str(e.value)


def test_the_example_documents_sensors_off(tmp_path: Path) -> None:
    serial = tmp_path / "serial-number"
    serial.write_bytes(b"100000004a3b2c1d\x00")
    cfg = load_agent_config(EXAMPLE, serial_sources=[serial])
    assert cfg.sensors == SensorsSection()
    text = EXAMPLE.read_text()
    assert "# bme280 = { bus = 1, address = 0x76 }" in text and "raspi-config nonint do_i2c 0" in text
    # the commented line, uncommented, is a valid config
    p = tmp_path / "agent.toml"
    p.write_text(text.replace("# bme280 = { bus = 1, address = 0x76 }", "bme280 = { bus = 1, address = 0x76 }"))
    assert load_agent_config(p, serial_sources=[serial]).sensors.bme280 == Bme280Section()


# --- opening the BME280 ---------------------------------------------------------------------------
def test_a_missing_bus_is_one_line_with_how_to_turn_i2c_on(tmp_path: Path) -> None:
    # the real /dev and the real smbus2
    with pytest.raises(SensorError) as e:
        Bme280Sensor.open(NO_BUS, 0x76)
    msg = str(e.value)
    assert msg.startswith(f"/dev/i2c-{NO_BUS} does not exist: I2C is off (sudo raspi-config nonint do_i2c 0")
    assert "dtparam=i2c_arm=on" in msg and "\n" not in msg


def test_wrong_address_wrong_chip_and_no_permission(tmp_path: Path) -> None:
    dev = i2c_dev(tmp_path, 1)
    bus = FakeI2CBus(address=0x77)  # the sensor strapped to 0x77, the config says 0x76
    with pytest.raises(SensorError) as e:
        Bme280Sensor.open(1, 0x76, dev_dir=dev, smbus=BusFactory({1: bus}))
    assert "no BME280 answers at I2C 0x76" in str(e.value) and "0x77 is the other one" in str(e.value)
    assert bus.closed  # the bus is not left open behind the error
    with pytest.raises(SensorError, match=r"chip id 0x58 at 0x76 is not a BME280 \(0x60\) \(a BMP280"):
        Bme280Sensor.open(1, 0x76, dev_dir=dev, smbus=BusFactory({1: FakeI2CBus(chip_id=0x58)}))
    denied = PermissionError(13, "Permission denied")
    with pytest.raises(SensorError, match=r"i2c-1: Permission denied .*needs group i2c"):
        Bme280Sensor.open(1, 0x76, dev_dir=dev, smbus=BusFactory({1: denied}))
    ok = Bme280Sensor.open(1, 0x77, dev_dir=dev, smbus=BusFactory({1: bus}))
    assert ok.sample().temperature_c == pytest.approx(25.08)


# --- the agent uses what is configured -----------------------------------------------------------
def test_build_environment_sensors_null_bme280_and_wind(tmp_path: Path) -> None:
    clock = ManualClock()
    none = build_environment_sensors(decode_agent_config({}), clock)
    assert isinstance(none.sensor, NullEnvironmentSensor) and none.bme280 is None and none.wind is None
    cfg = decode_agent_config({"vehicle": {"backend": "mavsdk"},
                               "sensors": {"bme280": {"bus": 1, "address": 0x76}, "wind": "ardupilot"}})
    bus = FakeI2CBus()
    factory = BusFactory({1: bus})
    env = build_environment_sensors(cfg, clock, dev_dir=i2c_dev(tmp_path, 1), smbus=factory)
    assert factory.opened == [1] and isinstance(env.sensor, CompositeEnvironmentSensor)
    assert isinstance(env.wind, MavlinkWindSource) and env.wind.max_age_s == 10.0
    env.wind.feed({"direction": 0.0, "speed": 3.0})  # from the north
    r = env.sensor.read(np.zeros((1, 2)))
    assert r.temperature_c[0] == pytest.approx(25.08) and r.humidity_pct[0] == pytest.approx(71319 / 1024)
    np.testing.assert_allclose(r.wind_en_mps, [[0.0, -3.0]], atol=1e-9)
    env.close()
    assert bus.closed


def _transport() -> ZenohTransport:
    return ZenohTransport(TransportConfig(listen=[f"tcp/127.0.0.1:{free_tcp_port()}"])).open()


@pytest.mark.timeout(60)
def test_edge_agent_stops_at_start_on_a_missing_bus_and_feeds_wind_to_the_vehicle() -> None:
    cfg = decode_agent_config({"sensors": {"bme280": {"bus": NO_BUS}}})
    with _transport() as t:
        with pytest.raises(SensorError, match=f"/dev/i2c-{NO_BUS} does not exist"):
            EdgeAgent(cfg, t, ManualClock(), PolicyStore())
        plain = EdgeAgent(decode_agent_config({}), t, ManualClock(), PolicyStore())
        assert isinstance(plain.runtime.env_sensor, NullEnvironmentSensor)
        cfg = decode_agent_config({"agent": {"id": "d1"}, "vehicle": {"backend": "mavsdk"},
                                   "home": {"east_m": 0.0, "north_m": 0.0}, "sensors": {"wind": "ardupilot"}})
        agent = EdgeAgent(cfg, t, ManualClock(), PolicyStore())
        try:
            wind = agent.sensors.wind
            assert wind is not None and agent.runtime.env_sensor is agent.sensors.sensor
            assert agent.single is not None and agent.single.vehicle.on_wind == wind.feed
            wind.on_wind(90.0, 5.0)  # from the east: what the MAVSDK callback would feed
            np.testing.assert_allclose(agent.runtime.env_sensor.read(np.zeros((1, 2))).wind_en_mps, [[-5.0, 0.0]],
                                       atol=1e-9)
        finally:
            agent._loop.close()


@pytest.mark.timeout(60)
def test_firefleet_agent_exits_1_with_one_sensors_line(tmp_path: Path, caplog) -> None:
    p = tmp_path / "agent.toml"
    p.write_text(f'[agent]\nid = "d1"\nstartup_wait_s = 0.0\n[zenoh]\nconnect = []\n'
                 f'listen = ["tcp/127.0.0.1:{free_tcp_port()}"]\n[sensors]\nbme280 = {{ bus = {NO_BUS} }}\n')
    with caplog.at_level(logging.ERROR, logger="edge_agent.cli"):
        assert agent_main(["--config", str(p)]) == 1
    lines = [r.getMessage() for r in caplog.records if r.name == "edge_agent.cli"]
    assert len(lines) == 1 and lines[0].startswith(f"sensors: /dev/i2c-{NO_BUS} does not exist") and "\n" not in lines[0]


# --- firefleet agent check ------------------------------------------------------------------------
def test_agent_check_reads_the_bme280_or_says_what_is_wrong(tmp_path: Path) -> None:
    dev = i2c_dev(tmp_path, 1)
    good = System(dev=dev, smbus=BusFactory({1: FakeI2CBus()}))
    s = SensorsSection(bme280=Bme280Section(bus=1, address=0x76))
    assert [r.line() for r in check_sensors(s, good)] == [
        f"OK bme280: {dev}/i2c-1 0x76: 25.1 degC, 70 %RH, 1006.5 hPa"]
    wrong = System(dev=dev, smbus=BusFactory({1: FakeI2CBus(address=0x77)}))
    (r,) = check_sensors(s, wrong)
    assert r.failed and r.line().startswith("FAIL bme280: no BME280 answers at I2C 0x76") and "0x77" in r.line()
    (r,) = check_sensors(SensorsSection(bme280=Bme280Section(bus=2)), good)
    assert r.line().startswith(f"FAIL bme280: {dev}/i2c-2 does not exist: I2C is off")
    assert [r.line() for r in check_sensors(SensorsSection(), good)] == [
        "OK sensors: none configured (reports carry no temperature/humidity, and calm wind)"]
    (w,) = check_sensors(SensorsSection(wind="ardupilot"), good)
    assert w.line().startswith("OK wind: ArduPilot's WIND estimate")


def test_run_checks_includes_the_sensor_lines(tmp_path: Path) -> None:
    serial = tmp_path / "serial-number"
    serial.write_bytes(b"10000000deadbeef\x00")
    p = tmp_path / "agent.toml"
    p.write_text("[zenoh]\nconnect = []\n[sensors]\nbme280 = { bus = 1, address = 0x77 }\n")
    system = System(serial_sources=(serial,), dev=i2c_dev(tmp_path), smbus=BusFactory({}))
    lines = [r.line() for r in run_checks(p, system=system)]
    bme = [line for line in lines if " bme280: " in line]
    assert len(bme) == 1 and bme[0].startswith("FAIL bme280: ") and "i2c-1 does not exist" in bme[0], lines


# --- WIND end to end --------------------------------------------------------------------------------
@pytest.mark.timeout(60)
@pytest.mark.skipif(importlib.util.find_spec("mavsdk") is None, reason="mavsdk (the [edge] extra) not installed")
def test_the_mavsdk_vehicle_requests_and_delivers_ardupilot_wind() -> None:
    from sim.mavlink_emulator import MavlinkVehicleEmulator

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    cfg = decode_agent_config({"vehicle": {"backend": "mavsdk", "url": f"udpin://127.0.0.1:{port}"},
                               "sensors": {"wind": "ardupilot"}})
    wind = MavlinkWindSource(WallClock())
    with MavlinkVehicleEmulator(f"udpout:127.0.0.1:{port}", Group.MEDIUM) as emulator:
        emulator.wind = (-90.0, 4.0)  # from the west, 4 m/s (ArduPilot's -180..180)
        vehicle = make_vehicle(cfg, WallClock(), on_wind=wind.feed)

        async def run() -> None:
            async with vehicle:
                await vehicle.connect(20.0)
                deadline = time.monotonic() + 10.0
                while wind.latest() is None and time.monotonic() < deadline:
                    await asyncio.sleep(0.05)

        asyncio.run(run())
        # the emulator sends WIND only once asked (SET_MESSAGE_INTERVAL 168, 1 Hz), as ArduPilot can
        asked = [c for c in emulator.command_log if c.command == 511 and int(c.params[0]) == 168]
        assert asked and asked[0].params[1] == 1e6
    np.testing.assert_allclose(wind.wind_en_mps(), [4.0, 0.0], atol=1e-6)  # towards the east
    assert wind.rejected == 0
