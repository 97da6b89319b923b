"""The agent's fire-detector cache: verifies every blob, installs atomically, hot-swaps.

The detector reaches a drone through the same channel and checks as its policies: the
station announces a release on `detector/latest`, the link queries the blob, and
`DetectorStore.install` loads it only if it is newer than the one in use and passes every
check `FireDetector` applies (sha256, size, kind "detector", input size and format,
output stride, the preprocessing constants of `preprocess.py`, and ONNX Runtime loading it
with the manifest's io names). A rejected blob raises `DetectorRejected` with a stable
`reason` and the detector in use stays.

With a `cache_dir` a verified detector is also written there, in the trainer's release
layout (`v00003/detector.onnx` + `manifest.json`), through a temporary directory renamed
into place: a crash mid-write leaves no half version behind, and `load_detector` reads the
cache at the next start like any release directory. The newest `keep` versions stay.

`pinned` (a local release directory from the config) turns off following the station: the
operator chose that file.

A blob from the network (`install_blob`) must carry the station's Ed25519 signature over
its manifest (`shared.signing`, verified with the keys of `trust`) and a version that may
follow the one in use (newer, at most `trust.max_version_jump` ahead); without a trusted
key nothing from the network is installed. Refusals raise `DetectorRejected` with the
signing reason and are counted in `refused`. With a trust, the cache is used at start
only if the cached manifest's signature still verifies.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from edge_agent.perception.fire_detector import DetectorRejected, FireDetector, load_detector
from shared.detector import (
    MANIFEST_FILE,
    ONNX_FILE,
    VERSION_DIR,
    ManifestMalformed,
    manifest_from_release,
    release_from_manifest,
    version_dir_name,
)
from shared.messages import DetectorBlob, DetectorManifest
from shared.signing import NO_TRUST, SignatureRejected, StationTrust

log = logging.getLogger(__name__)


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


class DetectorStore:
    """The detector one drone uses, and where new ones are installed."""

    def __init__(self, cache_dir: Path | None = None, threads: int = 1,
                 on_swap: Callable[[FireDetector], None] | None = None, keep: int = 2,
                 trust: StationTrust | None = None) -> None:
        self.trust = trust if trust is not None else NO_TRUST
        self.refused: Counter[str] = Counter()
        """Refusals by reason (every rejection, signature and version checks included)."""
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.threads = int(threads)
        self.on_swap = on_swap
        """Called with every newly installed detector (e.g. `DetectorFireSensor.swap`)."""
        self.keep = max(1, int(keep))
        self.detector: FireDetector | None = None
        self.pinned = False
        """True when the detector came from a local release directory: station releases are ignored."""
        self.rejected = 0
        if self.cache_dir is not None:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            self._load_cache()

    @property
    def version(self) -> int:
        """The version in use; 0 while there is none."""
        return self.detector.version if self.detector is not None else 0

    @property
    def follows_station(self) -> bool:
        return not self.pinned

    def _load_cache(self) -> None:
        assert self.cache_dir is not None
        if not any(VERSION_DIR.match(p.name) for p in self.cache_dir.iterdir()):
            return
        try:
            det = load_detector(self.cache_dir, threads=self.threads)
            if self.trust.enabled:  # the cache is as untrusted as the network
                raw = json.loads((self.cache_dir / version_dir_name(det.version) / MANIFEST_FILE).read_text())
                self.trust.verify(manifest_from_release(raw))
            self._use(det)
            log.info("fire detector v%d from the cache %s", self.version, self.cache_dir)
        except (DetectorRejected, SignatureRejected, ManifestMalformed, OSError, ValueError) as e:
            log.warning("no usable detector in the cache %s: %s", self.cache_dir, e)

    def load_local(self, release_dir: Path) -> FireDetector:
        """Use the newest verified release of a local directory and stop following the station.
        Raises DetectorRejected if it holds none."""
        det = load_detector(release_dir, threads=self.threads)
        self._use(det)
        self.pinned = True
        log.info("fire detector v%d from %s (pinned: station releases are ignored)", det.version, release_dir)
        return det

    def _use(self, det: FireDetector) -> None:
        self.detector = det  # the swap: the sensor's next frame runs the new graph
        if self.on_swap is not None:
            self.on_swap(det)

    def install(self, manifest: DetectorManifest, onnx: bytes) -> bool:
        """Install if newer than the one in use; True if installed. Raises DetectorRejected."""
        if self.pinned or manifest.version <= self.version:
            return False
        try:
            det = FireDetector(onnx, manifest, self.threads)  # every check, and ORT must load it
        except DetectorRejected as e:
            self.rejected += 1
            self.refused[e.reason] += 1
            raise
        if self.cache_dir is not None:
            self._persist(manifest, onnx)
        self._use(det)
        log.info("installed fire detector v%d", manifest.version)
        return True

    def install_blob(self, blob: DetectorBlob) -> bool:
        """Install a blob from the network: signature and version checks, then `install`.
        False if pinned or the very release in use; raises DetectorRejected (counted)."""
        m = blob.manifest
        if self.pinned:
            return False
        held = self.detector
        try:
            self.trust.verify(m)
            if held is not None and m.version == held.version and m.sha256 == held.info.sha256:
                return False  # the same release again (a re-fetch of latest)
            self.trust.check_version(m.version, self.version)
        except SignatureRejected as e:
            self.rejected += 1
            self.refused[e.reason] += 1
            raise DetectorRejected(f"detector v{m.version}: {e}", e.reason) from None
        return self.install(m, blob.onnx)

    def _persist(self, manifest: DetectorManifest, onnx: bytes) -> None:
        assert self.cache_dir is not None
        name = version_dir_name(manifest.version)
        final = self.cache_dir / name
        tmp = self.cache_dir / f".tmp-{name}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        _write_synced(tmp / ONNX_FILE, onnx)
        _write_synced(tmp / MANIFEST_FILE, json.dumps(release_from_manifest(manifest, ONNX_FILE), indent=1).encode())
        if final.exists():  # a leftover of an earlier run (it did not load, or we would not be here)
            shutil.rmtree(final)
        os.replace(tmp, final)
        try:  # make the rename itself durable
            fd = os.open(self.cache_dir, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError:
            pass
        versions = sorted((p for p in self.cache_dir.iterdir() if VERSION_DIR.match(p.name) and p.is_dir()),
                          key=lambda p: int(VERSION_DIR.match(p.name).group(1)), reverse=True)  # type: ignore[union-attr]
        for old in versions[self.keep:]:
            shutil.rmtree(old, ignore_errors=True)
