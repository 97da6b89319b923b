"""The agent's policy cache: verifies every blob, installs atomically, selects by (group, activity).

A policy is installed only if its bytes hash to the manifest's sha256, its layout versions
and sizes match this build's observation/action layout, and ONNX Runtime loads it with the
manifest's io names. Anything else raises PolicyRejected and the previous version stays.

What arrives over the network (`install_blob`) must also carry the station's Ed25519
signature over its manifest (`shared.signing`), verified with the keys of `trust`, and a
version that may follow the installed one: not older or equal (a replay; the very same
artifact again is a silent no-op), not more than `trust.max_version_jump` ahead. Without
a trusted key nothing from the network is installed. Every refusal is counted in
`refused` by reason. `install` is the local, trusted path (tests, benchmarks, tools).
With a trust, cached policies are used at start only if their signature still verifies.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections import Counter
from pathlib import Path

import msgspec

from edge_agent.policy.runner import PolicyRunner
from shared.action import ACTION_LAYOUT_VERSION, N_ACTIONS
from shared.activities import ActivityType
from shared.errors import PolicyRejected
from shared.groups import Group
from shared.messages import PolicyBlob, PolicyManifest
from shared.observation import OBS_DIM, OBS_LAYOUT_VERSION
from shared.signing import NO_TRUST, SignatureRejected, StationTrust

log = logging.getLogger(__name__)


def policy_key(group: Group, activity: ActivityType) -> str:
    return f"{group.key}/{activity.key}"


def verify_blob(manifest: PolicyManifest, onnx: bytes) -> None:
    digest = hashlib.sha256(onnx).hexdigest()
    if digest != manifest.sha256:
        raise PolicyRejected(f"policy {policy_key(manifest.group, manifest.activity_type)} v{manifest.version}: sha256 mismatch", "sha256")
    if len(onnx) != manifest.size_bytes:
        raise PolicyRejected(f"policy v{manifest.version}: {len(onnx)} bytes, manifest says {manifest.size_bytes}", "size")
    if manifest.obs_layout_version != OBS_LAYOUT_VERSION or manifest.obs_dim != OBS_DIM:
        raise PolicyRejected(f"policy v{manifest.version}: observation layout {manifest.obs_layout_version}/{manifest.obs_dim} != {OBS_LAYOUT_VERSION}/{OBS_DIM}", "layout")
    if manifest.action_layout_version != ACTION_LAYOUT_VERSION or manifest.n_actions != N_ACTIONS:
        raise PolicyRejected(f"policy v{manifest.version}: action layout {manifest.action_layout_version}/{manifest.n_actions} != {ACTION_LAYOUT_VERSION}/{N_ACTIONS}", "layout")


def atomic_write(path: Path, data: bytes) -> None:
    """Write `data` so that a crash leaves the old file or the new one, never a mix."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class PolicyStore:
    """Installed policies for one process (a drone, or a swarm host shared by all its agents)."""

    def __init__(self, cache_dir: Path | None = None, threads: int = 1, trust: StationTrust | None = None) -> None:
        self.cache_dir = cache_dir
        self.threads = threads
        self.trust = trust if trust is not None else NO_TRUST
        """The station keys network blobs must be signed with (none: nothing is accepted)."""
        self._runners: dict[str, PolicyRunner] = {}
        self._staged: dict[str, PolicyRunner] = {}
        """Per line, a newer version the station stages for some agents (never persisted: a
        restarted agent flies the installed one until an assignment stages it again)."""
        self.rejected = 0
        self.refused: Counter[str] = Counter()
        """Refusals by reason (every rejection, signature and version checks included)."""
        if cache_dir is not None:
            cache_dir.mkdir(parents=True, exist_ok=True)
            self._load_cache()

    def _load_cache(self) -> None:
        assert self.cache_dir is not None
        for man_path in sorted(self.cache_dir.glob("*.manifest.json")):
            try:
                manifest = msgspec.json.decode(man_path.read_bytes(), type=PolicyManifest)
                onnx = man_path.with_name(man_path.name.replace(".manifest.json", ".onnx")).read_bytes()
                if self.trust.enabled:
                    self.trust.verify(manifest)  # the cache is as untrusted as the network
                self.install(manifest, onnx, persist=False)
            except (OSError, msgspec.DecodeError, PolicyRejected, SignatureRejected) as e:
                log.warning("ignoring cached policy %s: %s", man_path.name, e)

    def install(self, manifest: PolicyManifest, onnx: bytes, persist: bool = True) -> bool:
        """Install if newer than what is held; True if installed. Raises PolicyRejected."""
        key = policy_key(manifest.group, manifest.activity_type)
        held = self._runners.get(key)
        if held is not None and held.manifest.version >= manifest.version:
            return False
        try:
            verify_blob(manifest, onnx)
            runner = PolicyRunner(onnx, manifest, self.threads)
        except PolicyRejected as e:
            self.rejected += 1
            self.refused[e.reason] += 1
            raise
        if persist and self.cache_dir is not None:
            stem = key.replace("/", "_")
            atomic_write(self.cache_dir / f"{stem}.onnx", onnx)
            atomic_write(self.cache_dir / f"{stem}.manifest.json", msgspec.json.encode(manifest))
        self._runners[key] = runner  # the swap: the next decision step uses the new version
        staged = self._staged.get(key)
        if staged is not None and staged.manifest.version <= manifest.version:
            del self._staged[key]  # promoted (or overtaken): the installed one is the same or newer
        log.info("installed policy %s v%d", key, manifest.version)
        return True

    def install_blob(self, blob: PolicyBlob) -> bool:
        """Install a blob from the network: signature and version checks, then `install`.
        True if installed, False if it is the very artifact already installed; raises
        PolicyRejected (counted in `refused`) otherwise."""
        m = blob.manifest
        key = policy_key(m.group, m.activity_type)
        held = self._runners.get(key)
        try:
            self.trust.verify(m)
            if held is not None and m.version == held.manifest.version and m.sha256 == held.manifest.sha256:
                return False  # the same artifact again (a re-fetch of latest): nothing to do
            self.trust.check_version(m.version, held.manifest.version if held is not None else 0)
        except SignatureRejected as e:
            self.rejected += 1
            self.refused[e.reason] += 1
            raise PolicyRejected(f"policy {key} v{m.version}: {e}", e.reason) from None
        return self.install(m, blob.onnx)

    def install_staged(self, blob: PolicyBlob) -> bool:
        """Hold a staged version of a line beside the installed one (signature checked; it must
        be newer than the installed version). True if held now; raises PolicyRejected."""
        m = blob.manifest
        key = policy_key(m.group, m.activity_type)
        held = self._runners.get(key)
        staged = self._staged.get(key)
        if staged is not None and staged.manifest.version == m.version and staged.manifest.sha256 == m.sha256:
            return False
        try:
            self.trust.verify(m)
            self.trust.check_version(m.version, held.manifest.version if held is not None else 0)
            verify_blob(m, blob.onnx)
            runner = PolicyRunner(blob.onnx, m, self.threads)
        except SignatureRejected as e:
            self.rejected += 1
            self.refused[e.reason] += 1
            raise PolicyRejected(f"staged policy {key} v{m.version}: {e}", e.reason) from None
        except PolicyRejected as e:
            self.rejected += 1
            self.refused[e.reason] += 1
            raise
        self._staged[key] = runner
        log.info("holding staged policy %s v%d", key, m.version)
        return True

    def runner_at(self, group: Group, activity: ActivityType, version: int) -> PolicyRunner | None:
        """The installed or staged runner of exactly `version`, else None."""
        key = policy_key(group, activity)
        for r in (self._runners.get(key), self._staged.get(key)):
            if r is not None and r.manifest.version == version:
                return r
        return None

    def runner(self, group: Group, activity: ActivityType) -> PolicyRunner | None:
        return self._runners.get(policy_key(group, activity))

    def version(self, group: Group, activity: ActivityType) -> int:
        r = self._runners.get(policy_key(group, activity))
        return r.manifest.version if r else 0

    def versions(self) -> dict[str, int]:
        return {k: r.manifest.version for k, r in self._runners.items()}
