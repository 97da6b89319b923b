"""Trajectory uploads kept until the station acknowledges them (crash and restart).

A Zenoh put is fire-and-forget: an episode's trajectories sent while the station is down,
or received by a station that is then killed before it trained them, are gone. So the
link keeps the encoded batches of every episode it sent until a signed station status
lists the episode as trained or lost (`StationStatus.episodes_trained` / `episodes_lost`),
and re-sends what is still unacknowledged when a new station incarnation (`boot_id`)
appears or the station's liveliness returns. The station drops parts it already holds, so
a re-send is safe to repeat.

Bounded, because a drone's companion computer has little memory and a swarm host holds
thousands of agents: at most `max_episodes` episodes and `max_bytes` encoded bytes. Whole
episodes are dropped, oldest first (a partial episode is worth less than a complete newer
one: the station would wait for the missing final parts until its timeout), and counted.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RetentionConfig:
    max_episodes: int = 8
    """Unacknowledged episodes kept (a station normally acknowledges one within a minute)."""
    max_bytes: int = 64 * 1024 * 1024
    """Encoded bytes kept, all episodes together (one agent sends ~10 kB per 300 s episode;
    a 300-agent swarm host ~3 MB)."""

    def __post_init__(self) -> None:
        if self.max_episodes < 1 or self.max_bytes < 1:
            raise ValueError(f"retention bounds must be >= 1, got {self.max_episodes} episodes, {self.max_bytes} bytes")


@dataclass
class RetentionStats:
    kept_episodes: int = 0
    acknowledged: int = 0
    """Episodes released because the station listed them as trained or lost."""
    dropped_episodes: int = 0
    """Episodes dropped unacknowledged to stay within the bounds (their data is lost)."""
    dropped_bytes: int = 0
    resends: int = 0
    """Re-sends done (each sends every unacknowledged batch)."""
    resent_batches: int = 0


class TrajectoryRetention:
    """Encoded (key, payload) uploads per episode, oldest episode first. Not thread-safe: the
    link's owner thread calls it."""

    def __init__(self, cfg: RetentionConfig | None = None) -> None:
        self.cfg = cfg or RetentionConfig()
        self._episodes: OrderedDict[int, list[tuple[str, bytes]]] = OrderedDict()
        self._bytes = 0
        self.stats = RetentionStats()

    @property
    def episodes(self) -> list[int]:
        return list(self._episodes)

    @property
    def bytes(self) -> int:
        return self._bytes

    def keep(self, episode: int, uploads: list[tuple[str, bytes]]) -> bool:
        """Keep one episode's uploads (added to what is kept of it); False if it cannot be kept."""
        size = sum(len(p) for _, p in uploads)
        held = self._episodes.get(episode)
        if size + sum(len(p) for _, p in held or []) > self.cfg.max_bytes:
            # Bigger than the whole bound on its own: keeping part of it would only make the
            # station wait for the rest, so none of it is kept.
            if held is not None:
                self._drop(episode, "larger than the retention bound on its own")
            else:
                self.stats.dropped_episodes += 1
            self.stats.dropped_bytes += size
            log.warning("episode %d: %d bytes of trajectories exceed the retention bound (%d): not kept for re-send",
                        episode, size, self.cfg.max_bytes)
            return False
        if held is None:
            self._episodes[episode] = held = []
            self.stats.kept_episodes += 1
        held.extend(uploads)
        self._bytes += size
        while len(self._episodes) > self.cfg.max_episodes or self._bytes > self.cfg.max_bytes:
            oldest = next(iter(self._episodes))
            self._drop(oldest, "retention bound reached")
        return True

    def _drop(self, episode: int, why: str) -> None:
        uploads = self._episodes.pop(episode)
        size = sum(len(p) for _, p in uploads)
        self._bytes -= size
        self.stats.dropped_episodes += 1
        self.stats.dropped_bytes += size
        log.warning("episode %d dropped unacknowledged (%s): %d uploads, %d bytes", episode, why, len(uploads), size)

    def acknowledge(self, episodes: Iterable[int]) -> int:
        """Release the episodes the station trained or gave up; returns how many were held."""
        n = 0
        for e in episodes:
            uploads = self._episodes.pop(e, None)
            if uploads is not None:
                self._bytes -= sum(len(p) for _, p in uploads)
                n += 1
        self.stats.acknowledged += n
        return n

    def unacknowledged(self) -> list[tuple[str, bytes]]:
        """Every kept upload, oldest episode first, in the order it was sent."""
        return [u for uploads in self._episodes.values() for u in uploads]
