"""`report.html` of real demo, train and eval runs at small scale: self-contained (no URL, every
image a PNG data URI), the named sections, time series as long as the run, the no-drone
baseline equal to a real `--agents 0` run, and a render in headless Chromium that is not blank."""

from __future__ import annotations

import base64
import io
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest

from firefleet.demo import build_parser, run_demo
from firefleet.report import runs as sections
from shared.units import REPORT_PERIOD_S
from sim.scenario import ScenarioConfig
from sim.timeline import no_drone_timeline

# The demo tests' scale (tests/integration/test_demo_loop.py), shorter: two iterations of 60 s.
EPISODE_S = 60.0
ITERATIONS = 2
SMALL = ["--iterations", str(ITERATIONS), "--episode-s", str(EPISODE_S), "--grid-cells", "80", "--fire-units", "0.15",
         "--hotspots", "4", "--seed", "3", "--no-progress", "--no-record"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CHROMIUM = Path("/usr/bin/chromium")


class _Page(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.refs: list[tuple[str, str, str]] = []
        self.h2: list[str] = []
        self.tags: set[str] = set()
        self._in_h2 = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.add(tag)
        self._in_h2 = tag == "h2"
        for k, v in attrs:
            if k in ("src", "href", "srcset", "data", "poster", "action") and v is not None:
                self.refs.append((tag, k, v))

    def handle_endtag(self, tag: str) -> None:
        if tag == "h2":
            self._in_h2 = False

    def handle_data(self, data: str) -> None:
        if self._in_h2:
            self.h2.append(data.strip())


def check_self_contained(path: Path) -> _Page:
    """No external reference of any kind; every image a data URI that decodes as a PNG."""
    from PIL import Image

    text = path.read_text(encoding="utf-8")
    page = _Page()
    page.feed(text)
    assert not page.tags & {"script", "link", "iframe", "object", "embed"}, page.tags
    assert "url(" not in text and "@import" not in text  # no CSS fetches either
    imgs = [v for tag, k, v in page.refs if tag == "img"]
    assert imgs, "a report without images"
    for tag, k, v in page.refs:
        assert not v.lower().startswith(("http:", "https:", "//", "file:", "ftp:")), (tag, k, v[:80])
        assert tag == "img" or v.startswith("#"), (tag, k, v[:80])  # only in-page anchors besides images
    for src in imgs:
        assert src.startswith("data:image/png;base64,"), src[:60]
        png = base64.b64decode(src.split(",", 1)[1], validate=True)
        assert png.startswith(PNG_MAGIC)
        with Image.open(io.BytesIO(png)) as im:
            im.verify()
    return page


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("report") / "d20"
    args = build_parser("test").parse_args(["--agents", "20", "--out", str(out), *SMALL])
    return out, run_demo(args, argv=["--agents", "20", "--out", str(out), *SMALL])


@pytest.mark.timeout(600)
def test_demo_report_is_self_contained_with_every_section(demo: tuple[Path, dict]) -> None:
    out, _ = demo
    page = check_self_contained(out / "report.html")
    for title in (sections.SECTION_SUMMARY, sections.SECTION_FIRE, sections.SECTION_WATER, sections.SECTION_RETURNS,
                  sections.SECTION_VERSIONS, sections.SECTION_ASSIGNMENTS, sections.SECTION_MAP):
        assert title in page.h2, (title, page.h2)
    text = (out / "report.html").read_text()
    assert "firefleet demo --agents 20" in text and "machine: host" in text  # the header: command, machine
    assert (out / "fire_final.png").read_bytes().startswith(PNG_MAGIC)


@pytest.mark.timeout(600)
def test_demo_time_series_cover_the_run(demo: tuple[Path, dict]) -> None:
    _, s = demo
    tl = s["timeline"]
    rounds = int(ITERATIONS * EPISODE_S / REPORT_PERIOD_S)
    for key in ("t_s", "burning_fu", "intensity", "water_l", "assignment_changes", "versions"):
        assert len(tl[key]) == rounds + 1, (key, len(tl[key]))  # every report round, and the end
    assert tl["t_s"][0] == 0.0 and tl["t_s"][-1] == s["sim_seconds"] == ITERATIONS * EPISODE_S
    assert tl["iteration_end_s"] == [EPISODE_S * (i + 1) for i in range(ITERATIONS)]
    assert len(tl["returns"]) == ITERATIONS and all("all" in r for r in tl["returns"])
    # the samples at the iteration ends are the summary's per-iteration fire area
    ends = [tl["burning_fu"][tl["t_s"].index(t)] for t in tl["iteration_end_s"]]
    assert ends == pytest.approx(s["fire_area"])
    assert tl["water_l"][-1] == pytest.approx(s["water_used_l"]) and tl["water_l"] == sorted(tl["water_l"])
    assert tl["assignment_changes"][0] > 0  # the first round assigns the fleet
    assert all(v for v in tl["versions"]) and max(tl["versions"][-1].values()) >= 2  # trained versions flown


@pytest.mark.timeout(600)
def test_no_drone_baseline_is_the_fire_of_a_demo_without_agents(demo: tuple[Path, dict], tmp_path: Path) -> None:
    args = build_parser("test").parse_args(["--agents", "0", "--out", str(tmp_path), *SMALL])
    none = run_demo(args)
    base = no_drone_timeline(ScenarioConfig(seed=3, hotspots=4, fire_units=0.15, grid_cells=80), none["timeline"]["t_s"])
    assert base.burning_fu == none["timeline"]["burning_fu"]
    assert base.intensity == none["timeline"]["intensity"]
    # and the drones did something against it in the run with agents
    assert demo[1]["timeline"]["intensity"][-1] < base.intensity[-1]


@pytest.mark.timeout(600)
def test_train_report_has_the_curve_and_the_last_iteration(tmp_path: Path) -> None:
    from firefleet.train import load_train_config, train

    cfg = load_train_config(None, {"iterations": 2, "episode_s": EPISODE_S, "eval_every": 1, "eval_seeds": 1,
                                   "eval_cap_s": 120.0, "train_sizes": ["small"], "eval_sizes": ["small"], "seed_steps": 50,
                                   "agents": 20, "grid_cells": 80})
    train(cfg, tmp_path, argv=["--out", str(tmp_path)])
    page = check_self_contained(tmp_path / "report.html")
    for title in (sections.SECTION_CURVE, "Returns per (group, activity) over training", "Policy versions over training",
                  sections.SECTION_FIRE, sections.SECTION_WATER, sections.SECTION_ASSIGNMENTS, sections.SECTION_MAP):
        assert title in page.h2, (title, page.h2)
    # the curve PNG is embedded as it is on disk
    assert base64.b64encode((tmp_path / "curve.png").read_bytes()).decode() in (tmp_path / "report.html").read_text()


@pytest.mark.timeout(600)
def test_eval_report_has_the_arms_and_their_first_episode(tmp_path: Path) -> None:
    from firefleet.eval_cli import main

    rc = main(["--arms", "none", "teacher", "--sizes", "small", "--hotspots", "10", "--seeds", "2", "--agents", "20",
               "--cap-s", "120", "--out", str(tmp_path), "--no-progress"])
    assert rc == 0
    page = check_self_contained(tmp_path / "report.html")
    for title in (sections.SECTION_ARMS, sections.SECTION_RETURNS, sections.SECTION_FIRE, sections.SECTION_MAP):
        assert title in page.h2, (title, page.h2)
    text = (tmp_path / "report.html").read_text()
    assert "<table>" in text and "teacher" in text and "containment" in text  # eval.md's table, as HTML
    assert text.count("data:image/png;base64,") >= 6  # arms, returns, area per arm, teacher x2, two maps


@pytest.mark.timeout(600)
def test_chromium_renders_the_demo_report(demo: tuple[Path, dict], tmp_path: Path) -> None:
    if not CHROMIUM.exists() or shutil.which(str(CHROMIUM)) is None:
        pytest.skip("no /usr/bin/chromium (Debian: apt-get install chromium) to render the report")
    import numpy as np
    from PIL import Image

    shot = tmp_path / "report.png"
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1280,2400",
           (demo[0] / "report.html").resolve().as_uri()]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert shot.is_file(), r.stderr[-2000:]
    with Image.open(shot) as im:
        px = np.asarray(im.convert("RGB"))
    assert px.shape[:2] == (2400, 1280)
    inked = (px.min(axis=2) < 200).mean()  # not the white of an empty page
    colours = len(np.unique(px.reshape(-1, 3)[::7], axis=0))
    assert inked > 0.05 and colours > 100, (inked, colours)
