"""Train the station's hotspot forecaster on simulator rollouts, evaluate it on held-out fires
against persistence and the threshold ablation, export ONNX (checked against torch) and store
a versioned release the station reads without torch (`ground_station.phase1.forecast`).

The rollouts are the directory `python -m sim.forecast_data` writes (`--generate` runs it in a
subprocess: the station never imports the simulator). Choices, documented in docs/results.md:

* grid: the fused map's own 30 m cells (no downsampling: a hotspot pocket is 7 cells across);
  training on random `crop` x `crop` windows that hold fire, evaluation on the whole grid;
* history: T = 6 frames 30 s apart (2.5 min back); horizon 180 s (3 min: about what a drone
  at 10 m/s needs to cross the 1.8 km between staging and a medium fire's front, so a hotspot
  predicted now can be staffed when it flares);
* target: the hotspot mask (intensity >= the decompose hotspot threshold 0.6) at the horizon,
  with the intensity itself as a second output (L1 on cells that burn now or then);
* the probability threshold that turns the map into hotspot cells is chosen on training
  windows (best F1 there), never on held-out ones.

Output layout (one directory per version)::

    out_dir/v00001/forecaster.onnx   "x" float32 [n, T, C, H, W] -> "hotspot_prob", "intensity" [n, H, W]
                  /state.pt          torch weights
                  /metrics.json      held-out metrics of the model, persistence and the threshold ablation
                  /manifest.json     written last: the version exists once this file does
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import os
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
import torch.nn.functional as F

from ground_station.forecast.metrics import Counter, threshold_hotspots
from ground_station.forecast.model import ExportWrapper, ForecastNet
from ground_station.phase2.bank import atomic_write
from shared.errors import FirefleetError
from shared.version_dirs import next_version, version_dir_name
from shared.forecast import (
    ARCHITECTURE,
    CHANNELS,
    INPUT_NAME,
    MANIFEST_FILE,
    MANIFEST_KIND,
    METRICS_FILE,
    NORMALISATION,
    ONNX_FILE,
    OUTPUT_NAMES,
    STATE_FILE,
    build_input,
)

log = logging.getLogger(__name__)

DATASET_FORMAT = "firefleet.fire-forecast"
OPSET = 17
VERIFY_ATOL = 1e-4
HOTSPOT_THRESHOLD = 0.6
"""The decompose default (DecomposeConfig.hotspot_threshold): what a hotspot is, here too."""
MIN_HOTSPOT_CELLS = 3
POS_WEIGHT = 3.0
"""BCE weight of hotspot cells (>1 trades precision for recall; the threshold is calibrated after)."""
BURNING_THRESHOLD = 0.05


class DatasetError(FirefleetError):
    default_message = "bad forecaster dataset"


class ForecastExportMismatch(FirefleetError):
    default_message = "forecaster ONNX export differs from torch"


# ---------------------------------------------------------------------------------------
# Dataset
# ---------------------------------------------------------------------------------------


@dataclass
class Rollout:
    frames: np.ndarray  # uint8 [F, H, W]
    wind: np.ndarray  # float32 [F, 2]
    rh: np.ndarray  # float32 [F]
    fuel: np.ndarray  # float32 [H, W]
    seed: int


def load_rollouts(dataset_dir: Path) -> tuple[dict, list[Rollout], list[Rollout]]:
    """(index, training rollouts, held-out rollouts)."""
    try:
        index = json.loads((Path(dataset_dir) / "index.json").read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{dataset_dir}: cannot read index.json ({e}); generate it with --generate") from None
    if index.get("format") != DATASET_FORMAT:
        raise DatasetError(f"{dataset_dir}: format {index.get('format')!r}, expected {DATASET_FORMAT!r}")
    split: dict[str, list[Rollout]] = {"train": [], "heldout": []}
    for e in index["rollouts"]:
        try:
            with np.load(Path(dataset_dir) / e["file"]) as z:
                r = Rollout(z["frames"], z["wind_en_mps"].astype(np.float32), z["humidity_pct"].astype(np.float32),
                            z["fuel"].astype(np.float32) / 255.0, int(e["seed"]))
        except (OSError, KeyError, ValueError) as err:
            raise DatasetError(f"{dataset_dir}/{e.get('file')}: {err}") from None
        split[e["split"]].append(r)
    if not split["train"] or not split["heldout"]:
        raise DatasetError(f"{dataset_dir}: need training and held-out rollouts")
    if {r.seed for r in split["train"]} & {r.seed for r in split["heldout"]}:
        raise DatasetError(f"{dataset_dir}: training and held-out rollouts share scenario seeds")
    return index, split["train"], split["heldout"]


def windows(rollouts: list[Rollout], history: int, ahead: int) -> list[tuple[int, int]]:
    """(rollout, index of the 'now' frame) of every window whose current frame has fire."""
    out = []
    for i, r in enumerate(rollouts):
        for k in range(history - 1, len(r.frames) - ahead):
            if (r.frames[k] >= int(BURNING_THRESHOLD * 255)).any():
                out.append((i, k))
    return out


def window_input(r: Rollout, k: int, history: int, fuel_known: bool = True) -> np.ndarray:
    sl = slice(k - history + 1, k + 1)
    return build_input(r.frames[sl].astype(np.float32) / 255.0, r.wind[sl], r.rh[sl], r.fuel if fuel_known else None)


def _dihedral(x: np.ndarray, y: np.ndarray, op: int) -> tuple[np.ndarray, np.ndarray]:
    """A flip/transpose of the grid with the wind channels turned to match (rows go north,
    columns east; channel 1 = wind east, 2 = wind north)."""
    ie, inn = CHANNELS.index("wind_e"), CHANNELS.index("wind_n")
    if op & 1:  # mirror east-west
        x, y = x[..., ::-1], y[..., ::-1]
        x = x.copy()
        x[:, ie] *= -1
    if op & 2:  # mirror north-south
        x, y = x[..., ::-1, :], y[..., ::-1, :]
        x = x.copy()
        x[:, inn] *= -1
    if op & 4:  # swap the axes: east <-> north
        x, y = np.swapaxes(x, -1, -2), np.swapaxes(y, -1, -2)
        x = x.copy()
        x[:, [ie, inn]] = x[:, [inn, ie]]
    return np.ascontiguousarray(x), np.ascontiguousarray(y)


def sample_batch(rollouts: list[Rollout], wins: list[tuple[int, int]], idx: np.ndarray, history: int, ahead: int,
                 crop: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Inputs [B, T, C, crop, crop] and targets [B, crop, crop] (future intensity 0..1), each crop
    holding fire, under a random dihedral transform; the fuel layer is dropped (unknown, 1) for
    a quarter of them, as a station without a terrain layer sees it."""
    xs, ys = [], []
    for j in idx:
        ri, k = wins[j]
        r = rollouts[ri]
        fut = r.frames[k + ahead]
        fire = np.argwhere((r.frames[k] >= 13) | (fut >= 13))
        h, w = r.frames.shape[1:]
        cr, cc = fire[rng.integers(len(fire))] + rng.integers(-crop // 3, crop // 3 + 1, 2)
        r0 = int(np.clip(cr - crop // 2, 0, h - crop))
        c0 = int(np.clip(cc - crop // 2, 0, w - crop))
        x = window_input(r, k, history, fuel_known=rng.random() >= 0.25)[:, :, r0 : r0 + crop, c0 : c0 + crop]
        y = fut[r0 : r0 + crop, c0 : c0 + crop].astype(np.float32) / 255.0
        x, y = _dihedral(x, y, int(rng.integers(8)))
        xs.append(x)
        ys.append(y)
    return np.stack(xs), np.stack(ys)


# ---------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------


def predict_torch(wrapper: ExportWrapper, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    was = wrapper.training
    wrapper.eval()
    with torch.no_grad():
        p, i = wrapper(torch.from_numpy(np.ascontiguousarray(x)))
    wrapper.train(was)
    return p.numpy(), i.numpy()


def _pad4(x: np.ndarray) -> tuple[np.ndarray, int, int]:
    h, w = x.shape[-2:]
    ph, pw = -h % 4, -w % 4
    if ph or pw:
        x = np.pad(x, [(0, 0)] * (x.ndim - 2) + [(0, ph), (0, pw)])
    return x, h, w


def evaluate(predict, rollouts: list[Rollout], history: int, ahead: int, prob_threshold: float,
             max_windows: int | None = None) -> dict:
    """Held-out metrics of the model (`predict(x[1,T,C,H,W]) -> (prob, intensity)`), persistence
    and the threshold ablation, pooled over every window of every rollout."""
    model, persist, ablation = Counter(), Counter(), Counter()
    wins = windows(rollouts, history, ahead)
    if max_windows is not None and len(wins) > max_windows:
        wins = [wins[i] for i in np.linspace(0, len(wins) - 1, max_windows).round().astype(int)]
    for ri, k in wins:
        r = rollouts[ri]
        now = r.frames[k].astype(np.float32) / 255.0
        fut = r.frames[k + ahead].astype(np.float32) / 255.0
        x, h, w = _pad4(window_input(r, k, history)[None])
        prob, inten = predict(x)
        prob, inten = prob[0, :h, :w], inten[0, :h, :w]
        now_hot = now >= HOTSPOT_THRESHOLD
        fut_hot = fut >= HOTSPOT_THRESHOLD
        burning = (now >= BURNING_THRESHOLD) | (fut >= BURNING_THRESHOLD)
        model.add(prob >= prob_threshold, now_hot, fut_hot, MIN_HOTSPOT_CELLS, inten, fut, burning)
        persist.add(now_hot, now_hot, fut_hot, MIN_HOTSPOT_CELLS, now, fut, burning)
        ablation.add(threshold_hotspots(now, HOTSPOT_THRESHOLD, MIN_HOTSPOT_CELLS), now_hot, fut_hot, MIN_HOTSPOT_CELLS)
    return {"windows": len(wins), "model": model.result(), "persistence": persist.result(),
            "threshold": ablation.result()}


def calibrate_threshold(predict, rollouts: list[Rollout], history: int, ahead: int, max_windows: int = 24) -> float:
    """The probability threshold with the best `all` F1 on (training) windows."""
    wins = windows(rollouts, history, ahead)
    pick = np.linspace(0, len(wins) - 1, min(max_windows, len(wins))).round().astype(int)
    grid = np.round(np.arange(0.2, 0.91, 0.05), 2)
    counters = [Counter() for _ in grid]
    for j in pick:
        ri, k = wins[j]
        r = rollouts[ri]
        now_hot = r.frames[k] >= int(math.ceil(HOTSPOT_THRESHOLD * 255))
        fut_hot = r.frames[k + ahead] >= int(math.ceil(HOTSPOT_THRESHOLD * 255))
        x, h, w = _pad4(window_input(r, k, history)[None])
        prob = predict(x)[0][0, :h, :w]
        for c, t in zip(counters, grid):
            c.add(prob >= t, now_hot, fut_hot)
    f1 = [c.result()["all_f1"] for c in counters]
    return float(grid[int(np.argmax(f1))])


# ---------------------------------------------------------------------------------------
# Export
# ---------------------------------------------------------------------------------------


def export_onnx(wrapper: ExportWrapper, history: int, size: int = 32) -> bytes:
    was = wrapper.training
    wrapper.eval()
    buf = io.BytesIO()
    dummy = torch.zeros(1, history, len(CHANNELS), size, size)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation note; ORT checks the result
            torch.onnx.export(wrapper, (dummy,), buf, input_names=[INPUT_NAME], output_names=list(OUTPUT_NAMES),
                              dynamic_axes={INPUT_NAME: {0: "n", 3: "h", 4: "w"},
                                            OUTPUT_NAMES[0]: {0: "n", 1: "h", 2: "w"},
                                            OUTPUT_NAMES[1]: {0: "n", 1: "h", 2: "w"}},
                              opset_version=OPSET, do_constant_folding=True, dynamo=False)
    finally:
        wrapper.train(was)
    return buf.getvalue()


def ort_session(onnx_bytes: bytes) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(onnx_bytes, so, providers=["CPUExecutionProvider"])


def ort_predictor(sess: ort.InferenceSession):
    def predict(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p, i = sess.run(list(OUTPUT_NAMES), {INPUT_NAME: np.ascontiguousarray(x, dtype=np.float32)})
        return p, i

    return predict


def verify_onnx(onnx_bytes: bytes, wrapper: ExportWrapper, x: np.ndarray, atol: float = VERIFY_ATOL) -> float:
    """Run ORT and torch on `x`; raise ForecastExportMismatch past `atol`. Returns the largest difference."""
    try:
        sess = ort_session(onnx_bytes)
    except Exception as e:  # onnxruntime's exception types are not exported
        raise ForecastExportMismatch(f"onnxruntime cannot load the export: {e}") from None
    got = ort_predictor(sess)(x)
    want = predict_torch(wrapper, x)
    diff = 0.0
    for g, w, name in zip(got, want, OUTPUT_NAMES):
        if g.shape != w.shape:
            raise ForecastExportMismatch(f"{name}: onnx shape {g.shape}, torch {w.shape}")
        diff = max(diff, float(np.max(np.abs(g - w))))
    if not diff <= atol:
        raise ForecastExportMismatch(f"max |onnx - torch| = {diff:.3g} > {atol:.3g}")
    return diff


# ---------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    version: int
    path: Path
    manifest: dict
    metrics: dict
    torch_onnx_max_abs_diff: float
    wall_s: float
    steps: int
    history: list[dict] = field(default_factory=list)


def train_forecaster(dataset_dir: str | Path, out_dir: str | Path, steps: int = 600, *, batch_size: int = 16,
                     crop: int = 48, lr: float = 3e-3, history: int = 6, horizon_s: float = 180.0, dim: int = 32,
                     seed: int = 0, threads: int | None = 1, eval_windows: int | None = None,
                     progress: bool = True) -> TrainResult:
    """Train, calibrate the probability threshold on training windows, export + verify ONNX,
    evaluate the ONNX graph on every held-out window, store a version. `threads` defaults to 1:
    on the shared 2-core machine two torch threads ran a step 5x slower than one."""
    t_start = time.perf_counter()
    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    index, train, held = load_rollouts(dataset_dir)
    frame_dt = float(index["frame_dt_s"])
    ahead = int(round(horizon_s / frame_dt))
    if ahead < 1 or abs(ahead * frame_dt - horizon_s) > 1e-6:
        raise DatasetError(f"horizon {horizon_s} s is not a whole number of {frame_dt} s frames")
    crop = min(int(crop), int(index["grid_cells"])) // 4 * 4
    wins = windows(train, history, ahead)
    if not wins or not windows(held, history, ahead):
        raise DatasetError(f"{dataset_dir}: rollouts too short for {history} frames + {ahead} ahead")
    if threads:
        torch.set_num_threads(int(threads))
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = ForecastNet(history, dim, hotspot_threshold=HOTSPOT_THRESHOLD)
    wrapper = ExportWrapper(net)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc="train forecaster", unit="step", dynamic_ncols=True)
    log_rows: list[dict] = []
    ema = None
    net.train()
    t_train = time.perf_counter()
    for step in range(steps):
        frac = step / max(1, steps)
        cur_lr = lr * min(1.0, (step + 1) / 20) * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))
        for g in opt.param_groups:
            g["lr"] = cur_lr
        x, y = sample_batch(train, wins, rng.integers(0, len(wins), batch_size), history, ahead, crop, rng)
        xt, yt = torch.from_numpy(x), torch.from_numpy(y)
        out = net(xt)
        hot = (yt >= HOTSPOT_THRESHOLD).float()
        bce = F.binary_cross_entropy_with_logits(out[:, 0], hot, pos_weight=torch.tensor(POS_WEIGHT))
        cur = xt[:, -1, 0]
        burn = ((cur >= BURNING_THRESHOLD) | (yt >= BURNING_THRESHOLD)).float()
        l1 = ((torch.sigmoid(out[:, 1]) - yt).abs() * (0.1 + burn)).sum() / (0.1 * burn.numel() + burn.sum())
        loss = bce + l1
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        lv = loss.item()
        ema = lv if ema is None else 0.95 * ema + 0.05 * lv
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{ema:.3f}")
        if step % 50 == 0 or step == steps - 1:
            log_rows.append({"step": step + 1, "loss_ema": ema, "wall_s": time.perf_counter() - t_train})
    if bar is not None:
        bar.close()
    train_s = time.perf_counter() - t_train
    net.eval()
    torch_pred = lambda x: predict_torch(wrapper, x)  # noqa: E731
    prob_threshold = calibrate_threshold(torch_pred, train, history, ahead)
    onnx_bytes = export_onnx(wrapper, history)
    r0 = held[0]
    k0 = windows([r0], history, ahead)[0][1]
    sample = _pad4(window_input(r0, k0, history)[None])[0]
    diff = verify_onnx(onnx_bytes, wrapper, sample)
    metrics = evaluate(ort_predictor(ort_session(onnx_bytes)), held, history, ahead, prob_threshold, eval_windows)
    metrics["heldout_seeds"] = sorted(r.seed for r in held)
    metrics["train_seeds"] = sorted(r.seed for r in train)
    log.info("held-out: model all F1 %.3f new F1 %.3f | persistence all F1 %.3f | threshold all F1 %.3f",
             metrics["model"]["all_f1"], metrics["model"]["new_f1"], metrics["persistence"]["all_f1"],
             metrics["threshold"]["all_f1"])

    out_dir.mkdir(parents=True, exist_ok=True)
    version = next_version(out_dir)
    vdir = out_dir / version_dir_name(version)
    vdir.mkdir()
    manifest = {
        "kind": MANIFEST_KIND, "version": version, "architecture": ARCHITECTURE, "file": ONNX_FILE,
        "sha256": hashlib.sha256(onnx_bytes).hexdigest(), "size_bytes": len(onnx_bytes), "created_s": time.time(),
        "input_name": INPUT_NAME, "input_shape": ["n", history, len(CHANNELS), "h", "w"], "input_layout": "NTCHW",
        "spatial_multiple": 4, "output_names": list(OUTPUT_NAMES), "output_shape": ["n", "h", "w"],
        "channels": list(CHANNELS), "normalisation": dict(NORMALISATION), "history_frames": history,
        "frame_dt_s": frame_dt, "horizon_s": float(horizon_s), "hotspot_threshold": HOTSPOT_THRESHOLD,
        "burning_threshold": BURNING_THRESHOLD, "prob_threshold": prob_threshold, "cell_m": float(index["cell_m"]),
        "torch_onnx_max_abs_diff": diff, "metrics": metrics,
        "training": {"steps": steps, "batch_size": batch_size, "crop": crop, "lr": lr, "dim": dim, "seed": seed,
                     "wall_s": train_s, "n_train_rollouts": len(train), "n_heldout_rollouts": len(held),
                     "train_windows": len(wins), "dataset": str(dataset_dir)},
    }
    buf = io.BytesIO()
    torch.save({"history": history, "dim": dim, "state_dict": net.state_dict()}, buf)
    atomic_write(vdir / ONNX_FILE, onnx_bytes)
    atomic_write(vdir / STATE_FILE, buf.getvalue())
    atomic_write(vdir / METRICS_FILE, json.dumps({**metrics, "loss": log_rows}, indent=1).encode())
    atomic_write(vdir / MANIFEST_FILE, json.dumps(manifest, indent=1).encode())  # the commit point
    wall = time.perf_counter() - t_start
    log.info("stored forecaster v%d in %s (%.1f s, %d steps)", version, vdir, wall, steps)
    return TrainResult(version, vdir, manifest, metrics, diff, wall, steps, log_rows)


def generate_dataset(dataset_dir: Path, n_train: int, n_heldout: int, duration_s: float, seed: int = 0,
                     progress: bool = True, fire_model: str = "grid", grid_cells: int = 128) -> None:
    """Run the simulator's rollout writer in a subprocess (the station never imports sim)."""
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(repo)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    cmd = [sys.executable, "-m", "sim.forecast_data", "--out", str(dataset_dir), "--train", str(n_train),
           "--heldout", str(n_heldout), "--duration-s", str(duration_s), "--seed", str(seed),
           "--fire-model", fire_model, "--grid-cells", str(grid_cells)]
    if not progress:
        cmd.append("--no-progress")
    log.info("generating rollouts: %s", " ".join(cmd))
    subprocess.run(cmd, check=True, env=env)


# ---------------------------------------------------------------------------------------
# docs/results.md section, written from the metrics
# ---------------------------------------------------------------------------------------

RESULTS_BEGIN = "<!-- forecast:begin -->"
RESULTS_END = "<!-- forecast:end -->"


def results_markdown(res: TrainResult, command: str, machine: str) -> str:
    m = res.metrics
    rows = [("learned forecaster (ONNX)", m["model"]), ("persistence (future = now)", m["persistence"]),
            ("threshold ablation (today's decompose)", m["threshold"])]
    man = res.manifest
    lines = [
        RESULTS_BEGIN,
        f"Command: `{command}` ({machine}; wall {res.wall_s:.0f} s, of which training {man['training']['wall_s']:.0f} s,"
        f" {res.steps} steps). Release v{res.version:05d}, sha256 `{man['sha256'][:16]}…`, torch vs ONNX Runtime max"
        f" |diff| {res.torch_onnx_max_abs_diff:.1e}.",
        "",
        f"Held-out: {len(m['heldout_seeds'])} rollouts (scenario seeds {m['heldout_seeds'][0]}–{m['heldout_seeds'][-1]}),"
        f" {m['windows']} windows; training: {man['training']['n_train_rollouts']} rollouts (seeds"
        f" {m['train_seeds'][0]}–{m['train_seeds'][-1]}). Horizon {man['horizon_s']:.0f} s, history"
        f" {man['history_frames']} frames × {man['frame_dt_s']:.0f} s, hotspot = intensity ≥ {man['hotspot_threshold']}"
        f" at the horizon, probability threshold {man['prob_threshold']:.2f} (chosen on training windows).",
        "",
        "| predictor | hotspot F1 | IoU | precision | recall | new-cell F1 | new-cell recall | changed-cell F1 | new regions hit | intensity MAE |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, r in rows:
        mae = f"{r['intensity_mae']:.4f}" if "intensity_mae" in r else "–"
        lines.append(f"| {name} | {r['all_f1']:.3f} | {r['all_iou']:.3f} | {r['all_precision']:.3f} | {r['all_recall']:.3f}"
                     f" | {r['new_f1']:.3f} | {r['new_recall']:.3f} | {r['changed_f1']:.3f} | {r['new_regions_hit']:.3f}"
                     f" | {mae} |")
    lines += ["", f"Cells pooled over the windows: {m['model']['all_cells']} hotspot cells at the horizon, of which"
              f" {m['model']['new_cells']} new (not a hotspot now); {m['model']['new_regions']} new hotspot regions"
              f" (≥ {MIN_HOTSPOT_CELLS} cells, touching no current hotspot).", RESULTS_END]
    return "\n".join(lines) + "\n"


def write_results(path: Path, block: str) -> None:
    """Replace the generated block in `path` (between the markers), or append it under a new section."""
    text = path.read_text() if path.exists() else ""
    if RESULTS_BEGIN in text and RESULTS_END in text:
        a = text.index(RESULTS_BEGIN)
        b = text.index(RESULTS_END) + len(RESULTS_END)
        text = text[:a] + block.rstrip("\n") + text[b:]
    else:
        text = text.rstrip("\n") + "\n\n## Hotspot forecasting (issue 9 item 2)\n\n" + block
    path.write_text(text)


__all__ = ["DatasetError", "ForecastExportMismatch", "TrainResult", "evaluate", "generate_dataset", "export_onnx",
           "load_rollouts", "results_markdown", "train_forecaster", "verify_onnx", "write_results"]
