"""The policy bank B_g: every version of the policy for each (capability group, activity type),
on disk, surviving restarts.

Layout::

    root/{group}/{activity}/v{version:05d}/policy.onnx    the actor the drones run
                                          /state.pt       actor, critic, optimizer state
                                          /manifest.json  shared.messages.PolicyManifest

Every file is written atomically (temporary file in the same directory, fsync, rename,
fsync of the directory), and the manifest is written last: a version exists once its
manifest does. A crash mid-write leaves a directory without a manifest, which loading
skips. A version whose ONNX bytes no longer hash to its manifest is skipped too. Skipped
versions are logged once and left on disk for inspection (never deleted), and the
previous good version is served instead; their numbers are never reused.

Several processes may open one bank (the station, its training process with
`train_process = true`, `firefleet ground bank`): every read and write holds `_BankLock`, a
thread lock plus an exclusive `flock` on `root/.bank.lock`, so a version number is taken and a
served pointer moved by one writer at a time.
"""

from __future__ import annotations

import copy
import errno
import fcntl
import io
import json
import logging
import os
import pickle
import re
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import torch

from ground_station.phase2.export import (
    INPUT_NAME,
    OUTPUT_NAME,
    VerifiedExport,
    export_verified,
    sha256_hex,
)
from ground_station.phase2.nets import Actor, Critic
from ground_station.phase2.ppo import make_optimizer
from shared.action import N_ACTIONS
from shared.activities import ActivityType
from shared.errors import FirefleetError
from shared.groups import Group
from shared.messages import PolicyManifest
from shared.observation import OBS_DIM
from shared.version import ACTION_LAYOUT_VERSION, OBS_LAYOUT_VERSION
from shared.version_dirs import version_dir_name, version_dirs

log = logging.getLogger(__name__)

ONNX_FILE = "policy.onnx"
STATE_FILE = "state.pt"
MANIFEST_FILE = "manifest.json"
LINEAGE_FILE = "lineage.json"
"""Where a version came from: parent, algorithm, episodes, merge (written before the manifest)."""
EVAL_FILE = "eval.json"
"""Held-out evaluation score of a version (written by `PolicyBank.record_eval`, may come later)."""
SERVED_FILE = "served.json"
"""Per (group, activity): the version served now and the ones served before (rollback)."""
SEED_ALGORITHM = "bc"
"""`algorithm` of the version-1 policies cloned from the heuristic."""

_TMP_FILE = re.compile(r"^\..+\.[0-9a-f]{32}\.tmp$")
"""The temporary files of `atomic_write` (`.{name}.{uuid hex}.tmp`)."""


@dataclass
class BankRecovery:
    """What `PolicyBank.recover` found after a crash."""

    removed_tmp: list[Path] = field(default_factory=list)
    incomplete: list[Path] = field(default_factory=list)


class PolicyNotFound(FirefleetError):
    """The bank holds no good version for a (group, activity); seed it first."""

    default_message = "no policy in the bank"


class BankWriteError(FirefleetError, OSError):
    """A file of the bank could not be written (a full disk, a quota, an I/O error). One line:
    the path and the cause (an OSError too, so callers that handle OS errors still do);
    nothing half-written is left that loading would serve."""

    default_message = "policy bank write failed"


class StateUnreadable(FirefleetError):
    """A version's state.pt cannot be loaded (its ONNX may still be served)."""

    default_message = "policy training state unreadable"


@dataclass(frozen=True)
class BankEntry:
    manifest: PolicyManifest
    onnx: bytes
    path: Path
    """The version directory."""


def bank_key(group: Group, activity: ActivityType) -> str:
    """"group/activity", the key `AgentStatus.policy_versions` and `versions()` use."""
    return f"{group.key}/{activity.key}"


def parse_bank_key(text: str) -> tuple[Group, ActivityType]:
    """The inverse of `bank_key`; ValueError naming the bad part."""
    g, _, a = text.partition("/")
    acts = {x.key: x for x in ActivityType}
    if a not in acts:
        raise ValueError(f"unknown activity {a!r} in {text!r}; expected one of {sorted(acts)}")
    return Group.parse(g), acts[a]


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that a crash leaves either the old file or the new one.

    Raises BankWriteError (one line naming `path`) if the OS refuses: a full disk reads
    "no space left on device"; the temporary file is removed and `path` is untouched."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass  # the write's error is the one to report
        if isinstance(e, OSError):
            raise BankWriteError(f"policy bank: cannot write {path}: {_os_cause(e)}") from e
        raise
    _fsync_dir(path.parent)


def _mkdir_version(path: Path) -> None:
    """Create a version directory (and make its entry durable); BankWriteError if refused."""
    try:
        path.mkdir()
        _fsync_dir(path.parent)
    except FileExistsError:
        raise
    except OSError as e:
        raise BankWriteError(f"policy bank: cannot create {path}: {_os_cause(e)}") from e


def _os_cause(e: OSError) -> str:
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        return "no space left on device"
    return (e.strerror or str(e)).lower()


class _BankLock:
    """Re-entrant within a process (a thread lock), exclusive between processes (`flock` on a
    file in the bank, taken at the outermost entry, released at the last exit). Where the file
    cannot be opened (a read-only bank) the thread lock alone is held."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._thread = threading.RLock()
        self._depth = 0
        self._fd: int | None = None

    def __enter__(self) -> "_BankLock":
        self._thread.acquire()
        if self._depth == 0:
            try:
                self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
                fcntl.flock(self._fd, fcntl.LOCK_EX)
            except OSError as e:
                if self._fd is not None:
                    os.close(self._fd)
                self._fd = None
                log.debug("bank lock %s not held (%s): this process's threads only", self.path, _os_cause(e))
        self._depth += 1
        return self

    def __exit__(self, *exc) -> None:
        self._depth -= 1
        if self._depth == 0 and self._fd is not None:
            fd, self._fd = self._fd, None
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
        self._thread.release()


class PolicyBank:
    """Versions per (group, activity) under `root`; safe to share between threads and processes."""

    LOCK_FILE = ".bank.lock"

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = _BankLock(self.root / self.LOCK_FILE)
        self._warned: set[Path] = set()

    # -- reading -----------------------------------------------------------------------

    def _dir(self, group: Group, activity: ActivityType) -> Path:
        return self.root / group.key / activity.key

    def _version_dirs(self, group: Group, activity: ActivityType) -> list[tuple[int, Path]]:
        """Every v* directory, good or not, newest first."""
        return version_dirs(self._dir(group, activity))

    def _skip(self, path: Path, why: str) -> None:
        if path not in self._warned:
            self._warned.add(path)
            log.warning("policy bank: skipping %s: %s (left on disk; serving the previous good version)", path, why)

    def _load(self, group: Group, activity: ActivityType, version: int, path: Path) -> BankEntry | None:
        """The entry at `path` if it is complete and intact, else None (logged once)."""
        man_path = path / MANIFEST_FILE
        if not man_path.is_file():
            self._skip(path, "no manifest (interrupted write)")
            return None
        try:
            manifest = msgspec.json.decode(man_path.read_bytes(), type=PolicyManifest)
            onnx = (path / ONNX_FILE).read_bytes()
        except (OSError, msgspec.DecodeError) as e:
            self._skip(path, f"unreadable: {e}")
            return None
        if (manifest.group, manifest.activity_type, manifest.version) != (group, activity, version):
            self._skip(path, f"manifest names {manifest.group.key}/{manifest.activity_type.key} v{manifest.version}")
            return None
        if sha256_hex(onnx) != manifest.sha256 or len(onnx) != manifest.size_bytes:
            self._skip(path, "policy.onnx does not match the manifest's sha256")
            return None
        return BankEntry(manifest, onnx, path)

    def latest(self, group: Group, activity: ActivityType) -> BankEntry | None:
        """The newest good version, or None if there is none."""
        with self._lock:
            for version, path in self._version_dirs(group, activity):
                entry = self._load(group, activity, version, path)
                if entry is not None:
                    return entry
            return None

    def get(self, group: Group, activity: ActivityType, version: int) -> BankEntry | None:
        """That version if it exists and is intact, else None."""
        with self._lock:
            path = self._dir(group, activity) / version_dir_name(version)
            if not path.is_dir():
                return None
            return self._load(group, activity, version, path)

    def load_state(self, entry: BankEntry) -> dict:
        """{"actor", "critic", "optimizer": state dicts, "obs_dim", "n_actions", "hidden"}."""
        # weights_only: a state file is data; never let it execute code on the station.
        try:
            return torch.load(entry.path / STATE_FILE, map_location="cpu", weights_only=True)
        except (OSError, EOFError, RuntimeError, pickle.UnpicklingError) as e:
            raise StateUnreadable(f"{entry.path / STATE_FILE}: {e}") from None

    def versions(self) -> dict[str, int]:
        """"group/activity" -> latest good version, for every pair that has one."""
        out: dict[str, int] = {}
        for g in Group:
            for a in ActivityType:
                e = self.latest(g, a)
                if e is not None:
                    out[bank_key(g, a)] = e.manifest.version
        return out

    def lineage(self, entry: BankEntry) -> dict:
        """Where a version came from (parent, algorithm, episodes, merge); {} for old versions."""
        try:
            return json.loads((entry.path / LINEAGE_FILE).read_text())
        except (OSError, ValueError):
            return {}

    def eval_score(self, entry: BankEntry) -> float | None:
        """The held-out score recorded for a version (higher is better), or None."""
        try:
            return float(json.loads((entry.path / EVAL_FILE).read_text())["score"])
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def all_versions(self, group: Group, activity: ActivityType) -> list[BankEntry]:
        """Every good version, oldest first."""
        with self._lock:
            out = [self._load(group, activity, v, p) for v, p in self._version_dirs(group, activity)]
            return [e for e in reversed(out) if e is not None]

    def served(self, group: Group, activity: ActivityType) -> BankEntry | None:
        """The version the station hands out: the one promoted last (`promote`, `rollback`)
        if it is still good; else the best held-out score; else the newest."""
        with self._lock:
            pointer = self._served_pointer(group, activity)
            if pointer.get("version") is not None:
                entry = self.get(group, activity, int(pointer["version"]))
                if entry is not None:
                    return entry
                self._skip(self._dir(group, activity) / SERVED_FILE, f"served version v{pointer['version']} is gone")
            scored = [(sc, e.manifest.version, e) for e in self.all_versions(group, activity)
                      if (sc := self.eval_score(e)) is not None]
            if scored:
                return max(scored, key=lambda t: (t[0], t[1]))[2]
            return self.latest(group, activity)

    def served_versions(self) -> dict[str, int]:
        """"group/activity" -> served version, for every pair that has one."""
        out: dict[str, int] = {}
        for g in Group:
            for a in ActivityType:
                e = self.served(g, a)
                if e is not None:
                    out[bank_key(g, a)] = e.manifest.version
        return out

    def is_pinned(self, group: Group, activity: ActivityType) -> bool:
        """Whether a version was promoted explicitly (else `served` falls back to score or newest)."""
        return self._served_pointer(group, activity).get("version") is not None

    def _served_pointer(self, group: Group, activity: ActivityType) -> dict:
        try:
            return json.loads((self._dir(group, activity) / SERVED_FILE).read_text())
        except (OSError, ValueError):
            return {}

    def record_eval(self, group: Group, activity: ActivityType, version: int, score: float, details: dict | None = None) -> None:
        """Store a version's held-out score (higher is better)."""
        entry = self.get(group, activity, version)
        if entry is None:
            raise PolicyNotFound(f"{bank_key(group, activity)} v{version} is not in the bank")
        atomic_write(entry.path / EVAL_FILE, json.dumps({"score": float(score), **(details or {})}, indent=1).encode())

    def promote(self, group: Group, activity: ActivityType, version: int, why: str) -> None:
        """Serve `version` from now on (kept across restarts); the previous one is remembered."""
        with self._lock:
            if self.get(group, activity, version) is None:
                raise PolicyNotFound(f"{bank_key(group, activity)} v{version} is not in the bank")
            cur = self.served(group, activity)
            pointer = self._served_pointer(group, activity)
            history = list(pointer.get("history", []))
            if cur is not None and cur.manifest.version != version:
                history.append(cur.manifest.version)
            self._dir(group, activity).mkdir(parents=True, exist_ok=True)
            atomic_write(self._dir(group, activity) / SERVED_FILE,
                         json.dumps({"version": version, "why": why, "history": history[-50:]}, indent=1).encode())
            log.info("policy bank: serving %s v%d (%s)", bank_key(group, activity), version, why)

    def promote_if_better(self, group: Group, activity: ActivityType, version: int) -> bool:
        """Promote a scored version if it scores at least as well as the served one."""
        cand = self.get(group, activity, version)
        cur = self.served(group, activity)
        if cand is None:
            raise PolicyNotFound(f"{bank_key(group, activity)} v{version} is not in the bank")
        c_score = self.eval_score(cand)
        if c_score is None:
            raise ValueError(f"{bank_key(group, activity)} v{version} has no held-out score; record_eval first")
        inc = self.eval_score(cur) if cur is not None else None
        if cur is None or inc is None or c_score >= inc:
            self.promote(group, activity, version, f"score {c_score:.4g} >= incumbent {inc}")
            return True
        return False

    def rollback(self, group: Group, activity: ActivityType, to_version: int | None = None) -> int:
        """Serve an earlier version's policy again: `to_version`, else the one served before.

        Versions only grow (agents refuse an older version than the one they fly, so a replayed
        announcement cannot downgrade them), so the old policy is re-published under a new
        version number whose lineage says `rollback_of`; returns that new version.
        """
        with self._lock:
            pointer = self._served_pointer(group, activity)
            history = list(pointer.get("history", []))
            if to_version is None:
                current = pointer.get("version")
                while history and (self.get(group, activity, history[-1]) is None or history[-1] == current):
                    history.pop()
                if not history:
                    raise PolicyNotFound(f"{bank_key(group, activity)}: nothing served before to roll back to")
                to_version = history.pop()
            old = self.get(group, activity, to_version)
            if old is None:
                raise PolicyNotFound(f"{bank_key(group, activity)} v{to_version} is not in the bank")
            manifest = self._republish(old, {"rollback_of": to_version})
            cur = self.served(group, activity)
            if cur is not None:
                history.append(cur.manifest.version)
            atomic_write(self._dir(group, activity) / SERVED_FILE,
                         json.dumps({"version": manifest.version, "why": f"rollback to v{to_version}",
                                     "history": history[-50:]}, indent=1).encode())
            log.warning("policy bank: rolled %s back to v%d's policy as v%d", bank_key(group, activity), to_version, manifest.version)
            return manifest.version

    def adopt(self, group: Group, activity: ActivityType, source: BankEntry, why: str, lineage: dict | None = None) -> PolicyManifest:
        """Start the line (group, activity) from another line's policy: `source`'s actor and
        training state become the next version here (lineage `adopted_from`), served from now on."""
        with self._lock:
            cur = self.served(group, activity)
            src_key = bank_key(source.manifest.group, source.manifest.activity_type)
            manifest = self._republish(source, {"adopted_from": src_key, "adopted_version": source.manifest.version,
                                                **(lineage or {})},
                                       into=(group, activity), parent_version=cur.manifest.version if cur is not None else 0)
            self.promote(group, activity, manifest.version, f"adopted {src_key} v{source.manifest.version}: {why}")
            return manifest

    def _republish(self, old: BankEntry, lineage: dict, into: tuple[Group, ActivityType] | None = None,
                   parent_version: int | None = None) -> PolicyManifest:
        """A copy of `old` (ONNX, training state) as the next version of its line, or of `into`."""
        g, a = into if into is not None else (old.manifest.group, old.manifest.activity_type)
        existing = self._version_dirs(g, a)
        version = existing[0][0] + 1 if existing else 1
        self._dir(g, a).mkdir(parents=True, exist_ok=True)
        path = self._dir(g, a) / version_dir_name(version)
        _mkdir_version(path)
        parent = old.manifest.version if parent_version is None else parent_version
        manifest = msgspec.structs.replace(old.manifest, group=g, activity_type=a, version=version,
                                           parent_version=parent, signature="")
        atomic_write(path / ONNX_FILE, old.onnx)
        atomic_write(path / STATE_FILE, (old.path / STATE_FILE).read_bytes())
        atomic_write(path / LINEAGE_FILE, json.dumps({"version": version, "parent_version": parent,
                                                      "algorithm": old.manifest.algorithm, **lineage}, indent=1).encode())
        atomic_write(path / MANIFEST_FILE, msgspec.json.encode(manifest))
        return manifest

    def highest_trained_episode(self) -> int:
        """The highest `trained_on_episode` of any good version (-1: only seeds); the episode
        ledger's floor when its own file is gone."""
        with self._lock:
            return max((e.manifest.trained_on_episode for g in Group for a in ActivityType
                        for e in self.all_versions(g, a)), default=-1)

    def recover(self, min_age_s: float = 5.0) -> BankRecovery:
        """After a crash: remove `atomic_write` temporary files older than `min_age_s` (a live
        write holds one for milliseconds; younger ones may belong to a bank command running
        now) and list the version directories without a manifest. Those are never served or
        renumbered (`add` counts them) and are left on disk for inspection. Logs one line each."""
        rec = BankRecovery()
        now = time.time()
        with self._lock:
            for tmp in self.root.rglob(".*.tmp"):
                if _TMP_FILE.match(tmp.name) and tmp.is_file():
                    try:
                        if now - tmp.stat().st_mtime >= min_age_s:
                            tmp.unlink()
                            rec.removed_tmp.append(tmp)
                    except OSError:
                        pass  # gone meanwhile, or not ours to remove: readers ignore it either way
            for g in Group:
                for a in ActivityType:
                    rec.incomplete.extend(p for _, p in self._version_dirs(g, a) if not (p / MANIFEST_FILE).is_file())
        if rec.removed_tmp:
            log.warning("policy bank: removed %d temporary file(s) of an interrupted write: %s",
                        len(rec.removed_tmp), ", ".join(str(p.relative_to(self.root)) for p in rec.removed_tmp[:5]))
        if rec.incomplete:
            log.warning("policy bank: %d version dir(s) without a manifest (interrupted write) ignored, never served: %s",
                        len(rec.incomplete), ", ".join(str(p.relative_to(self.root)) for p in rec.incomplete[:5]))
        return rec

    # -- writing -----------------------------------------------------------------------

    def add(
        self,
        group: Group,
        activity: ActivityType,
        actor: Actor,
        critic: Critic,
        optimizer: torch.optim.Optimizer,
        onnx_bytes: bytes,
        parent_version: int,
        algorithm: str,
        trained_on_episode: int,
        created_s: float,
        extra_state: dict | None = None,
        lineage: dict | None = None,
    ) -> PolicyManifest:
        """Store a new version (latest + 1) and return its manifest.

        The number is one past the highest version directory present, good or not, so a
        skipped version's number is never given to different bytes.
        """
        if actor.obs_dim != OBS_DIM or actor.n_actions != N_ACTIONS:
            # The manifest states the shared layout versions; a different size would lie.
            raise ValueError(f"actor {actor.obs_dim} -> {actor.n_actions} is not the shared layout {OBS_DIM} -> {N_ACTIONS}")
        with self._lock:
            existing = self._version_dirs(group, activity)
            version = existing[0][0] + 1 if existing else 1
            act_dir = self._dir(group, activity)
            act_dir.mkdir(parents=True, exist_ok=True)
            path = act_dir / version_dir_name(version)
            _mkdir_version(path)
            manifest = PolicyManifest(
                group=group,
                activity_type=activity,
                version=version,
                parent_version=parent_version,
                algorithm=algorithm,
                sha256=sha256_hex(onnx_bytes),
                size_bytes=len(onnx_bytes),
                obs_layout_version=OBS_LAYOUT_VERSION,
                action_layout_version=ACTION_LAYOUT_VERSION,
                obs_dim=actor.obs_dim,
                n_actions=actor.n_actions,
                input_name=INPUT_NAME,
                output_name=OUTPUT_NAME,
                created_s=created_s,
                trained_on_episode=trained_on_episode,
            )
            state = {
                "actor": actor.state_dict(),
                "critic": critic.state_dict(),
                "optimizer": optimizer.state_dict(),
                "obs_dim": actor.obs_dim,
                "n_actions": actor.n_actions,
                "hidden": actor.hidden,
                "critic_dim": critic.obs_dim,
                **(extra_state or {}),
            }
            buf = io.BytesIO()
            torch.save(state, buf)
            atomic_write(path / ONNX_FILE, onnx_bytes)
            atomic_write(path / STATE_FILE, buf.getvalue())
            atomic_write(path / LINEAGE_FILE, json.dumps({"version": version, "parent_version": parent_version,
                                                          "algorithm": algorithm, **(lineage or {})}, indent=1).encode())
            atomic_write(path / MANIFEST_FILE, msgspec.json.encode(manifest))  # the commit point
            log.info("policy bank: stored %s v%d (%s, parent v%d)", bank_key(group, activity), version, algorithm, parent_version)
            return manifest

    def missing_seed(self) -> list[tuple[Group, ActivityType]]:
        """The (group, activity) pairs without a good version: what `ensure_seeded` would seed."""
        with self._lock:
            return [(g, a) for g in Group for a in ActivityType if self.latest(g, a) is None]

    def ensure_seeded(self, seed_fn: Callable[[], Actor | VerifiedExport], created_s: float,
                      should_stop: Callable[[], bool] | None = None) -> dict[str, PolicyManifest]:
        """Give every (group, activity) without a good version a seed version; returns the new manifests.

        `seed_fn` (behaviour cloning, or a verified cached seed) runs at most once, without
        the bank's lock held: it may take a minute, and the station's readers (status, the
        policy queryable) must not wait for it. It returns an actor, exported and verified
        here, or a `VerifiedExport`. Each pair gets its own copy of that actor, a fresh critic
        and a fresh optimizer. `should_stop` is asked between pairs: each stored pair is a
        whole version (manifest last), the rest are seeded on the next start.
        """
        if not self.missing_seed():
            return {}
        base = seed_fn()
        seeded = base if isinstance(base, VerifiedExport) else export_verified(base)
        out: dict[str, PolicyManifest] = {}
        with self._lock:
            for g, a in self.missing_seed():  # again: another writer may have added some meanwhile
                if should_stop is not None and should_stop():
                    log.warning("policy bank: seeding stopped with %d pair(s) seeded; the rest are seeded on the next start", len(out))
                    break
                actor = copy.deepcopy(seeded.actor)
                with torch.random.fork_rng(devices=[]):
                    # A fixed seed per pair: the same bank is built from the same seed actor.
                    torch.manual_seed(1000 + 10 * int(g) + int(a))
                    critic = Critic(actor.obs_dim, actor.hidden)
                optimizer = make_optimizer(actor, critic)
                out[bank_key(g, a)] = self.add(
                    g, a, actor, critic, optimizer, seeded.onnx,
                    parent_version=0, algorithm=SEED_ALGORITHM, trained_on_episode=-1, created_s=created_s,
                )
        return out


def restore(state: dict) -> tuple[Actor, Critic, torch.optim.Optimizer]:
    """Rebuild (actor, critic, optimizer) from `PolicyBank.load_state`."""
    actor = Actor(state["obs_dim"], state["n_actions"], state["hidden"])
    # A centralised critic's input is wider than the actor's (shared.critic_state).
    critic = Critic(state.get("critic_dim", state["obs_dim"]), state["hidden"])
    actor.load_state_dict(state["actor"])
    critic.load_state_dict(state["critic"])
    optimizer = make_optimizer(actor, critic)
    optimizer.load_state_dict(state["optimizer"])
    return actor, critic, optimizer


