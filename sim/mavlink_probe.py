"""A real vehicle's position and tank, read from its own MAVLink stream (issue 10 item 5).

`MavlinkProbe` is the `sim.vehicle_bridge.VehicleProbe` for ArduPilot SITL and hardware: it
listens as a second MAVLink client beside the drone's agent (SITL's or MAVProxy's `--out
udp:HOST:PORT`, mavlink-router's extra UDP endpoint on the Pi, or the emulator's `outputs`) and
follows two messages:

* GLOBAL_POSITION_INT: latitude, longitude, altitude AMSL (the bridge converts them to the
  world's frame with the world's announced origin);
* SERVO_OUTPUT_RAW: the pump servo's PWM (`pump_servo`, ArduPilot's SERVOn_FUNCTION = 0 output
  that `MavsdkVehicle.spray` drives with DO_SET_SERVO). The tank is what `MavsdkVehicle`
  assumes too, since ArduPilot has no tank sensor: capacity minus pump-on time x the group's
  spray rate, integrated over the vehicle's own `time_usec` (so SITL's `--speedup` and link
  jitter do not bend it), and full again whenever the vehicle disarms on the ground (a refill at
  the base between sorties). A pump driven by a relay (DO_SET_RELAY) is not seen.

It asks for both streams (SET_MESSAGE_INTERVAL) once it hears the autopilot, and again every
few seconds until they arrive, because a second output's stream rates are not set by the first
client.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

from shared.groups import CAPABILITIES, Group
from sim.vehicle_bridge import VehicleSample

log = logging.getLogger(__name__)

_ON_GROUND = 1  # MAV_LANDED_STATE_ON_GROUND
_WRAP_US = 1 << 32  # SERVO_OUTPUT_RAW.time_usec is a uint32 (wraps after 71.6 min)


@dataclass
class ProbeCounters:
    positions: int = 0
    servo_samples: int = 0
    refills: int = 0
    stream_requests: int = 0
    time_jumps: int = 0
    """SERVO_OUTPUT_RAW samples whose time went backwards by more than a wrap explains (a reboot):
    no water is counted across them."""


class ProbeTimeout(TimeoutError):
    """No position from the vehicle in time: wrong port, no `--out` for this client, or no GPS fix."""


class MavlinkProbe:
    def __init__(self, connection: str, group: Group, *, pump_servo: int = 9, pump_on_pwm_threshold: int = 1500,
                 rate_hz: float = 10.0, first_fix_timeout_s: float = 30.0, source_system: int = 254,
                 source_component: int = 190) -> None:
        """`connection`: pymavlink's form, e.g. `udpin:127.0.0.1:14551` (listen where the vehicle's
        second output sends). `source_system`/`source_component` identify this client on the link
        (default a ground observer, 254/190, apart from the agent's MAVSDK 1/195)."""
        if not 1 <= pump_servo <= 16:
            raise ValueError(f"pump_servo must be 1..16 (SERVO_OUTPUT_RAW port 0), got {pump_servo}")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.connection = connection
        self.capability = CAPABILITIES[Group(group)]
        self.pump_servo = pump_servo
        self.pump_on_pwm_threshold = pump_on_pwm_threshold
        self.rate_hz = rate_hz
        self.first_fix_timeout_s = first_fix_timeout_s
        self.counters = ProbeCounters()
        self._source = (source_system, source_component)
        self._lock = threading.Lock()
        self._fix = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn = None
        self._position: tuple[float, float, float] | None = None
        self._water_l = self.capability.water_capacity_l
        self._last_servo: tuple[int, bool] | None = None  # (time_usec, pump on) of the previous sample
        self._armed: bool | None = None
        self._landed_state = 0
        self._target: tuple[int, int] | None = None
        self._streams_seen: set[str] = set()

    # -- lifetime --------------------------------------------------------------------
    def start(self) -> "MavlinkProbe":
        from pymavlink import mavutil

        if self._thread is not None:
            raise RuntimeError("probe already started")
        self._conn = mavutil.mavlink_connection(self.connection, source_system=self._source[0],
                                                source_component=self._source[1], dialect="ardupilotmega")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"mavlink-probe[{self.connection}]", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> "MavlinkProbe":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the VehicleProbe protocol ---------------------------------------------------
    def sample(self) -> VehicleSample:
        """The latest position and tank; waits (bounded) for the first position."""
        if not self._fix.wait(self.first_fix_timeout_s):
            raise ProbeTimeout(f"no GLOBAL_POSITION_INT on {self.connection} within {self.first_fix_timeout_s:g} s "
                               "(is the vehicle's second output pointed here, and has it a GPS fix?)")
        with self._lock:
            assert self._position is not None
            lat, lon, amsl = self._position
            return VehicleSample(lat, lon, amsl, self._water_l)

    # -- the reader thread -----------------------------------------------------------
    def _run(self) -> None:
        next_request = 0.0
        while not self._stop.is_set():
            msg = self._conn.recv_match(blocking=True, timeout=0.1)
            if msg is not None:
                self._on(msg)
            now = time.monotonic()
            if self._target is not None and len(self._streams_seen) < 2 and now >= next_request:
                self._request_streams()
                next_request = now + 3.0

    def _request_streams(self) -> None:
        from pymavlink import mavutil

        sysid, compid = self._target
        interval_us = int(1e6 / self.rate_hz)
        for msg_id in (mavutil.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavutil.mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW):
            self._conn.mav.command_long_send(sysid, compid, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                             msg_id, interval_us, 0, 0, 0, 0, 0)
        self.counters.stream_requests += 1

    def _on(self, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() != 1 or msg.autopilot == 8:  # MAV_COMP_ID_AUTOPILOT1; 8: MAV_AUTOPILOT_INVALID (a GCS)
                return
            self._target = (msg.get_srcSystem(), msg.get_srcComponent())
            armed = bool(msg.base_mode & 128)  # MAV_MODE_FLAG_SAFETY_ARMED
            if self._armed and not armed and self._landed_state == _ON_GROUND:
                with self._lock:
                    self._water_l = self.capability.water_capacity_l
                self.counters.refills += 1
                log.info("%s: disarmed on the ground: tank assumed refilled", self.connection)
            self._armed = armed
        elif kind == "EXTENDED_SYS_STATE":
            self._landed_state = int(msg.landed_state)
        elif kind == "GLOBAL_POSITION_INT":
            with self._lock:
                self._position = (msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            self.counters.positions += 1
            self._streams_seen.add(kind)
            self._fix.set()
        elif kind == "SERVO_OUTPUT_RAW" and int(getattr(msg, "port", 0)) == 0:
            self._streams_seen.add(kind)
            self.counters.servo_samples += 1
            pwm = int(getattr(msg, f"servo{self.pump_servo}_raw", 0) or 0)
            on = pwm >= self.pump_on_pwm_threshold
            t = int(msg.time_usec)
            if self._last_servo is not None:
                t0, was_on = self._last_servo
                dt_us = t - t0
                if dt_us < 0:
                    dt_us += _WRAP_US
                    if dt_us > 60_000_000:  # not a wrap: the vehicle rebooted
                        self.counters.time_jumps += 1
                        dt_us = 0
                if was_on and dt_us > 0:
                    with self._lock:
                        self._water_l = max(0.0, self._water_l - self.capability.spray_rate_lps * dt_us * 1e-6)
            self._last_servo = (t, on)

    @property
    def water_l(self) -> float:
        with self._lock:
            return self._water_l

    def __repr__(self) -> str:
        pos = self._position
        where = "no fix" if pos is None else f"{pos[0]:.7f},{pos[1]:.7f},{pos[2]:.1f}"
        return f"MavlinkProbe({self.connection!r}, {where}, water {self._water_l:.1f} L)"
