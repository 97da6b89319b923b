"""A swarm host's side of the simulation world (issue 10 item 4; the world: `sim.world_server`).

The host keeps a replica of the world's fire (built from the announced scenario and seed) and,
every fire step, sends its drones' water (`WaterDrops`), waits for the world's merge of every
host's water (`MergedDrops`), applies exactly that to its replica and steps it (`sim.lockstep`).
Its agents sense the replica, which equals the world's fire bit for bit (checked by digest every
report round). Every wait is bounded: the world's liveliness token going ends it at once, and
`world_timeout_s` of wall time without a merge ends it with one line.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from shared import codec, keys
from shared.errors import BadMessage
from shared.messages import HostJoin, MergedDrops, WaterDrops, WorldAnnouncement, header
from shared.transport import Inbox, ZenohTransport
from sim import lockstep
from sim.lockstep import WORLD_SENDER, Drops

log = logging.getLogger(__name__)


class WorldLost(RuntimeError):
    """The world went away, refused this host, or gave up on it (a one-line reason)."""


class WorldLink:
    def __init__(self, transport: ZenohTransport, host_id: str, agents: int, join_timeout_s: float = 60.0,
                 world_timeout_s: float = 900.0, join_period_s: float = 0.25) -> None:
        self.t = transport
        self.host_id = host_id
        self.agents = agents
        self.join_timeout_s = join_timeout_s
        self.world_timeout_s = world_timeout_s
        """Wall seconds to wait for one step's merge: the world waits for the slowest host, which
        may be waiting for the station's training (the swarm's `training_timeout_s` = 600 s)."""
        self.join_period_s = join_period_s
        self.announcement: WorldAnnouncement | None = None
        self.divergences = 0
        """World digests that differed from this replica's at the same step."""
        self.drops = codec.DropCounter()
        self.steps = 0
        self._seq = 0
        self._announce_in = Inbox(max_messages=1000)
        self._merged_in = Inbox(max_messages=100_000, max_bytes=512 * 1024 * 1024, policy="drop_newest")
        self._world_alive: bool | None = None
        self._digests: dict[int, str] = {}
        """Our digests of steps sent and not yet received (the world's comes with its merge)."""
        self._opened = False

    def _open(self) -> None:
        if self._opened:
            return
        self._opened = True
        self.t.inbox(keys.SIM_WORLD_ANNOUNCE, self._announce_in)
        self.t.inbox(keys.SIM_WORLD_DROPS, self._merged_in)
        self.t.watch_alive(keys.SIM_WORLD_ALIVE, self._on_world_alive)
        self.t.declare_alive(keys.sim_host_alive(self.host_id))

    def _on_world_alive(self, key: str, alive: bool) -> None:
        self._world_alive = alive

    def _header(self, sent_s: float) -> dict:
        self._seq += 1
        return header(self.host_id, self._seq, sent_s)

    # -- joining ---------------------------------------------------------------------------------
    def _latest_announcement(self) -> WorldAnnouncement | None:
        latest = None
        for _, payload in self._announce_in.drain():
            try:
                msg = codec.decode_ingress(payload, WorldAnnouncement, sender_in_key=WORLD_SENDER)
            except BadMessage as e:
                self.drops.drop("world_announcement", e.reason, e.detail)
                continue
            if self.announcement is not None and self.announcement.started and msg.world_id != self.announcement.world_id:
                self.drops.drop("world_announcement", codec.STALE, f"another world {msg.world_id}")
                continue
            latest = msg
        return latest

    def join(self, poll: Callable[[], None] | None = None) -> WorldAnnouncement:
        """Ask to join until the world starts with this host; the started announcement.
        TimeoutError: no world (or no start) within `join_timeout_s`; WorldLost: it started without us."""
        self._open()
        deadline = time.monotonic() + self.join_timeout_s
        last_join = -1e9
        while True:
            msg = self._latest_announcement()
            if msg is not None:
                if msg.started:
                    if self.host_id not in msg.hosts:
                        raise WorldLost(f"the simulation world {msg.world_id} started without host {self.host_id} "
                                        f"(hosts {', '.join(msg.hosts)}); start the hosts before the world fills up")
                    self.announcement = msg
                    return msg
                self.announcement = msg
            if time.monotonic() > deadline:
                raise TimeoutError(f"no simulation world started with host {self.host_id} within "
                                   f"{self.join_timeout_s:.0f} s; is `firefleet sim world` running?")
            if time.monotonic() - last_join >= self.join_period_s:
                self.t.put(keys.sim_host_join(self.host_id),
                           codec.encode(HostJoin(**self._header(0.0), host_id=self.host_id, agents=self.agents)),
                           keys.QOS_SIM_STEP)
                last_join = time.monotonic()
            if poll is not None:
                poll()
            time.sleep(0.01)

    # -- one step --------------------------------------------------------------------------------
    def step(self, k: int, fire, own: Drops, credit=None, n_own: int = 0,
             poll: Callable[[], None] | None = None) -> MergedDrops:
        """Fire step k on this host's replica: send our water, wait for the world's merge, apply
        it (with the threat credit of our agents, if any) and step the fire."""
        self.send(k, fire, own)
        return self.receive(k, fire, own, credit, n_own, poll)

    def send(self, k: int, fire, own: Drops) -> None:
        """Our water for step k (with the replica's digest at a digest step: the replica must then
        be at step k, i.e. every earlier step received)."""
        ann = self.announcement
        if ann is None or not ann.started:
            raise RuntimeError("join the world before stepping")
        digest = ""
        if k % ann.digest_every == 0:
            if self.steps != k:
                raise RuntimeError(f"digest of step {k} asked with the replica at step {self.steps}")
            digest = lockstep.fire_digest(fire)
            self._digests[k] = digest
        msg = WaterDrops(**self._header(fire.time_s), host_id=self.host_id, world_id=ann.world_id, step=k,
                         agent_index=codec.pack_array(own.index.astype("int32")),
                         pos_en_m=codec.pack_array(own.pos_en_m.astype("float64").reshape(-1, 2)),
                         litres=codec.pack_array(own.litres.astype("float64")), digest=digest)
        self.t.put(keys.sim_host_drops(self.host_id), codec.encode(msg), keys.QOS_SIM_STEP)

    def receive(self, k: int, fire, own: Drops, credit=None, n_own: int = 0,
                poll: Callable[[], None] | None = None) -> MergedDrops:
        """Wait for the world's merge of step k (already sent), apply it and step the replica."""
        ann = self.announcement
        assert ann is not None
        if self.steps != k:
            raise RuntimeError(f"step {k} received with the replica at step {self.steps}")
        merged, drops = self._wait_merged(k, poll)
        digest = self._digests.pop(k, "")
        if digest and merged.digest and merged.digest != digest:
            self.divergences += 1
            log.error("DIVERGENCE at step %d: this host's (%s) fire digest %s != the world's %s",
                      k, self.host_id, digest, merged.digest)
        lockstep.apply(fire, drops, credit, own, n_own)
        fire.step(ann.fire_dt_s)
        self.steps += 1
        return merged

    def _wait_merged(self, k: int, poll: Callable[[], None] | None) -> tuple[MergedDrops, Drops]:
        assert self.announcement is not None
        deadline = time.monotonic() + self.world_timeout_s
        while True:
            item = self._merged_in.get(timeout_s=0.002)
            if item is not None:
                try:
                    msg, drops = lockstep.decode_merged(item[1])
                    if msg.world_id != self.announcement.world_id:
                        raise BadMessage(codec.STALE, f"world {msg.world_id}")
                except BadMessage as e:
                    self.drops.drop("merged_drops", e.reason, e.detail)
                    continue
                if self.host_id in msg.gone:
                    raise WorldLost(f"the simulation world gave up on host {self.host_id} at step {msg.step}")
                if msg.step > k:
                    # merges come in order on one key (reliable): a later one means step k was lost
                    raise WorldLost(f"host {self.host_id} missed the world's step {k} (got {msg.step}): its replica cannot follow")
                if msg.step == k:
                    return msg, drops
                self.drops.drop("merged_drops", codec.DUPLICATE, f"step {msg.step} at {k}")
                continue
            if self._world_alive is False:
                raise WorldLost(f"the simulation world went away at step {k}")
            if time.monotonic() > deadline:
                raise WorldLost(f"no step {k} from the simulation world within {self.world_timeout_s:.0f} s")
            if poll is not None:
                poll()
