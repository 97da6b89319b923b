"""A cache of the behaviour-cloned seed actor, so a new policy bank is seeded in seconds.

Cloning the scripted teacher (`phase2.seed`) takes tens of seconds to minutes on a small
station, and every fresh bank needs the same actor: the same seed and steps give the same
weights. The first bank trains it; the cache keeps the actor's weights and its ONNX export
under a key that names everything the result depends on; later banks copy it.

Layout::

    root/{key}/actor.pt      the actor's state dict (torch.save, loaded weights_only)
              /policy.onnx   its ONNX export
              /meta.json     the key, what it was computed from, the sha256 and size of both files

An entry is written into a temporary directory and renamed into place, so it exists
whole or not at all. Before use it passes the checks a fresh seed passes and more: the
meta names this key, both files hash to the meta, the weights load into an `Actor` of the
shared layout, and ONNX Runtime computes what torch computes on them (`verify_onnx`, as
after every export). An entry that fails any of them is rejected with a one-line warning
naming the file and the reason, removed, and the actor trained and cached afresh.
"""

from __future__ import annotations

import hashlib
import inspect
import io
import json
import logging
import os
import pickle
import shutil
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from ground_station.phase2 import nets
from ground_station.phase2 import seed as seed_module
from ground_station.phase2.export import VerifiedExport, export_verified, sha256_hex, verify_onnx
from ground_station.phase2.nets import HIDDEN, Actor
from shared import heuristic
from shared.action import N_ACTIONS
from shared.errors import FirefleetError
from shared.observation import OBS_DIM
from shared.version import ACTION_LAYOUT_VERSION, OBS_LAYOUT_VERSION

log = logging.getLogger(__name__)

CACHE_FORMAT = 1
"""Bumped when the entry layout changes: older entries are simply never looked up."""
ACTOR_FILE = "actor.pt"
ONNX_FILE = "policy.onnx"
META_FILE = "meta.json"
HIT, TRAINED, REPLACED = "cache", "trained", "replaced"
"""`SeedOutcome.source`: from the cache; trained (no entry); trained because the entry was rejected."""


class SeedCacheCorrupt(FirefleetError):
    """A cache entry failed its checks (the message names the file and why)."""

    default_message = "seed cache entry rejected"


def default_cache_dir() -> Path:
    """$XDG_CACHE_HOME/firefleet/seeds, else ~/.cache/firefleet/seeds."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "firefleet" / "seeds"


@dataclass(frozen=True)
class SeedSpec:
    """What a seed actor is computed from; its `key` names the cache entry."""

    seed: int = 0
    steps: int = seed_module.SeedConfig.steps

    def inputs(self) -> dict:
        cfg = seed_module.SeedConfig(steps=self.steps)
        return {
            "format": CACHE_FORMAT,
            "seed": self.seed,
            "seed_config": asdict(cfg),
            "obs_layout_version": OBS_LAYOUT_VERSION,
            "action_layout_version": ACTION_LAYOUT_VERSION,
            "obs_dim": OBS_DIM,
            "n_actions": N_ACTIONS,
            "hidden": HIDDEN,
            "torch": torch.__version__,
            # The teacher, the sampler and the network are code: a change to any of them
            # changes the clone without necessarily bumping a layout version.
            "code_sha256": hashlib.sha256("".join(inspect.getsource(m) for m in (heuristic, seed_module, nets)).encode()).hexdigest(),
        }

    def key(self) -> str:
        return hashlib.sha256(json.dumps(self.inputs(), sort_keys=True).encode()).hexdigest()[:32]


@dataclass(frozen=True)
class SeedOutcome:
    export: VerifiedExport
    source: str
    """HIT, TRAINED or REPLACED."""
    path: Path
    """The cache entry used or written."""
    rejected: str = ""
    """Why the entry on disk was rejected (source REPLACED)."""


class SeedCache:
    """Seed actors under `root`, keyed by `SeedSpec.key`."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def entry(self, spec: SeedSpec) -> Path:
        return self.root / spec.key()

    def load(self, spec: SeedSpec) -> VerifiedExport | None:
        """The cached seed for `spec`, checked; None if there is none; SeedCacheCorrupt if it fails a check."""
        path = self.entry(spec)
        if not path.exists():
            return None
        meta_path = path / META_FILE
        try:
            meta = json.loads(meta_path.read_text())
            actor_bytes = (path / ACTOR_FILE).read_bytes()
            onnx_bytes = (path / ONNX_FILE).read_bytes()
        except (OSError, ValueError) as e:
            raise SeedCacheCorrupt(f"seed cache {path}: unreadable: {e}") from None
        if not isinstance(meta, dict) or meta.get("key") != spec.key() or meta.get("inputs") != spec.inputs():
            raise SeedCacheCorrupt(f"seed cache {meta_path}: names another seed than {spec}")
        for name, data in ((ACTOR_FILE, actor_bytes), (ONNX_FILE, onnx_bytes)):
            want = meta.get("files", {}).get(name, {})
            if want.get("sha256") != sha256_hex(data) or want.get("size_bytes") != len(data):
                raise SeedCacheCorrupt(f"seed cache {path / name}: does not match the sha256 in {META_FILE}")
        try:
            # weights_only: the cache is data, never code to run on the station.
            state = torch.load(io.BytesIO(actor_bytes), map_location="cpu", weights_only=True)
            actor = Actor(OBS_DIM, N_ACTIONS, HIDDEN)
            actor.load_state_dict(state)
        except (RuntimeError, pickle.UnpicklingError, EOFError, KeyError, TypeError) as e:
            raise SeedCacheCorrupt(f"seed cache {path / ACTOR_FILE}: not an actor of the shared layout: {e}") from None
        actor.eval()
        try:
            verify_onnx(onnx_bytes, actor, OBS_DIM)
        except FirefleetError as e:
            raise SeedCacheCorrupt(f"seed cache {path / ONNX_FILE}: {e}") from None
        return VerifiedExport(actor, onnx_bytes)

    def store(self, spec: SeedSpec, export: VerifiedExport) -> Path:
        """Write the entry for `spec` whole (temporary directory, then a rename); returns its path."""
        path = self.entry(spec)
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / f".{spec.key()}.{uuid.uuid4().hex}.tmp"
        tmp.mkdir()
        try:
            buf = io.BytesIO()
            torch.save(export.actor.state_dict(), buf)
            files = {ACTOR_FILE: buf.getvalue(), ONNX_FILE: export.onnx}
            meta = {"key": spec.key(), "inputs": spec.inputs(),
                    "files": {n: {"sha256": sha256_hex(d), "size_bytes": len(d)} for n, d in files.items()}}
            files[META_FILE] = json.dumps(meta, indent=1, sort_keys=True).encode()
            for name, data in files.items():
                with open(tmp / name, "wb") as f:
                    f.write(data)
                    f.flush()
                    os.fsync(f.fileno())
            if path.exists():
                shutil.rmtree(path)  # a rejected entry: replaced, never mixed with the new files
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return path

    def get_or_train(self, spec: SeedSpec, train: Callable[[], Actor]) -> SeedOutcome:
        """The cached seed for `spec` if it passes its checks, else `train()`, exported,
        verified and cached. A cache that cannot be written is logged and skipped: the
        seed is still good, the next bank just trains again."""
        rejected = ""
        try:
            cached = self.load(spec)
        except SeedCacheCorrupt as e:
            rejected = str(e)
            log.warning("%s; rejected, training the seed afresh", rejected)
            cached = None
        if cached is not None:
            log.info("seed actor from the cache %s", self.entry(spec))
            return SeedOutcome(cached, HIT, self.entry(spec))
        export = export_verified(train())
        path = self.entry(spec)
        try:
            path = self.store(spec, export)
            log.info("seed actor cached in %s", path)
        except OSError as e:
            log.warning("seed cache %s: cannot write (%s); the next fresh bank trains its seed again", path, e)
        return SeedOutcome(export, REPLACED if rejected else TRAINED, path, rejected)
