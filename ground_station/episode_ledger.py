"""Which episodes the station has trained, given up or opened: on disk, surviving restarts.

A kill -9 of the station must not make it forget an episode: a restarted station that did
not know it had trained episode 7 would train it again on re-sent data, and one that did
not know episode 8 was open could neither wait for its re-send nor tell the swarm it is
lost. So `{bank_dir}/episodes.json` holds

    {"trained": [...], "lost": [...], "open": [...], "next_episode": N}

written atomically (`bank.atomic_write`: temporary file, fsync, rename, fsync of the
directory) when it changes. Episodes are opened on their first accepted trajectory, before
the station trains them, and the ledger is saved before every status that acknowledges an
episode leaves the station (`Station.publish_status`), so an acknowledged episode is always
on disk. `next_episode` never goes down: the swarm numbers its episodes from it.

A ledger that cannot be read is moved aside (`episodes.json.corrupt-<time>`) with an error
log line; the station then starts from the bank's own record (the highest
`trained_on_episode` of its versions), so episode numbers still do not go back.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from ground_station.phase2.bank import atomic_write

log = logging.getLogger(__name__)

LEDGER_FILE = "episodes.json"
MAX_LEDGER_EPISODES = 10_000
"""Trained and lost episodes kept in the file (the newest of each); older ones are still
below `next_episode`, which is what stops a swarm from reusing them."""


@dataclass
class EpisodeLedger:
    path: Path
    trained: list[int] = field(default_factory=list)
    lost: list[int] = field(default_factory=list)
    open: set[int] = field(default_factory=set)
    """Opened (a trajectory accepted) and neither trained nor lost yet."""
    next_episode: int = 0
    _saved: tuple = ()

    @classmethod
    def load(cls, bank_dir: Path, floor: int = 0) -> EpisodeLedger:
        """The ledger in `bank_dir` (empty if none); `next_episode` is at least `floor`."""
        path = Path(bank_dir) / LEDGER_FILE
        led = cls(path)
        if path.is_file():
            try:
                raw = json.loads(path.read_text())
                led.trained = [int(e) for e in raw.get("trained", [])]
                led.lost = [int(e) for e in raw.get("lost", [])]
                led.open = {int(e) for e in raw.get("open", [])}
                led.next_episode = int(raw.get("next_episode", 0))
            except (OSError, ValueError, TypeError, AttributeError) as e:
                aside = path.with_name(f"{LEDGER_FILE}.corrupt-{int(time.time())}")
                path.replace(aside)
                log.error("episode ledger %s unreadable (%s): moved to %s; starting from the bank's episodes", path, e, aside.name)
                led = cls(path)
        led.next_episode = max(led.next_episode, floor, *(e + 1 for e in (*led.trained, *led.lost, *led.open)))
        led._saved = led._snapshot()
        return led

    def _snapshot(self) -> tuple:
        return (tuple(self.trained), tuple(self.lost), tuple(sorted(self.opened_not_closed())), self.next_episode)

    def opened_not_closed(self) -> set[int]:
        return self.open - set(self.trained) - set(self.lost)

    def is_closed(self, episode: int) -> bool:
        """Trained or lost: its trajectories are no longer wanted."""
        return episode in self.trained or episode in self.lost

    def opened(self, episode: int) -> None:
        """An episode's first trajectory was accepted: record it at once (one small write)."""
        if episode in self.open:
            return
        self.open.add(episode)
        self.next_episode = max(self.next_episode, episode + 1)
        self.save()

    def update(self, trained: Iterable[int], lost: Iterable[int]) -> None:
        """Adopt the station's trained and lost lists (they only grow) and save if anything changed."""
        self.trained = list(trained)[-MAX_LEDGER_EPISODES:]
        self.lost = list(lost)[-MAX_LEDGER_EPISODES:]
        self.open = self.opened_not_closed()
        self.next_episode = max([self.next_episode, *(e + 1 for e in (*self.trained, *self.lost))])
        self.save()

    def save(self) -> None:
        snap = self._snapshot()
        if snap == self._saved:
            return
        trained, lost, open_, nxt = snap
        atomic_write(self.path, json.dumps({"trained": list(trained), "lost": list(lost), "open": list(open_),
                                            "next_episode": nxt}).encode())
        self._saved = snap
