"""Issue 12 item 3: the offline install. `firefleet deploy wheelhouse` builds a folder of every
wheel the edge needs; `deploy/rpi/wheelhouse-install.sh` (what `install.sh --wheelhouse`
runs) installs it into a fresh venv with no network, and the agent then runs.

The end-to-end test builds the wheelhouse for this machine (x86_64 or aarch64, this Python)
from the index (about 15 s here, 150 MB), installs it in a network namespace without any
interface when `unshare -n` works (root), else with every proxy pointed at a closed port,
and runs `firefleet agent --help` and a 2 s agent. The aarch64 Pi itself is proven under
emulation by deploy/rpi/emulated_smoke.sh (its own CI step).
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

from firefleet.deploy import Target, WheelhouseError, main, requirements, wheel_glibc

ROOT = Path(__file__).resolve().parents[2]
HELPER = ROOT / "deploy" / "rpi" / "wheelhouse-install.sh"
INSTALL = ROOT / "deploy" / "rpi" / "install.sh"
PY = f"{sys.version_info[0]}.{sys.version_info[1]}"


def _env() -> dict[str, str]:
    env = {**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    env.pop("PYTHONPATH", None)
    # tests/conftest.py points XDG_CACHE_HOME at a fresh directory: keep pip's own cache
    env.setdefault("PIP_CACHE_DIR", str(Path.home() / ".cache" / "pip"))
    return env


def _offline_prefix() -> tuple[list[str], dict[str, str]]:
    """A command prefix (and env) under which nothing can reach the network."""
    if shutil.which("unshare") and subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode == 0:
        return ["unshare", "-n"], {}
    dead = "http://127.0.0.1:9"
    return [], {"http_proxy": dead, "https_proxy": dead, "HTTP_PROXY": dead, "HTTPS_PROXY": dead, "no_proxy": ""}


def test_targets_and_their_tags() -> None:
    t = Target("aarch64", "3.11")
    tags = t.platform_tags()
    assert t.abi == "cp311" and tags[0] == "manylinux_2_36_aarch64" and tags[-1] == "manylinux2014_aarch64"
    assert "manylinux_2_28_aarch64" in tags and "manylinux_2_17_aarch64" in tags
    assert not any("musllinux" in x or "x86_64" in x for x in tags)
    assert "manylinux1_x86_64" in Target("x86_64", "3.13", "2.41").platform_tags()
    for bad, word in ((("armv7l", "3.11"), "unknown platform 'armv7l'"), (("aarch64", "3.10"), "unsupported python '3.10'"),
                      (("aarch64", "3.11", "2.5"), "glibc '2.5'")):
        with pytest.raises(WheelhouseError, match=word):
            Target(*bad)
    assert wheel_glibc("manylinux_2_26_aarch64.manylinux_2_28_aarch64") == (2, 26)
    assert wheel_glibc("manylinux2014_aarch64") == (2, 17) and wheel_glibc("any") is None


def test_requirements_come_from_pyproject_without_torch() -> None:
    reqs = requirements(ROOT / "pyproject.toml", ["edge", "picamera"])
    names = {r.split("==")[0] for r in reqs}
    assert {"numpy", "msgspec", "eclipse-zenoh", "onnxruntime", "mavsdk", "opencv-python-headless", "simplejpeg"} <= names
    assert "torch" not in names and all("==" in r for r in reqs)
    # `sim` names firefleet[edge]: expanded, not passed to pip as a package
    assert not any(r.startswith("firefleet") for r in requirements(ROOT / "pyproject.toml", ["sim"]))
    with pytest.raises(WheelhouseError, match="the edge never needs torch"):
        requirements(ROOT / "pyproject.toml", ["ground"])
    with pytest.raises(WheelhouseError, match="unknown extra 'camera'"):
        requirements(ROOT / "pyproject.toml", ["camera"])


def test_the_project_wheel_is_built_from_a_clean_copy(tmp_path: Path) -> None:
    """No venvs, build/ output or wheelhouses in the copy: `--out deploy/rpi/wheelhouse` puts the
    staging directory inside the checkout, which must not copy itself."""
    from firefleet.deploy import _copy_sources

    src = tmp_path / "src"
    for rel in ("pkg/a.py", "build/lib/old.py", ".venv/bin/python", "pkg/x.egg-info/PKG-INFO", ".wheelhouse-1/wheels/w.whl",
                "deploy/rpi/wheelhouse/SHA256SUMS", "deploy/rpi/wheelhouse/manifest.json", "deploy/rpi/install.sh"):
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        (src / rel).write_text("x")
    _copy_sources(src, tmp_path / "copy")
    got = sorted(str(p.relative_to(tmp_path / "copy")) for p in (tmp_path / "copy").rglob("*") if p.is_file())
    assert got == ["deploy/rpi/install.sh", "pkg/a.py"]


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["wheelhouse", "--platform", "armhf", "--python", "3.11", "--out", str(tmp_path / "w")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown platform 'armhf'" in err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("x")
    assert main(["wheelhouse", "--platform", "aarch64", "--python", "3.11", "--out", str(tmp_path / "full"), "--force"]) == 2
    assert "not a wheelhouse" in capsys.readouterr().err and (tmp_path / "full" / "keep.txt").exists()
    assert main(["bogus"]) == 2


def test_a_package_without_a_wheel_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """docopt 0.6.2 is published as an sdist only: the build stops and names it."""
    src = tmp_path / "proj"
    src.mkdir()
    (src / "pyproject.toml").write_text(
        '[build-system]\nrequires = ["setuptools>=68"]\nbuild-backend = "setuptools.build_meta"\n'
        '[project]\nname = "firefleet"\nversion = "0.0.1"\ndependencies = []\n'
        '[project.optional-dependencies]\nedge = ["docopt==0.6.2"]\n[tool.setuptools]\npy-modules = []\n')
    from firefleet.deploy import build

    with pytest.raises(WheelhouseError, match=r"docopt==0\.6\.2 has no wheel for CPython 3\.11 on aarch64"):
        build(Target("aarch64", "3.11"), tmp_path / "wh", ["edge"], src=src, timeout=300)
    assert not (tmp_path / "wh").exists()  # a failed build leaves nothing behind


def _fake_wheelhouse(tmp: Path, platform_: str, python: str, extras: list[str]) -> Path:
    wh = tmp / "fake-wh"
    wh.mkdir()
    w = wh / "firefleet-0.1.0-py3-none-any.whl"
    w.write_bytes(b"not really a wheel")
    (wh / "SHA256SUMS").write_text(f"{hashlib.sha256(w.read_bytes()).hexdigest()}  {w.name}\n")
    (wh / "manifest.json").write_text(json.dumps({"platform": platform_, "python": python, "extras": extras}))
    return wh


def _helper(wh: Path, extras: str = "edge") -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(HELPER), str(wh), sys.executable, extras], capture_output=True, text=True,
                          timeout=60, env=_env())


def test_the_installer_refuses_altered_or_foreign_wheelhouses(tmp_path: Path) -> None:
    here = platform.machine()
    wh = _fake_wheelhouse(tmp_path, here, PY, ["edge"])
    (wh / "firefleet-0.1.0-py3-none-any.whl").write_bytes(b"altered")
    r = _helper(wh)
    assert r.returncode == 1 and "checksums do not match" in r.stderr, r.stderr
    shutil.rmtree(wh)

    wh = _fake_wheelhouse(tmp_path, here, PY, ["edge"])
    (wh / "extra-1.0-py3-none-any.whl").write_bytes(b"x")
    r = _helper(wh)
    assert r.returncode == 1 and "extra-1.0-py3-none-any.whl is in" in r.stderr and "not in its SHA256SUMS" in r.stderr
    shutil.rmtree(wh)

    other = "x86_64" if here == "aarch64" else "aarch64"
    wh = _fake_wheelhouse(tmp_path, other, PY, ["edge"])
    r = _helper(wh)
    assert r.returncode == 1 and f"the wheelhouse is for {other} CPython {PY}, this venv is {here}" in r.stderr, r.stderr
    assert f"--platform {here} --python {PY}" in r.stderr
    shutil.rmtree(wh)

    wh = _fake_wheelhouse(tmp_path, here, PY, ["edge"])
    r = _helper(wh, "edge,picamera")
    assert r.returncode == 1 and "not picamera" in r.stderr and "--extras edge,picamera" in r.stderr, r.stderr


def test_install_sh_takes_a_wheelhouse() -> None:
    body = INSTALL.read_text()
    assert 'bash "$SRC/deploy/rpi/wheelhouse-install.sh" "$WHEELHOUSE" "$VENV/bin/python" "$extras"' in body
    assert '"$SRC/deploy/rpi/wheelhouse/manifest.json"' in body  # the one beside the script is found
    # arguments are checked before anything else (and before the root check): safe to run here
    r = subprocess.run(["bash", str(INSTALL), "--wheelhouse", "/nonexistent/wh"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "no manifest.json there" in r.stderr, r.stderr
    r = subprocess.run(["bash", str(INSTALL), "--bogus"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "unknown argument --bogus" in r.stderr


@pytest.mark.timeout(600)
def test_wheelhouse_installs_offline_and_the_agent_runs(tmp_path: Path) -> None:
    arch = platform.machine()
    if arch not in ("x86_64", "aarch64") or PY not in ("3.11", "3.12", "3.13"):
        pytest.skip(f"no wheelhouse target for {arch} CPython {PY}")
    wh = tmp_path / "wh"
    r = subprocess.run([sys.executable, "-m", "firefleet", "deploy", "wheelhouse", "--platform", arch, "--python", PY,
                        "--out", str(wh), "--timeout-s", "400"],
                       capture_output=True, text=True, timeout=450, cwd=ROOT, env={**_env(), "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    m = json.loads((wh / "manifest.json").read_text())
    names = {w["name"] for w in m["wheels"]}
    assert {"firefleet", "numpy", "onnxruntime", "eclipse_zenoh", "mavsdk", "opencv_python_headless", "pip",
            "simplejpeg"} <= names and "torch" not in names
    assert m["count"] == len(list(wh.glob("*.whl"))) == len((wh / "SHA256SUMS").read_text().splitlines())
    assert m["platform"] == arch and m["python"] == PY and m["total_mb"] > 10
    assert all(w["platform"] == "any" or w["platform"].endswith(arch) for w in m["wheels"])

    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    prefix, extra_env = _offline_prefix()
    env = {**_env(), **extra_env}
    r = subprocess.run([*prefix, "bash", str(HELPER), str(wh), str(py), "edge,picamera"], capture_output=True,
                       text=True, timeout=400, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "installed firefleet[edge,picamera]" in r.stdout and "WARNING" not in r.stderr, r.stderr
    r = subprocess.run([*prefix, str(env_dir / "bin" / "firefleet"), "agent", "--help"], capture_output=True,
                       text=True, env=env, cwd=tmp_path, timeout=120)
    assert r.returncode == 0 and "--vehicle" in r.stdout, r.stderr
    probe = ("import importlib.util, sys, edge_agent.cli, edge_agent.vehicle.mavsdk_vehicle, simplejpeg;"
             "assert importlib.util.find_spec('torch') is None; import firefleet; print(firefleet.__file__)")
    r = subprocess.run([*prefix, str(py), "-c", probe], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert r.returncode == 0 and r.stdout.startswith(str(env_dir)), r.stderr  # the wheel, not this checkout
    cfg = tmp_path / "agent.toml"
    cfg.write_text('[agent]\nid = "offline-1"\ngroup = "small"\nduration_s = 2.0\n'
                   '[vehicle]\nbackend = "simulated"\nwait_for_station = false\n[zenoh]\nconnect = []\n')
    r = subprocess.run([*prefix, str(env_dir / "bin" / "firefleet"), "agent", "--config", str(cfg)], capture_output=True,
                       text=True, env=env, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
