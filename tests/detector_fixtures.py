"""Tiny fire detectors for tests: a hand-built ONNX graph with the real detector's io
contract (no training: milliseconds), written as a release directory in the trainer's
layout, and rendered camera frames to feed it."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import cv2
import numpy as np

from edge_agent.perception import preprocess as pp
from shared.detector import MANIFEST_FILE, ONNX_FILE, version_dir_name


def oracle_detector(bias: float = -5.0) -> bytes:
    """fire_prob = sigmoid(20 * avgpool4((R - G) / 255) + bias), intensity = avgpool4(R / 255).

    Flames (red to yellow) beat vegetation's green; `bias` makes versions differ in bytes."""
    import onnx
    from onnx import TensorProto, helper

    nodes = [
        helper.make_node("Cast", ["image"], ["f"], to=TensorProto.FLOAT),
        helper.make_node("Transpose", ["f"], ["x"], perm=[0, 3, 1, 2]),
        helper.make_node("Conv", ["x", "w_rg"], ["rg"]),
        helper.make_node("Conv", ["x", "w_r"], ["r"]),
        helper.make_node("AveragePool", ["rg"], ["rg4"], kernel_shape=[4, 4], strides=[4, 4]),
        helper.make_node("AveragePool", ["r"], ["r4"], kernel_shape=[4, 4], strides=[4, 4]),
        helper.make_node("Mul", ["rg4", "k"], ["s"]),
        helper.make_node("Add", ["s", "b"], ["t"]),
        helper.make_node("Sigmoid", ["t"], ["p4"]),
        helper.make_node("Squeeze", ["p4", "ax"], ["fire_prob"]),
        helper.make_node("Squeeze", ["r4", "ax"], ["intensity"]),
    ]
    inits = [
        helper.make_tensor("w_rg", TensorProto.FLOAT, [1, 3, 1, 1], [1 / 255, -1 / 255, 0.0]),
        helper.make_tensor("w_r", TensorProto.FLOAT, [1, 3, 1, 1], [1 / 255, 0.0, 0.0]),
        helper.make_tensor("k", TensorProto.FLOAT, [], [20.0]),
        helper.make_tensor("b", TensorProto.FLOAT, [], [float(bias)]),
        helper.make_tensor("ax", TensorProto.INT64, [1], [1]),
    ]
    graph = helper.make_graph(
        nodes, "oracle",
        [helper.make_tensor_value_info("image", TensorProto.UINT8, ["n", 384, 384, 3])],
        [helper.make_tensor_value_info("fire_prob", TensorProto.FLOAT, ["n", 96, 96]),
         helper.make_tensor_value_info("intensity", TensorProto.FLOAT, ["n", 96, 96])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def release_manifest(blob: bytes, version: int, **overrides) -> dict:
    """A manifest exactly as `ground_station.detector.train.make_manifest` writes it."""
    man = {
        "kind": "detector", "version": int(version), "architecture": "oracle", "precision": "fp32", "file": ONNX_FILE,
        "sha256": hashlib.sha256(blob).hexdigest(), "size_bytes": len(blob), "created_s": 1_700_000_000.0 + version,
        "input_name": "image", "input_shape": ["n", 384, 384, 3], "input_dtype": "uint8", "input_layout": "NHWC",
        "color_order": "RGB", "output_names": ["fire_prob", "intensity"], "output_shape": ["n", 96, 96],
        "output_stride": 4, "threshold": 0.5, "preprocessing": pp.preprocessing_spec(),
        "metrics": {"f1": 1.0},
    }
    man.update(overrides)
    return man


def _atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def signed_release_manifest(blob: bytes, version: int, signer, **overrides) -> dict:
    """`release_manifest` with the station's signature over its wire manifest (a cache the
    agent wrote after verifying a station's release)."""
    from shared.detector import manifest_from_release

    man = release_manifest(blob, version, **overrides)
    man["signature"] = signer.signature(manifest_from_release(man))
    return man


def write_release(root: Path, version: int, blob: bytes, *, manifest: dict | None = None,
                  graph: bytes | None = None, with_manifest: bool = True) -> Path:
    """root/vNNNNN/{detector.onnx, manifest.json}, the manifest last (the trainer's commit
    point). `graph` replaces the bytes written (a tampered release); `manifest` the manifest."""
    vdir = Path(root) / version_dir_name(version)
    vdir.mkdir(parents=True, exist_ok=True)
    _atomic(vdir / ONNX_FILE, blob if graph is None else graph)
    if with_manifest:
        _atomic(vdir / MANIFEST_FILE, json.dumps(manifest or release_manifest(blob, version), indent=1).encode())
    return vdir


def rendered_frames(folder: Path, n: int = 3, alt_m: float = 120.0, seed: int = 9) -> tuple[Path, tuple[float, float]]:
    """n frames of a burning scenario from above its fire centre (PNG, RGB written as BGR);
    returns (folder, (east, north) of the camera)."""
    from sim.camera import SimulatedCamera
    from sim.scenario import ScenarioConfig, build_scenario

    sc = build_scenario(ScenarioConfig(seed=seed, fire_units=0.3))
    c = sc.fire_centre_en_m
    cam = SimulatedCamera(sc.fire, seed=0)
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        rgb, _ = cam.render(float(c[0]), float(c[1]), alt_m, 0.0)
        cv2.imwrite(str(folder / f"{i:03d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return folder, (float(c[0]), float(c[1]))


def red_square_frames(folder: Path, n: int = 2) -> Path:
    """Synthetic frames: green ground with a red square in the middle (cheap, no simulator)."""
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        img = np.zeros((384, 384, 3), np.uint8)
        img[:] = (50, 120, 40)
        img[160:224, 160:224] = (230, 40, 10)
        cv2.imwrite(str(folder / f"{i:03d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return folder
