"""One self-contained HTML page: inline CSS, every image a base64 PNG data URI, no scripts,
no external resource (it must open from a USB stick on a laptop in the field, offline).

`HtmlReport` collects sections of headings, paragraphs, tables and figures and writes them in
one go; text is escaped, so labels from configs or arm names cannot inject markup.
"""

from __future__ import annotations

import base64
import html
import io
import os
import platform
import shlex
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

_CSS = """
body { font-family: DejaVu Sans, Helvetica, Arial, sans-serif; margin: 24px auto; max-width: 1180px; color: #222; }
h1 { font-size: 24px; margin-bottom: 4px; } h2 { font-size: 19px; margin-top: 28px; border-bottom: 1px solid #ccc; }
h3 { font-size: 15px; margin-top: 18px; }
table { border-collapse: collapse; font-size: 13px; margin: 8px 0; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: left; vertical-align: top; }
th { background: #f0f0f0; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 10px 0 18px 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 12px; color: #555; margin-top: 3px; }
code, pre { font-family: DejaVu Sans Mono, monospace; font-size: 12px; }
pre { background: #f6f6f6; padding: 8px; overflow-x: auto; white-space: pre-wrap; }
nav a { margin-right: 12px; font-size: 13px; }
"""


@dataclass
class RunInfo:
    """The header of every report: what ran, with what, where and when."""

    kind: str
    """"demo" | "train" | "eval"."""
    command: str
    config: dict[str, Any]
    seed: int | str
    started_utc: str
    wall_s: float
    machine: dict[str, str] = field(default_factory=dict)

    @classmethod
    def collect(cls, kind: str, argv: list[str] | None, config: dict[str, Any], seed: int | str,
                started: float, wall_s: float) -> "RunInfo":
        """`argv`: the command's arguments as given (None: called as a function, not from the CLI)."""
        command = shlex.join(["firefleet", kind, *argv]) if argv is not None else f"firefleet.{kind} (called in-process)"
        return cls(kind=kind, command=command, config={k: _plain(v) for k, v in config.items()}, seed=seed,
                   started_utc=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(started)), wall_s=wall_s,
                   machine=machine_info())


def machine_info() -> dict[str, str]:
    return {"host": socket.gethostname(), "platform": platform.platform(), "python": sys.version.split()[0],
            "cpus": str(os.cpu_count()), "commit": _git_commit()}


def _git_commit() -> str:
    """The checkout's commit, if this runs from one (a pip-installed copy has none)."""
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).resolve().parent,
                           capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=Path(__file__).resolve().parent,
                               capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if r.returncode != 0:
        return "unknown"
    return r.stdout.strip() + (" (modified)" if dirty.stdout.strip() else "")


def _plain(v: Any) -> Any:
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    return v


def png_data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def figure_png(fig) -> bytes:
    """A matplotlib Figure as PNG bytes (the figure is not kept)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def fmt(v: Any) -> str:
    if isinstance(v, float):
        if v != v:  # NaN
            return "—"
        return f"{v:.0f}" if abs(v) >= 1000 else f"{v:.4g}"  # litres as 18835, not 1.884e+04
    return str(v)


class HtmlReport:
    def __init__(self, title: str, info: RunInfo) -> None:
        self.title = title
        self.info = info
        self._parts: list[str] = []
        self._toc: list[tuple[str, str]] = []

    # -- content --------------------------------------------------------------------------
    def section(self, title: str) -> None:
        anchor = f"s{len(self._toc) + 1}"
        self._toc.append((anchor, title))
        self._parts.append(f'<h2 id="{anchor}">{html.escape(title)}</h2>')

    def subheading(self, text: str) -> None:
        self._parts.append(f"<h3>{html.escape(text)}</h3>")

    def paragraph(self, text: str) -> None:
        self._parts.append(f"<p>{html.escape(text)}</p>")

    def table(self, header: list[str], rows: list[list[Any]]) -> None:
        head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
        body = []
        for r in rows:
            cells = []
            for v in r:
                cls = ' class="num"' if isinstance(v, (int, float)) and not isinstance(v, bool) else ""
                cells.append(f"<td{cls}>{html.escape(fmt(v))}</td>")
            body.append("<tr>" + "".join(cells) + "</tr>")
        self._parts.append(f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>")

    def markdown_table(self, md: str) -> None:
        """A GitHub pipe table (what `firefleet eval` writes to eval.md) as an HTML table;
        other lines become paragraphs."""
        lines = [ln for ln in md.splitlines()]
        i = 0
        while i < len(lines):
            ln = lines[i].strip()
            if ln.startswith("|") and i + 1 < len(lines) and set(lines[i + 1].replace("|", "").strip()) <= set("-: "):
                header = _cells(ln)
                rows = []
                i += 2
                while i < len(lines) and lines[i].strip().startswith("|"):
                    rows.append(_cells(lines[i].strip()))
                    i += 1
                self.table(header, rows)
                continue
            if ln:
                self.paragraph(ln)
            i += 1

    def figure(self, fig_or_png, caption: str, alt: str | None = None) -> None:
        """A matplotlib Figure (closed after) or PNG bytes, embedded as a data URI."""
        png = fig_or_png if isinstance(fig_or_png, bytes) else figure_png(fig_or_png)
        self._parts.append(f'<figure><img src="{png_data_uri(png)}" alt="{html.escape(alt or caption)}">'
                           f"<figcaption>{html.escape(caption)}</figcaption></figure>")

    # -- output ---------------------------------------------------------------------------
    def render(self) -> str:
        i = self.info
        head_rows = [["command", i.command], ["seed", str(i.seed)], ["started", i.started_utc],
                     ["wall time", f"{i.wall_s:.1f} s"]]
        head_rows += [[f"machine: {k}", v] for k, v in i.machine.items()]
        header = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in head_rows)
        cfg = "\n".join(f"{k} = {v!r}" for k, v in i.config.items())
        toc = "".join(f'<a href="#{a}">{html.escape(t)}</a>' for a, t in self._toc)
        return (
            "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(self.title)}</title><style>{_CSS}</style></head><body>"
            f"<h1>{html.escape(self.title)}</h1><table>{header}</table>"
            f"<details open><summary>configuration</summary><pre>{html.escape(cfg)}</pre></details>"
            f"<nav>{toc}</nav>" + "\n".join(self._parts) + "</body></html>\n"
        )

    def write(self, path: Path) -> Path:
        path = Path(path)
        tmp = path.with_suffix(".html.tmp")
        tmp.write_text(self.render(), encoding="utf-8")
        tmp.replace(path)  # a reader never sees half a report
        return path


def _cells(line: str) -> list[str]:
    return [c.strip().strip("`") for c in line.strip().strip("|").split("|")]
