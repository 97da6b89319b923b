"""Versioned release directories, one layout for every artefact a station serves: the policy
bank's `{group}/{activity}/vNNNNN/`, the detector's and the forecaster's `vNNNNN/`.

A version is a positive integer; its directory is `v` plus at least five digits, so names sort
as numbers up to 99 999 and a longer number still parses. Anything else in the folder (a
temporary file, a stray copy) is not a version.
"""

from __future__ import annotations

import re
from pathlib import Path

VERSION_DIR = re.compile(r"^v(\d{5,})$")
"""A version directory's name: v00001, v00002, ..."""


def version_dir_name(version: int) -> str:
    return f"v{int(version):05d}"


def version_dirs(root: Path) -> list[tuple[int, Path]]:
    """(version, path) of every version directory under `root`, newest first; [] if `root` is absent."""
    root = Path(root)
    if not root.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in root.iterdir() if (m := VERSION_DIR.match(p.name)) and p.is_dir()]
    return sorted(found, reverse=True)


def next_version(root: Path) -> int:
    """The version a new release under `root` gets: one past the newest there (1 in an empty or absent folder)."""
    found = version_dirs(root)
    return found[0][0] + 1 if found else 1
