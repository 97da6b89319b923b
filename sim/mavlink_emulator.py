"""An ArduPilot-Copter-like MAVLink vehicle that an unmodified MAVSDK client takes for ArduPilot.

`MavlinkVehicleEmulator` speaks MAVLink 2 over UDP with pymavlink's generated
`ardupilotmega` dialect object (explicit `MAVLink(file, srcSystem, srcComponent)`, no
`mavutil` globals) and flies `edge_agent.vehicle.simulated.CopterModel` - the same model
the simulated backend uses, so both backends obey the same GUIDED-mode rules.

What it emulates (see docs/vehicles.md for the full list and what it leaves out):

* identity: HEARTBEAT as MAV_AUTOPILOT_ARDUPILOTMEGA / MAV_TYPE_QUADROTOR with the Copter
  mode number in custom_mode; AUTOPILOT_VERSION on request; a few parameters.
* telemetry: HOME_POSITION 1 Hz, GLOBAL_POSITION_INT / LOCAL_POSITION_NED / ATTITUDE /
  VFR_HUD / SERVO_OUTPUT_RAW 10 Hz, SYS_STATUS / BATTERY_STATUS / GPS_RAW_INT / EXTENDED_SYS_STATE 2 Hz;
  SET_MESSAGE_INTERVAL changes those rates. HEARTBEAT and EXTENDED_SYS_STATE also go out at
  once when armed state, mode or landed state change, so clients see transitions promptly
  (real ArduPilot waits for the next scheduled message).
* commands (every COMMAND_LONG / COMMAND_INT gets a COMMAND_ACK): ARM_DISARM, DO_SET_MODE,
  NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH, DO_REPOSITION (COMMAND_INT only),
  DO_SET_SERVO / DO_SET_RELAY (the extinguisher pump), DO_CHANGE_SPEED, DO_SET_HOME,
  DO_FLIGHTTERMINATION, SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES,
  GET_HOME_POSITION; anything else is ACKed UNSUPPORTED.
* targets: SET_POSITION_TARGET_LOCAL_NED and SET_POSITION_TARGET_GLOBAL_INT, position or
  velocity, in GUIDED only; velocity targets expire 3 s after the last one.

* outputs: one connection the client uses, plus `outputs` (udpout) that hear the same stream
  and may command too, as SITL's or MAVProxy's `--out`: a second client such as the vehicle
  bridge's `sim.mavlink_probe.MavlinkProbe` listens there.

Time: the physics advances by deltas of an injectable monotonic `time_fn` (default
`time.monotonic`), multiplied by `speed_scale` (1.0 = real time). Boot times in messages
(`time_boot_ms`, `time_usec`) are the vehicle's simulated time, as SITL's with `--speedup`.
"""

from __future__ import annotations

import argparse
import logging
import math
import select
import socket
import threading
import time
from dataclasses import dataclass
from typing import Callable, Sequence

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from edge_agent.vehicle.mavsdk_vehicle import GeoOrigin, enu_to_global, global_to_enu
from edge_agent.vehicle.simulated import (
    ARM_FORCE_MAGIC,
    DISARM_FORCE_MAGIC,
    CommandResult,
    CopterConfig,
    CopterMode,
    CopterModel,
    CopterState,
)
from shared.groups import Group

log = logging.getLogger(__name__)

DEFAULT_HOME = GeoOrigin(lat_deg=-35.363261, lon_deg=149.165230, amsl_m=584.0)
"""ArduPilot SITL's default home (CMAC, Canberra), so logs from both look alike."""

FIRMWARE_VERSION = (4, 5, 7)
"""The ArduCopter version this emulator claims in AUTOPILOT_VERSION."""

# SYS_STATUS sensor bits MAVSDK reads for `health()`: present, enabled and healthy, so
# `health_all_ok()` is True. The pre-arm bit is healthy only while arming checks pass.
_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)

_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST  # ArduPilot sends params C-cast
)

# Default stream periods (s) by message id; SET_MESSAGE_INTERVAL overrides them.
_DEFAULT_PERIODS_S: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 1.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 0.1,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 0.1,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 0.5,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 0.5,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.5,
}

# Streams off until a SET_MESSAGE_INTERVAL asks for them (ArduPilot's EXTRA3 WIND is often off).
_ON_REQUEST_IDS = frozenset({mavlink.MAVLINK_MSG_ID_WIND})

# Global frames: AMSL, relative to home, or terrain (flat terrain: terrain == relative).
_FRAMES_AMSL = {mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT}
_FRAMES_REL = {
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
}

# SET_POSITION_TARGET_* type_mask bits: set = "ignore this field".
_IGNORE_POS = 0b111
_IGNORE_VEL = 0b111 << 3


@dataclass(frozen=True)
class EmulatorState:
    """What tests read about the emulated vehicle (ENU metres about the original home)."""

    position_enu: tuple[float, float, float]
    velocity_enu: tuple[float, float, float]
    mode: CopterMode
    armed: bool
    landed: bool
    water_l: float
    pump_on: bool
    spraying: bool
    battery_pct: float
    home_enu: tuple[float, float, float]
    time_s: float


@dataclass(frozen=True)
class CommandRecord:
    """One command the emulator answered, for tests and debugging."""

    command: int
    via: str  # "COMMAND_LONG" | "COMMAND_INT" | "SET_MODE"
    params: tuple[float, ...]
    result: CommandResult


class _UdpEndpoint:
    """A pymavlink-style UDP connection string on a plain socket.

    `udpout:HOST:PORT` sends to HOST:PORT from an ephemeral port, where the client's
    replies arrive; `udpin:HOST:PORT` (and pymavlink's bare `udp:`) binds HOST:PORT and
    sends to the last peer heard. The object is also the `file` the MAVLink object writes to.
    """

    def __init__(self, spec: str) -> None:
        kind, _, rest = spec.partition(":")
        host, _, port = rest.rpartition(":")
        if kind not in ("udpout", "udpin", "udp") or not host or not port.isdigit():
            raise ValueError(f"unsupported connection {spec!r}: expected udpout:HOST:PORT or udpin:HOST:PORT")
        self.spec = spec
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.peer: tuple[str, int] | None = None
        self._listener = kind != "udpout"
        if kind == "udpout":
            self.peer = (host, int(port))
        else:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, int(port)))
        self.dropped_sends = 0

    def write(self, buf: bytes) -> None:
        if self.peer is None:
            return  # udpin: nobody to talk to until a client has spoken
        try:
            self.sock.sendto(buf, self.peer)
        except OSError:
            # ICMP port-unreachable from a client not listening yet surfaces here; UDP is lossy anyway.
            self.dropped_sends += 1

    def read(self, timeout_s: float) -> list[bytes]:
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        out: list[bytes] = []
        if not ready:
            return out
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break  # e.g. ECONNREFUSED from an earlier send; nothing to read
            out.append(data)
            if self._listener:
                self.peer = addr  # answer the client we last heard
        return out

    def close(self) -> None:
        self.sock.close()


class _Fanout:
    """Several endpoints as the one `file` the MAVLink object writes to: every message goes to
    each, and what any of them hears is read (ArduPilot answers a command on any link)."""

    def __init__(self, endpoints: list[_UdpEndpoint]) -> None:
        self.endpoints = endpoints

    def write(self, buf: bytes) -> None:
        for e in self.endpoints:
            e.write(buf)

    def read(self, timeout_s: float) -> list[bytes]:
        ready, _, _ = select.select([e.sock for e in self.endpoints], [], [], timeout_s)
        return [d for e in self.endpoints if e.sock in ready for d in e.read(0.0)]

    def close(self) -> None:
        for e in self.endpoints:
            e.close()


class MavlinkVehicleEmulator:
    """An ArduCopter stand-in on a UDP MAVLink link, flown by `CopterModel` in its own thread.

    `connection` is a pymavlink-style string: "udpout:127.0.0.1:14550" (send there: a MAVSDK
    client on `udpin://127.0.0.1:14550` hears it) or "udpin:0.0.0.0:14550" (listen there: a
    client on `udpout://127.0.0.1:14550`). Use as a context manager or call `start()`/`stop()`.
    """

    def __init__(
        self,
        connection: str,
        group: Group = Group.MEDIUM,
        *,
        home: GeoOrigin = DEFAULT_HOME,
        system_id: int = 1,
        component_id: int = mavlink.MAV_COMP_ID_AUTOPILOT1,
        time_fn: Callable[[], float] = time.monotonic,
        speed_scale: float = 1.0,
        config: CopterConfig | None = None,
        pump_servo: int = 9,
        pump_pwm_on_threshold: int = 1500,
        pump_relay: int = 0,
        prearm_ok: bool = True,
        physics_dt_s: float = 0.02,
        outputs: Sequence[str] = (),
    ) -> None:
        self.connection = connection
        self.outputs = list(outputs)
        """Further `udpout:HOST:PORT` links that hear the same stream (SITL's `--out`)."""
        for o in self.outputs:
            if not o.startswith("udpout:"):
                raise ValueError(f"an extra output must be udpout:HOST:PORT (it sends first), got {o!r}")
        self.group = Group(group)
        self.home_origin = home
        self.system_id = system_id
        self.component_id = component_id
        self.speed_scale = speed_scale
        self.pump_servo = pump_servo
        self.pump_pwm_on_threshold = pump_pwm_on_threshold
        self.pump_relay = pump_relay
        self.physics_dt_s = physics_dt_s
        self.wind: tuple[float, float] = (0.0, 0.0)
        """(direction the wind comes from, deg -180..180; speed m/s) sent as WIND, once requested."""
        self._time_fn = time_fn
        self._model = CopterModel(config or CopterConfig.from_group(self.group), prearm_ok=prearm_ok)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._link: _Fanout | None = None
        self._mav: mavlink.MAVLink | None = None
        self._periods_s = dict(_DEFAULT_PERIODS_S)
        self._next_due: dict[int, float] = {}
        self._t0 = 0.0
        self._servo_pwm: dict[int, int] = {}
        self._last_flags: tuple[bool, int, int] | None = None
        self.command_log: list[CommandRecord] = []
        """Every command answered, in order (bounded to the last 1000)."""
        self.position_targets_received = 0
        self._params: dict[str, tuple[float, int]] = {}
        self._init_params()

    # -- lifetime --------------------------------------------------------------------

    def start(self) -> "MavlinkVehicleEmulator":
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        self._link = _Fanout([_UdpEndpoint(c) for c in [self.connection, *self.outputs]])
        self._mav = mavlink.MAVLink(self._link, srcSystem=self.system_id, srcComponent=self.component_id)
        self._mav.robust_parsing = True  # garbage on the port becomes BAD_DATA, not an exception
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"mavlink-emulator[{self.connection}]", daemon=True)
        self._thread.start()
        log.info("emulator %s (%s) on %s", self.group.key, "ArduCopter %d.%d.%d" % FIRMWARE_VERSION, self.connection)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        if self._link is not None:
            self._link.close()
            self._link = None

    def __enter__(self) -> "MavlinkVehicleEmulator":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- what tests read and poke ----------------------------------------------------

    @property
    def state(self) -> EmulatorState:
        with self._lock:
            s: CopterState = self._model.snapshot()
        return EmulatorState(
            position_enu=s.position_enu,
            velocity_enu=s.velocity_enu,
            mode=s.mode,
            armed=s.armed,
            landed=s.landed,
            water_l=s.water_l,
            pump_on=s.pump_on,
            spraying=s.spraying,
            battery_pct=s.battery_pct,
            home_enu=(s.home_east_m, s.home_north_m, s.home_up_m),
            time_s=s.time_s,
        )

    def refill(self) -> None:
        with self._lock:
            self._model.refill()

    @property
    def servo_pwm(self) -> dict[int, int]:
        with self._lock:
            return dict(self._servo_pwm)

    # -- the thread ------------------------------------------------------------------

    def _run(self) -> None:
        assert self._link is not None and self._mav is not None
        self._t0 = last = self._time_fn()
        try:
            while not self._stop.is_set():
                for data in self._link.read(timeout_s=0.005):
                    self._receive(data)
                now = self._time_fn()
                if now - last >= self.physics_dt_s:
                    # Cap one catch-up at 0.5 s so a stalled thread does not teleport the vehicle.
                    self._advance(min(now - last, 0.5) * self.speed_scale)
                    last = now
                self._send_due(now)
        except Exception:
            log.exception("emulator thread crashed")
            raise

    def _advance(self, dt_s: float) -> None:
        with self._lock:
            while dt_s > 1e-9:
                h = min(dt_s, self.physics_dt_s)
                self._model.step(h)
                dt_s -= h

    def _receive(self, data: bytes) -> None:
        assert self._mav is not None
        try:
            msgs = self._mav.parse_buffer(data) or []
        except mavlink.MAVError as e:
            log.debug("unparsable datagram: %s", e)
            return
        for msg in msgs:
            try:
                self._handle(msg)
            except Exception:
                # One bad message must not kill the vehicle; log it and carry on.
                log.exception("handling %s failed", msg.get_type())

    # -- incoming messages -----------------------------------------------------------

    def _for_me(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.system_id) and target_component in (0, self.component_id)

    def _handle(self, msg: mavlink.MAVLink_message) -> None:
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_me(msg.target_system, msg.target_component):
                self._handle_command(msg, kind)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_me(msg.target_system, msg.target_component):
                self._handle_local_target(msg)
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
            if self._for_me(msg.target_system, msg.target_component):
                self._handle_global_target(msg)
        elif kind == "SET_MODE":
            if msg.target_system in (0, self.system_id):
                with self._lock:
                    result = self._model.set_mode(msg.custom_mode)
                self._record(mavlink.MAV_CMD_DO_SET_MODE, "SET_MODE", (float(msg.base_mode), float(msg.custom_mode)), result)
        elif kind == "PARAM_REQUEST_READ":
            if self._for_me(msg.target_system, msg.target_component):
                self._handle_param_read(msg)
        elif kind == "PARAM_REQUEST_LIST":
            if self._for_me(msg.target_system, msg.target_component):
                for name in self._params:
                    self._send_param(name)
        elif kind == "PARAM_SET":
            if self._for_me(msg.target_system, msg.target_component):
                self._handle_param_set(msg)
        # HEARTBEAT from the client and everything else: nothing to do.

    def _handle_command(self, msg: mavlink.MAVLink_message, via: str) -> None:
        cmd = msg.command
        params = (msg.param1, msg.param2, msg.param3, msg.param4)
        if via == "COMMAND_LONG":
            params += (msg.param5, msg.param6, msg.param7)
        else:
            params += (float(msg.x), float(msg.y), msg.z)
        result = self._dispatch(cmd, via, msg, params)
        self._record(cmd, via, params, result)
        assert self._mav is not None
        self._mav.command_ack_send(
            cmd, int(result), progress=0, result_param2=0,
            target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent(),
        )
        self._send_state_if_changed()

    def _dispatch(self, cmd: int, via: str, msg: mavlink.MAVLink_message, p: tuple[float, ...]) -> CommandResult:
        m = self._model
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            with self._lock:
                if p[0] >= 0.5:
                    return m.arm(force=abs(p[1] - ARM_FORCE_MAGIC) < 0.5)
                return m.disarm(force=abs(p[1] - DISARM_FORCE_MAGIC) < 0.5)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            with self._lock:
                return m.set_mode(int(p[1]))
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            with self._lock:
                return m.takeoff(p[6])  # param7 (COMMAND_INT: z): metres above home
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            with self._lock:
                return m.set_mode(CopterMode.LAND)
        if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            with self._lock:
                return m.set_mode(CopterMode.RTL)
        if cmd == mavlink.MAV_CMD_DO_REPOSITION:
            if via != "COMMAND_INT":
                # ArduCopter only handles DO_REPOSITION as COMMAND_INT (the integer lat/lon).
                return CommandResult.DENIED
            enu = self._global_to_local(msg.x / 1e7, msg.y / 1e7, msg.z, msg.frame)
            if enu is None:
                return CommandResult.DENIED
            with self._lock:
                return m.reposition(*enu, change_mode=bool(int(p[1]) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE))
        if cmd == mavlink.MAV_CMD_DO_SET_SERVO:
            servo, pwm = int(p[0]), int(p[1])
            with self._lock:
                self._servo_pwm[servo] = pwm
                if servo == self.pump_servo:
                    m.set_pump(pwm >= self.pump_pwm_on_threshold)
            return CommandResult.ACCEPTED
        if cmd == mavlink.MAV_CMD_DO_SET_RELAY:
            if int(p[0]) == self.pump_relay:
                with self._lock:
                    m.set_pump(int(p[1]) == 1)
            return CommandResult.ACCEPTED
        if cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            with self._lock:
                return m.set_speed(p[1])
        if cmd == mavlink.MAV_CMD_DO_SET_HOME:
            with self._lock:
                if p[0] >= 0.5:
                    return m.set_home(m.east_m, m.north_m, m.up_m)
                e, n, u = global_to_enu(p[4] if via == "COMMAND_LONG" else p[4] / 1e7,
                                        p[5] if via == "COMMAND_LONG" else p[5] / 1e7, p[6], self.home_origin)
                return m.set_home(e, n, u)
        if cmd == mavlink.MAV_CMD_DO_FLIGHTTERMINATION:
            with self._lock:
                return m.disarm(force=True) if p[0] >= 0.5 else CommandResult.ACCEPTED
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            if interval_us < 0:
                self._periods_s.pop(msg_id, None)  # -1: stop sending it
            elif interval_us == 0:
                if msg_id in _DEFAULT_PERIODS_S:
                    self._periods_s[msg_id] = _DEFAULT_PERIODS_S[msg_id]
            elif msg_id in _DEFAULT_PERIODS_S or msg_id in _ON_REQUEST_IDS:
                self._periods_s[msg_id] = interval_us / 1e6
            return CommandResult.ACCEPTED
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return CommandResult.ACCEPTED if self._send_by_id(int(p[0])) else CommandResult.UNSUPPORTED
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_autopilot_version()
            return CommandResult.ACCEPTED
        if cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            self._send_home()
            return CommandResult.ACCEPTED
        return CommandResult.UNSUPPORTED

    def _global_to_local(self, lat_deg: float, lon_deg: float, alt_m: float, frame: int) -> tuple[float, float, float] | None:
        e, n, _ = global_to_enu(lat_deg, lon_deg, self.home_origin.amsl_m, self.home_origin)
        if frame in _FRAMES_AMSL:
            return e, n, alt_m - self.home_origin.amsl_m
        if frame in _FRAMES_REL:
            return e, n, self._model.home[2] + alt_m
        return None

    def _handle_local_target(self, msg: mavlink.MAVLink_message) -> None:
        self.position_targets_received += 1
        mask = msg.type_mask
        with self._lock:
            m = self._model
            if msg.coordinate_frame in (mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
                base = (m.north_m, m.east_m, -m.up_m)
            else:
                base = (0.0, 0.0, 0.0)  # LOCAL_NED: about the EKF origin = the original home
            if not mask & _IGNORE_POS:
                north, east, down = base[0] + msg.x, base[1] + msg.y, base[2] + msg.z
                m.set_position_target(east, north, -down)
            elif not mask & _IGNORE_VEL:
                # BODY frames would rotate by yaw; the model flies nose-along-track, so treat as NED.
                m.set_velocity_target(msg.vy, msg.vx, -msg.vz)

    def _handle_global_target(self, msg: mavlink.MAVLink_message) -> None:
        self.position_targets_received += 1
        mask = msg.type_mask
        if not mask & _IGNORE_POS:
            enu = self._global_to_local(msg.lat_int / 1e7, msg.lon_int / 1e7, msg.alt, msg.coordinate_frame)
            if enu is not None:
                with self._lock:
                    self._model.set_position_target(*enu)
        elif not mask & _IGNORE_VEL:
            with self._lock:
                self._model.set_velocity_target(msg.vy, msg.vx, -msg.vz)

    # -- parameters ------------------------------------------------------------------

    def _init_params(self) -> None:
        cfg = self._model.config
        real, i32, i16, i8 = (mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32,
                              mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_INT8)
        self._params = {
            "WPNAV_SPEED": (cfg.max_speed_mps * 100.0, real),
            "WPNAV_SPEED_UP": (cfg.climb_rate_mps * 100.0, real),
            "WPNAV_SPEED_DN": (cfg.descent_rate_mps * 100.0, real),
            "RTL_ALT": (cfg.rtl_alt_m * 100.0, i32),
            "LAND_SPEED": (cfg.descent_rate_mps * 100.0, i16),
            "DISARM_DELAY": (cfg.disarm_delay_s, i8),
            "SYSID_THISMAV": (float(self.system_id), i16),
            "SYSID_MYGCS": (255.0, i16),
            "FS_GCS_ENABLE": (0.0, i8),
        }

    def _send_param(self, name: str) -> None:
        assert self._mav is not None
        value, ptype = self._params[name]
        index = list(self._params).index(name)
        self._mav.param_value_send(name.encode(), value, ptype, len(self._params), index)

    def _handle_param_read(self, msg: mavlink.MAVLink_message) -> None:
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
        if msg.param_index >= 0 and not name:
            names = list(self._params)
            if msg.param_index < len(names):
                self._send_param(names[msg.param_index])
        elif name in self._params:
            self._send_param(name)
        # Unknown names get no answer, as ArduPilot does; MAVSDK then times out.

    def _handle_param_set(self, msg: mavlink.MAVLink_message) -> None:
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
        if name not in self._params:
            return
        _, ptype = self._params[name]
        self._params[name] = (float(msg.param_value), ptype)
        with self._lock:
            if name == "WPNAV_SPEED":
                self._model.set_speed(msg.param_value / 100.0)
            elif name == "RTL_ALT":
                self._model.rtl_alt_m = msg.param_value / 100.0
        self._send_param(name)

    # -- outgoing messages -----------------------------------------------------------

    def _record(self, command: int, via: str, params: tuple[float, ...], result: CommandResult) -> None:
        self.command_log.append(CommandRecord(command, via, tuple(float(x) for x in params), result))
        del self.command_log[:-1000]
        log.debug("command %d via %s %s -> %s", command, via, params, result.name)

    def _send_due(self, now: float) -> None:
        for msg_id, period in list(self._periods_s.items()):
            due = self._next_due.get(msg_id, now)
            if now >= due:
                self._send_by_id(msg_id)
                # Schedule from the due time (no drift) unless we fell far behind.
                self._next_due[msg_id] = due + period if now - due < period else now + period
        self._send_state_if_changed()

    def _send_state_if_changed(self) -> None:
        with self._lock:
            flags = (self._model.armed, int(self._model.mode), int(self._model.landed_state))
        if flags != self._last_flags:
            self._last_flags = flags
            self._send_heartbeat()
            self._send_extended_sys_state()

    def _send_by_id(self, msg_id: int) -> bool:
        senders: dict[int, Callable[[], None]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._send_heartbeat,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._send_home,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._send_global_position,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._send_local_position,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._send_attitude,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: self._send_vfr_hud,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._send_sys_status,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._send_battery_status,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._send_gps_raw,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._send_extended_sys_state,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._send_autopilot_version,
            mavlink.MAVLINK_MSG_ID_WIND: self._send_wind,
            mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: self._send_servo_output,
        }
        sender = senders.get(msg_id)
        if sender is None:
            return False
        sender()
        return True

    def _snap(self) -> CopterState:
        with self._lock:
            return self._model.snapshot()

    def _boot_ms(self) -> int:
        return int(self._snap().time_s * 1000) & 0xFFFFFFFF

    def _send_servo_output(self) -> None:
        """SERVO_OUTPUT_RAW of port 0 (servos 1-16, MAVLink 2's extension fields): what a second
        client reads the pump from. Unset servos read 0, as ArduPilot's disabled outputs."""
        assert self._mav is not None
        s = self._snap()
        pwm = self.servo_pwm
        self._mav.servo_output_raw_send(int(s.time_s * 1e6) & 0xFFFFFFFF, 0, *(pwm.get(i, 0) for i in range(1, 17)))

    def _send_wind(self) -> None:
        assert self._mav is not None
        direction, speed = self.wind
        self._mav.wind_send(direction, speed, 0.0)

    def _send_heartbeat(self) -> None:
        assert self._mav is not None
        s = self._snap()
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if s.mode in (CopterMode.GUIDED, CopterMode.RTL, CopterMode.LAND):
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if s.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_ACTIVE if s.armed else mavlink.MAV_STATE_STANDBY
        self._mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, int(s.mode), status)

    def _send_home(self) -> None:
        assert self._mav is not None
        s = self._snap()
        lat, lon, amsl = enu_to_global(s.home_east_m, s.home_north_m, s.home_up_m, self.home_origin)
        self._mav.home_position_send(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(amsl * 1000)),
            s.home_north_m, s.home_east_m, -s.home_up_m, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
        )

    def _send_global_position(self) -> None:
        assert self._mav is not None
        s = self._snap()
        lat, lon, amsl = enu_to_global(s.east_m, s.north_m, s.up_m, self.home_origin)
        self._mav.global_position_int_send(
            self._boot_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(amsl * 1000)),
            int(round((s.up_m - s.home_up_m) * 1000)),
            int(round(s.vel_north_mps * 100)), int(round(s.vel_east_mps * 100)), int(round(-s.vel_up_mps * 100)),
            int(round(s.yaw_deg * 100)) % 36000,
        )

    def _send_local_position(self) -> None:
        assert self._mav is not None
        s = self._snap()
        self._mav.local_position_ned_send(self._boot_ms(), s.north_m, s.east_m, -s.up_m,
                                          s.vel_north_mps, s.vel_east_mps, -s.vel_up_mps)

    def _send_attitude(self) -> None:
        assert self._mav is not None
        s = self._snap()
        yaw = math.radians(s.yaw_deg)
        self._mav.attitude_send(self._boot_ms(), 0.0, 0.0, yaw if yaw <= math.pi else yaw - 2 * math.pi, 0.0, 0.0, 0.0)

    def _send_vfr_hud(self) -> None:
        assert self._mav is not None
        s = self._snap()
        throttle = 0 if s.landed else 45
        self._mav.vfr_hud_send(s.ground_speed_mps, s.ground_speed_mps, int(s.yaw_deg) % 360, throttle,
                               self.home_origin.amsl_m + s.up_m, s.vel_up_mps)

    def _battery_voltage_v(self, pct: float) -> float:
        return 14.0 + 2.8 * pct / 100.0  # a 4S pack, 3.5 to 4.2 V a cell

    def _send_sys_status(self) -> None:
        assert self._mav is not None
        s = self._snap()
        health = _SENSORS if self._model.prearm_ok else _SENSORS & ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        current_ca = 1500 if (s.armed and not s.landed) else (200 if s.armed else 50)
        self._mav.sys_status_send(_SENSORS, _SENSORS, health, 250, int(self._battery_voltage_v(s.battery_pct) * 1000),
                                  current_ca, int(s.battery_pct), 0, 0, 0, 0, 0, 0)

    def _send_battery_status(self) -> None:
        assert self._mav is not None
        s = self._snap()
        voltages = [int(self._battery_voltage_v(s.battery_pct) * 1000)] + [0xFFFF] * 9
        current_ca = 1500 if (s.armed and not s.landed) else (200 if s.armed else 50)
        self._mav.battery_status_send(0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500,
                                      voltages, current_ca, int((100.0 - s.battery_pct) * 50), -1, int(s.battery_pct))

    def _send_gps_raw(self) -> None:
        assert self._mav is not None
        s = self._snap()
        lat, lon, amsl = enu_to_global(s.east_m, s.north_m, s.up_m, self.home_origin)
        cog = int(round(s.yaw_deg * 100)) % 36000
        self._mav.gps_raw_int_send(int(s.time_s * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX,
                                   int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(amsl * 1000)),
                                   80, 120, int(s.ground_speed_mps * 100), cog, 14)

    def _send_extended_sys_state(self) -> None:
        assert self._mav is not None
        s = self._snap()
        self._mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, int(s.landed_state))

    def _send_autopilot_version(self) -> None:
        assert self._mav is not None
        major, minor, patch = FIRMWARE_VERSION
        sw = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
        self._mav.autopilot_version_send(_CAPABILITIES, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                         0x1209, 0x5740, 0x0123456789ABCDEF)


# ---------------------------------------------------------------------------------------
# CLI: `firefleet sim vehicle --listen udp:127.0.0.1:14550 --group medium`
# ---------------------------------------------------------------------------------------


def connection_for_cli(address: str) -> str:
    """`udp:HOST:PORT` (the CLI's form, like SITL's `--out udp:`) -> pymavlink `udpout:HOST:PORT`.

    `udpout:`/`udpin:` are passed through unchanged for whoever wants the other direction.
    """
    kind, _, rest = address.partition(":")
    if kind == "udp":
        return f"udpout:{rest}"
    if kind in ("udpout", "udpin"):
        return address
    raise ValueError(f"unsupported address {address!r}: expected udp:HOST:PORT, udpout:HOST:PORT or udpin:HOST:PORT")


def build_parser(prog: str = "firefleet sim vehicle") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description=(
            "Run an ArduCopter-like MAVLink vehicle emulator until Ctrl-C. "
            "It SENDS its MAVLink stream to the --listen address (as ArduPilot SITL's "
            "`--out udp:HOST:PORT` does), so a client listening there hears it: e.g. with "
            "--listen udp:127.0.0.1:14550 point the agent (MAVSDK) at udpin://127.0.0.1:14550 "
            "or udpin://0.0.0.0:14550. Replies from the client come back to the emulator's port."
        ),
    )
    parser.add_argument(
        "--listen", default="udp:127.0.0.1:14550", metavar="udp:HOST:PORT",
        help="where the client listens; the emulator sends there (default %(default)s). "
             "udpin:HOST:PORT instead makes the emulator bind HOST:PORT and wait for a client "
             "using udpout://HOST:PORT.",
    )
    parser.add_argument("--group", default="medium", choices=[g.key for g in Group],
                        help="capability group: speed and water (default %(default)s)")
    parser.add_argument("--home", default=f"{DEFAULT_HOME.lat_deg},{DEFAULT_HOME.lon_deg},{DEFAULT_HOME.amsl_m}",
                        metavar="LAT,LON,AMSL", help="home position (default %(default)s, SITL's CMAC)")
    parser.add_argument("--speed-scale", type=float, default=1.0, help="simulated seconds per real second (default 1)")
    parser.add_argument("--out", action="append", default=[], metavar="udp:HOST:PORT",
                        help="a further client that hears the same stream (repeatable), as SITL's --out: e.g. "
                             "`firefleet sim bridge --mavlink udpin:HOST:PORT` for a drone flown by its own agent")
    parser.add_argument("--world", metavar="AGENT_ID", default="",
                        help="join a simulation world (`firefleet sim world`) as this drone's vehicle bridge "
                             "(sim/vehicle_bridge.py): its water lands on the world's fire and the agent's "
                             "[sensors] fire = \"world\" reads the world's fire under it; stops when the world ends")
    from sim.bridge_cli import add_world_arguments

    add_world_arguments(parser)
    parser.add_argument("--log-level", default="INFO", help="logging level (default %(default)s)")
    return parser


def main(argv: Sequence[str] | None = None, prog: str = "firefleet sim vehicle") -> int:
    """Run the emulator until Ctrl-C (SIGINT); returns the exit status."""
    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    lat, lon, amsl = (float(x) for x in args.home.split(","))
    emulator = MavlinkVehicleEmulator(
        connection_for_cli(args.listen), Group.parse(args.group),
        home=GeoOrigin(lat, lon, amsl), speed_scale=args.speed_scale,
        outputs=[connection_for_cli(o) for o in args.out],
    )
    from shared.cliutil import stop_on_signals

    stop = stop_on_signals()
    if args.world:
        return _run_bridged(emulator, args, prog, stop)
    with emulator:
        log.info("sending MAVLink to %s; Ctrl-C to stop", args.listen)
        while not stop.wait(1.0):
            pass
        log.info("stopping")
    return 0


def _run_bridged(emulator: MavlinkVehicleEmulator, args: argparse.Namespace, prog: str, stop: threading.Event) -> int:
    """The emulator with its vehicle bridge in this process (it reads the emulator object)."""
    from sim.bridge_cli import run_bridge
    from sim.vehicle_bridge import EmulatorProbe

    with emulator:
        log.info("sending MAVLink to %s; bridging %s to the simulation world", args.listen, args.world)
        return run_bridge(EmulatorProbe(emulator), args.world, args, prog, stop)


if __name__ == "__main__":
    raise SystemExit(main())
