"""Which agent hosts are alive, and which agents each carries (the station's side of presence).

Liveness is per host process, not per agent (issue 10): a swarm host or a real drone (a host of
one) declares one liveliness token, `keys.host_alive(host_id)`; one token per agent made every
put cost O(N) (docs/benchmarks.md, "Presence"). Which agents a host carries comes from what
they send: every report, status and upload names its `host_id` (schema 1.6; `shared.codec`
has already checked that the host may speak for the agent).

- A host's token goes: every agent it carried leaves at once (`departed`), and for `stale_s`
  what its agents still send (reports already in flight) is refused (`recently_gone`), so no
  ghost of it rejoins the fleet.
- A host that declares no token (a schema 1.5 agent, a drone heard only over the radio) is
  still heard: its agents are in the fleet and go stale on the wall clock.
- An agent stops reporting while its host lives: it is stale once its host has gone on
  reporting for `stale_s` of the host's own clock (the reports' `sent_s`) without it. The host's
  clock, not the station's, because a swarm host's time is simulated and stands still while it
  waits for training: nobody goes stale then. An agent that is its own host (a real drone, on a
  wall clock) or that has no live host (heard only over the telemetry radio) is stale after
  `stale_s` wall seconds without a report.

Token events arrive on Zenoh threads (`on_token`, `is_alive` take a lock); everything else is
called from the station loop only.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from shared import keys

log = logging.getLogger(__name__)


@dataclass
class _Heard:
    wall_s: float
    """Station monotonic time the agent was last heard from (report, status or upload)."""
    host_s: float | None
    """Its host's clock when it last reported (its report's `sent_s`); None: not reported yet
    (known from a status or an upload), its staleness counts from its host's first report."""


class HostPresence:
    def __init__(self, stale_s: float, wall: Callable[[], float] = time.monotonic) -> None:
        self.stale_s = stale_s
        self.wall = wall
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._departed: set[str] = set()
        self._gone: dict[str, float] = {}
        """Host -> wall time its token went (kept `stale_s`)."""
        self.members: dict[str, set[str]] = {}
        """Live host -> the agents it carries (learned from their messages)."""
        self._host_of: dict[str, str] = {}
        self._heard: dict[str, _Heard] = {}
        self._host_first_s: dict[str, float] = {}
        self._host_last_s: dict[str, float] = {}
        """Live host -> the oldest / newest `sent_s` of its accepted reports."""

    # -- Zenoh threads ---------------------------------------------------------------------
    def on_token(self, key: str, alive: bool) -> None:
        host = keys.chunk(key, keys.HOST_ID_CHUNK)
        with self._lock:
            if alive:
                self._alive.add(host)
                self._departed.discard(host)  # a quick flap: its agents never left
                self._gone.pop(host, None)
            else:
                self._alive.discard(host)
                self._departed.add(host)
                self._gone[host] = self.wall()

    def recently_gone(self, host: str) -> bool:
        """Whether `host`'s token went less than `stale_s` ago (and has not come back)."""
        with self._lock:
            went = self._gone.get(host)
        return went is not None and self.wall() - went <= self.stale_s

    def is_alive(self, host: str) -> bool:
        with self._lock:
            return host in self._alive

    @property
    def hosts_alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    # -- the station loop ------------------------------------------------------------------
    def departed(self) -> list[str]:
        """The agents of every host whose token went since the last call (they are forgotten here)."""
        now = self.wall()
        with self._lock:
            gone, self._departed = self._departed, set()
            for host in [h for h, went in self._gone.items() if now - went > self.stale_s]:
                del self._gone[host]
        out: list[str] = []
        for host in gone:
            agents = self.members.pop(host, set())
            self._host_first_s.pop(host, None)
            self._host_last_s.pop(host, None)
            for aid in agents:
                self._host_of.pop(aid, None)
                self._heard.pop(aid, None)
            if agents:
                log.info("host %s gone: its %d agent(s) leave the fleet", host, len(agents))
            out += agents
        return out

    def heard(self, agent_id: str, host: str, host_s: float | None = None) -> None:
        """An accepted message from `agent_id` of `host`; `host_s` is a report's `sent_s`."""
        self._heard_one(agent_id, host, host_s, self.wall(), self.is_alive(host))

    def heard_reports(self, reports: list, host: str) -> None:
        """`heard` for the reports of one host (a batch): the host's liveness and the wall clock
        read once, not once per report."""
        wall, alive = self.wall(), self.is_alive(host)
        one = self._heard_one
        for rep in reports:
            one(rep.agent_id, host, rep.sent_s, wall, alive)

    def _heard_one(self, agent_id: str, host: str, host_s: float | None, wall: float, alive: bool) -> None:
        prev_host = self._host_of.get(agent_id)
        if prev_host is not None and prev_host != host:
            self.forget(agent_id)  # moved to another host process (a restarted swarm under a new prefix)
        prev = self._heard.get(agent_id)
        if host_s is None:
            host_s = prev.host_s if prev is not None else self._host_last_s.get(host)
        else:
            self._host_first_s.setdefault(host, host_s)
            self._host_last_s[host] = max(self._host_last_s.get(host, host_s), host_s)
        self._heard[agent_id] = _Heard(wall, host_s)
        self._host_of[agent_id] = host
        if alive:
            self.members.setdefault(host, set()).add(agent_id)

    def forget(self, agent_id: str) -> None:
        host = self._host_of.pop(agent_id, None)
        self._heard.pop(agent_id, None)
        if host is not None and host in self.members:
            self.members[host].discard(agent_id)

    def knows(self, agent_id: str) -> bool:
        """Whether `agent_id` is carried by a live host (as far as its messages said)."""
        host = self._host_of.get(agent_id)
        return host is not None and agent_id in self.members.get(host, ())

    def agents(self) -> set[str]:
        """Every agent carried by a live host."""
        out: set[str] = set()
        for agents in self.members.values():
            out |= agents
        return out

    def host_of(self, agent_id: str) -> str | None:
        return self._host_of.get(agent_id)

    def stale(self) -> list[str]:
        """Agents silent for `stale_s` (host clock for hosted agents, else wall clock); not
        forgotten here: the caller forgets them with the rest of their state."""
        now = self.wall()
        out = []
        for aid, h in self._heard.items():
            host = self._host_of.get(aid, aid)
            if host != aid and aid in self.members.get(host, ()):
                ref = h.host_s if h.host_s is not None else self._host_first_s.get(host)
                last = self._host_last_s.get(host)
                if ref is not None and last is not None and last - ref >= self.stale_s:
                    out.append(aid)
            elif now - h.wall_s > self.stale_s:
                out.append(aid)
        return out
