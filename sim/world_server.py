"""The simulation world (issue 10 item 4): the one fire and simulated time of a run that several
swarm hosts share through a Zenoh router (`firefleet sim world`).

The world is the authority of a lockstep (`sim.lockstep`): it builds the scenario from its seed,
announces it (`WorldAnnouncement` on `sim/world/announce`), waits for `hosts` swarm hosts to join
(`HostJoin`), then for every fire step k collects each host's water for step k (`WaterDrops` on
`sim/host/{id}/drops`), merges them in the canonical order, publishes the merge (`MergedDrops` on
`sim/world/drops`), and applies it to its own replica and steps it, as every host does to its
replica. Every report round each host sends the digest of its replica; the world compares them
with its own and counts and logs every divergence (at ERROR: a divergence means the hosts no
longer fly over the same fire).

Time: the world is the time authority (no host steps past k before the merge of k exists), and it
runs as fast as its slowest host unless `realtime` paces it to wall time (a real drone in the
run). Hosts still pace themselves on the station (a report round waits for its assignments, an
episode's end for training), and the world waits for them meanwhile.

A host that vanishes: its liveliness token (`sim/host/{id}/alive`) goes, or it stays silent for
`host_timeout_s` (wall): the world logs it, names it in every later merge's `gone`, and goes on
without it (the other hosts' fire goes on; its water stops). Decision documented in
docs/multi-host.md. A host that asks to join after the start is refused (the announcement it gets
does not list it, and its CLI stops with one line): a replica cannot be built mid-run without a
snapshot of the fire and its generator, which this version does not send.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field

from shared import codec, keys, limits
from shared.clock import Clock, WallClock
from shared.codec import DropCounter
from shared.errors import BadMessage
from shared.geo import SITL_HOME, GeoOrigin
from shared.messages import HostJoin, MergedDrops, WorldAnnouncement, header
from shared.transport import Inbox, ZenohTransport
from shared.units import REPORT_PERIOD_S, m2_to_fire_units
from sim import lockstep
from sim.lockstep import WORLD_SENDER, Drops
from sim.scenario import Scenario

log = logging.getLogger(__name__)



@dataclass
class WorldServerConfig:
    hosts: int = 2
    """Swarm hosts to wait for before the first step."""
    iterations: int = 1
    episode_s: float = 300.0
    fire_dt_s: float = 1.0
    report_period_s: float = REPORT_PERIOD_S
    """Replica digests are compared every this many simulated seconds (a report round)."""
    join_timeout_s: float = 120.0
    """Wall seconds to wait for every host to join; then the world stops with one line."""
    host_timeout_s: float = 900.0
    """Wall seconds a joined host may stay silent (it may be waiting for the station's training,
    up to the swarm's `training_timeout_s` = 600 s) before the world goes on without it."""
    realtime: bool = False
    """Pace the steps to wall time: one `fire_dt_s` of simulated time per `fire_dt_s` of wall."""
    announce_period_s: float = 0.25
    origin: GeoOrigin = SITL_HOME
    """The geodetic point of the scenario's ENU (0, 0, 0), announced (schema 1.10) so a real
    drone's bridge (`sim.vehicle_bridge`) and its `[home]` share the fire's frame."""

    def __post_init__(self) -> None:
        if not 1 <= self.hosts <= limits.MAX_WORLD_HOSTS:
            raise ValueError(f"world hosts must be 1..{limits.MAX_WORLD_HOSTS}, got {self.hosts}")
        for name in ("episode_s", "fire_dt_s", "report_period_s", "join_timeout_s", "host_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"world {name} must be > 0, got {getattr(self, name)}")
        if self.iterations < 1:
            raise ValueError(f"world iterations must be >= 1, got {self.iterations}")

    @property
    def steps_per_episode(self) -> int:
        return int(round(self.episode_s / self.fire_dt_s))

    @property
    def steps(self) -> int:
        return self.steps_per_episode * self.iterations

    @property
    def digest_every(self) -> int:
        return max(1, int(round(self.report_period_s / self.fire_dt_s)))


@dataclass
class WorldResult:
    hosts: list[str] = field(default_factory=list)
    steps: int = 0
    gone: list[str] = field(default_factory=list)
    divergences: int = 0
    """Host digests that differed from the world's at the same step (0 in a healthy run)."""
    digest_rounds: int = 0
    """Digest steps at which every active host's digest was compared."""
    digests: dict[int, dict[str, str]] = field(default_factory=dict)
    """step -> {"world": its digest, host: the host's}, at every digest step."""
    water_l: float = 0.0
    """Litres every host dropped, as the world's replica received them."""
    drops: dict[str, int] = field(default_factory=dict)
    """Refused inbound messages, "kind/reason" -> count."""
    fire_area: list[float] = field(default_factory=list)
    """Burning area at the end of each iteration, fire units."""
    fire_intensity: list[float] = field(default_factory=list)
    sim_seconds: float = 0.0
    wall_seconds: float = 0.0


class WorldError(RuntimeError):
    """The world cannot run (no hosts joined in time, a stop was asked)."""


class WorldServer:
    def __init__(self, scenario: Scenario, cfg: WorldServerConfig, transport: ZenohTransport,
                 progress: Callable[[str, float], None] | None = None, pace_clock: Clock | None = None) -> None:
        """`pace_clock` paces a `realtime` world (default: the wall clock); the bounded waits for
        hosts are wall time."""
        self.sc = scenario
        self.pace_clock: Clock = pace_clock or WallClock()
        self.cfg = cfg
        self.t = transport
        self.world_id = secrets.token_hex(8)
        self.progress = progress or (lambda label, frac: None)
        self.drops = DropCounter()
        self.joined: list[str] = []
        self.active: list[str] = []
        self.started = False
        self.result = WorldResult()
        self._seq = 0
        self._joins = Inbox(max_messages=10_000, max_bytes=16 * 1024 * 1024)
        self._drops_in = Inbox(max_messages=200_000, max_bytes=1024 * 1024 * 1024, policy="drop_newest")
        self._alive: dict[str, bool] = {}
        self._alive_lock = threading.Lock()
        self._pending: dict[str, dict[int, WaterDrops]] = defaultdict(dict)
        self._last_heard: dict[str, float] = {}
        self._last_announce = -1e9

    # -- wire ----------------------------------------------------------------------------------
    def _header(self, sent_s: float) -> dict:
        self._seq += 1
        return header(WORLD_SENDER, self._seq, sent_s)

    def announcement(self) -> WorldAnnouncement:
        c = self.cfg
        return WorldAnnouncement(**self._header(self.sc.fire.time_s), world_id=self.world_id,
                                 scenario=lockstep.scenario_message(self.sc.config), fire_dt_s=c.fire_dt_s,
                                 steps=c.steps, iterations=c.iterations, episode_s=c.episode_s,
                                 digest_every=c.digest_every, hosts=list(self.joined), started=self.started,
                                 realtime=c.realtime, origin_lat_deg=c.origin.lat_deg,
                                 origin_lon_deg=c.origin.lon_deg, origin_amsl_m=c.origin.amsl_m)

    def _announce(self) -> None:
        self.t.put(keys.SIM_WORLD_ANNOUNCE, codec.encode(self.announcement()), keys.QOS_SIM_STEP)
        self._last_announce = time.monotonic()

    def _on_alive(self, key: str, alive: bool) -> None:
        host = keys.chunk(key, keys.SIM_HOST_ID_CHUNK)
        with self._alive_lock:
            self._alive[host] = alive

    def _host_gone(self, host: str) -> bool:
        """Its token was seen and has gone (a host whose token never arrived is judged by its timeout)."""
        with self._alive_lock:
            return self._alive.get(host) is False

    # -- joining -------------------------------------------------------------------------------
    def _take_joins(self, first: tuple[str, bytes] | None = None) -> None:
        for key, payload in ([first] if first is not None else []) + self._joins.drain():
            host = keys.chunk(key, keys.SIM_HOST_ID_CHUNK)
            try:
                msg = codec.decode_ingress(payload, HostJoin, sender_in_key=host)
                if msg.host_id != host:
                    raise BadMessage(codec.SENDER_MISMATCH, f"host {msg.host_id!r} on the key of {host!r}")
            except BadMessage as e:
                self.drops.drop("host_join", e.reason, e.detail)
                continue
            if host in self.joined:
                continue
            if self.started:
                log.error("host %s asked to join after the start: refused (a replica cannot join mid-run)", host)
                self._announce()  # it learns it is not listed and stops
                continue
            clash = [h for h in self.joined if h.startswith(host) or host.startswith(h)]
            if clash:
                # one host id a prefix of another would let it speak for the other's agents (shared.ids.hosted_by)
                log.error("host %s refused: its id and %s are prefixes of one another", host, clash[0])
                self.drops.drop("host_join", "prefix_clash", host)
                continue
            if len(self.joined) >= self.cfg.hosts:
                self.drops.drop("host_join", "full", host)
                continue
            self.joined.append(host)
            self._last_heard[host] = time.monotonic()
            log.info("host %s joined with %d agents (%d of %d)", host, msg.agents, len(self.joined), self.cfg.hosts)
            self._announce()

    def _wait_for_hosts(self, stop: threading.Event) -> None:
        deadline = time.monotonic() + self.cfg.join_timeout_s
        while len(self.joined) < self.cfg.hosts:
            if stop.is_set():
                raise WorldError("stopped before every host joined")
            if time.monotonic() > deadline:
                raise WorldError(f"{len(self.joined)} of {self.cfg.hosts} swarm hosts joined within "
                                 f"{self.cfg.join_timeout_s:.0f} s (joined: {', '.join(self.joined) or 'none'}); "
                                 "start them with `firefleet swarm --world`")
            if time.monotonic() - self._last_announce >= self.cfg.announce_period_s:
                self._announce()
            item = self._joins.get(timeout_s=0.02)
            self._take_joins(item)
        self.started = True
        self.active = sorted(self.joined)
        self.result.hosts = list(self.active)
        for h in self.active:
            self._last_heard[h] = time.monotonic()
        self._announce()
        log.info("world %s started with hosts %s", self.world_id, ", ".join(self.active))

    # -- one step --------------------------------------------------------------------------------
    def _take_drops(self, step: int, first: tuple[str, bytes] | None = None) -> None:
        for key, payload in ([first] if first is not None else []) + self._drops_in.drain():
            try:
                msg = lockstep.decode_drops(key, payload)
                host = msg.host_id
                if msg.world_id != self.world_id:
                    raise BadMessage(codec.STALE, f"world {msg.world_id!r}, not this run's")
                if host not in self.active:
                    raise BadMessage(codec.UNKNOWN_AGENT, f"host {host} is not in this run")
                if msg.step < step or msg.step in self._pending[host]:
                    raise BadMessage(codec.DUPLICATE, f"host {host} step {msg.step} at step {step}")
                if msg.step >= self.cfg.steps:
                    raise BadMessage(codec.BAD_VALUE, f"step {msg.step} past the run's {self.cfg.steps}")
            except BadMessage as e:
                self.drops.drop("water_drops", e.reason, e.detail)
                continue
            self._pending[host][msg.step] = msg
            self._last_heard[host] = time.monotonic()

    def _give_up(self, host: str, why: str) -> None:
        log.error("world: giving up on host %s (%s); going on without it", host, why)
        self.active.remove(host)
        self.result.gone.append(host)
        self._pending.pop(host, None)

    def _collect(self, step: int, stop: threading.Event) -> dict[str, Drops]:
        got: dict[str, Drops] = {}
        item: tuple[str, bytes] | None = None
        while True:
            self._take_drops(step, item)
            for h in list(self.active):
                if h in got:
                    continue
                msg = self._pending[h].pop(step, None)
                if msg is None:
                    continue
                try:
                    got[h] = lockstep.unpack_drops(msg)
                except BadMessage as e:
                    # refused drops would split the replicas: that host's water of this step is dropped by every replica
                    self.drops.drop("water_drops", e.reason, e.detail)
                    got[h] = Drops.empty()
                if step % self.cfg.digest_every == 0:
                    self.result.digests.setdefault(step, {})[h] = msg.digest
            missing = [h for h in self.active if h not in got]
            if not missing:
                return got
            now = time.monotonic()
            for h in missing:
                if self._host_gone(h):
                    self._give_up(h, "its liveliness token went")
                elif now - self._last_heard.get(h, now) > self.cfg.host_timeout_s:
                    self._give_up(h, f"silent for {self.cfg.host_timeout_s:.0f} s")
            if stop.is_set():
                raise WorldError(f"stopped at step {step}")
            if self._joins and time.monotonic() - self._last_announce > 1.0:
                self._take_joins()
            item = self._drops_in.get(timeout_s=0.005)

    def _check_digests(self, step: int, own: str) -> None:
        row = self.result.digests.setdefault(step, {})
        row["world"] = own
        self.result.digest_rounds += 1
        for h, d in sorted(row.items()):
            if h != "world" and d != own:
                self.result.divergences += 1
                log.error("DIVERGENCE at step %d: host %s's fire digest %s != the world's %s "
                          "(its agents no longer see this fire)", step, h, d or "(none)", own)

    # -- the run ---------------------------------------------------------------------------------
    def run(self, stop: threading.Event | None = None) -> WorldResult:
        stop = stop or threading.Event()
        cfg, fire, res = self.cfg, self.sc.fire, self.result
        wall0 = time.monotonic()
        self.t.declare_alive(keys.SIM_WORLD_ALIVE)
        self.t.watch_alive(keys.ALL_SIM_HOST_ALIVE, self._on_alive)
        self.t.inbox(keys.ALL_SIM_HOST_JOIN, self._joins)
        self.t.inbox(keys.ALL_SIM_HOST_DROPS, self._drops_in)
        self._wait_for_hosts(stop)
        paced0 = self.pace_clock.now()
        for k in range(cfg.steps):
            got = self._collect(k, stop)
            own = lockstep.fire_digest(fire) if k % cfg.digest_every == 0 else ""
            hosts, counts, merged = lockstep.merge(got)
            msg = MergedDrops(**self._header(fire.time_s), world_id=self.world_id, step=k, hosts=hosts, counts=counts,
                              pos_en_m=codec.pack_array(merged.pos_en_m.astype("float64").reshape(-1, 2)),
                              litres=codec.pack_array(merged.litres.astype("float64")), digest=own,
                              gone=list(res.gone), final=k == cfg.steps - 1)
            self.t.put(keys.SIM_WORLD_DROPS, codec.encode(msg), keys.QOS_SIM_STEP)
            if own:
                self._check_digests(k, own)
            res.water_l += float(merged.litres.sum())
            lockstep.apply(fire, merged)
            fire.step(cfg.fire_dt_s)
            if (k + 1) % cfg.steps_per_episode == 0:
                res.fire_area.append(m2_to_fire_units(fire.burning_area_m2()))
                res.fire_intensity.append(fire.total_intensity())
            if (k + 1) % 30 == 0:
                self.progress("world", (k + 1) / cfg.steps)
            if cfg.realtime:  # step k+1 starts no earlier than (k+1) fire steps after the first
                ahead = paced0 + (k + 1) * cfg.fire_dt_s - self.pace_clock.now()
                if ahead > 0 and not stop.is_set():
                    self.pace_clock.sleep(ahead)
        res.steps = cfg.steps
        res.sim_seconds = fire.time_s
        res.drops = self.drops.snapshot()
        res.wall_seconds = time.monotonic() - wall0
        if res.divergences:
            log.error("world: %d replica divergence(s) in %d digest rounds", res.divergences, res.digest_rounds)
        return res
