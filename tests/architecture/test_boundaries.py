"""Package boundaries from DESIGN.md, checked on the source and in a real edge-only install."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _imports(pkg: str) -> list[tuple[Path, str]]:
    out = []
    for path in (ROOT / pkg).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                out += [(path, a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                out.append((path, node.module))
    return out


@pytest.mark.parametrize("pkg,forbidden", [
    ("edge_agent", ("torch", "ground_station", "sim", "onnx.")),
    ("shared", ("torch", "ground_station", "sim", "edge_agent", "onnxruntime")),
    ("sim", ("ground_station", "torch")),
    ("ground_station", ("sim",)),
])
def test_package_imports_respect_the_design(pkg: str, forbidden: tuple[str, ...]) -> None:
    bad = [(str(p.relative_to(ROOT)), m) for p, m in _imports(pkg)
           if any(m == f.rstrip(".") or m.startswith(f.rstrip(".") + ".") for f in forbidden)]
    assert not bad, f"{pkg} imports what it must not: {bad}"


def test_the_marl_environment_is_the_one_sim_module_on_the_in_process_loop() -> None:
    """sim/env.py runs phase 1 inside the env, through firefleet.world (the in-process loop), not
    by importing ground_station; no other sim module reaches firefleet, and PettingZoo and
    gymnasium stay in the environment module (DESIGN.md) and the MARL baselines' adapters of
    PettingZoo envs for torchrl (firefleet/marl/envs.py: the critics' per-agent inputs, a gymnasium
    Dict space; firefleet/marl/batched.py: many ParallelEnv copies as one torchrl env)."""
    via_loop = {str(p.relative_to(ROOT)) for p, m in _imports("sim") if m.split(".")[0] == "firefleet"}
    assert via_loop <= {"sim/env.py"}, via_loop
    zoo = {str(p.relative_to(ROOT)) for pkg in ("shared", "edge_agent", "ground_station", "sim", "firefleet")
           for p, m in _imports(pkg) if m.split(".")[0] in ("pettingzoo", "gymnasium")}
    assert zoo == {"sim/env.py", "firefleet/marl/envs.py", "firefleet/marl/batched.py"}, zoo


def test_zenoh_is_only_imported_by_the_transport_in_shared() -> None:
    users = {str(p.relative_to(ROOT)) for p, m in _imports("shared") if m.split(".")[0] == "zenoh"}
    assert users == {"shared/transport.py"}


def test_no_key_literals_outside_shared() -> None:
    hits = []
    for pkg in ("edge_agent", "ground_station", "sim", "firefleet"):
        for path in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.startswith("firefleet/v"):
                    hits.append(str(path.relative_to(ROOT)))
    assert not hits, f"build keys with shared.keys: {hits}"


@pytest.mark.timeout(900)
def test_edge_extra_alone_runs_the_agent(tmp_path: Path) -> None:
    """A fresh venv with only `pip install .[edge]`: no torch, yet the agent imports and runs."""
    env_dir = tmp_path / "edge-venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    env = {**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    env.pop("PYTHONPATH", None)
    subprocess.run([str(py), "-m", "pip", "install", "-q", f"{ROOT}[edge]"], check=True, env=env, cwd=tmp_path, timeout=800)
    probe = ("import importlib.util, edge_agent.cli, edge_agent.runtime, edge_agent.link, edge_agent.vehicle.mavsdk_vehicle;"
             "assert importlib.util.find_spec('torch') is None, 'torch is installed';"
             "print('ok')")
    r = subprocess.run([str(py), "-c", probe], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr
    r = subprocess.run([str(env_dir / "bin" / "firefleet"), "agent", "--help"], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 0 and "--vehicle" in r.stdout, r.stderr
    # and the whole agent runs from a config file, still without torch
    cfg = tmp_path / "agent.toml"
    cfg.write_text('[agent]\nid = "edge-only-1"\ngroup = "small"\nduration_s = 2.0\n'
                   '[vehicle]\nbackend = "simulated"\nwait_for_station = false\n[zenoh]\nconnect = []\n')
    r = subprocess.run([str(env_dir / "bin" / "firefleet"), "agent", "--config", str(cfg)], capture_output=True,
                       text=True, env=env, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    assert sys.prefix != str(env_dir)


def test_edge_suite_list_is_complete_and_real() -> None:
    """Every onboard test file is either in the edge-only suite (run on Python 3.13 by CI) or
    listed as needing the ground extra; every entry names a test file that exists."""
    from tests.edge_suite import EDGE_TESTS, NEEDS_GROUND

    for entry in (*EDGE_TESTS, *NEEDS_GROUND):
        path = ROOT / entry.split("::")[0]
        assert path.exists(), f"tests/edge_suite.py names {entry}, which does not exist"
        if "::" in entry:
            assert f"def {entry.split('::')[1]}(" in path.read_text(), f"no test {entry}"
    listed = {e.split("::")[0] for e in EDGE_TESTS} | set(NEEDS_GROUND)
    onboard = {str(p.relative_to(ROOT)) for p in (ROOT / "tests" / "onboard").glob("test_*.py")}
    assert not onboard - listed, f"add these to tests/edge_suite.py (EDGE_TESTS or NEEDS_GROUND): {sorted(onboard - listed)}"
    assert not {e.split("::")[0] for e in EDGE_TESTS} & set(NEEDS_GROUND)
