"""The station's hotspot forecaster (issue 9 items 2, 3, 7): rollouts -> torch training -> ONNX
release checked against torch -> the station's ONNX Runtime forecaster without torch ->
predicted hotspots as activities before the threshold would make them.

One small release is trained once per module (`release`: 4 + 2 small grid fires on a 64 x 64
grid, 40 steps, ~10 s on an idle 2-core machine) and used by every test here. The export tests
only need it to be some trained network; `test_the_learned_model_beats_persistence_on_onset`
is the CI-sized form of issue 9 item 7. The full-size comparison is the docs/results.md table
(`firefleet ground train-forecaster --out runs/forecaster --results-md docs/results.md`).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from ground_station.forecast.metrics import Counter, threshold_hotspots  # noqa: E402
from ground_station.forecast.model import ExportWrapper, ForecastNet  # noqa: E402
from ground_station.forecast.train import (  # noqa: E402
    ForecastExportMismatch,
    export_onnx,
    load_rollouts,
    predict_torch,
    results_markdown,
    train_forecaster,
    verify_onnx,
    write_results,
)
from ground_station.phase1.assign import make_distributor  # noqa: E402
from ground_station.phase1.decompose import AgentInfo, DecomposeConfig, decompose  # noqa: E402
from ground_station.phase1.forecast import Forecaster, ForecasterInvalid, read_manifest  # noqa: E402
from ground_station.phase1.fusion import FireMap  # noqa: E402
from ground_station.phase1.planner import plan_round  # noqa: E402
from shared.activities import ActivityType  # noqa: E402
from shared.codec import pack_array  # noqa: E402
from shared.errors import ConfigError  # noqa: E402
from shared.forecast import CHANNELS, INPUT_NAME, MANIFEST_FILE, MANIFEST_KIND, OUTPUT_NAMES, build_input  # noqa: E402
from shared.groups import Group, fleet_groups  # noqa: E402
from shared.messages import FirePatch  # noqa: E402
from shared.messages import SensorReport, header  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
CELL = 30.0


def sensor_report(agent_id: str, group: Group, east_m: float, north_m: float) -> SensorReport:
    return SensorReport(**header(agent_id, 1, 0.0), agent_id=agent_id, group=group, east_m=east_m, north_m=north_m,
                        up_m=30.0, vel_east_mps=0.0, vel_north_mps=0.0, battery_pct=90.0, water_l=10.0, state="idle",
                        activity_id=None, activity_type=None, policy_version=0, wind_speed_mps=0.0, wind_from_deg=0.0,
                        temperature_c=30.0, humidity_pct=20.0)


def _env() -> dict:
    import os

    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fc-data")
    subprocess.run([sys.executable, "-m", "sim.forecast_data", "--out", str(out), "--train", "4", "--heldout", "2",
                    "--grid-cells", "64", "--duration-s", "300", "--sizes", "small", "--no-progress"], check=True,
                   env=_env(), timeout=120)
    return out


@pytest.fixture(scope="module")
def release(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("fc-release")
    return train_forecaster(dataset, out, steps=40, batch_size=8, crop=32, history=3, horizon_s=90.0, progress=False)


def test_the_learned_model_beats_persistence_on_onset(release):
    """Held-out fires (seeds disjoint from training): persistence and the threshold ablation predict
    no cell that is not a hotspot now, so their new-cell and changed-cell F1 are 0; the learned
    model must catch a real share of the cells that flare within the horizon, with a precision
    well above chance (new cells are under 1 % of the grid's cells)."""
    m = release.metrics
    assert m["persistence"]["new_f1"] == 0.0 and m["threshold"]["new_f1"] == 0.0
    assert m["model"]["new_cells"] > 50  # there is onset to catch in the held-out windows
    assert m["model"]["new_recall"] > 0.2
    assert m["model"]["new_precision"] > 0.03
    assert m["model"]["changed_f1"] > m["persistence"]["changed_f1"] + 0.05


# ---------------------------------------------------------------------------- dataset
def test_rollouts_have_disjoint_seeds_and_the_contract_layout(dataset):
    index, train, held = load_rollouts(dataset)
    assert len(train) == 4 and len(held) == 2
    assert not {r.seed for r in train} & {r.seed for r in held}
    r = train[0]
    assert r.frames.dtype == np.uint8 and r.frames.shape == (11, 64, 64)
    assert (r.frames[0] > 0).any()  # fire at the start
    assert (r.frames[-1] > 0).sum() > (r.frames[0] > 0).sum()  # it spread (no drones)
    x = build_input(r.frames[:3] / 255.0, r.wind[:3], r.rh[:3], r.fuel)
    assert x.shape == (3, len(CHANNELS), 64, 64)
    np.testing.assert_allclose(x[0, CHANNELS.index("wind_e")], r.wind[0, 0] / 10.0, rtol=1e-6)


# ---------------------------------------------------------------------------- export
def test_release_onnx_matches_torch_and_the_manifest_verifies(release):
    man = release.manifest
    assert man["kind"] == MANIFEST_KIND and man["history_frames"] == 3 and man["horizon_s"] == 90.0
    assert release.torch_onnx_max_abs_diff <= 1e-4
    manifest, graph = read_manifest(release.path)
    assert manifest["sha256"] == man["sha256"]
    # the stored torch weights, rebuilt, against the release's graph on a map of another size
    state = torch.load(release.path / "state.pt", weights_only=True)
    net = ForecastNet(state["history"], state["dim"])
    net.load_state_dict(state["state_dict"])
    rng = np.random.default_rng(3)
    x = rng.random((2, 3, len(CHANNELS), 44, 60), dtype=np.float32)
    assert verify_onnx(graph, ExportWrapper(net), x) <= 1e-4


def test_a_tampered_release_is_refused(release, tmp_path):
    import shutil

    bad = tmp_path / "v00001"
    shutil.copytree(release.path, bad)
    raw = bytearray((bad / "forecaster.onnx").read_bytes())
    raw[-1] ^= 0xFF
    (bad / "forecaster.onnx").write_bytes(bytes(raw))
    with pytest.raises(ForecasterInvalid, match="sha256"):
        Forecaster.load(bad)
    with pytest.raises(ForecasterInvalid, match="no valid version"):
        Forecaster.load(tmp_path)
    with pytest.raises(ForecasterInvalid, match="20.0 m cells"):
        Forecaster.load(release.path, cell_m=20.0)


def test_verify_catches_a_graph_that_differs(release):
    net = ForecastNet(3)
    with torch.no_grad():
        net.head[-1].bias.fill_(0.5)  # not the exported weights
    x = np.zeros((1, 3, len(CHANNELS), 32, 32), np.float32)
    with pytest.raises(ForecastExportMismatch):
        verify_onnx(read_manifest(release.path)[1], ExportWrapper(net), x)


# ---------------------------------------------------------------------------- runtime
def _map(img: np.ndarray, t: float, fm: FireMap | None = None) -> FireMap:
    fm = fm or FireMap(0.0, 0.0, CELL, img.shape)
    fm.ingest(FirePatch(0.0, 0.0, CELL, pack_array((np.clip(img, 0, 1) * 255).astype(np.uint8))), t)
    return fm


def test_station_forecast_equals_torch_on_the_map_window(release):
    """The runtime's history, window and input building give what torch gives on the same frames."""
    fc = Forecaster.load(release.path.parent)
    _, train, _ = load_rollouts(Path(release.manifest["training"]["dataset"]))
    r = train[0]
    big = np.zeros((3, 100, 100), np.float32)  # the rollout's 64 x 64 fire in a corner of a bigger map
    big[:, 20:84, 30:94] = r.frames[3:6] / 255.0
    fm = FireMap(0.0, 0.0, CELL, (100, 100))
    assert fc.forecast(fm, 0.0) is None  # no history yet
    for k in range(3):
        _map(big[k], 30.0 * k, fm)
        fc.observe(fm, 30.0 * k, r.wind[3 + k], float(r.rh[3 + k]))
    f = fc.forecast(fm, 60.0)
    assert f is not None and f.prob.shape == (100, 100) and f.horizon_s == 90.0
    # torch on the whole map (no window): inside the fire's window the two agree
    state = torch.load(release.path / "state.pt", weights_only=True)
    net = ForecastNet(state["history"], state["dim"])
    net.load_state_dict(state["state_dict"])
    frames = np.stack([np.asarray(_map(big[k], 0.0).intensity) for k in range(3)])
    x = build_input(frames, r.wind[3:6], r.rh[3:6], None)[None]
    p, _ = predict_torch(ExportWrapper(net), x)
    burning = np.argwhere(big[2] >= 0.05)
    (r0, c0), (r1, c1) = burning.min(0), burning.max(0)
    inner = (slice(r0 - 2, r1 + 3), slice(c0 - 2, c1 + 3))  # the margin (24) minus the receptive field (21)
    np.testing.assert_allclose(f.prob[inner], p[0][inner], atol=1e-4)


def test_forecaster_runs_without_torch(release):
    code = f"""
import sys, numpy as np
from ground_station.phase1.forecast import Forecaster
from ground_station.phase1.fusion import FireMap
fc = Forecaster.load({str(release.path.parent)!r})
fm = FireMap(0.0, 0.0, 30.0, (64, 64))
for k in range(3):
    fm.intensity[20:30, 20:30 + 3 * k] = 0.7
    fc.observe(fm, 30.0 * k, (2.0, 1.0), 20.0)
f = fc.forecast(fm, 60.0)
assert f is not None and f.prob.shape == (64, 64)
assert 'torch' not in sys.modules, 'torch was imported'
print('ok', float(f.prob.max()))
"""
    out = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok")


# ---------------------------------------------------------------------------- predicted hotspots
class _Ember(torch.nn.Module):
    """A stand-in forecaster graph: a cell is predicted hot when its intensity grew over the
    history (last - first > 0.1), with the predicted intensity 0.9 there."""

    def forward(self, x):
        grow = (x[:, -1, 0] - x[:, 0, 0] > 0.1).float()
        return grow, 0.9 * grow


def _ember_release(tmp: Path) -> Path:
    import hashlib
    import io
    import warnings

    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(_Ember(), (torch.zeros(1, 3, len(CHANNELS), 8, 8),), buf, input_names=[INPUT_NAME],
                          output_names=list(OUTPUT_NAMES), dynamic_axes={INPUT_NAME: {0: "n", 3: "h", 4: "w"}},
                          opset_version=17, dynamo=False)
    graph = buf.getvalue()
    vdir = tmp / "v00001"
    vdir.mkdir(parents=True)
    (vdir / "forecaster.onnx").write_bytes(graph)
    manifest = {"kind": MANIFEST_KIND, "version": 1, "architecture": "test-ember", "file": "forecaster.onnx",
                "sha256": hashlib.sha256(graph).hexdigest(), "size_bytes": len(graph), "input_name": INPUT_NAME,
                "output_names": list(OUTPUT_NAMES), "channels": list(CHANNELS), "normalisation": {},
                "history_frames": 3, "frame_dt_s": 30.0, "horizon_s": 120.0, "hotspot_threshold": 0.6,
                "prob_threshold": 0.5, "cell_m": CELL}
    (vdir / MANIFEST_FILE).write_text(json.dumps(manifest))
    return tmp


def _fire(k: int) -> np.ndarray:
    """A 0.3 fire with one pocket at (30, 40) warming 0.1 -> 0.3 -> 0.5: below the 0.6 threshold."""
    img = np.zeros((64, 64), np.float32)
    img[20:44, 20:34] = 0.3
    img[28:33, 38:43] = (0.1, 0.3, 0.5)[k]
    return img


def test_a_predicted_hotspot_becomes_an_activity_before_it_flares(tmp_path):
    fc = Forecaster.load(_ember_release(tmp_path))
    fm = FireMap(0.0, 0.0, CELL, (64, 64))
    dist = make_distributor("lsap")
    reports = {f"a{i:02d}": sensor_report(f"a{i:02d}", group=g, east_m=900.0, north_m=900.0)
               for i, g in enumerate(fleet_groups(12))}
    plans = []
    for k in range(3):
        _map(_fire(k), 30.0 * k, fm)
        plans.append(plan_round(fm, reports, {}, dist, 30.0 * k, forecaster=fc))
        base = plan_round(fm, reports, {}, dist, 30.0 * k)  # hotspots = "threshold"
        assert not [a for a in base.activities if a.type == ActivityType.FIGHT_HOTSPOT]
    assert plans[0].forecast is None and plans[1].forecast is None  # history shorter than the model's
    last = plans[2]
    assert last.forecast is not None
    pred = [a for a in last.activities if a.predicted]
    assert len(pred) == 1
    a = pred[0]
    assert a.type == ActivityType.FIGHT_HOTSPOT and a.id.startswith("p-")
    r, c = fm.cell_of(a.target_east_m, a.target_north_m)
    assert (int(r), int(c)) == (30, 40)
    assert last.violations.total == 0
    assert any(a.id in [x.id for x in acts] for acts in last.assignment.values())  # staffed
    # the same region already a hotspot on the map: no second, predicted, activity for it
    img = _fire(2)
    img[28:33, 38:43] = 0.8
    _map(img, 90.0, fm)
    fc.observe(fm, 90.0, (0.0, 0.0), 20.0)
    f = fc.forecast(fm, 90.0)
    acts = decompose(fm, [AgentInfo(k, r_.group, 900.0, 900.0) for k, r_ in reports.items()], (0.0, 0.0), 90.0,
                     forecast=f)
    hot = [a for a in acts if a.type == ActivityType.FIGHT_HOTSPOT]
    assert hot and not any(a.predicted for a in hot)


def test_predicted_hotspots_respect_the_fleet_budget(tmp_path):
    """Guarantee of decompose: sum r(w) <= agents, also with predicted hotspots."""
    fc = Forecaster.load(_ember_release(tmp_path))
    fm = FireMap(0.0, 0.0, CELL, (64, 64))
    agents = [AgentInfo(f"a{i}", Group.SMALL, 0.0, 0.0) for i in range(3)]
    for k in range(3):
        img = np.zeros((64, 64), np.float32)
        for j in range(6):  # six warming pockets, more than the fleet
            img[5 + 9 * j : 9 + 9 * j, 5:9] = (0.1, 0.3, 0.5)[k]
        img[5:60, 30:34] = 0.3
        _map(img, 30.0 * k, fm)
        fc.observe(fm, 30.0 * k, (0.0, 0.0), 20.0)
    acts = decompose(fm, agents, (0.0, 0.0), 60.0, DecomposeConfig(), forecast=fc.forecast(fm, 60.0))
    assert sum(a.required_agents for a in acts) <= len(agents)
    assert sum(a.predicted for a in acts) >= 1


# ---------------------------------------------------------------------------- metrics and config
def test_metrics_persistence_scores_zero_on_new_cells():
    now = np.zeros((10, 10), bool)
    now[2:4, 2:4] = True
    fut = now.copy()
    fut[2:4, 4:6] = True
    c = Counter()
    c.add(now, now, fut)
    r = c.result()
    assert r["all_precision"] == 1.0 and r["all_recall"] == 0.5 and r["new_f1"] == 0.0 and r["changed_f1"] == 0.0
    c2 = Counter()
    c2.add(fut, now, fut)
    assert c2.result()["new_f1"] == 1.0 and c2.result()["all_iou"] == 1.0
    img = np.zeros((10, 10), np.float32)
    img[0, 0] = 0.9  # a single hot cell is not a hotspot for the threshold ablation
    img[5:7, 5:7] = 0.9
    assert threshold_hotspots(img, 0.6, 3).sum() == 4


def test_results_markdown_is_written_in_place(release, tmp_path):
    md = tmp_path / "results.md"
    md.write_text("# Results\n\nother text\n")
    block = results_markdown(release, "firefleet ground train-forecaster --quick", "test machine")
    write_results(md, block)
    write_results(md, block)  # a second run replaces its block
    text = md.read_text()
    assert text.count("## Hotspot forecasting (issue 9 item 2)") == 1 and text.count("| persistence") == 1
    assert "other text" in text


def test_config_selects_hotspot_mode(tmp_path):
    from ground_station.config import load_station_config

    assert load_station_config(None).hotspots == "threshold"
    with pytest.raises(ConfigError, match="forecaster_dir"):
        load_station_config(None, {"hotspots": "forecast"})
    with pytest.raises(ConfigError, match="hotspots"):
        load_station_config(None, {"hotspots": "crystal-ball"})
    cfg = load_station_config(None, {"hotspots": "forecast", "forecaster_dir": str(tmp_path)})
    assert cfg.forecaster_dir == str(tmp_path)


def test_cli_bad_flag_is_one_line():
    out = subprocess.run([sys.executable, "-m", "firefleet", "ground", "train-forecaster", "--out", "/nonexistent",
                          "--steps", "0"], env=_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1 and "--steps" in out.stderr


def test_world_plans_with_the_forecaster(tmp_path):
    """WorldConfig(hotspots="forecast") wires the forecaster into every report round: once the
    history spans the model's, rounds carry a forecast, and every plan passes the checker."""
    from firefleet.world import TeacherPolicies, World, WorldConfig
    from sim.scenario import training_scenario

    with pytest.raises(ValueError, match="forecaster_dir"):
        World(training_scenario(5, "small", 10, grid_cells=64), TeacherPolicies(), WorldConfig(agents=12, hotspots="forecast"))
    w = World(training_scenario(5, "small", 10, grid_cells=64), TeacherPolicies(),
              WorldConfig(agents=12, hotspots="forecast", forecaster_dir=str(_ember_release(tmp_path))))
    assert w.forecaster is not None and w.terrain is not None
    w.run(90.0, stop_when_contained=False)
    assert w.rounds >= 6 and w.violations == 0
    assert w.forecaster.ready(w.now_s)
