"""Planning on the station's clock: one plan per planning period, with the reports it has.

Before this, a round was "the reports with one `sent_s`" and was planned once every known
agent had reported for it (or `round_timeout_s` later). Real drones each run their own clock,
so every drone opened a round of its own and each was planned late, after the timeout; a
swarm whose 3000 reports took longer than the timeout to arrive had its round planned in
parts, again and again (issue 10: 17 planning passes for 11 rounds). Here nothing waits for
a round to be complete:

- **The period.** Planning boundaries lie every `period_s` on the planner's clock, a grid
  from its zero (`next_boundary`). The clock is injected by the caller as `now_s` values: the
  station's monotonic wall clock in the field, simulated time in the in-process world
  (`firefleet.world.World`, deterministic for a seed). Once the clock has reached a boundary,
  the first moment that has news (a report not yet planned, or released, see below) is
  planned, and the next plan waits for the next boundary: at most one plan per period, none
  in a period without news, and a station that fell behind by several periods (a plan that
  took longer than the period) plans once, not once per missed period.
- **What a plan holds.** The latest report of every agent (by arrival: a drone's clock starts
  again at 0 after a reboot), received within `fresh_s` of the plan on the planner's clock.
  Older ones are stale: left out of the plan (no assignment from a position that old) and
  listed in `PlanInput.stale`; presence (`ground_station.presence`) removes the agent later.
- **A host's round stays whole.** A host process that speaks for many agents (a swarm host)
  reports them all with one `sent_s`; if only part of such a round has arrived at a plan,
  the host's new reports are held back (the plan uses their previous ones) until every
  member it waits for has reported or `hold_s` has passed since the round's first report.
  Then the round is released into the next plan whole (or what came of it), so a lockstep
  swarm gets exactly one plan per round. Members a host round was released without are
  `lagging`: its later rounds do not wait for them until they report again. An agent that is
  its own host (a drone) is never held: its report is the whole of its round.
- **Lockstep hosts share a plan.** Several swarm hosts stepped by one world (docs/multi-host.md)
  send the same `sent_s` per world round, each finishing at a slightly different wall time. A
  host's whole round at T is also held while a peer has not reached T: a peer is another host
  of several live agents (`members`; a host without a token has none), not waited out, whose
  newest round is the one just before T at this host's cadence (T minus the gap between this
  host's last two rounds, within a quarter of it). So every host of a world round goes into
  one plan. The bound is the same `hold_s` since the round's first report; a peer that misses
  it is counted (`rounds_released_without_peers`), its round goes into the next plan as news,
  and it is not waited for again until one of its rounds is planned before or with its peers'. Hosts on
  unrelated clocks, one host, or drones never match the cadence test, so nothing is held for
  them (and `firefleet.world.World`, which has no `members`, holds nothing).
- **Late reports.** A report of a host round that an earlier plan already held (some of the
  round's reports were in it) is late: it goes into the next plan, like any news, and is
  counted (`late_reports`). Nothing is ever planned twice for the same news.

Every method is called from one thread (the station's loop, or the world's step).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from shared.messages import SensorReport

_EPS = 1e-9
_ROUNDS_REMEMBERED = 4
"""Planned round times kept per host, to tell a late report of one of them."""


@dataclass(frozen=True)
class PeriodicConfig:
    period_s: float
    """Planning boundaries every this many seconds of the planner's clock."""
    fresh_s: float = math.inf
    """A report older than this (planner clock, since it arrived) leaves the plan as stale."""
    hold_s: float = 0.0
    """Most seconds a host's incomplete round is held back from the plans; 0: never held."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and self.period_s > 0):
            raise ValueError(f"period_s must be a finite number > 0, got {self.period_s}")
        if not self.fresh_s > 0 or not (math.isfinite(self.hold_s) and self.hold_s >= 0):
            raise ValueError(f"need fresh_s > 0 and a finite hold_s >= 0, got {self.fresh_s}, {self.hold_s}")


@dataclass
class PlannerCounters:
    planning_passes: int = 0
    """Plans made."""
    rounds_planned: int = 0
    """Host rounds (a host and one report time) that reached a plan; each counts once."""
    late_reports: int = 0
    """Reports of a host round an earlier plan already held part of (they go into the next)."""
    rounds_held: int = 0
    """Times a host's incomplete round was kept out of a plan."""
    rounds_released_incomplete: int = 0
    """Host rounds released after `hold_s` without some members."""
    rounds_released_without_peers: int = 0
    """Host rounds released after `hold_s` while a lockstep peer host had not sent the same round."""
    stale_last_plan: int = 0
    """Agents left out of the last plan as stale."""


@dataclass(frozen=True)
class PlanInput:
    """What one plan works from."""

    now_s: float
    """The planner's clock at the plan."""
    reports: dict[str, SensorReport]
    """Agent -> the report it is planned with (fresh ones only)."""
    round_s: float
    """The newest report time (its sender's clock) among them: the plan's "as of" for the map."""
    stale: list[str] = field(default_factory=list)
    new_agents: int = 0
    """Agents whose report is news in this plan."""


@dataclass
class _Pending:
    round_s: float
    """The newest `sent_s` among the host's reports not yet released."""
    since_s: float
    """Planner clock when the first of them arrived."""
    agents: set[str] = field(default_factory=set)


class PeriodicPlanner:
    """Latest reports in, at most one `PlanInput` per planning period out."""

    def __init__(self, cfg: PeriodicConfig, members: Callable[[str], set[str]] | None = None) -> None:
        """`members(host)`: the agents a live host carries (empty if unknown); without it no
        round is held (every report is released at once)."""
        self.cfg = cfg
        self.members = members
        self.latest: dict[str, SensorReport] = {}
        """Agent -> its latest report, released or not (what the station calls its fleet)."""
        self.counters = PlannerCounters()
        self.lagging: set[str] = set()
        self._released: dict[str, SensorReport] = {}
        self._received_s: dict[str, float] = {}
        """Agent -> planner clock when its released report arrived."""
        self._arrived_s: dict[str, float] = {}
        self._host: dict[str, str] = {}
        self._pending: dict[str, _Pending] = {}
        """Host -> its reports not yet released."""
        self._planned_rounds: dict[str, deque[float]] = {}
        self._last_round: dict[str, float] = {}
        """Host -> the round it last released (its newest `sent_s` then: the order, not the
        largest, as an episode's clock may start again at 0)."""
        self._waited_out: set[str] = set()
        """Peer hosts a round was released without: not waited for until they lead again."""
        self._next_s: float | None = None

    # -- in ------------------------------------------------------------------------------
    def offer(self, rep: SensorReport, host: str, now_s: float) -> None:
        """An accepted report of `host`, arrived at `now_s` on the planner's clock."""
        aid = rep.agent_id
        prev_host = self._host.get(aid)
        if prev_host is not None and prev_host != host:
            self._drop_pending(aid)
        self.latest[aid] = rep
        self._arrived_s[aid] = now_s
        self._host[aid] = host
        self.lagging.discard(aid)
        if rep.sent_s in self._planned_rounds.get(host, ()):
            self.counters.late_reports += 1
        p = self._pending.get(host)
        if p is None:
            p = self._pending[host] = _Pending(rep.sent_s, now_s)
        p.round_s = max(p.round_s, rep.sent_s)
        p.agents.add(aid)
        if self._next_s is None:
            self._next_s = self._grid_at_or_after(now_s)

    def forget(self, aid: str) -> None:
        """An agent that left the fleet (expired, its host gone)."""
        self._drop_pending(aid)
        for d in (self.latest, self._released, self._received_s, self._arrived_s, self._host):
            d.pop(aid, None)
        self.lagging.discard(aid)

    def _drop_pending(self, aid: str) -> None:
        host = self._host.get(aid)
        p = self._pending.get(host) if host is not None else None
        if p is not None:
            p.agents.discard(aid)
            if not p.agents:
                del self._pending[host]

    # -- the period ----------------------------------------------------------------------
    def _grid_at_or_after(self, t: float) -> float:
        p = self.cfg.period_s
        return math.ceil(t / p - _EPS) * p

    @property
    def next_boundary(self) -> float | None:
        """The planner-clock time from which the next plan may be made (None before any report)."""
        return self._next_s

    def due(self, now_s: float) -> bool:
        """Whether the period allows a plan now and there is news to plan."""
        return self._next_s is not None and now_s + _EPS >= self._next_s and bool(self._pending)

    def take(self, now_s: float) -> PlanInput | None:
        """The plan of this period, if due and something is released; None otherwise (and the
        boundary still stands, so a round released later in the period is planned then)."""
        if not self.due(now_s):
            return None
        released = self._release(now_s)
        if not released:
            return None
        nxt = self._grid_at_or_after(now_s)
        self._next_s = nxt + self.cfg.period_s if nxt <= now_s + _EPS else nxt
        reports: dict[str, SensorReport] = {}
        stale: list[str] = []
        for aid, rep in self._released.items():
            if now_s - self._received_s[aid] > self.cfg.fresh_s + _EPS:
                stale.append(aid)
            else:
                reports[aid] = rep
        self.counters.planning_passes += 1
        self.counters.stale_last_plan = len(stale)
        round_s = max((r.sent_s for r in reports.values()), default=now_s)
        return PlanInput(now_s, reports, round_s, sorted(stale), released)

    def _release(self, now_s: float) -> int:
        """Move the pending reports of every host whose round may go into the plan; returns how many."""
        n = 0
        missing_of = {host: self._missing(host) for host in self._pending}
        last_before = dict(self._last_round)
        for host in sorted(self._pending):
            p = self._pending[host]
            missing = missing_of[host]
            held_out = now_s - p.since_s >= self.cfg.hold_s - _EPS
            if missing and not held_out:
                self.counters.rounds_held += 1
                continue
            peers = set() if missing else self._peers_behind(host, p.round_s, missing_of)
            if peers and not held_out:
                self.counters.rounds_held += 1
                continue
            if missing:
                self.counters.rounds_released_incomplete += 1
                self.lagging |= missing
            if peers:
                self.counters.rounds_released_without_peers += 1
                self._waited_out |= peers
            if host in self._waited_out and not any(
                    h != host and abs(r - p.round_s) <= _EPS and self._speaks_for_several(h)
                    for h, r in last_before.items()):
                self._waited_out.discard(host)  # no earlier plan had its round: in step again
            del self._pending[host]
            self._last_round[host] = p.round_s
            rounds = self._planned_rounds.setdefault(host, deque(maxlen=_ROUNDS_REMEMBERED))
            for aid in sorted(p.agents):
                rep = self.latest[aid]
                self._released[aid] = rep
                self._received_s[aid] = self._arrived_s[aid]
                if rep.sent_s not in rounds:
                    rounds.append(rep.sent_s)
                    self.counters.rounds_planned += 1
                n += 1
        return n

    def _missing(self, host: str) -> set[str]:
        """The members `host`'s pending round still waits for."""
        p = self._pending[host]
        # a member has the round if its latest report is of it (pending or already planned)
        return {a for a in self._waited_members(host) if a not in self.latest or self.latest[a].sent_s < p.round_s}

    def _peers_behind(self, host: str, t: float, missing_of: dict[str, set[str]]) -> set[str]:
        """Lockstep peer hosts that have not yet sent `host`'s round `t` whole (see the module doc)."""
        if self.cfg.hold_s <= 0 or not self._speaks_for_several(host):
            return set()  # a drone, or holding is off: never held for peers
        own = self._last_round.get(host)
        if own is None or own >= t - _EPS:
            return set()  # no cadence yet
        cadence = t - own
        behind: set[str] = set()
        for peer in set(self._host.values()) - {host} - self._waited_out:
            if not self._speaks_for_several(peer):
                continue  # a drone, gone (no token), or its agents expired
            q = self._pending.get(peer)
            if q is not None and q.round_s >= t - _EPS:
                if missing_of.get(peer):
                    behind.add(peer)  # it is sending t: wait for it to be whole
                continue
            newest = q.round_s if q is not None else self._last_round.get(peer, -math.inf)
            if newest >= t - _EPS:
                continue  # already planned t (or later)
            if abs((t - newest) - cadence) <= 0.25 * cadence + _EPS:
                behind.add(peer)
        return behind

    def _speaks_for_several(self, host: str) -> bool:
        """A live host of several agents (a swarm host), as `members` knows it."""
        return self.members is not None and len(self.members(host)) > 1

    def _waited_members(self, host: str) -> set[str]:
        """The members of `host` whose report its round waits for (none if it is one agent)."""
        if self.members is None or self.cfg.hold_s <= 0:
            return set()
        m = self.members(host) - self.lagging
        return m if len(m) > 1 else set()


__all__ = ["PeriodicConfig", "PeriodicPlanner", "PlanInput", "PlannerCounters"]
