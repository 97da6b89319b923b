"""What every experiment writes: CSV, PNGs and a Markdown section, and the in-place
replacement of that section in docs/results.md."""

from __future__ import annotations

import csv
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Section:
    """An experiment's result: the Markdown body of its section, and the files it wrote."""

    name: str
    markdown: str
    files: list[Path] = field(default_factory=list)


def write_rows(path: Path, rows: Sequence[dict]) -> Path:
    """Rows of dicts with the same keys -> CSV (the header from the first row)."""
    if not rows:
        raise ValueError(f"{path}: no rows to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return path


def publish_images(results_md: Path, section: Section) -> str:
    """Copy the section's PNGs to `img/` beside `results_md` and return its Markdown with the
    image links pointing there: the section links its plots by bare file name (right beside
    OUT/NAME.md), which inside docs/results.md would point at files that are not there."""
    img = results_md.parent / "img"
    body = section.markdown
    for f in section.files:
        if f.suffix.lower() != ".png":
            continue
        img.mkdir(parents=True, exist_ok=True)
        (img / f.name).write_bytes(f.read_bytes())
        body = body.replace(f"]({f.name})", f"](img/{f.name})")
    return body


def markers(name: str) -> tuple[str, str]:
    return f"<!-- experiment:{name} -->", f"<!-- /experiment:{name} -->"


def replace_section(results_md: Path, name: str, body: str) -> None:
    """Put `body` between the experiment's markers in `results_md`, leaving everything else
    byte for byte; without markers the section is appended (once: the next run replaces it)."""
    start, end = markers(name)
    block = f"{start}\n{body.rstrip()}\n{end}"
    text = results_md.read_text() if results_md.exists() else ""
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.DOTALL)
    found = pattern.findall(text)
    if len(found) > 1:
        raise ValueError(f"{results_md}: the markers of experiment {name!r} occur {len(found)} times")
    if text.count(start) != text.count(end) or text.count(start) > 1:
        raise ValueError(f"{results_md}: unbalanced markers {start} ... {end}")
    if found:
        new = pattern.sub(lambda _: block, text, count=1)
    else:
        new = text + ("\n" if text and not text.endswith("\n") else "") + ("\n" if text else "") + block + "\n"
    results_md.write_text(new)


def machine_line() -> str:
    """Host, platform, CPUs, Python, commit and the load average at the end of the run: what a
    full run's wall time was measured on (the project's machine is shared, so the load matters)."""
    import os

    from firefleet.report.html import machine_info

    m = machine_info()
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return (f"{m['host']} ({m['platform']}, {m['cpus']} CPUs, Python {m['python']}, commit {m['commit']}; "
            f"load average {load} at the end)")
