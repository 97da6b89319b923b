"""Waiting at start for what may come up after the agent: the serial device, the autopilot,
the Zenoh router.

On a drone the Pi often boots before the flight controller is powered (a USB autopilot's
/dev/ttyACM0 appears only then; a UART's heartbeat starts only then), and the router may
come up after the agent. Exiting on each would burn through systemd restarts; instead every
such step is retried here with a growing, logged delay for `agent.startup_wait_s`, pinging
the systemd watchdog while it waits, and only then fails (exit 1: systemd restarts later).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

from shared.sd_notify import NULL_NOTIFIER, SystemdNotifier

log = logging.getLogger(__name__)

T = TypeVar("T")

_SERIAL_SCHEMES = ("serial://", "serial_flowcontrol://")


def serial_device_of(url: str) -> str | None:
    """The device path of a MAVSDK serial URL (`serial:///dev/serial0:921600` -> /dev/serial0);
    None for UDP/TCP URLs."""
    for scheme in _SERIAL_SCHEMES:
        if url.startswith(scheme):
            rest = url[len(scheme):]
            path, sep, baud = rest.rpartition(":")
            return path if sep and baud.isdigit() else rest
    return None


@dataclass
class StartupWait:
    """Retry policy of the start-up steps: bounded in total, logged on every attempt."""

    wait_s: float
    """Give up (re-raise the last error) after this many seconds of retrying one step."""
    stop: threading.Event = field(default_factory=threading.Event)
    notifier: SystemdNotifier = NULL_NOTIFIER
    first_delay_s: float = 1.0
    max_delay_s: float = 10.0
    monotonic: Callable[[], float] = time.monotonic
    attempts: int = 0
    """Attempts made by the last `retry` (tests and the log read it)."""

    def retry(self, what: str, attempt: Callable[[], T], retry_on: tuple[type[BaseException], ...]) -> T | None:
        """`attempt()` until it returns (its value) or `stop` is set (None); an error of
        `retry_on` is logged and retried until `wait_s` has passed, then re-raised."""
        deadline = self.monotonic() + self.wait_s
        delay = self.first_delay_s
        self.attempts = 0
        while True:
            if self.stop.is_set():
                return None
            self.attempts += 1
            try:
                value = attempt()
            except retry_on as e:
                left = deadline - self.monotonic()
                if left <= 0:
                    log.error("%s: giving up after %d attempts in %.0f s: %s", what, self.attempts, self.wait_s, e)
                    raise
                wait = min(delay, left)
                log.warning("%s: %s; retrying in %.0f s (attempt %d, giving up in %.0f s)", what, e, wait,
                            self.attempts, left)
                self.notifier.status(f"waiting for {what}: {e}")
                self._sleep(wait)
                delay = min(delay * 2, self.max_delay_s)
                continue
            if self.attempts > 1:
                log.info("%s: up after %d attempts", what, self.attempts)
            return value

    def _sleep(self, seconds: float) -> None:
        # In slices, so the watchdog is fed and a stop is seen within a second.
        end = self.monotonic() + seconds
        while not self.stop.is_set():
            self.notifier.watchdog()
            left = end - self.monotonic()
            if left <= 0:
                return
            self.stop.wait(min(left, 1.0))
