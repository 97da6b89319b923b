"""`LiveSink`: the recording's channels served live on a Foxglove WebSocket server.

foxglove-sdk's server (`foxglove.start_server`) on the recorder's context: a client (the
Foxglove app: Open connection -> Foxglove WebSocket -> ws://127.0.0.1:8765) is advertised every
channel the recorder has and gets what it subscribes to from then on. What bounds it:
- each client has a queue of `message_backlog` messages; a client that reads slower loses the
  oldest (foxglove-sdk drops them; `Channel.log` never waits for a socket), and a channel no
  client subscribes to costs nothing (`has_sinks` is false: the recorder skips converting);
- the server is started without capabilities: clients can subscribe, not publish, call
  services or set parameters. It has no authentication either, so it binds to 127.0.0.1 unless
  the operator says otherwise (`[live] host`);
- `WebSocketServer.stop()` waits for every client to take its queue, forever if one stopped
  reading (foxglove-sdk 0.30.3); `close` waits `stop_timeout_s` on a helper thread, then
  leaves the rest to the process's exit.
"""

from __future__ import annotations

import ipaddress
import logging
import threading

import foxglove

from ground_station.config import LiveConfig
from shared.errors import ConfigError

log = logging.getLogger(__name__)


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


class LiveSink:
    def __init__(self, cfg: LiveConfig, station_id: str, stop_timeout_s: float = 3.0) -> None:
        self.cfg = cfg
        self.station_id = station_id
        self.stop_timeout_s = stop_timeout_s
        self.port: int | None = None
        """The port served on (the configured one, or the one picked for port 0); None until open."""
        self._server: foxglove.WebSocketServer | None = None

    @property
    def url(self) -> str:
        host = f"[{self.cfg.host}]" if ":" in self.cfg.host else self.cfg.host
        return f"ws://{host}:{self.port if self.port is not None else self.cfg.port}"

    def describe(self) -> str:
        return f"a Foxglove WebSocket at {self.url}"

    def open(self, ctx: foxglove.Context) -> None:
        try:
            self._server = foxglove.start_server(name=f"firefleet station {self.station_id}", host=self.cfg.host,
                                                 port=self.cfg.port, context=ctx, capabilities=[],
                                                 message_backlog_size=self.cfg.message_backlog)
        except RuntimeError as e:  # FoxgloveError: the port is taken, the host does not resolve
            raise ConfigError(f"live view: cannot serve on {self.cfg.host}:{self.cfg.port}: {e} "
                              f"(choose another with live.port / --live-port)") from None
        self.port = self._server.port
        if not _is_loopback(self.cfg.host):
            log.warning("live view on %s: the Foxglove WebSocket protocol has no authentication; whoever reaches "
                        "this address sees every drone, the plan and the raw payloads", self.url)

    def after_item(self) -> None:
        pass

    def close(self) -> None:
        server, self._server = self._server, None
        if server is None:
            return
        t = threading.Thread(target=server.stop, name="live-stop", daemon=True)
        t.start()
        t.join(self.stop_timeout_s)
        if t.is_alive():
            log.warning("live view: a client that stopped reading holds %s open; it closes with the process", self.url)
