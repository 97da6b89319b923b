"""The systemd notify protocol (sd_notify(3)), in the few lines it takes, with no dependency.

A `Type=notify` service sends newline-separated `KEY=value` datagrams to the unix socket
named by `$NOTIFY_SOCKET` (a path, or `@name` in the abstract namespace): `READY=1` once it
runs, `WATCHDOG=1` at least every `$WATCHDOG_USEC` microseconds when the unit has
`WatchdogSec=` (else systemd kills and restarts it: a wedged loop is a failure), `STATUS=`
free text for `systemctl status`, `STOPPING=1` on the way out. Outside systemd the variable
is unset and every call does nothing, so the agent runs the same from a shell or a test.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)


class SystemdNotifier:
    """Sends notifications when `$NOTIFY_SOCKET` is set; `watchdog()` rate-limits itself.

    `watchdog()` may be called from every loop iteration: it sends at most once per half
    the watchdog interval (systemd's own advice), measured on the monotonic wall clock
    because systemd's timer is wall time whatever clock the agent flies on."""

    def __init__(self, environ: Mapping[str, str] | None = None,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        env = os.environ if environ is None else environ
        self.address = env.get("NOTIFY_SOCKET", "") or None
        self._monotonic = monotonic
        self.watchdog_interval_s: float | None = None
        usec, pid = env.get("WATCHDOG_USEC", ""), env.get("WATCHDOG_PID", "")
        # WATCHDOG_PID names the process systemd expects pings from; a child that inherited
        # the environment must not ping for its parent.
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_interval_s = int(usec) / 1e6
        self._next_ping = float("-inf")
        self._sock: socket.socket | None = None
        self.sent = 0
        self.failures = 0

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def _target(self) -> str | bytes:
        assert self.address is not None
        if self.address.startswith("@"):  # abstract namespace: a leading NUL byte
            return b"\0" + self.address[1:].encode()
        return self.address

    def notify(self, *fields: str) -> bool:
        """Send `fields` ("READY=1", "STATUS=...") as one datagram; False if not sent."""
        if self.address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto("\n".join(fields).encode(), self._target())
        except OSError as e:
            # Never let the supervisor's socket stop the drone; systemd will notice the silence.
            self.failures += 1
            log.warning("sd_notify to %s failed: %s", self.address, e)
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def stopping(self, status: str = "") -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        """`WATCHDOG=1` if the unit has a watchdog and half its interval has passed."""
        if self.address is None or self.watchdog_interval_s is None:
            return False
        now = self._monotonic()
        if now < self._next_ping:
            return False
        self._next_ping = now + self.watchdog_interval_s / 2
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


NULL_NOTIFIER = SystemdNotifier(environ={})
"""A notifier that never sends (tests, and code paths that run outside a service)."""
