"""One real vehicle in the runtime's array shape (N = 1): the bridge from the batched runtime
to an async `Vehicle` backend (MAVSDK/ArduPilot, or the simulated one).

The runtime reads `pos_en`, `vel_en`, `water_l`, `home_en` (and `battery_pct`, which turns
on the battery failsafe) and calls `command_velocity`, `command_spray` and `refill`. Here
those calls only record what is wanted; `apply(action)` sends it to the vehicle once per
decision step, and `refresh()` copies the latest telemetry into the arrays every tick.

The vehicle's coroutines run on their own event loop in one thread (`VehicleLoop`), because
MAVSDK's asyncio API must stay on one loop while the agent's loop is synchronous; every
call waits with a timeout. Long manoeuvres (take off, land) run in the background and the
adapter sends no setpoints while one is in flight, so a velocity setpoint never cuts a
takeoff short or pulls an RTL/LAND back into GUIDED.

Frames: the backend's ENU origin is the vehicle's home at connect time; the runtime works
about the incident origin. `home_en` (the configured home) is the offset between the two.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import threading
import time
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

import numpy as np

from edge_agent.failsafe import FailsafeAction, Geofence
from edge_agent.vehicle.base import FlightMode, Telemetry, Vehicle, VehicleTimeout
from shared.clock import Clock
from shared.errors import VehicleError
from shared.groups import CAPABILITIES, Group

log = logging.getLogger(__name__)

T = TypeVar("T")


class VehicleLoop:
    """An asyncio event loop in its own thread; `call` runs a coroutine there with a timeout."""

    def __init__(self, name: str = "vehicle-loop") -> None:
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._started = False

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_forever()

    def start(self) -> "VehicleLoop":
        if not self._started:
            self._thread.start()
            self._started = True
        return self

    def submit(self, coro: Coroutine[Any, Any, T]) -> concurrent.futures.Future[T]:
        """Start `coro` on the loop; the caller checks the future later."""
        return asyncio.run_coroutine_threadsafe(coro, self._loop)

    def call(self, coro: Coroutine[Any, Any, T], timeout_s: float,
             on_wait: Callable[[], object] | None = None) -> T:
        """Run `coro` on the loop and wait for it, at most `timeout_s` (then cancel it).

        `on_wait` is called about every half second while waiting: a long call (connect,
        takeoff) still feeds the systemd watchdog."""
        fut = self.submit(coro)
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                left = deadline - time.monotonic()
                try:
                    return fut.result(max(0.0, min(left, 0.5)) if on_wait is not None else timeout_s)
                except concurrent.futures.TimeoutError:
                    if on_wait is None or left <= 0.5:
                        raise
                    on_wait()
        except concurrent.futures.TimeoutError:
            fut.cancel()
            raise VehicleTimeout(f"vehicle call did not finish within {timeout_s:.1f} s") from None

    def close(self, timeout_s: float = 5.0) -> None:
        if self._started:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout_s)
            self._started = False
        if not self._loop.is_running():
            self._loop.close()

    def __enter__(self) -> "VehicleLoop":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


class SingleVehicleArray:
    """What `AgentRuntime` needs of its vehicles, for one `Vehicle` (N = 1)."""

    def __init__(
        self,
        vehicle: Vehicle,
        loop: VehicleLoop,
        group: Group,
        home_en: tuple[float, float] = (0.0, 0.0),
        *,
        takeoff_alt_m: float = 20.0,
        fence: Geofence | None = None,
        call_timeout_s: float = 10.0,
        home_radius_m: float = 30.0,
        clock: Clock | None = None,
        max_extrapolation_s: float = 0.5,
    ) -> None:
        self.vehicle = vehicle
        self.loop = loop
        self.clock = clock
        """The clock that stamps the vehicle's telemetry (for the position's age); None: age 0."""
        self.max_extrapolation_s = max_extrapolation_s
        self.group = Group(group)
        cap = CAPABILITIES[self.group]
        self.takeoff_alt_m = float(fence.clip_up(takeoff_alt_m)) if fence is not None else float(takeoff_alt_m)
        self.call_timeout_s = call_timeout_s
        self.home_radius_m = home_radius_m
        self.home_en = np.array([home_en], dtype=np.float64)
        self.pos_en = self.home_en.copy()
        self.vel_en = np.zeros((1, 2))
        self.alt = np.zeros(1)
        self.water_l = np.array([cap.water_capacity_l])
        self.battery_pct = np.full(1, np.nan)
        """NaN until the autopilot reports it (the battery rule skips NaN)."""
        self.max_speed_mps = np.array([cap.max_speed_mps])
        self.water_capacity_l = np.array([cap.water_capacity_l])
        self.telemetry: Telemetry | None = None
        self._want_vel = np.zeros(2)
        self._want_spray = False
        self._pump_on: bool | None = None
        self._busy: concurrent.futures.Future[None] | None = None
        self._busy_what = ""
        self._mode_sent: FailsafeAction | None = None
        self.auto_takeoff = True
        """Take off again when the failsafe lets it fly and it is on the ground (after an RTL)."""
        self.errors = 0
        self.setpoints_sent = 0

    def __len__(self) -> int:
        return 1

    # -- lifecycle ---------------------------------------------------------------------
    def connect(self, timeout_s: float = 30.0, on_wait: Callable[[], object] | None = None) -> None:
        self.loop.call(self.vehicle.connect(timeout_s=timeout_s), timeout_s + 5.0, on_wait)
        self.refresh()

    def takeoff(self, timeout_s: float = 60.0, on_wait: Callable[[], object] | None = None) -> None:
        """Arm and climb to the takeoff altitude; blocks until there (or raises VehicleError)."""
        self.loop.call(self.vehicle.takeoff(self.takeoff_alt_m, timeout_s=timeout_s), timeout_s + 5.0, on_wait)
        self.refresh()

    def safe_stop(self, action: FailsafeAction, timeout_s: float = 10.0,
                  on_wait: Callable[[], object] | None = None) -> bool:
        """Leave a flying vehicle in RTL or LAND (`action`), pump off, before the agent exits.

        Nothing flies the vehicle after this: in GUIDED it would hover (BRAKE) until its
        battery ran out. Returns True once telemetry shows the mode, or the vehicle is on the
        ground; False if it could not be confirmed within `timeout_s` (logged: the operator
        must take over). Any manoeuvre in flight (a takeoff) is cancelled first."""
        action = FailsafeAction(int(action))
        if action not in (FailsafeAction.RTL, FailsafeAction.LAND):
            raise ValueError(f"safe_stop takes RTL or LAND, not {action.name}")
        want = FlightMode.RTL if action == FailsafeAction.RTL else FlightMode.LAND
        if self._busy is not None and not self._busy.done():
            self._busy.cancel()
        self._busy = None
        try:
            self._pump(False)
        except Exception:  # the pump must not keep the vehicle from its RTL
            log.exception("pump off on stop")
        deadline = time.monotonic() + timeout_s
        fut: concurrent.futures.Future[None] | None = None
        while True:
            try:
                t = self.refresh()
            except VehicleError as e:
                log.warning("safe stop: telemetry: %s", e)
                t = self.telemetry
            if t is not None and (t.mode in (want, FlightMode.LAND) or not t.in_air):
                if fut is not None and not fut.done():
                    fut.cancel()  # land() would wait for touchdown; the mode is what matters
                log.info("safe stop: vehicle in %s (%s)", t.mode.name, "in the air" if t.in_air else "on the ground")
                return True
            if fut is None or fut.done():
                if fut is not None:
                    try:
                        fut.result()
                    except (VehicleError, concurrent.futures.CancelledError) as e:
                        self.errors += 1
                        log.warning("safe stop: %s failed: %s; retrying", want.name, e)
                if time.monotonic() >= deadline:
                    break
                log.info("safe stop: commanding %s", want.name)
                left = max(1.0, deadline - time.monotonic())
                fut = self.loop.submit(self.vehicle.return_to_launch(timeout_s=left) if want == FlightMode.RTL
                                       else self.vehicle.land(timeout_s=left))
            if time.monotonic() >= deadline:
                break
            if on_wait is not None:
                on_wait()
            time.sleep(0.1)
        if fut is not None and not fut.done():
            fut.cancel()
        log.error("safe stop: the vehicle did not confirm %s within %.0f s: take over with the RC or a GCS",
                  want.name, timeout_s)
        return False

    def close(self) -> None:
        if self._busy is not None and not self._busy.done():
            self._busy.cancel()
        try:
            self.loop.call(self.vehicle.close(), 10.0)
        except VehicleError as e:
            log.warning("vehicle close: %s", e)

    # -- what the runtime reads ---------------------------------------------------------
    def refresh(self) -> Telemetry:
        """Copy the latest telemetry into the arrays (incident frame).

        The position is carried forward by the velocity over the sample's age (at 10 Hz up
        to 0.1 s, a metre at 10 m/s): the fence clip starts from where the drone is now."""
        t = self.loop.call(self.vehicle.telemetry(), self.call_timeout_s)
        self.telemetry = t
        if np.isfinite(t.east_m) and np.isfinite(t.north_m):
            age = 0.0
            if self.clock is not None and np.isfinite(t.time_s):
                age = min(max(self.clock.now() - t.time_s, 0.0), self.max_extrapolation_s)
            self.pos_en[0] = self.home_en[0] + (t.east_m + t.vel_east_mps * age, t.north_m + t.vel_north_mps * age)
        self.vel_en[0] = (t.vel_east_mps, t.vel_north_mps)
        self.alt[0] = t.up_m
        self.water_l[0] = t.water_l
        self.battery_pct[0] = t.battery_pct
        self._check_busy()
        return t

    # -- what the runtime commands -------------------------------------------------------
    def command_velocity(self, vel_en: np.ndarray) -> None:
        v = np.asarray(vel_en, dtype=np.float64).reshape(1, 2)[0]
        speed = float(np.hypot(*v))
        limit = float(self.max_speed_mps[0])
        self._want_vel = v * min(1.0, limit / speed) if speed > 0 else np.zeros(2)

    def command_spray(self, on: np.ndarray) -> None:
        self._want_spray = bool(np.asarray(on, dtype=bool).reshape(1)[0])

    def refill(self, mask: np.ndarray) -> None:
        if not bool(np.asarray(mask, dtype=bool).reshape(1)[0]):
            return
        # ArduPilot knows nothing of the tank: the backend's estimate is reset to full.
        for name in ("refill_water", "refill"):
            fn = getattr(self.vehicle, name, None)
            if fn is not None:
                fn()
                break
        self.water_l[0] = self.water_capacity_l[0]

    # -- sending ---------------------------------------------------------------------------
    def _check_busy(self) -> None:
        if self._busy is not None and self._busy.done():
            try:
                self._busy.result()
            except (VehicleError, concurrent.futures.CancelledError) as e:
                self.errors += 1
                log.error("vehicle %s failed: %s", self._busy_what, e)
            except Exception:  # a backend bug in a background manoeuvre must not kill the agent loop
                self.errors += 1
                log.exception("vehicle %s raised", self._busy_what)
            self._busy = None

    def _start(self, what: str, coro: Coroutine[Any, Any, None]) -> None:
        log.info("vehicle: %s", what)
        self._busy_what = what
        self._busy = self.loop.submit(coro)

    @property
    def busy(self) -> bool:
        """A takeoff/land/RTL is in flight: no setpoints until it is done."""
        self._check_busy()
        return self._busy is not None

    def _send(self, coro: Coroutine[Any, Any, None], what: str) -> bool:
        try:
            self.loop.call(coro, self.call_timeout_s)
            return True
        except VehicleError as e:
            # One failed setpoint must not stop the agent: count, log, try again next step.
            self.errors += 1
            log.warning("vehicle %s failed: %s", what, e)
            return False

    def apply(self, action: FailsafeAction | int) -> None:
        """Send this decision step's commands for the failsafe `action` (runtime.failsafe_actions[0])."""
        action = FailsafeAction(int(action))
        if self.busy:
            return
        t = self.telemetry
        in_air = t is not None and t.in_air
        mode = t.mode if t is not None else FlightMode.UNKNOWN
        if action == FailsafeAction.LAND:
            self._pump(False)
            if in_air and mode != FlightMode.LAND:
                self._start("land", self.vehicle.land())
            return
        if action == FailsafeAction.RTL:
            self._pump(False)
            near_home = float(np.hypot(*(self.pos_en[0] - self.home_en[0]))) < self.home_radius_m
            if not in_air or mode in (FlightMode.RTL, FlightMode.LAND):
                return  # down already, or ArduPilot is finishing its RTL
            if near_home:
                # Over home: ArduPilot's own RTL descends and lands here (it armed here).
                self._start("return_to_launch", self.vehicle.return_to_launch())
                return
            self._fly(self._want_vel)  # the runtime's fence-filtered flight home
            return
        if not in_air:
            if action == FailsafeAction.HOLD or not self.auto_takeoff:
                return  # stay on the ground
            self._start(f"takeoff to {self.takeoff_alt_m:.0f} m", self.vehicle.takeoff(self.takeoff_alt_m))
            return
        self._fly(self._want_vel)  # HOLD: the runtime commanded zero
        self._pump(self._want_spray and action == FailsafeAction.NONE)

    def _fly(self, vel: np.ndarray) -> None:
        if self._send(self.vehicle.set_velocity(float(vel[0]), float(vel[1]), 0.0), "set_velocity"):
            self.setpoints_sent += 1

    def pump_off(self) -> None:
        """Switch the pump off if it may be on (the way out of a vehicle on the ground)."""
        self._pump(False)

    def _pump(self, on: bool) -> None:
        if self._pump_on == on:
            return
        if self._send(self.vehicle.spray(on), f"spray({'on' if on else 'off'})"):
            self._pump_on = on
