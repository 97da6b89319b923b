"""MAVSDK 4.1 backend for an ArduPilot Copter: the only module in Firefleet that imports mavsdk.

`MavsdkVehicle` implements `edge_agent.vehicle.base.Vehicle` over `mavsdk.asyncio` (the
native binding, no mavsdk_server). mavsdk is imported inside the class on first use, so this
module (and its geodesy helpers) imports fine where mavsdk is not installed.

How each call reaches ArduCopter (measured against `sim.mavlink_emulator`, see
docs/vehicles.md and shared/notes/integration-facts.md section 1.5):

* connect: `add_any_connection(url)`, `first_autopilot`, then the telemetry streams; it
  returns once a 3D GPS fix, a home position and the flight mode have arrived. Home at that moment is the
  ENU origin of this vehicle for its whole life (ArduPilot moves home to where it arms;
  the agent's frame must not move with it).
* arm: MAVSDK's arm does not pick GUIDED, and ArduCopter refuses to arm in BRAKE/RTL/LAND,
  so GUIDED is set first with DO_SET_MODE(176, custom 4) through the MavlinkDirect plugin.
* takeoff: `set_takeoff_altitude` (a local MAVSDK value on ArduPilot), `takeoff`
  (DO_SET_MODE GUIDED + NAV_TAKEOFF param7), then wait for the relative altitude.
* goto: ENU -> lat/lon by a flat-earth projection about the origin (`enu_to_global`),
  AMSL = origin AMSL + up; `goto_location` sends COMMAND_INT DO_REPOSITION.
* set_velocity: offboard `set_velocity_ned` (ENU -> NED: north, east, -up); MAVSDK re-sends
  it at 20 Hz so ArduPilot's 3 s velocity timeout does not stop the vehicle. The first call
  starts offboard (which switches to GUIDED). Yaw follows the track.
* spray: `action.set_actuator(servo, pwm)`: on ArduPilot MAVSDK 4.1 sends it as
  DO_SET_SERVO(183) with param1 = servo and param2 = the value unchanged, so the value is
  the PWM (measured). The pump is SERVOn on the flight controller (default SERVO9).
* hold: offboard.stop() when offboard is active, else action.hold(); both are BRAKE (17) in
  MAVSDK 4.1. land: NAV_LAND and wait until disarmed on the ground. RTL: mode 6.
* telemetry(): the latest values cached by background tasks following the MAVSDK streams;
  the flight mode comes from HEARTBEAT.custom_mode (via MavlinkDirect), because MAVSDK
  folds BRAKE and LOITER into one HOLD. water_l is tracked here from spray time at the
  group's spray rate: ArduPilot knows nothing about the tank. Call `refill_water()` when
  the tank is filled.

Every call is bounded by asyncio.wait_for and raises VehicleTimeout, VehicleRejected or
VehicleNotConnected with a message naming the call and the MAVSDK result.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, AsyncIterator, Awaitable, Callable, TypeVar

from edge_agent.vehicle.base import (
    FlightMode,
    Telemetry,
    VehicleNotConnected,
    VehicleRejected,
    VehicleTimeout,
)
from shared.clock import Clock
from shared.errors import VehicleError
from shared.geo import EARTH_RADIUS_M, GeoOrigin, enu_to_global, global_to_enu  # noqa: F401
from shared.groups import CAPABILITIES, Group

log = logging.getLogger(__name__)

T = TypeVar("T")

# The geodesy lives in shared.geo (the station's recordings use it too); re-exported here
# for the callers that import it from this module.


# ArduCopter custom_mode numbers -> the agent's modes (HEARTBEAT.custom_mode).
_COPTER_MODES: dict[int, FlightMode] = {
    0: FlightMode.STABILIZE,
    4: FlightMode.GUIDED,
    5: FlightMode.LOITER,
    6: FlightMode.RTL,
    9: FlightMode.LAND,
    17: FlightMode.BRAKE,
}
_GUIDED = 4

# MAVSDK's FlightMode names -> the agent's, used only until a HEARTBEAT has been decoded.
# On ArduPilot MAVSDK maps GUIDED to OFFBOARD and both BRAKE and LOITER to HOLD.
_MAVSDK_MODES: dict[str, FlightMode] = {
    "OFFBOARD": FlightMode.GUIDED,
    "HOLD": FlightMode.BRAKE,
    "RETURN_TO_LAUNCH": FlightMode.RTL,
    "LAND": FlightMode.LAND,
    "STABILIZED": FlightMode.STABILIZE,
}

_MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}
_MAV_CMD_SET_MESSAGE_INTERVAL = 511
_MSG_ID_WIND = 168  # ardupilotmega.xml: ArduPilot's wind estimate


@dataclass
class _Cache:
    """Latest values from the streams; written only by the stream tasks (one event loop)."""

    lat_deg: float = math.nan
    lon_deg: float = math.nan
    amsl_m: float = math.nan
    rel_alt_m: float = math.nan
    vel_north_mps: float = 0.0
    vel_east_mps: float = 0.0
    vel_down_mps: float = 0.0
    heading_deg: float = math.nan
    battery_pct: float = math.nan
    armed: bool = False
    in_air: bool = False
    fix_type: int = 0
    home_lat_deg: float = math.nan
    home_lon_deg: float = math.nan
    home_amsl_m: float = math.nan
    copter_mode: int | None = None  # from HEARTBEAT
    mavsdk_mode: str = "UNKNOWN"  # from MAVSDK's flight_mode stream
    position_time_s: float = math.nan

    @property
    def mode(self) -> FlightMode:
        if self.copter_mode is not None:
            return _COPTER_MODES.get(self.copter_mode, FlightMode.UNKNOWN)
        return _MAVSDK_MODES.get(self.mavsdk_mode, FlightMode.UNKNOWN)

    @property
    def has_home(self) -> bool:
        return not math.isnan(self.home_lat_deg)

    @property
    def has_position(self) -> bool:
        return not math.isnan(self.lat_deg)

    @property
    def gps_fix(self) -> bool:
        return self.fix_type >= 3  # FixType.FIX_3D


class MavsdkVehicle:
    """One ArduPilot Copter through MAVSDK 4.1 (`mavsdk.asyncio`).

    `url` is a MAVSDK connection URL: `serial:///dev/ttyAMA0:921600` on the Pi,
    `udpin://0.0.0.0:14550` for SITL (`--out udp:127.0.0.1:14550`) or the emulator.
    `clock` stamps telemetry (the agent's injected clock).
    """

    def __init__(
        self,
        url: str,
        group: Group,
        clock: Clock,
        *,
        component_type: str = "COMPANION_COMPUTER",
        call_timeout_s: float = 10.0,
        pump_servo: int = 9,
        pump_on_pwm: int = 1900,
        pump_off_pwm: int = 1100,
        altitude_tolerance_m: float = 0.5,
        telemetry_rate_hz: float = 10.0,
        on_wind: Callable[[dict[str, Any]], Any] | None = None,
    ) -> None:
        self.url = url
        self.group = Group(group)
        self.capability = CAPABILITIES[self.group]
        self.clock = clock
        self.component_type = component_type
        """MAVSDK identity: COMPANION_COMPUTER (sysid 1 / compid 195) on the Pi, or GROUND_STATION."""
        self.call_timeout_s = call_timeout_s
        """Timeout for calls the protocol gives no timeout (set_velocity) and for each MAVSDK step."""
        self.pump_servo = pump_servo
        self.pump_on_pwm = pump_on_pwm
        self.pump_off_pwm = pump_off_pwm
        self.altitude_tolerance_m = altitude_tolerance_m
        self.telemetry_rate_hz = telemetry_rate_hz
        self.on_wind = on_wind
        """Called with the fields of every WIND message (ArduPilot's wind estimate), e.g.
        `MavlinkWindSource.feed`; None: WIND is neither requested nor followed."""
        self.origin: GeoOrigin | None = None
        self._mavsdk: Any = None
        self._system: Any = None
        self._telemetry: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._direct: Any = None
        self._sdk: Any = None  # the lazily imported mavsdk names
        self._tasks: set[asyncio.Task[None]] = set()
        self._cache = _Cache()
        self._tick = asyncio.Event()
        self._offboard_active = False
        self._autopilot_sysid = 1
        self._water_l = self.capability.water_capacity_l
        self._spray_since_s: float | None = None

    # -- lazy import -----------------------------------------------------------------

    @staticmethod
    def _import_mavsdk() -> Any:
        """Import mavsdk on first use so the module loads without it (the sim, CI without wheels)."""
        try:
            import mavsdk.asyncio as sdk_asyncio
            from mavsdk.asyncio.plugins.action import ActionAsync
            from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
            from mavsdk.asyncio.plugins.offboard import OffboardAsync
            from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
            from mavsdk.exceptions import MavsdkError
            from mavsdk.plugins.mavlink_direct import MavlinkMessage
            from mavsdk.plugins.offboard import VelocityNedYaw
        except ImportError as e:
            raise VehicleNotConnected(f"connect: mavsdk is not installed ({e}); pip install firefleet[edge]") from e

        return SimpleNamespace(
            Mavsdk=sdk_asyncio.Mavsdk, Configuration=sdk_asyncio.Configuration, ComponentType=sdk_asyncio.ComponentType,
            MavsdkError=MavsdkError, TelemetryAsync=TelemetryAsync, ActionAsync=ActionAsync, OffboardAsync=OffboardAsync,
            MavlinkDirectAsync=MavlinkDirectAsync, MavlinkMessage=MavlinkMessage, VelocityNedYaw=VelocityNedYaw,
        )

    # -- plumbing --------------------------------------------------------------------

    def _require(self, call: str) -> None:
        if self._system is None or self.origin is None:
            raise VehicleNotConnected(f"{call}: not connected (call connect() first)")

    def _translate(self, call: str, error: Exception) -> VehicleError:
        result = getattr(error, "result", None)
        name = getattr(result, "name", None) or type(error).__name__
        origin = getattr(error, "origin", "")
        text = f"{call}: {name}" + (f" ({origin})" if origin else "")
        if name in ("NO_SYSTEM", "CONNECTION_ERROR"):
            return VehicleNotConnected(text)
        if name == "TIMEOUT":
            return VehicleTimeout(text)
        return VehicleRejected(text)

    async def _call(self, call: str, awaitable: Awaitable[T], timeout_s: float | None = None) -> T:
        """Await one MAVSDK call within a timeout, turning its failures into VehicleErrors."""
        timeout = self.call_timeout_s if timeout_s is None else timeout_s
        try:
            return await asyncio.wait_for(awaitable, timeout)
        except asyncio.TimeoutError:
            raise VehicleTimeout(f"{call}: no answer within {timeout:.1f} s") from None
        except VehicleError:
            raise
        except self._sdk.MavsdkError as e:
            raise self._translate(call, e) from e

    def _notify(self) -> None:
        # Wake every waiter: they hold the old event; new waiters take the new one.
        event, self._tick = self._tick, asyncio.Event()
        event.set()

    async def _wait_until(self, predicate: Callable[[_Cache], bool], timeout_s: float, call: str, what: str) -> None:
        async def wait() -> None:
            while not predicate(self._cache):
                await self._tick.wait()

        try:
            await asyncio.wait_for(wait(), timeout_s)
        except asyncio.TimeoutError:
            c = self._cache
            raise VehicleTimeout(
                f"{call}: {what} not seen within {timeout_s:.1f} s "
                f"(mode {c.mode.value}, armed {c.armed}, in_air {c.in_air}, rel_alt {c.rel_alt_m:.1f} m)"
            ) from None

    def _spawn(self, name: str, stream: Callable[[], AsyncIterator[Any]], apply: Callable[[Any], None]) -> None:
        async def follow() -> None:
            try:
                async for value in stream():
                    apply(value)
                    self._notify()
            except asyncio.CancelledError:
                raise
            except Exception:
                # A dead stream leaves stale values, which the waits then time out on; say why.
                log.exception("telemetry stream %s stopped", name)

        task = asyncio.create_task(follow(), name=f"mavsdk-{name}")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _send_command_long(self, call: str, command: int, *params: float, timeout_s: float | None = None) -> None:
        """COMMAND_LONG through MavlinkDirect (MAVSDK retransmits and waits for the ACK)."""
        fields = {"target_system": self._autopilot_sysid, "target_component": 1, "command": command, "confirmation": 0}
        padded = list(params) + [0.0] * (7 - len(params))
        fields.update({f"param{i + 1}": float(v) for i, v in enumerate(padded)})
        message = self._sdk.MavlinkMessage(
            message_name="COMMAND_LONG", target_system_id=self._autopilot_sysid, target_component_id=1,
            fields_json=json.dumps(fields),
        )
        ack = await self._call(call, self._direct.send_command(message), timeout_s)
        try:
            result = int(json.loads(ack.fields_json).get("result", -1))
        except (ValueError, AttributeError) as e:
            raise VehicleRejected(f"{call}: unreadable COMMAND_ACK ({e})") from e
        if result != 0:
            raise VehicleRejected(f"{call}: MAV_RESULT {_MAV_RESULT_NAMES.get(result, result)}")

    async def _ensure_guided(self, call: str, timeout_s: float) -> None:
        if self._cache.mode == FlightMode.GUIDED:
            return
        await self._send_command_long(f"{call} (DO_SET_MODE GUIDED)", 176, 1.0, float(_GUIDED), timeout_s=timeout_s)
        await self._wait_until(lambda c: c.mode == FlightMode.GUIDED, timeout_s, call, "GUIDED mode")

    async def _stop_offboard(self, call: str, timeout_s: float) -> None:
        """Stop MAVSDK's 20 Hz setpoint stream before another command takes over (ArduPilot:
        BRAKE), else the stream would keep overriding the new target while in GUIDED."""
        if self._offboard_active:
            self._offboard_active = False
            await self._call(f"{call} (offboard stop)", self._offboard.stop(), timeout_s)

    # -- the Vehicle protocol --------------------------------------------------------

    async def connect(self, timeout_s: float = 30.0) -> None:
        if self._system is not None:
            return
        self._sdk = self._import_mavsdk()
        stage = ["connection"]
        try:
            await asyncio.wait_for(self._connect(stage), timeout_s)
        except asyncio.TimeoutError:
            await self.close()
            raise VehicleNotConnected(f"connect({self.url}): no {stage[0]} within {timeout_s:.1f} s") from None
        except VehicleError:
            await self.close()
            raise
        except self._sdk.MavsdkError as e:
            await self.close()
            raise VehicleNotConnected(f"connect({self.url}): {type(e).__name__}: {e}") from e
        log.info("connected to %s: origin %.7f, %.7f, %.1f m AMSL", self.url, self.origin.lat_deg, self.origin.lon_deg, self.origin.amsl_m)

    async def _connect(self, stage: list[str]) -> None:
        sdk = self._sdk
        config = sdk.Configuration.create_with_component_type(getattr(sdk.ComponentType, self.component_type))
        self._mavsdk = sdk.Mavsdk(config)
        await self._mavsdk.add_any_connection(self.url)
        stage[0] = "autopilot"
        system = None
        while system is None:  # first_autopilot polls in slices so the outer timeout can cancel it
            system = await self._mavsdk.first_autopilot(timeout_s=1.0)
        self._autopilot_sysid = await system.get_system_id()
        self._telemetry = sdk.TelemetryAsync(system)
        self._action = sdk.ActionAsync(system)
        self._offboard = sdk.OffboardAsync(system)
        self._direct = sdk.MavlinkDirectAsync(system)
        self._system = system
        self._start_streams()
        stage[0] = "GPS fix, home position and flight mode"
        await self._rates()
        # The mode too: the first HEARTBEAT after subscribing can be up to 1 s away, and the
        # agent must not see UNKNOWN from a connected vehicle.
        while not (self._cache.gps_fix and self._cache.has_home and self._cache.has_position
                   and self._cache.mode != FlightMode.UNKNOWN):
            await self._tick.wait()
        c = self._cache
        self.origin = GeoOrigin(c.home_lat_deg, c.home_lon_deg, c.home_amsl_m)

    async def _rates(self) -> None:
        """Ask for the stream rates the agent needs (SET_MESSAGE_INTERVAL). ArduPilot otherwise
        streams at its SRn_* parameter rates, which can be as low as 1-2 Hz. Best effort."""
        t = self._telemetry
        hz = self.telemetry_rate_hz
        results = await asyncio.gather(
            t.set_rate_position(hz), t.set_rate_battery(1.0), t.set_rate_gps_info(1.0), t.set_rate_in_air(2.0),
            return_exceptions=True,
        )
        for name, r in zip(("position", "battery", "gps_info", "in_air"), results):
            if isinstance(r, Exception):
                log.warning("set_rate_%s failed: %s (using the autopilot's stream rates)", name, r)
        if self.on_wind is not None:
            # WIND is in ArduPilot's EXTRA3 stream, off or slow on many setups: ask for 1 Hz.
            try:
                await self._send_command_long("WIND message interval", _MAV_CMD_SET_MESSAGE_INTERVAL,
                                              float(_MSG_ID_WIND), 1e6)
            except VehicleError as e:
                log.warning("%s (the wind estimate comes at the autopilot's SRn_EXTRA3 rate, if at all)", e)

    def _start_streams(self) -> None:
        t, c = self._telemetry, self._cache

        def on_position(p: Any) -> None:
            c.lat_deg, c.lon_deg, c.amsl_m, c.rel_alt_m = p.latitude_deg, p.longitude_deg, p.absolute_altitude_m, p.relative_altitude_m
            c.position_time_s = self.clock.now()

        def on_velocity(v: Any) -> None:
            c.vel_north_mps, c.vel_east_mps, c.vel_down_mps = v.north_m_s, v.east_m_s, v.down_m_s

        def on_home(h: Any) -> None:
            c.home_lat_deg, c.home_lon_deg, c.home_amsl_m = h.latitude_deg, h.longitude_deg, h.absolute_altitude_m

        def on_heartbeat(m: Any) -> None:
            if m.system_id != self._autopilot_sysid or m.component_id != 1:
                return  # another component's heartbeat (gimbal, GCS, ourselves)
            fields = json.loads(m.fields_json)
            if fields.get("autopilot") != 8:  # MAV_AUTOPILOT_INVALID: not a flight controller
                c.copter_mode = int(fields.get("custom_mode", -1))

        def set_attr(name: str, convert: Callable[[Any], Any]) -> Callable[[Any], None]:
            return lambda v: setattr(c, name, convert(v))

        self._spawn("position", t.subscribe_position, on_position)
        self._spawn("velocity_ned", t.subscribe_velocity_ned, on_velocity)
        self._spawn("home", t.subscribe_home, on_home)
        self._spawn("battery", t.subscribe_battery, set_attr("battery_pct", lambda b: b.remaining_percent))
        self._spawn("armed", t.subscribe_armed, set_attr("armed", bool))
        self._spawn("in_air", t.subscribe_in_air, set_attr("in_air", bool))
        self._spawn("gps_info", t.subscribe_gps_info, set_attr("fix_type", lambda g: int(g.fix_type)))
        self._spawn("heading", t.subscribe_heading, set_attr("heading_deg", lambda h: h.heading_deg))
        self._spawn("flight_mode", t.subscribe_flight_mode, set_attr("mavsdk_mode", lambda m: getattr(m, "name", str(m))))
        self._spawn("heartbeat", lambda: self._direct.subscribe_message("HEARTBEAT"), on_heartbeat)
        on_wind = self.on_wind
        if on_wind is not None:
            def on_wind_message(m: Any) -> None:
                if m.system_id == self._autopilot_sysid:
                    on_wind(json.loads(m.fields_json))

            self._spawn("wind", lambda: self._direct.subscribe_message("WIND"), on_wind_message)

    async def arm(self, timeout_s: float = 10.0) -> None:
        self._require("arm")
        if self._cache.armed:
            return
        await self._ensure_guided("arm", timeout_s)
        await self._call("arm", self._action.arm(), timeout_s)
        await self._wait_until(lambda c: c.armed, timeout_s, "arm", "armed state")

    async def takeoff(self, altitude_m: float, timeout_s: float = 60.0) -> None:
        self._require("takeoff")
        if self._cache.in_air:
            raise VehicleRejected("takeoff: already in the air (use goto to change altitude)")
        await self._stop_offboard("takeoff", timeout_s)
        if not self._cache.armed:
            await self.arm(timeout_s=min(timeout_s, 10.0))
        await self._call("takeoff (set_takeoff_altitude)", self._action.set_takeoff_altitude(float(altitude_m)), timeout_s)
        await self._call("takeoff", self._action.takeoff(), timeout_s)
        target = altitude_m - self.altitude_tolerance_m
        await self._wait_until(lambda c: c.rel_alt_m >= target, timeout_s, "takeoff", f"relative altitude >= {target:.1f} m")

    async def goto(self, east_m: float, north_m: float, up_m: float, timeout_s: float = 10.0) -> None:
        self._require("goto")
        assert self.origin is not None
        await self._stop_offboard("goto", timeout_s)
        lat, lon, amsl = enu_to_global(east_m, north_m, up_m, self.origin)
        # yaw NaN: let ArduPilot keep its default yaw behaviour (nose along the track).
        await self._call("goto", self._action.goto_location(lat, lon, amsl, math.nan), timeout_s)

    async def set_velocity(self, vel_east_mps: float, vel_north_mps: float, vel_up_mps: float = 0.0) -> None:
        self._require("set_velocity")
        speed = math.hypot(vel_east_mps, vel_north_mps)
        limit = self.capability.max_speed_mps
        if speed > limit:  # the group's speed is a capability the policy must not exceed
            vel_east_mps, vel_north_mps = vel_east_mps * limit / speed, vel_north_mps * limit / speed
        # MAVSDK's velocity setpoint uses its yaw (type_mask 2503), so give one: along the
        # track when moving, else keep the current heading instead of spinning to north.
        if speed > 0.5:
            yaw_deg = math.degrees(math.atan2(vel_east_mps, vel_north_mps)) % 360.0
        else:
            yaw_deg = 0.0 if math.isnan(self._cache.heading_deg) else self._cache.heading_deg
        setpoint = self._sdk.VelocityNedYaw(vel_north_mps, vel_east_mps, -vel_up_mps, yaw_deg)  # ENU -> NED
        await self._call("set_velocity", self._offboard.set_velocity_ned(setpoint))
        # MAVSDK's watchdog stops streaming once the mode has not been GUIDED for 3 s (e.g. the
        # pilot took over); ask MAVSDK only then, since the HEARTBEAT showing GUIDED can lag
        # the mode change by up to a second.
        restart = not self._offboard_active or (
            self._cache.mode != FlightMode.GUIDED and not await self._call("set_velocity (offboard is_active)", self._offboard.is_active()))
        if restart:
            await self._call("set_velocity (offboard start)", self._offboard.start())
            self._offboard_active = True

    async def spray(self, on: bool, timeout_s: float = 5.0) -> None:
        self._require("spray")
        pwm = self.pump_on_pwm if on else self.pump_off_pwm
        await self._call(f"spray({'on' if on else 'off'})", self._action.set_actuator(self.pump_servo, float(pwm)), timeout_s)
        self._account_water()
        self._spray_since_s = self.clock.now() if on else None

    async def hold(self, timeout_s: float = 10.0) -> None:
        self._require("hold")
        if self._offboard_active:
            await self._stop_offboard("hold", timeout_s)  # offboard.stop() is BRAKE on ArduPilot
        else:
            await self._call("hold", self._action.hold(), timeout_s)
        await self._wait_until(lambda c: c.mode in (FlightMode.BRAKE, FlightMode.LOITER), timeout_s, "hold", "BRAKE/LOITER mode")

    async def land(self, timeout_s: float = 120.0) -> None:
        self._require("land")
        await self._stop_offboard("land", timeout_s)
        await self._call("land", self._action.land(), timeout_s)
        await self._wait_until(lambda c: not c.armed and not c.in_air, timeout_s, "land", "disarmed on the ground")

    async def return_to_launch(self, timeout_s: float = 10.0) -> None:
        self._require("return_to_launch")
        await self._stop_offboard("return_to_launch", timeout_s)
        await self._call("return_to_launch", self._action.return_to_launch(), timeout_s)
        await self._wait_until(lambda c: c.mode == FlightMode.RTL, timeout_s, "return_to_launch", "RTL mode")

    async def telemetry(self) -> Telemetry:
        self._require("telemetry")
        assert self.origin is not None
        c = self._cache
        east, north, up = global_to_enu(c.lat_deg, c.lon_deg, c.amsl_m, self.origin)
        return Telemetry(
            time_s=c.position_time_s,
            east_m=east,
            north_m=north,
            up_m=up,
            vel_east_mps=c.vel_east_mps,
            vel_north_mps=c.vel_north_mps,
            vel_up_mps=-c.vel_down_mps,
            battery_pct=c.battery_pct,
            armed=c.armed,
            in_air=c.in_air,
            mode=c.mode,
            gps_fix=c.gps_fix,
            water_l=self.water_l,
        )

    async def close(self) -> None:
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        # Plugins before the Mavsdk instance they hang off.
        for name in ("_direct", "_offboard", "_action", "_telemetry"):
            plugin = getattr(self, name)
            if plugin is not None:
                plugin.destroy()
                setattr(self, name, None)
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None
        self._system = None
        self._offboard_active = False

    async def __aenter__(self) -> "MavsdkVehicle":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # -- water bookkeeping (the autopilot has no idea of the tank) --------------------

    def _account_water(self) -> None:
        if self._spray_since_s is not None:
            now = self.clock.now()
            self._water_l = max(0.0, self._water_l - self.capability.spray_rate_lps * (now - self._spray_since_s))
            self._spray_since_s = now

    @property
    def water_l(self) -> float:
        """Estimated water left: capacity minus spray time x the group's spray rate."""
        self._account_water()
        return self._water_l

    def refill_water(self, liters: float | None = None) -> None:
        """Record a refill (to capacity by default)."""
        self._account_water()
        self._water_l = self.capability.water_capacity_l if liters is None else min(liters, self.capability.water_capacity_l)
