"""One edge agent at its own clock: the loop a drone runs (N = 1 through the batched runtime).

Each tick it handles inbound messages and station presence, steps a simulated vehicle or
reads a real one's telemetry, decides every decision period (policy, then the failsafe
filter) and reports every 15 s. Episodes (trajectory uploads) end every `episode_s` of its
clock.

With `vehicle.backend = "mavsdk"` it first connects the autopilot, waits on the ground for
a ground station (if configured), arms and takes off to the configured altitude, then flies
the runtime's commands through `SingleVehicleArray.apply` after every decision. The serial
device and the autopilot are waited for (`edge_agent.startup`), not failed on. On the way
out (stop, SIGTERM, an error) it stops the pump and, if the vehicle is flying, commands
`failsafe.on_stop` (RTL or LAND): nothing would fly it after the agent has gone.

Under systemd (`Type=notify`, `WatchdogSec=`) every loop, including the waits, pings the
watchdog through `shared.sd_notify`, so a wedged agent is killed and restarted.

With a `[camera]` source the fire sensor is the onboard detector (`DetectorFireSensor`):
frames from the configured source, the camera pose from the vehicle (its position and
altitude above home, the configured gimbal heading), and the detector either from a local
release directory or from the ground station -- fetched at start, then hot-swapped on
every announced newer release that passes verification (`AgentLink`, `DetectorStore`).
Its hotspots go into the reports. Without a camera the fire sensor sees nothing.

With `[sensors]` the reports carry a BME280's temperature and humidity (I2C, opened at
start: a wrong bus or address stops the agent with one line) and ArduPilot's wind estimate
(MAVLink WIND, requested and followed by the MAVSDK vehicle); without, the null sensor.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from edge_agent.config import AgentConfig
from edge_agent.env_sensors import Bme280Sensor, CompositeEnvironmentSensor, MavlinkWindSource
from edge_agent.failsafe import FailsafeAction, FailsafeConfig, FailsafeReason, Geofence, OperatorCommand
from edge_agent.link import AgentLink
from edge_agent.policy.store import PolicyStore
from edge_agent.runtime import AgentRuntime, RuntimeConfig
from edge_agent.sensors import EnvironmentSensor, FireSensor, NullEnvironmentSensor, NullFireSensor
from edge_agent.startup import StartupWait, serial_device_of
from edge_agent.vehicle.base import Vehicle, VehicleNotConnected
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from edge_agent.vehicle.single import SingleVehicleArray, VehicleLoop
from shared.clock import Clock
from shared.sd_notify import NULL_NOTIFIER, SystemdNotifier
from shared.signing import StationTrust
from shared.transport import ZenohTransport

if TYPE_CHECKING:
    from edge_agent.perception.camera_sources import CameraSource
    from edge_agent.perception.detector_store import DetectorStore
    from edge_agent.radio import RadioFallback

log = logging.getLogger(__name__)

SAFE_STOP_TIMEOUT_S = 15.0
"""How long the agent waits on the way out for the vehicle to confirm RTL/LAND; inside the
unit's TimeoutStopSec (30 s) with room for closing the link."""


class DeviceMissing(VehicleNotConnected):
    """The serial device of `vehicle.url` does not exist (yet)."""


def build_fence(cfg: AgentConfig) -> Geofence | None:
    g = cfg.geofence
    if not g.enabled:
        return None
    return Geofence([list(p) for p in g.polygon_en_m], g.min_alt_m, g.max_alt_m, g.braking_accel_mps2, g.latency_s)


def runtime_config(cfg: AgentConfig, fence: Geofence | None) -> RuntimeConfig:
    f = cfg.failsafe
    return RuntimeConfig(
        decision_period_s=cfg.agent.decision_period_s,
        refill_time_s=cfg.home.refill_time_s,
        home_radius_m=cfg.home.radius_m,
        failsafe=FailsafeConfig(
            link_hold_after_s=f.link_hold_after_s, link_rtl_after_s=f.link_rtl_after_s,
            battery_drain_pct_per_s=f.battery_drain_pct_per_s, battery_margin_pct=f.battery_margin_pct,
            battery_resume_pct=f.battery_resume_pct, home_radius_m=cfg.home.radius_m),
        fence=fence,
    )


def make_vehicle(cfg: AgentConfig, clock: Clock, on_wind: Callable[[dict], object] | None = None) -> Vehicle:
    """The MAVSDK backend from the config (imports mavsdk only when connecting); `on_wind`
    gets every WIND message (`[sensors] wind = "ardupilot"`)."""
    from edge_agent.vehicle.mavsdk_vehicle import MavsdkVehicle

    v = cfg.vehicle
    return MavsdkVehicle(v.url, cfg.group, clock, call_timeout_s=v.call_timeout_s, pump_servo=v.pump_servo,
                         pump_on_pwm=v.pump_on_pwm, pump_off_pwm=v.pump_off_pwm, on_wind=on_wind)


@dataclass
class EnvironmentSensors:
    """What `[sensors]` turned on: the sensor the runtime reads and its parts (to close, to feed)."""

    sensor: EnvironmentSensor
    bme280: Bme280Sensor | None = None
    wind: MavlinkWindSource | None = None

    def close(self) -> None:
        if self.bme280 is not None:
            self.bme280.close()
            self.bme280 = None


def build_environment_sensors(cfg: AgentConfig, clock: Clock, *, dev_dir: Path = Path("/dev"),
                              smbus: Callable[[int], Any] | None = None) -> EnvironmentSensors:
    """The `[sensors]` section: nothing configured is the null sensor (temperature and humidity
    unknown, wind calm); else a composite of the BME280 and ArduPilot's WIND estimate.

    Raises SensorError (one line: no such I2C bus, no permission, nothing or not a BME280 at
    the address) -- a configured sensor that is not there is a mistake worth stopping for."""
    s = cfg.sensors
    if not s.enabled:
        return EnvironmentSensors(NullEnvironmentSensor())
    bme = None
    if s.bme280 is not None:
        bme = Bme280Sensor.open(s.bme280.bus, s.bme280.address, dev_dir=dev_dir, smbus=smbus)
        log.info("BME280 on /dev/i2c-%d at 0x%02x", s.bme280.bus, s.bme280.address)
    wind = MavlinkWindSource(clock, max_age_s=s.wind_max_age_s) if s.wind == "ardupilot" else None
    return EnvironmentSensors(CompositeEnvironmentSensor(bme, wind), bme, wind)


def build_camera_sensor(cfg: AgentConfig, alt_m: Callable[[], float],
                        trust: StationTrust | None = None) -> tuple[FireSensor, DetectorStore, CameraSource]:
    """The `[camera]` section as a fire sensor: (DetectorFireSensor, its DetectorStore, the source).

    `alt_m()` is the drone's current height above home (the camera's above flat ground).

    Raises CameraError if the source cannot be opened and DetectorRejected if a local
    `detector_dir` holds no verified release (both configuration mistakes worth stopping for)."""
    # Imported here: an agent without a camera never loads OpenCV or the detector code.
    from edge_agent.perception.camera_sources import CameraPose, NadirPinholeCamera, open_camera_source
    from edge_agent.perception.detector_store import DetectorStore
    from edge_agent.perception.fire_detector import DetectorFireSensor
    from edge_agent.perception.preprocess import INPUT_SIZE_PX

    c = cfg.camera
    source = open_camera_source(c.source, width_px=c.width_px, height_px=c.height_px,
                                read_timeout_s=c.read_timeout_s, loop=c.loop)
    try:
        # The model's size is only a first guess: the sensor adopts the frames' own size.
        model = NadirPinholeCamera(c.width_px or INPUT_SIZE_PX, c.height_px or INPUT_SIZE_PX, c.fov_deg)

        def pose(pos_en_m: np.ndarray) -> CameraPose:
            # Telemetry carries no heading: the gimbal is assumed to hold `yaw_deg`.
            return CameraPose(float(pos_en_m[0]), float(pos_en_m[1]), alt_m(), c.yaw_deg)

        sensor = DetectorFireSensor(None, source, model, pose_fn=pose)
        store = DetectorStore(Path(c.detector_cache_dir) if c.detector_cache_dir else None, on_swap=sensor.swap,
                              trust=trust)
        if c.detector_dir:
            store.load_local(Path(c.detector_dir))
    except BaseException:
        source.close()
        raise
    log.info("camera %r, fov %.1f deg; detector %s", c.source, c.fov_deg,
             f"v{store.version} from {c.detector_dir}" if store.pinned else
             (f"v{store.version} cached, following the station" if store.version else "from the station"))
    return sensor, store, source


class EdgeAgent:
    """A single agent: the runtime, its Zenoh link and one vehicle (simulated or real).

    `vehicle` overrides the backend the config would build (tests pass a prepared one); it
    is used when `vehicle.backend` is "mavsdk" and flown through `SingleVehicleArray`.
    `fire_sensor` overrides the one `[camera]` would build.
    """

    def __init__(self, cfg: AgentConfig, transport: ZenohTransport, clock: Clock, store: PolicyStore, *,
                 vehicle: Vehicle | None = None, fire_sensor: FireSensor | None = None,
                 env_sensor: EnvironmentSensor | None = None, notifier: SystemdNotifier = NULL_NOTIFIER) -> None:
        self.cfg = cfg
        self.clock = clock
        self.notifier = notifier
        self.fence = build_fence(cfg)
        self.trust = cfg.security.trust()
        if not store.trust.enabled:
            store.trust = self.trust
        if not self.trust.enabled:
            log.warning("no station public key configured (security.station_public_key): policies, detectors, "
                        "assignments and commands from the network will all be refused")
        # First, before any vehicle thread starts: a sensor or camera that does not open stops the agent here.
        self.sensors = EnvironmentSensors(env_sensor) if env_sensor is not None else build_environment_sensors(cfg, clock)
        self.camera_source: CameraSource | None = None
        self.detectors: DetectorStore | None = None
        if fire_sensor is None and cfg.sensors.fire == "world":
            from edge_agent.world_sensor import WorldFireSensor

            fire_sensor = WorldFireSensor(transport, cfg.agent.id, clock, max_age_s=cfg.sensors.fire_max_age_s)
        if fire_sensor is None and cfg.camera.enabled:
            try:
                fire_sensor, self.detectors, self.camera_source = build_camera_sensor(
                    cfg, lambda: float(self.vehicles.alt[0]), self.trust)
            except BaseException:
                self.sensors.close()
                raise
        self._loop: VehicleLoop | None = None
        self.single: SingleVehicleArray | None = None
        if cfg.vehicle.backend == "mavsdk" or vehicle is not None:
            self._loop = VehicleLoop(f"vehicle[{cfg.agent.id}]").start()
            wind = self.sensors.wind
            self.single = SingleVehicleArray(
                vehicle if vehicle is not None else make_vehicle(cfg, clock, wind.feed if wind is not None else None),
                self._loop, cfg.group, cfg.home_en_m,
                takeoff_alt_m=cfg.vehicle.takeoff_alt_m, fence=self.fence, call_timeout_s=cfg.vehicle.call_timeout_s,
                home_radius_m=cfg.home.radius_m, clock=clock)
            self.vehicles: SimulatedVehicleArray | SingleVehicleArray = self.single
        else:
            alt = float(self.fence.clip_up(cfg.vehicle.takeoff_alt_m)) if self.fence is not None else cfg.vehicle.takeoff_alt_m
            self.vehicles = SimulatedVehicleArray.from_groups([cfg.group], np.array([cfg.home_en_m]), alt_m=alt)
        self.runtime = AgentRuntime([cfg.agent.id], [cfg.group], self.vehicles, fire_sensor or NullFireSensor(),
                                    self.sensors.sensor, store, np.random.default_rng(cfg.agent.seed),
                                    runtime_config(cfg, self.fence))
        # Beside the cached policies: a restarted drone still refuses a replayed old command.
        seq_path = store.cache_dir / "command_seq.json" if store.cache_dir is not None else None
        self.link = AgentLink(transport, self.runtime, store, clock=clock, radio=self._radio(cfg, clock),
                              detectors=self.detectors, trust=self.trust, command_seq_path=seq_path)
        self._started_s: float | None = None
        self._last_reason = FailsafeReason.NONE

    def _radio(self, cfg: AgentConfig, clock: Clock) -> RadioFallback | None:
        """The telemetry-radio fallback, active while no station is present on Zenoh."""
        if not cfg.radio.enabled:
            return None
        from pymavlink import mavutil

        from edge_agent.radio import RadioConfig, RadioFallback

        conn = mavutil.mavlink_connection(cfg.radio.url, source_system=cfg.radio.source_system,
                                          source_component=cfg.radio.source_component)
        return RadioFallback(lambda: self.link.station_present, conn, clock,
                             RadioConfig(source_system=cfg.radio.source_system, source_component=cfg.radio.source_component,
                                         signing_key=cfg.radio.signing_secret(), signing_link_id=cfg.radio.signing_link_id))

    # -- operator and failsafe ---------------------------------------------------------
    def apply_operator_command(self, name: str) -> OperatorCommand:
        """HOLD / RTL / LAND / RESUME for this drone (takes effect at the next decision)."""
        return self.runtime.apply_operator_command(0, name)

    @property
    def failsafe_action(self) -> FailsafeAction:
        return FailsafeAction(int(self.runtime.failsafe_actions[0]))

    def _feed_presence(self) -> None:
        # A drone that has never heard a station counts it lost since the agent started, so
        # it still holds and then returns home instead of hovering for ever.
        self.runtime.station_present = self.link.station_present
        start = self._started_s if self._started_s is not None else self.clock.now()
        self.runtime.station_last_seen_s = max(self.link.station_last_seen_s, start)

    def _report_failsafe(self) -> None:
        last = self.runtime.failsafe.last
        if last is None:
            return
        reason = FailsafeReason(int(last.reasons[0]))
        if reason != self._last_reason:
            self.link.send_status(f"failsafe {reason.name.lower()}" if reason else "failsafe cleared")
            self._last_reason = reason

    # -- vehicle start-up (real vehicles) ------------------------------------------------
    def _start_vehicle(self, stop: threading.Event) -> bool:
        """Connect, wait for a station, take off. False if stopped before flying."""
        single = self.single
        assert single is not None
        v = self.cfg.vehicle
        device = serial_device_of(v.url)

        def connect() -> None:
            if device is not None and not os.path.exists(device):
                raise DeviceMissing(f"{device} does not exist")
            single.connect(v.connect_timeout_s, on_wait=self.notifier.watchdog)

        wait = StartupWait(self.cfg.agent.startup_wait_s, stop, self.notifier)
        if wait.retry(f"the flight controller ({v.url})", connect, (VehicleNotConnected,)) is None and stop.is_set():
            return False
        log.info("vehicle connected: %s", single.telemetry)
        if v.wait_for_station:
            next_note = self.clock.now()
            self.notifier.status("on the ground, waiting for a ground station")
            while not self.link.station_present:
                if stop.is_set():
                    return False
                if self.clock.now() >= next_note:
                    log.info("on the ground, waiting for a ground station")
                    next_note += 10.0
                self.notifier.watchdog()
                self.link.poll()
                self.clock.sleep(self.cfg.agent.tick_s)
        if stop.is_set():
            return False
        if single.telemetry is not None and not single.telemetry.in_air:
            self.notifier.status("taking off")
            single.takeoff(on_wait=self.notifier.watchdog)
        log.info("airborne at %.1f m", single.alt[0])
        self.notifier.status(f"flying ({self.cfg.agent.id})")
        return True

    def _stop_vehicle(self) -> None:
        """The way out: a flying vehicle is left in `failsafe.on_stop` (RTL or LAND), pump off."""
        s = self.single
        if s is None:
            return
        try:
            try:
                s.refresh()
            except Exception as e:  # not connected, or the link is gone: nothing to command
                log.info("stop: no vehicle telemetry (%s)", e)
                return
            if s.telemetry is not None and s.telemetry.in_air:
                action = FailsafeAction.RTL if self.cfg.failsafe.on_stop == "rtl" else FailsafeAction.LAND
                log.warning("stopping while flying: commanding %s (failsafe.on_stop)", action.name)
                self.notifier.stopping(f"stopping: commanding {action.name}")
                s.safe_stop(action, SAFE_STOP_TIMEOUT_S, on_wait=self.notifier.watchdog)
            else:
                s.pump_off()
        finally:
            s.close()

    # -- the loop ----------------------------------------------------------------------
    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        cfg = self.cfg.agent
        duration_s = cfg.duration_s if duration_s is None else duration_s
        t0 = self._started_s = self.clock.now()
        try:
            self.link.fetch_all_latest()
            self.link.fetch_detector_latest()
            self.link.send_status("start")
            if self.single is not None and not self._start_vehicle(stop):
                return
            self._loop_until(stop, t0, duration_s)
        finally:
            try:
                self._stop_vehicle()
            finally:
                if self._loop is not None:
                    self._loop.close()
                self.close_camera()
                self.sensors.close()

    def close_camera(self) -> None:
        if self.camera_source is not None:
            self.camera_source.close()
            self.camera_source = None

    def _loop_until(self, stop: threading.Event, t0: float, duration_s: float | None) -> None:
        cfg = self.cfg.agent
        now = self.clock.now()
        next_decide = next_report = now
        next_episode, episode, last = now + cfg.episode_s, 0, now
        while not stop.is_set():
            now = self.clock.now()
            if duration_s is not None and now - t0 >= duration_s:
                break
            self.notifier.watchdog()
            self.link.poll()
            self._feed_presence()
            if self.single is not None:
                self.single.refresh()
            else:
                self.vehicles.step(now - last)  # type: ignore[union-attr]
            last = now
            if now >= next_report:
                self.link.send_reports(now)
                next_report += cfg.report_period_s
            if now >= next_decide:
                self.runtime.decide(now)
                if self.single is not None:
                    self.single.apply(self.runtime.failsafe_actions[0])
                self._report_failsafe()
                next_decide += cfg.decision_period_s
            if now >= next_episode:
                episode = self.link.usable_episode(episode)  # a restarted agent counts from 0 again
                self.link.send_trajectories(episode, now)
                episode += 1
                next_episode += cfg.episode_s
            self.clock.sleep(cfg.tick_s)
