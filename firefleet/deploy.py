"""`firefleet deploy wheelhouse`: build, on the ground, a folder of every wheel the edge needs.

The folder is what `deploy/rpi/install.sh --wheelhouse DIR` installs from with no network:
the project's own wheel (`pip wheel --no-deps`), every wheel of its base and edge
requirements for the target (CPU, CPython version, glibc) fetched with
`pip download --only-binary=:all:`, a pip wheel (the venv's pip is upgraded from it, offline),
`SHA256SUMS` (`sha256sum -c` format) and `manifest.json` (platform, python, tags, count, size).

The requirements are read from pyproject.toml, the one source of truth: `dependencies` plus
the chosen extras (`edge,picamera` by default), `firefleet[...]` self-references expanded.
torch is refused: the edge never needs it.

Runs where the checkout is (it builds the project from its sources) and needs the index, or
a mirror pip is configured for; the Pi then needs neither.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

from shared.cliutil import OneLineParser, fail, positive_float

ROOT = Path(__file__).resolve().parents[1]
PLATFORMS = ("aarch64", "x86_64")
PYTHONS = ("3.11", "3.12", "3.13")
DEFAULT_EXTRAS = "edge,picamera"
DEFAULT_GLIBC = "2.36"
"""Raspberry Pi OS bookworm's glibc; trixie has 2.41, so a bookworm wheelhouse also fits trixie."""
FORBIDDEN = ("torch",)
MANIFEST, SUMS = "manifest.json", "SHA256SUMS"
_SKIP = {".git", ".venv", ".venv313", "build", "dist", "runs", "out", "__pycache__", ".pytest_cache"}


class WheelhouseError(Exception):
    """A wheelhouse that cannot be built, said in one line."""


@dataclass(frozen=True)
class Target:
    platform: str
    python: str
    glibc: str = DEFAULT_GLIBC

    def __post_init__(self) -> None:
        if self.platform not in PLATFORMS:
            raise WheelhouseError(f"unknown platform {self.platform!r}: one of {', '.join(PLATFORMS)} "
                                  "(the Pi needs a 64-bit OS: aarch64)")
        if self.python not in PYTHONS:
            raise WheelhouseError(f"unsupported python {self.python!r}: one of {', '.join(PYTHONS)} (pyproject's requires-python)")
        if not re.fullmatch(r"2\.(1[7-9]|[2-9]\d)", self.glibc):
            raise WheelhouseError(f"glibc {self.glibc!r}: give the target's glibc as 2.N, N >= 17 (bookworm 2.36, trixie 2.41)")

    @property
    def abi(self) -> str:
        return "cp" + self.python.replace(".", "")

    def platform_tags(self) -> list[str]:
        """Every manylinux tag a glibc-`glibc` machine of this CPU runs, newest first, with the
        legacy aliases (some wheels carry only `manylinux2014_*`). pip takes `--platform`
        literally, so each one is named. No musllinux: Raspberry Pi OS is glibc."""
        minor = int(self.glibc.split(".")[1])
        low = 17 if self.platform == "aarch64" else 5
        tags = [f"manylinux_2_{m}_{self.platform}" for m in range(minor, low - 1, -1)]
        tags.append(f"manylinux2014_{self.platform}")
        if self.platform == "x86_64":
            tags += ["manylinux2010_x86_64", "manylinux1_x86_64"]
        return tags


def requirements(pyproject: Path, extras: list[str]) -> list[str]:
    """The base dependencies plus `extras`, as pip requirement strings, from pyproject.toml."""
    project = tomllib.loads(pyproject.read_text())["project"]
    name, optional = project["name"], project.get("optional-dependencies", {})
    out: list[str] = list(project.get("dependencies", []))
    seen: set[str] = set()

    def add(extra: str) -> None:
        if extra in seen:
            return
        if extra not in optional:
            raise WheelhouseError(f"unknown extra {extra!r}: pyproject.toml has {', '.join(sorted(optional))}")
        seen.add(extra)
        for req in optional[extra]:
            m = re.fullmatch(rf"{re.escape(name)}\[([^\]]+)\]", req.replace(" ", ""))
            if m:
                for e in m.group(1).split(","):
                    add(e)
            elif req not in out:
                out.append(req)

    for e in extras:
        add(e)
    bad = [r for r in out if re.split(r"[\s\[<>=!~;@]", r, maxsplit=1)[0].lower() in FORBIDDEN]
    if bad:
        raise WheelhouseError(f"extras {','.join(extras)} pull in {', '.join(bad)}: the edge never needs torch")
    return out


def _pip(*args: str) -> list[str]:
    return [sys.executable, "-m", "pip", "--disable-pip-version-check", *args]


def _run(cmd: list[str], what: str, timeout: float) -> subprocess.CompletedProcess[str]:
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise WheelhouseError(f"{what} took more than {timeout:.0f} s") from None
    if r.returncode != 0:
        tail = " | ".join(line for line in (r.stderr or r.stdout).strip().splitlines()[-4:])
        raise WheelhouseError(f"{what} failed: {tail}")
    return r


def _copy_sources(src: Path, dst: Path) -> None:
    """The checkout without venvs, build output, VCS data or wheelhouses: `build/` left by an
    earlier in-tree build would leak deleted modules into the wheel."""
    def ignore(d: str, names: list[str]) -> set[str]:
        # nor wheelhouses (an earlier deploy/rpi/wheelhouse, or this build's own staging dir)
        return {n for n in names if n in _SKIP or n.endswith((".egg-info", ".pyc")) or n.startswith(".wheelhouse-")
                or (Path(d, n) / SUMS).is_file() and (Path(d, n) / MANIFEST).is_file()}

    shutil.copytree(src, dst, ignore=ignore, symlinks=True)


def _build_isolation_args() -> list[str]:
    """No build isolation when this interpreter already has the build backend (no index trip)."""
    try:
        import setuptools  # noqa: PLC0415

        return ["--no-build-isolation"] if int(setuptools.__version__.split(".")[0]) >= 68 else []
    except ImportError:
        return []


def _download(target: Target, reqs: list[str], dest: Path, timeout: float) -> None:
    cmd = _pip("download", "--only-binary=:all:", "--implementation", "cp", "--python-version", target.python,
               "--abi", target.abi, "--dest", str(dest))
    for tag in target.platform_tags():
        cmd += ["--platform", tag]
    cmd += [*reqs, "pip"]
    try:
        _run(cmd, "pip download", timeout)
    except WheelhouseError as e:
        m = re.search(r"No matching distribution found for (\S+)", str(e))
        if m:
            raise WheelhouseError(
                f"{m.group(1)} has no wheel for CPython {target.python} on {target.platform} with glibc {target.glibc} "
                f"(tags {target.abi}/abi3/none on manylinux_2_17..2_{target.glibc.split('.')[1]}); nothing compiles "
                "on the Pi, so pin a version that publishes one") from None
        raise


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _wheel_entry(path: Path) -> dict[str, object]:
    # name-version(-build)?-python-abi-platform.whl
    parts = path.name[:-4].split("-")
    return {"file": path.name, "name": parts[0], "version": parts[1], "python": parts[-3], "abi": parts[-2],
            "platform": parts[-1], "bytes": path.stat().st_size, "sha256": _sha256(path)}


_LEGACY = {"manylinux2014": (2, 17), "manylinux2010": (2, 12), "manylinux1": (2, 5)}


def wheel_glibc(platform_tag: str) -> tuple[int, int] | None:
    """The oldest glibc a wheel's (compressed) platform tag runs on; None for a pure wheel."""
    best: tuple[int, int] | None = None
    for tag in platform_tag.split("."):
        m = re.match(r"manylinux_(\d+)_(\d+)_", tag)
        v = (int(m.group(1)), int(m.group(2))) if m else _LEGACY.get(tag.split("_", 1)[0])
        if v is not None and (best is None or v < best):
            best = v
    return best


def _git_commit(src: Path) -> str | None:
    try:
        r = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(src), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if r.returncode != 0:
        return None
    return r.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def build(target: Target, out: Path, extras: list[str], src: Path = ROOT, force: bool = False,
          timeout: float = 900.0) -> dict[str, object]:
    """Build the wheelhouse into `out` (atomically: a failed build leaves nothing there);
    returns the manifest."""
    pyproject = src / "pyproject.toml"
    if not pyproject.is_file():
        raise WheelhouseError(f"{src} has no pyproject.toml: run it from a Firefleet checkout")
    reqs = requirements(pyproject, extras)
    project = tomllib.loads(pyproject.read_text())["project"]
    if out.exists():
        if not out.is_dir():
            raise WheelhouseError(f"--out {out} exists and is not a directory")
        if any(out.iterdir()):
            if not force:
                raise WheelhouseError(f"--out {out} is not empty (--force replaces an earlier wheelhouse)")
            if not (out / MANIFEST).is_file():
                raise WheelhouseError(f"--out {out} is not empty and not a wheelhouse (no {MANIFEST}); not replacing it")
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix=".wheelhouse-", dir=out.parent) as tmp_s:
        tmp = Path(tmp_s)
        stage = tmp / "wheels"
        stage.mkdir()
        _copy_sources(src, tmp / "src")
        _run(_pip("wheel", "--no-deps", *_build_isolation_args(), "--wheel-dir", str(stage), str(tmp / "src")),
             "building the project wheel", timeout)
        _download(target, reqs, stage, timeout)
        stray = [p.name for p in stage.iterdir() if not p.name.endswith(".whl")]
        if stray:  # --only-binary makes this impossible; a wheelhouse with an sdist would compile on the Pi
            raise WheelhouseError(f"pip left non-wheel files: {', '.join(stray)}")
        wheels = sorted((_wheel_entry(p) for p in stage.iterdir()), key=lambda w: str(w["file"]).lower())
        total = sum(int(w["bytes"]) for w in wheels)
        needs = {str(w["name"]): g for w in wheels if (g := wheel_glibc(str(w["platform"]))) is not None}
        newest = max(needs.values(), default=None)
        manifest: dict[str, object] = {
            "format": 1,
            "project": project["name"], "version": project["version"], "source_commit": _git_commit(src),
            "platform": target.platform, "python": target.python, "abi": target.abi, "glibc": target.glibc,
            "extras": extras, "requirements": reqs,
            "install": f"{project['name']}[{','.join(extras)}]",
            "platform_tags": sorted({str(w["platform"]) for w in wheels}),
            "glibc_needed": f"{newest[0]}.{newest[1]}" if newest else None,
            "glibc_needed_by": sorted(n for n, g in needs.items() if g == newest),
            "count": len(wheels), "total_mb": round(total / 1e6, 1),
            "built_with": f"pip on CPython {sys.version.split()[0]}",
            "built_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "build_s": round(time.monotonic() - t0, 1),
            "wheels": wheels,
        }
        (stage / SUMS).write_text("".join(f"{w['sha256']}  {w['file']}\n" for w in wheels))
        (stage / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        if out.exists():
            old = tmp / "old"
            out.rename(old)
        os.replace(stage, out)
    return manifest


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=(
        "Build a wheelhouse: every wheel an edge agent needs for one target (CPU and Python), so "
        "that `deploy/rpi/install.sh --wheelhouse DIR` installs on a Pi without network. Needs the "
        "package index (or pip's configured mirror) here, on the ground."))
    p.add_argument("--platform", required=True, help=f"target CPU: {' or '.join(PLATFORMS)} (a Raspberry Pi: aarch64)")
    p.add_argument("--python", required=True, help=f"target Python: {', '.join(PYTHONS)} (bookworm 3.11, trixie 3.13)")
    p.add_argument("--out", required=True, type=Path, help="the wheelhouse directory to create (empty or absent)")
    p.add_argument("--extras", default=DEFAULT_EXTRAS,
                   help=f"pyproject extras to include, comma-separated (default {DEFAULT_EXTRAS}: the picamera "
                        "extra is what install.sh adds when python3-picamera2 is installed)")
    p.add_argument("--glibc", default=DEFAULT_GLIBC,
                   help=f"the target's glibc, newest manylinux tag accepted (default {DEFAULT_GLIBC}, bookworm; "
                        "trixie runs it too)")
    p.add_argument("--force", action="store_true", help="replace an existing wheelhouse at --out")
    p.add_argument("--timeout-s", type=positive_float, default=900.0, help="bound on each pip step (default 900)")
    return p


def main(argv: list[str] | None = None, prog: str = "firefleet deploy") -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(f"usage: {prog} wheelhouse [options]\n\n"
              "  wheelhouse   build a folder of every wheel the edge needs, for an offline install.sh")
        return 0
    if args[0] != "wheelhouse":
        print(f"{prog}: unknown tool {args[0]!r} (one: wheelhouse)", file=sys.stderr)
        return 2
    wprog = f"{prog} wheelhouse"
    a = build_parser(wprog).parse_args(args[1:])
    extras = [e.strip() for e in a.extras.split(",") if e.strip()]
    try:
        target = Target(a.platform, a.python, a.glibc)
        m = build(target, a.out, extras, force=a.force, timeout=a.timeout_s)
    except WheelhouseError as e:
        return fail(wprog, e)
    print(f"{wprog}: {a.out}: {m['count']} wheels, {m['total_mb']} MB, for CPython {m['python']} on "
          f"{m['platform']}, needing glibc >= {m['glibc_needed']} ({', '.join(m['glibc_needed_by'])}), in {m['build_s']} s")
    print(f"  copy it to the Pi beside the checkout, then: sudo deploy/rpi/install.sh --wheelhouse {a.out.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
