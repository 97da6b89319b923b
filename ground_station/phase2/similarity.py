"""Policy selection by activity similarity (the paper's section 3.2.2: pi_w = Pi(w) is picked
"based on the similarity between the assigned activity and previously encountered activities").

The bank holds one policy line per (capability group, activity type). Every line starts as
the behaviour clone of the teacher (the group's default). A line that has never learned from
experience of its own is *new*; when the station first assigns activities to a new line, it
starts that line from the policy of the most similar line that has learned, instead of the
default: the learned line's actor and training state are republished as the next version of
the new line (lineage `adopted_from`), promoted and announced like any other version. From
then on the new line learns from its own trajectories.

Similarity compares what the station knows when it assigns:
- the activities themselves, as `ActivityProfile` vectors (type, size, complexity, staffing),
  against the mean profile of the activities each line has flown (`ExperienceBook`, kept in
  the bank directory so a restarted station remembers it);
- the drones, as the distance between the groups' capabilities (log speed, log tank), since
  the same activity is a different task for a drone 4x as fast with a tenth of the water.
The distance is a weighted Euclidean one over those features; the weights below say how much
one unit of each difference counts, and are the only tuning.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ground_station.phase2.bank import SEED_ALGORITHM, PolicyBank, atomic_write, bank_key, parse_bank_key
from shared.activities import Activity, ActivityType
from shared.messages import PolicyManifest
from shared.groups import CAPABILITIES, Group

log = logging.getLogger(__name__)

EXPERIENCE_FILE = "experience.json"

TYPE_WEIGHT = 1.0
"""An activity of another type counts like a radius e-fold (x2.7) different."""
GROUP_WEIGHT = 1.0
"""Per unit of log speed and log tank ratio: small vs medium (x2 speed, x5 tank) is about 1.7."""


@dataclass(frozen=True)
class ActivityProfile:
    """The features of one assigned activity that decide which experience applies to it."""

    activity_type: ActivityType
    radius_m: float
    complexity: float
    required_agents: int

    @classmethod
    def of(cls, act: Activity) -> "ActivityProfile":
        return cls(act.type, float(act.radius_m), float(act.complexity), int(act.required_agents))

    def vector(self) -> np.ndarray:
        onehot = np.zeros(len(ActivityType))
        onehot[int(self.activity_type)] = TYPE_WEIGHT / math.sqrt(2.0)  # two differing entries -> TYPE_WEIGHT
        # Sizes and workloads span orders of magnitude: compare them on a log scale.
        return np.concatenate([onehot, [math.log1p(max(self.radius_m, 0.0) / 10.0),
                                        math.log1p(max(self.complexity, 0.0)),
                                        math.log1p(max(self.required_agents, 0))]])


def group_vector(group: Group) -> np.ndarray:
    cap = CAPABILITIES[group]
    return GROUP_WEIGHT * np.array([math.log(cap.max_speed_mps), math.log(cap.water_capacity_l)])


@dataclass
class LineExperience:
    activities: int = 0
    """Activity assignments this line has flown (agent x round)."""
    mean: list[float] = field(default_factory=list)
    """Mean `ActivityProfile.vector()` of those assignments."""

    def add(self, vec: np.ndarray, count: int = 1) -> None:
        if self.activities == 0 or len(self.mean) != len(vec):
            self.mean, self.activities = [float(x) for x in vec], count
            return
        total = self.activities + count
        self.mean = [float(m + (v - m) * count / total) for m, v in zip(self.mean, vec)]
        self.activities = total


class ExperienceBook:
    """What each (group, activity) line has flown, persisted as `{bank}/experience.json`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.lines: dict[str, LineExperience] = {}
        try:
            raw = json.loads(path.read_text())
            for key, v in raw.items():
                parse_bank_key(key)  # a foreign key is a corrupt file, not a line
                self.lines[key] = LineExperience(int(v["activities"]), [float(x) for x in v["mean"]])
        except FileNotFoundError:
            pass
        except (OSError, ValueError, KeyError, TypeError) as e:
            # Experience only guides the choice of a starting policy: start afresh rather than stop.
            log.warning("experience book %s unreadable (%s); starting empty", path, e)
            self.lines = {}

    def save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        data = {k: {"activities": v.activities, "mean": v.mean} for k, v in sorted(self.lines.items())}
        atomic_write(self.path, json.dumps(data, indent=1).encode())


@dataclass(frozen=True)
class Match:
    source: str
    """Bank key of the most similar learned line."""
    distance: float


def _with_type(vec: np.ndarray, activity: ActivityType) -> np.ndarray:
    """`vec` (an `ActivityProfile.vector()`) as if its activities were of type `activity`."""
    out = vec.copy()
    out[: len(ActivityType)] = 0.0
    out[int(activity)] = TYPE_WEIGHT / math.sqrt(2.0)
    return out


def is_new(bank: PolicyBank, group: Group, activity: ActivityType) -> bool:
    """A line is new while every version of it is the untouched default (the BC seed)."""
    versions = bank.all_versions(group, activity)
    return bool(versions) and all(
        e.manifest.algorithm == SEED_ALGORITHM and not ({"adopted_from", "rollback_of"} & bank.lineage(e).keys())
        for e in versions)


def is_source(bank: PolicyBank, group: Group, activity: ActivityType) -> bool:
    """Whether the line serves a policy it learned itself (not the seed, not an adopted copy)."""
    served = bank.served(group, activity)
    return (served is not None and served.manifest.algorithm != SEED_ALGORITHM
            and "adopted_from" not in bank.lineage(served))


def learned_lines(bank: PolicyBank) -> list[str]:
    """Bank keys of the lines that serve a policy they learned themselves (the possible sources)."""
    return [bank_key(g, a) for g in Group for a in ActivityType if is_source(bank, g, a)]


def most_similar(group: Group, profile: np.ndarray, book: ExperienceBook, bank: PolicyBank,
                 exclude: str, sources: list[str] | None = None) -> Match | None:
    """The learned line nearest to activities of mean `profile` (`ActivityProfile.vector()`s)
    flown by `group`; None if no line has learned. `sources`: `learned_lines(bank)`, if known."""
    target = np.concatenate([profile, group_vector(group)])
    best: Match | None = None
    for key in sources if sources is not None else learned_lines(bank):
        if key == exclude:
            continue
        g, a = parse_bank_key(key)
        exp = book.lines.get(key)
        if exp is not None and exp.activities > 0 and len(exp.mean) + 2 == len(target):
            seen = np.asarray(exp.mean)
        else:  # a line trained elsewhere, with no recorded experience: type and drones only
            seen = _with_type(target[:-2], a)
        d = float(np.linalg.norm(target - np.concatenate([seen, group_vector(g)])))
        if best is None or d < best.distance:
            best = Match(key, d)
    return best


class PolicyMatcher:
    """The station's use of the above, once per planned round."""

    def __init__(self, bank: PolicyBank, book: ExperienceBook | None = None, save_period_s: float = 60.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bank = bank
        self.book = book if book is not None else ExperienceBook(bank.root / EXPERIENCE_FILE)
        self.save_period_s = save_period_s
        """The book is written (fsync'd) at most this often, and whenever a line adopts: what a
        crash loses is a minute of counts, which only guide the choice of a starting policy."""
        self.clock = clock
        self._saved_at = -math.inf
        self._settled: set[tuple[Group, ActivityType]] = set()
        """Lines known not to be new; versions only grow, so a line never becomes new again
        (this keeps the bank's disk reads out of every round)."""

    def after_round(self, assignment: dict[str, list[Activity]], groups: dict[str, Group]) -> list[PolicyManifest]:
        """Record what each line flies this round and start every new line that got activities
        from its most similar learned line; returns the adopted versions (to announce)."""
        means = self._line_means(assignment, groups)
        adopted = self._adopt(means)
        for (g, a), (profile, n) in means.items():
            self.book.lines.setdefault(bank_key(g, a), LineExperience()).add(profile, n)
        now = self.clock()
        if adopted or now - self._saved_at >= self.save_period_s:
            self.book.save()
            self._saved_at = now
        return adopted

    def adopt_flown(self, assignment: dict[str, list[Activity]], groups: dict[str, Group]) -> list[PolicyManifest]:
        """Start every new line of what the fleet flies now (its last assignments) from its most
        similar learned line, recording no experience (`after_round` did, when they were planned).
        The station calls it when an episode's training is done: a line assigned while nothing had
        learned yet is adopted before the status acknowledging the episode, so the fleet's next
        reports already fly it (docs/benchmarks.md, "Swarm": else that round reports the seed)."""
        adopted = self._adopt(self._line_means(assignment, groups))
        if adopted:
            self.book.save()
            self._saved_at = self.clock()
        return adopted

    @staticmethod
    def _line_means(assignment: dict[str, list[Activity]],
                    groups: dict[str, Group]) -> dict[tuple[Group, ActivityType], tuple[np.ndarray, int]]:
        """Per line flown: the mean profile of its activities weighted by their agents, and the agents."""
        # Per line, each activity once with the number of its agents: the cost grows with the
        # activities of a round, not with the fleet.
        staffed: dict[tuple[Group, ActivityType], dict[str, list]] = {}
        for agent_id, acts in assignment.items():
            g = groups.get(agent_id)
            if g is None or not acts:
                continue
            act = acts[0]  # kappa = 1: the first is flown
            entry = staffed.setdefault((g, act.type), {}).setdefault(act.id, [act, 0])
            entry[1] += 1
        flown: dict[tuple[Group, ActivityType], list[tuple[ActivityProfile, int]]] = {
            line: [(ActivityProfile.of(a), n) for _, (a, n) in sorted(acts.items())] for line, acts in staffed.items()}
        means: dict[tuple[Group, ActivityType], tuple[np.ndarray, int]] = {}
        for line, weighted in flown.items():
            vecs = np.array([p.vector() for p, _ in weighted])
            counts = np.array([n for _, n in weighted], dtype=np.float64)
            means[line] = ((vecs * counts[:, None]).sum(axis=0) / counts.sum(), int(counts.sum()))
        return means

    def _adopt(self, means: dict[tuple[Group, ActivityType], tuple[np.ndarray, int]]) -> list[PolicyManifest]:
        """Adopt every new line among `means` from its most similar learned line (none learned: none)."""
        adopted: list[PolicyManifest] = []
        sources: list[str] | None = None
        for (g, a), (profile, _) in sorted(means.items()):
            if (g, a) in self._settled:
                continue
            if not is_new(self.bank, g, a):
                self._settled.add((g, a))
                continue
            if sources is None:
                sources = learned_lines(self.bank)  # once per round, and only when a line is new
            m = most_similar(g, profile, self.book, self.bank, exclude=bank_key(g, a), sources=sources)
            if m is None:
                continue  # nothing learned yet anywhere: the default it is
            sg, sa = parse_bank_key(m.source)
            source = self.bank.served(sg, sa)
            manifest = self.bank.adopt(g, a, source, f"most similar learned line (distance {m.distance:.3f})",
                                       {"distance": m.distance})
            log.info("new activity line %s starts from %s v%d (distance %.3f)", bank_key(g, a), m.source,
                     source.manifest.version, m.distance)
            adopted.append(manifest)
            self._settled.add((g, a))
        return adopted
