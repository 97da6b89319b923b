"""Train the onboard fire detector on a synthetic camera dataset, export it to ONNX, check
ONNX Runtime against torch, quantise an int8 copy and store a versioned, verified release.

The dataset is the directory `python -m sim.camera --out DIR --n N` writes (index.json,
images/, masks/, intensity/); the station never imports the simulator, so the data crosses
as files. Its index also carries the preprocessing contract (input size, normalisation
constants) that the agent's `edge_agent.perception.preprocess` defines; the trainer bakes
those constants into the exported graph and repeats them in the manifest, and the agent
refuses a manifest whose contract differs from its own.

Held-out split: whole scenarios (by `scenario_seed`), so no held-out frame shows a fire the
network trained on. Metrics on the held-out frames are pixel-level at the full 384 x 384
resolution (the 1/4-resolution probabilities upsampled bilinearly, threshold 0.5),
summed over all held-out pixels: precision, recall, F1, IoU; plus the mean absolute error
of the intensity estimate on fire pixels.

Output layout (one directory per version, like the policy bank)::

    out_dir/v00001/detector.onnx         fp32 graph (input "image" uint8 NHWC)
                  /detector.int8.onnx    static int8 (QDQ) copy, if quantisation succeeded
                  /state.pt              torch weights (widths, state_dict)
                  /metrics.json          held-out metrics, fp32 and int8
                  /manifest.int8.json    manifest of the int8 graph
                  /manifest.json         manifest of the fp32 graph -- written last: the
                                         version exists once this file does
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import math
import os
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
import torch
import torch.nn.functional as F

from ground_station.detector.model import (
    ARCHITECTURE,
    DEFAULT_WIDTHS,
    INPUT_NAME,
    OUTPUT_NAMES,
    OUTPUT_STRIDE,
    ExportWrapper,
    FireSegNet,
    count_macs,
    normalise_batch,
)
from ground_station.phase2.bank import atomic_write
from ground_station.phase2.export import sha256_hex
from shared.errors import FirefleetError
from shared.version_dirs import next_version, version_dir_name

log = logging.getLogger(__name__)

DATASET_FORMAT = "firefleet.fire-segmentation"
DATASET_VERSIONS = (1,)
OPSET = 17
MANIFEST_KIND = "detector"
ONNX_FILE = "detector.onnx"
INT8_FILE = "detector.int8.onnx"
MANIFEST_FILE = "manifest.json"
INT8_MANIFEST_FILE = "manifest.int8.json"
STATE_FILE = "state.pt"
METRICS_FILE = "metrics.json"
MASK_THRESHOLD = 0.5
VERIFY_ATOL = 1e-4
_REQUIRED_SPEC = ("input_size_px", "layout", "dtype", "color_order", "pixel_scale", "mean_rgb", "std_rgb")


class DatasetError(FirefleetError):
    """The dataset directory is missing, malformed, or of an unknown format."""

    default_message = "bad detector dataset"


class DetectorExportMismatch(FirefleetError):
    """The exported detector graph does not compute what the torch model computes."""

    default_message = "detector ONNX export differs from torch"


# ---------------------------------------------------------------------------------------
# Dataset
# ---------------------------------------------------------------------------------------


@dataclass
class DetectorDataset:
    """Frames and labels in memory: images uint8 (N, H, W, 3); masks bool (N, H, W);
    frac / intensity float32 (N, H/4, W/4): the fire fraction of each 4x4 block and the
    mean intensity of its fire pixels (the network's two targets)."""

    images: np.ndarray
    masks: np.ndarray
    frac: np.ndarray
    intensity: np.ndarray
    scenario: np.ndarray
    ids: list[str]


def read_index(dataset_dir: Path) -> dict:
    path = Path(dataset_dir) / "index.json"
    try:
        index = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"cannot read {path}: {e}") from None
    if index.get("format") != DATASET_FORMAT or index.get("version") not in DATASET_VERSIONS:
        raise DatasetError(f"{path}: format {index.get('format')!r} v{index.get('version')} is not "
                           f"{DATASET_FORMAT!r} v{DATASET_VERSIONS}")
    spec = index.get("preprocessing") or {}
    missing = [k for k in _REQUIRED_SPEC if k not in spec]
    if missing:
        raise DatasetError(f"{path}: preprocessing contract lacks {missing}")
    if not index.get("images"):
        raise DatasetError(f"{path}: no images")
    return index


def _block_targets(mask: np.ndarray, inten: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Full-resolution mask and intensity -> per-4x4-block fire fraction and mean fire intensity."""
    h, w = mask.shape
    s = OUTPUT_STRIDE
    m = mask.reshape(h // s, s, w // s, s).astype(np.float32)
    i = (inten * mask).reshape(h // s, s, w // s, s).astype(np.float32)
    cnt = m.sum(axis=(1, 3))
    frac = cnt / (s * s)
    mean_i = np.where(cnt > 0, i.sum(axis=(1, 3)) / np.maximum(cnt, 1.0), 0.0)
    return frac.astype(np.float32), mean_i.astype(np.float32)


def load_dataset(dataset_dir: Path, entries: list[dict]) -> DetectorDataset:
    root = Path(dataset_dir)
    n = len(entries)
    first = cv2.imread(str(root / entries[0]["image"]), cv2.IMREAD_COLOR)
    if first is None:
        raise DatasetError(f"cannot read {root / entries[0]['image']}")
    h, w = first.shape[:2]
    if h % 16 or w % 16:
        raise DatasetError(f"image size {w}x{h} is not a multiple of 16")
    images = np.empty((n, h, w, 3), np.uint8)
    masks = np.empty((n, h, w), bool)
    frac = np.empty((n, h // OUTPUT_STRIDE, w // OUTPUT_STRIDE), np.float32)
    inten = np.empty_like(frac)
    for k, e in enumerate(entries):
        img = cv2.imread(str(root / e["image"]), cv2.IMREAD_COLOR)
        msk = cv2.imread(str(root / e["mask"]), cv2.IMREAD_GRAYSCALE)
        if img is None or msk is None or img.shape[:2] != (h, w) or msk.shape != (h, w):
            raise DatasetError(f"image/mask {e.get('id')} missing or of the wrong size")
        images[k] = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        masks[k] = msk > 127
        ipath = e.get("intensity")
        ival = cv2.imread(str(root / ipath), cv2.IMREAD_GRAYSCALE) if ipath else None
        ival = (ival.astype(np.float32) / 255.0) if ival is not None else masks[k].astype(np.float32)
        frac[k], inten[k] = _block_targets(masks[k], ival)
    scen = np.array([int(e.get("scenario_seed", -1)) for e in entries])
    return DetectorDataset(images, masks, frac, inten, scen, [str(e.get("id", i)) for i, e in enumerate(entries)])


def split_entries(entries: list[dict], val_fraction: float, seed: int) -> tuple[list[dict], list[dict], list[int]]:
    """(train, held-out, held-out scenario seeds): whole scenarios held out where there are >= 2."""
    scen = sorted({int(e.get("scenario_seed", -1)) for e in entries})
    rng = np.random.default_rng(seed)
    if len(scen) >= 2:
        k = min(len(scen) - 1, max(1, int(round(val_fraction * len(scen)))))
        val_s = sorted(int(s) for s in rng.choice(scen, size=k, replace=False))
        train = [e for e in entries if int(e.get("scenario_seed", -1)) not in val_s]
        val = [e for e in entries if int(e.get("scenario_seed", -1)) in val_s]
        return train, val, val_s
    order = rng.permutation(len(entries))
    k = max(1, int(round(val_fraction * len(entries))))
    val_idx = set(order[:k].tolist())
    return [e for i, e in enumerate(entries) if i not in val_idx], [e for i, e in enumerate(entries) if i in val_idx], []


# ---------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------


def upsample_prob(prob: np.ndarray, size_px: tuple[int, int]) -> np.ndarray:
    """(N, h, w) probabilities -> (N, H, W), bilinear with pixel-centre alignment."""
    return np.stack([cv2.resize(p, (size_px[1], size_px[0]), interpolation=cv2.INTER_LINEAR) for p in prob])


def mask_metrics(pred: np.ndarray, truth: np.ndarray) -> dict:
    """Pixel-level precision, recall, F1 and IoU of boolean masks, summed over all pixels."""
    pred = np.asarray(pred, bool)
    truth = np.asarray(truth, bool)
    tp = int(np.count_nonzero(pred & truth))
    fp = int(np.count_nonzero(pred & ~truth))
    fn = int(np.count_nonzero(~pred & truth))
    precision = tp / (tp + fp) if tp + fp else 1.0
    recall = tp / (tp + fn) if tp + fn else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    iou = tp / (tp + fp + fn) if tp + fp + fn else 1.0
    return {"precision": precision, "recall": recall, "f1": f1, "iou": iou, "tp": tp, "fp": fp, "fn": fn}


def evaluate(predict, data: DetectorDataset, batch: int = 16, threshold: float = MASK_THRESHOLD) -> dict:
    """Held-out metrics for `predict(uint8 NHWC batch) -> (fire_prob, intensity)` (torch or ORT)."""
    tp = fp = fn = 0
    err_sum = 0.0
    err_n = 0
    size = data.masks.shape[1:]
    for i in range(0, len(data.images), batch):
        chunk = data.images[i : i + batch]
        n = len(chunk)
        if n < batch and len(data.images) > batch:
            # Pad the last chunk to the batch shape (a new shape re-JITs torch's CPU kernels).
            chunk = np.concatenate([chunk, np.zeros((batch - n, *chunk.shape[1:]), chunk.dtype)])
        prob, inten = predict(chunk)
        prob, inten = np.asarray(prob)[:n], np.asarray(inten)[:n]
        full = upsample_prob(np.asarray(prob, np.float32), size) > threshold
        truth = data.masks[i : i + batch]
        tp += int(np.count_nonzero(full & truth))
        fp += int(np.count_nonzero(full & ~truth))
        fn += int(np.count_nonzero(~full & truth))
        sel = data.frac[i : i + batch] > 0.5
        err_sum += float(np.abs(np.asarray(inten)[sel] - data.intensity[i : i + batch][sel]).sum())
        err_n += int(sel.sum())
    precision = tp / (tp + fp) if tp + fp else 1.0
    recall = tp / (tp + fn) if tp + fn else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    iou = tp / (tp + fp + fn) if tp + fp + fn else 1.0
    return {"precision": precision, "recall": recall, "f1": f1, "iou": iou,
            "intensity_mae": err_sum / err_n if err_n else float("nan"),
            "n_images": int(len(data.images)), "fire_pixel_fraction": float(data.masks.mean()) if data.masks.size else 0.0}


def torch_predictor(wrapper: ExportWrapper):
    def predict(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        was = wrapper.training
        wrapper.eval()
        with torch.no_grad():
            p, i = wrapper(torch.from_numpy(np.ascontiguousarray(images)))
        wrapper.train(was)
        return p.numpy(), i.numpy()

    return predict


def ort_session(onnx_bytes: bytes, threads: int = 1) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(onnx_bytes, so, providers=["CPUExecutionProvider"])


def ort_predictor(sess: ort.InferenceSession):
    def predict(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p, i = sess.run(list(OUTPUT_NAMES), {INPUT_NAME: np.ascontiguousarray(images)})
        return p, i

    return predict


# ---------------------------------------------------------------------------------------
# Export, verification, quantisation
# ---------------------------------------------------------------------------------------


def export_detector_onnx(wrapper: ExportWrapper, size_px: tuple[int, int]) -> bytes:
    """The deployed graph: "image" uint8 [n, H, W, 3] -> "fire_prob", "intensity" [n, H/4, W/4]."""
    was = wrapper.training
    wrapper.eval()
    buf = io.BytesIO()
    dummy = torch.zeros(1, size_px[0], size_px[1], 3, dtype=torch.uint8)
    try:
        with warnings.catch_warnings():
            # The TorchScript exporter is deprecated in favour of dynamo (needs onnxscript,
            # not a dependency); it is exact for this graph, which the ORT check proves.
            warnings.simplefilter("ignore")
            torch.onnx.export(
                wrapper, (dummy,), buf,
                input_names=[INPUT_NAME], output_names=list(OUTPUT_NAMES),
                dynamic_axes={INPUT_NAME: {0: "n"}, OUTPUT_NAMES[0]: {0: "n"}, OUTPUT_NAMES[1]: {0: "n"}},
                opset_version=OPSET, do_constant_folding=True, dynamo=False,
            )
    finally:
        wrapper.train(was)
    return buf.getvalue()


def verify_detector_onnx(onnx_bytes: bytes, wrapper: ExportWrapper, images: np.ndarray, atol: float = VERIFY_ATOL) -> float:
    """Run ORT and torch on `images` (uint8 NHWC); raise DetectorExportMismatch if any output
    differs by more than `atol`. Returns the largest absolute difference."""
    try:
        sess = ort_session(onnx_bytes)
    except Exception as e:  # onnxruntime raises its own (non-exported) exception types
        raise DetectorExportMismatch(f"onnxruntime cannot load the export: {e}") from None
    ins = [i.name for i in sess.get_inputs()]
    outs = [o.name for o in sess.get_outputs()]
    if ins != [INPUT_NAME] or outs != list(OUTPUT_NAMES):
        raise DetectorExportMismatch(f"io names {ins} -> {outs}, expected [{INPUT_NAME!r}] -> {list(OUTPUT_NAMES)}")
    got = ort_predictor(sess)(images)
    want = torch_predictor(wrapper)(images)
    diff = 0.0
    for g, w, name in zip(got, want, OUTPUT_NAMES):
        if g.shape != w.shape:
            raise DetectorExportMismatch(f"{name}: onnx shape {g.shape}, torch {w.shape}")
        diff = max(diff, float(np.max(np.abs(g - w))) if g.size else 0.0)
    if not diff <= atol:  # also catches NaN
        raise DetectorExportMismatch(f"max |onnx - torch| = {diff:.3g} > {atol:.3g} on {len(images)} frames")
    return diff


def quantize_int8(onnx_bytes: bytes, calibration: np.ndarray | None = None, mode: str = "static") -> bytes:
    """An int8 copy of the graph.

    "static": QDQ, per-channel int8 weights, uint8 activations with ranges calibrated on
    `calibration` frames (the portable choice: ARM cores with dot-product instructions run
    QLinearConv fast). "dynamic": int8 weights, activation ranges computed per call
    (ConvInteger), no calibration. On this project's x86 VM both are slower than fp32 for
    a network this small (see docs/perception.md): it is memory- and overhead-bound, and
    the quantise/dequantise steps cost more than the int8 arithmetic saves.
    """
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_dynamic,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if mode not in ("static", "dynamic"):
        raise ValueError(f"quantisation mode must be 'static' or 'dynamic', got {mode!r}")
    if mode == "static" and (calibration is None or not len(calibration)):
        raise ValueError("static quantisation needs calibration frames")

    class Reader(CalibrationDataReader):
        def __init__(self, frames: np.ndarray) -> None:
            self._it = iter([{INPUT_NAME: frames[i : i + 1]} for i in range(len(frames))])

        def get_next(self):
            return next(self._it, None)

    with tempfile.TemporaryDirectory() as tmp:
        src, pre, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "pre.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(onnx_bytes)
        try:
            quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        except Exception as e:  # pre-processing is an optimisation; quantise the raw graph instead
            log.info("quant_pre_process failed (%s); quantising the unprocessed graph", e)
            pre = src
        # The quantiser warns on the root logger (and prints) that it leaves the uint8 input
        # alone -- which is intended: drop exactly those notes while it runs.
        root = logging.getLogger()
        quiet = _DropRecords("Inference failed or unsupported type to quantize")
        root.addFilter(quiet)
        try:
            with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
                warnings.simplefilter("ignore")
                if mode == "dynamic":
                    quantize_dynamic(str(pre), str(dst), weight_type=QuantType.QUInt8)
                else:
                    quantize_static(str(pre), str(dst), Reader(np.ascontiguousarray(calibration)),
                                    quant_format=QuantFormat.QDQ, per_channel=True,
                                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)
        finally:
            root.removeFilter(quiet)
        return dst.read_bytes()


class _DropRecords(logging.Filter):
    def __init__(self, prefix: str) -> None:
        super().__init__()
        self.prefix = prefix

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(self.prefix)


# ---------------------------------------------------------------------------------------
# Manifest and versions
# ---------------------------------------------------------------------------------------


def make_manifest(onnx_bytes: bytes, version: int, file: str, precision: str, spec: dict,
                  size_px: tuple[int, int], extra: dict) -> dict:
    """The detector manifest the agent verifies (see edge_agent.perception.fire_detector.DetectorInfo)."""
    h, w = size_px
    return {
        "kind": MANIFEST_KIND,
        "version": int(version),
        "architecture": ARCHITECTURE,
        "precision": precision,
        "file": file,
        "sha256": sha256_hex(onnx_bytes),
        "size_bytes": len(onnx_bytes),
        "created_s": time.time(),
        "input_name": INPUT_NAME,
        "input_shape": ["n", h, w, 3],
        "input_dtype": "uint8",
        "input_layout": "NHWC",
        "color_order": "RGB",
        "output_names": list(OUTPUT_NAMES),
        "output_shape": ["n", h // OUTPUT_STRIDE, w // OUTPUT_STRIDE],
        "output_stride": OUTPUT_STRIDE,
        "threshold": MASK_THRESHOLD,
        "preprocessing": dict(spec),
        **extra,
    }


# ---------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    version: int
    path: Path
    manifest: dict
    metrics: dict
    metrics_int8: dict | None
    torch_onnx_max_abs_diff: float
    wall_s: float
    steps: int
    epochs_done: float
    history: list[dict] = field(default_factory=list)


def _augment_batch(data: DetectorDataset, idx: np.ndarray, crop: int, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random crops (aligned to the 4 px output grid) under a random dihedral transform
    (a nadir view has no preferred heading)."""
    s = OUTPUT_STRIDE
    h, w = data.images.shape[1:3]
    c = crop // s
    imgs = np.empty((len(idx), crop, crop, 3), np.uint8)
    fr = np.empty((len(idx), c, c), np.float32)
    it = np.empty((len(idx), c, c), np.float32)
    for k, i in enumerate(idx):
        oy = int(rng.integers(0, (h - crop) // s + 1)) * s
        ox = int(rng.integers(0, (w - crop) // s + 1)) * s
        im = data.images[i, oy : oy + crop, ox : ox + crop]
        f = data.frac[i, oy // s : oy // s + c, ox // s : ox // s + c]
        t = data.intensity[i, oy // s : oy // s + c, ox // s : ox // s + c]
        op = int(rng.integers(8))
        if op & 1:
            im, f, t = im[:, ::-1], f[:, ::-1], t[:, ::-1]
        if op & 2:
            im, f, t = im[::-1], f[::-1], t[::-1]
        if op & 4:
            im, f, t = im.transpose(1, 0, 2), f.T, t.T
        imgs[k], fr[k], it[k] = im, f, t
    return imgs, fr, it


def train_detector(
    dataset_dir: str | Path,
    out_dir: str | Path,
    epochs: int = 20,
    *,
    batch_size: int = 16,
    crop_px: int = 192,
    lr: float = 4e-3,
    widths: tuple[int, ...] = DEFAULT_WIDTHS,
    time_budget_s: float | None = None,
    val_fraction: float = 0.15,
    seed: int = 0,
    threads: int | None = None,
    int8: bool = True,
    progress: bool = True,
) -> TrainResult:
    """Train, evaluate on held-out scenarios, export + verify ONNX, quantise, store a version.

    `epochs` counts passes over the training frames (one random crop of each per pass);
    `time_budget_s`, if set, stops earlier and stretches the learning-rate schedule over
    the budget instead. Returns the stored version, its manifest and the held-out metrics.
    """
    t_start = time.perf_counter()
    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    index = read_index(dataset_dir)
    spec = dict(index["preprocessing"])
    train_e, val_e, val_seeds = split_entries(index["images"], val_fraction, seed)
    if not train_e or not val_e:
        raise DatasetError(f"need training and held-out frames, got {len(train_e)} / {len(val_e)}")
    train = load_dataset(dataset_dir, train_e)
    val = load_dataset(dataset_dir, val_e)
    size_px = tuple(int(x) for x in train.images.shape[1:3])
    if list(size_px) != [int(x) for x in spec["input_size_px"]]:
        raise DatasetError(f"images are {size_px}, the contract says {spec['input_size_px']}")
    crop_px = min(int(crop_px), *size_px) // 16 * 16
    log.info("detector dataset: %d train / %d held-out frames (held-out scenarios %s)", len(train_e), len(val_e), val_seeds)

    if threads:
        torch.set_num_threads(int(threads))
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = FireSegNet(widths)
    mean, std, scale = spec["mean_rgb"], spec["std_rgb"], float(spec["pixel_scale"])
    wrapper = ExportWrapper(net, mean, std, scale)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    batch_size = min(int(batch_size), len(train.images))
    steps_per_epoch = max(1, len(train.images) // batch_size)
    total_steps = max(1, int(epochs) * steps_per_epoch)
    bar = None
    if progress:
        from tqdm import tqdm

        # With a time budget the step count is unknown: count steps without a bogus total.
        bar = tqdm(total=None if time_budget_s is not None else total_steps, desc="train detector", unit="step",
                   dynamic_ncols=True)
    step = 0
    history: list[dict] = []
    t_train = time.perf_counter()
    net.train()
    done = False
    ema = None
    while not done:
        order = rng.permutation(len(train.images))
        # Full batches only: every step has the same shape, so oneDNN builds its kernels
        # once (a new input shape costs seconds of primitive creation on CPU).
        for b in range(0, steps_per_epoch * batch_size, batch_size):
            elapsed = time.perf_counter() - t_train
            frac_done = step / total_steps
            if time_budget_s is not None:
                frac_done = max(frac_done, elapsed / time_budget_s)
            if frac_done >= 1.0:
                done = True
                break
            # Linear warm-up over the first 3 %, then cosine decay to 2 % of the peak.
            warm = min(1.0, frac_done / 0.03)
            cur_lr = lr * warm * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac_done)))
            for g in opt.param_groups:
                g["lr"] = cur_lr
            imgs, fr, it = _augment_batch(train, order[b : b + batch_size], crop_px, rng)
            x = torch.from_numpy(imgs)
            # Photometric jitter: exposure and white balance vary between cameras and flights.
            gain = torch.from_numpy(rng.uniform(0.8, 1.2, (len(imgs), 1, 1, 1)).astype(np.float32))
            wb = torch.from_numpy(rng.uniform(0.94, 1.06, (len(imgs), 1, 1, 3)).astype(np.float32))
            x = (x.to(torch.float32) * gain * wb).clamp_(0, 255)
            x = normalise_batch(x, mean, std, scale)
            target = torch.from_numpy(fr)
            tint = torch.from_numpy(it)
            logits = net(x)
            fire_logit, int_logit = logits[:, 0], logits[:, 1]
            bce = F.binary_cross_entropy_with_logits(fire_logit, target)
            p = torch.sigmoid(fire_logit)
            dice = 1.0 - (2.0 * (p * target).sum() + 1.0) / (p.sum() + target.sum() + 1.0)
            w = target
            int_loss = (w * (torch.sigmoid(int_logit) - tint).abs()).sum() / (w.sum() + 1e-3)
            loss = bce + 0.5 * dice + int_loss
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            lv = loss.item()
            ema = lv if ema is None else 0.95 * ema + 0.05 * lv
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{ema:.3f}", lr=f"{cur_lr:.1e}")
        if not done and step >= total_steps:
            done = True
        history.append({"step": step, "epoch": step / steps_per_epoch, "loss_ema": ema,
                        "wall_s": time.perf_counter() - t_train})
    if bar is not None:
        bar.close()
    train_s = time.perf_counter() - t_train
    net.eval()

    metrics = evaluate(torch_predictor(wrapper), val)
    log.info("held-out (torch): P %.3f R %.3f F1 %.3f IoU %.3f intensity MAE %.3f",
             metrics["precision"], metrics["recall"], metrics["f1"], metrics["iou"], metrics["intensity_mae"])
    onnx_bytes = export_detector_onnx(wrapper, size_px)
    check = val.images[: min(8, len(val.images))]
    diff = verify_detector_onnx(onnx_bytes, wrapper, check)
    metrics_ort = evaluate(ort_predictor(ort_session(onnx_bytes)), val)
    int8_bytes: bytes | None = None
    metrics_int8: dict | None = None
    if int8:
        try:
            calib = train.images[rng.choice(len(train.images), size=min(32, len(train.images)), replace=False)]
            int8_bytes = quantize_int8(onnx_bytes, calib)
            metrics_int8 = evaluate(ort_predictor(ort_session(int8_bytes)), val)
        except Exception as e:  # int8 is a benchmark extra: a failure must not lose the fp32 release
            log.warning("int8 quantisation failed: %s", e)
            int8_bytes, metrics_int8 = None, None

    out_dir.mkdir(parents=True, exist_ok=True)
    version = next_version(out_dir)
    vdir = out_dir / version_dir_name(version)
    vdir.mkdir()
    extra = {
        "metrics": metrics_ort,
        "torch_onnx_max_abs_diff": diff,
        "macs_per_frame": count_macs(net, size_px[0]),
        "dataset": {"path": str(dataset_dir), "n_train": len(train_e), "n_val": len(val_e),
                    "val_scenario_seeds": val_seeds},
        "training": {"steps": step, "epochs": step / steps_per_epoch, "wall_s": train_s, "batch_size": batch_size,
                     "crop_px": crop_px, "lr": lr, "widths": list(net.widths), "seed": seed},
    }
    manifest = make_manifest(onnx_bytes, version, ONNX_FILE, "fp32", spec, size_px, extra)
    buf = io.BytesIO()
    torch.save({"widths": list(net.widths), "state_dict": net.state_dict(), "preprocessing": spec}, buf)
    atomic_write(vdir / ONNX_FILE, onnx_bytes)
    atomic_write(vdir / STATE_FILE, buf.getvalue())
    atomic_write(vdir / METRICS_FILE, json.dumps({"torch": metrics, "onnx_fp32": metrics_ort, "onnx_int8": metrics_int8,
                                                  "history": history}, indent=1).encode())
    if int8_bytes is not None:
        man8 = make_manifest(int8_bytes, version, INT8_FILE, "int8", spec, size_px, {**extra, "metrics": metrics_int8})
        atomic_write(vdir / INT8_FILE, int8_bytes)
        atomic_write(vdir / INT8_MANIFEST_FILE, json.dumps(man8, indent=1).encode())
    atomic_write(vdir / MANIFEST_FILE, json.dumps(manifest, indent=1).encode())  # the commit point
    wall = time.perf_counter() - t_start
    log.info("stored detector v%d in %s (%.1f s, %d steps)", version, vdir, wall, step)
    return TrainResult(version, vdir, manifest, metrics_ort, metrics_int8, diff, wall, step, step / steps_per_epoch, history)


def load_trained(version_dir: str | Path) -> tuple[ExportWrapper, dict]:
    """(wrapper, manifest) of a stored version, for further training or analysis."""
    vdir = Path(version_dir)
    manifest = json.loads((vdir / MANIFEST_FILE).read_text())
    state = torch.load(vdir / STATE_FILE, map_location="cpu", weights_only=True)
    net = FireSegNet(tuple(state["widths"]))
    net.load_state_dict(state["state_dict"])
    spec = manifest["preprocessing"]
    wrapper = ExportWrapper(net, spec["mean_rgb"], spec["std_rgb"], float(spec["pixel_scale"]))
    wrapper.eval()
    return wrapper, manifest


# ---------------------------------------------------------------------------------------
# CLI: firefleet ground train-detector
# ---------------------------------------------------------------------------------------


def generate_dataset(dataset_dir: Path, n: int, seed: int = 0) -> None:
    """Run the simulator's dataset writer in a subprocess (the station never imports sim)."""
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(repo)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    cmd = [sys.executable, "-m", "sim.camera", "--out", str(dataset_dir), "--n", str(int(n)), "--seed", str(int(seed))]
    log.info("generating %d images: %s", n, " ".join(cmd))
    subprocess.run(cmd, check=True, env=env)


def build_parser(prog: str = "firefleet ground train-detector") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=(
        "Train the onboard fire detector CNN on a synthetic camera dataset, export ONNX (verified against "
        "torch), quantise an int8 copy and store a new version under --out."))
    p.add_argument("--dataset", type=Path, required=True, help="dataset directory (index.json from `python -m sim.camera`)")
    p.add_argument("--out", type=Path, required=True, help="detector release directory (versions v00001, ...)")
    p.add_argument("--epochs", type=int, default=20, help="passes over the training frames (default 20)")
    p.add_argument("--generate", type=int, metavar="N", help="first render N images into --dataset with the simulator")
    p.add_argument("--time-budget-s", type=float, help="stop training after this many seconds")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--crop", type=int, default=192, help="training crop side in pixels (multiple of 16)")
    p.add_argument("--lr", type=float, default=4e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, help="torch threads (default: all cores)")
    p.add_argument("--no-int8", action="store_true", help="skip the int8 quantised copy")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--log-level", default="INFO")
    return p


def cli_main(argv: list[str] | None = None, prog: str = "firefleet ground train-detector") -> int:
    a = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if a.generate:
        generate_dataset(a.dataset, a.generate, a.seed)
    try:
        res = train_detector(a.dataset, a.out, a.epochs, batch_size=a.batch_size, crop_px=a.crop, lr=a.lr,
                             time_budget_s=a.time_budget_s, seed=a.seed, threads=a.threads, int8=not a.no_int8,
                             progress=not a.no_progress)
    except (DatasetError, DetectorExportMismatch) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    m = res.metrics
    print(json.dumps({"version": res.version, "path": str(res.path), "precision": m["precision"], "recall": m["recall"],
                      "f1": m["f1"], "iou": m["iou"], "intensity_mae": m["intensity_mae"],
                      "int8_f1": res.metrics_int8["f1"] if res.metrics_int8 else None,
                      "torch_onnx_max_abs_diff": res.torch_onnx_max_abs_diff, "steps": res.steps,
                      "wall_s": round(res.wall_s, 1)}, indent=1))
    return 0


__all__ = [
    "DatasetError", "DetectorDataset", "DetectorExportMismatch", "TrainResult", "cli_main", "evaluate",
    "export_detector_onnx", "load_dataset", "load_trained", "mask_metrics", "quantize_int8", "read_index",
    "split_entries", "train_detector", "verify_detector_onnx",
]
