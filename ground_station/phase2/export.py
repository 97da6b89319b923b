"""ONNX export of an actor, the check that ONNX Runtime computes what torch computes, and the
hash that names a policy blob in its manifest.

The graph has one input "obs" float32[n, obs_dim] and one output "logits"
float32[n, n_actions] with a dynamic batch dimension: a drone runs a batch of one, a swarm
host one call for thousands of agents.
"""

from __future__ import annotations

import hashlib
import io
import warnings
from dataclasses import dataclass

import numpy as np
import onnxruntime as ort
import torch

from ground_station.phase2.nets import Actor
from shared.errors import FirefleetError

INPUT_NAME = "obs"
OUTPUT_NAME = "logits"
OPSET = 17
"""Opset 17 is read by every onnxruntime release the edge agent may pin (>= 1.14)."""


class ExportMismatch(FirefleetError):
    """The exported graph does not compute what the torch actor computes."""

    default_message = "ONNX export differs from the torch actor"


def export_actor_onnx(actor: Actor, obs_dim: int) -> bytes:
    """Serialised ONNX model of `actor.forward` (input "obs", output "logits")."""
    was_training = actor.training
    actor.eval()
    buf = io.BytesIO()
    dummy = torch.zeros(1, obs_dim, dtype=torch.float32)
    try:
        with warnings.catch_warnings():
            # The TorchScript exporter is deprecated in favour of the dynamo one, which needs
            # onnxscript (not a dependency). The legacy path is exact for an MLP.
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(
                actor,
                (dummy,),
                buf,
                input_names=[INPUT_NAME],
                output_names=[OUTPUT_NAME],
                dynamic_axes={INPUT_NAME: {0: "n"}, OUTPUT_NAME: {0: "n"}},
                opset_version=OPSET,
                do_constant_folding=True,
                dynamo=False,
            )
    finally:
        actor.train(was_training)
    return buf.getvalue()


def verify_onnx(onnx_bytes: bytes, actor: Actor, obs_dim: int, n: int = 256, atol: float = 1e-5) -> float:
    """Run ONNX Runtime and torch on `n` random observations; raise ExportMismatch if they differ.

    Returns the largest absolute difference. `atol` holds for logits of magnitude up to 1
    and scales with the largest logit beyond that, since float32 error is relative.
    """
    try:
        sess = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own (non-exported) exception types
        raise ExportMismatch(f"onnxruntime cannot load the export: {e}") from None
    inputs = [i.name for i in sess.get_inputs()]
    outputs = [o.name for o in sess.get_outputs()]
    if inputs != [INPUT_NAME] or outputs != [OUTPUT_NAME]:
        raise ExportMismatch(f"io names {inputs} -> {outputs}, expected [{INPUT_NAME!r}] -> [{OUTPUT_NAME!r}]")
    # Fixed seed: the check is reproducible. The range covers every observation field
    # (unit vectors, fractions, distances up to 3, one-hots, intensities) and a bit beyond.
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1.5, 3.0, size=(n, obs_dim)).astype(np.float32)
    got = sess.run([OUTPUT_NAME], {INPUT_NAME: obs})[0]
    was_training = actor.training
    actor.eval()
    try:
        with torch.no_grad():
            want = actor(torch.from_numpy(obs)).numpy()
    finally:
        actor.train(was_training)
    if got.shape != want.shape:
        raise ExportMismatch(f"onnx output shape {got.shape}, torch {want.shape}")
    diff = float(np.max(np.abs(got - want))) if got.size else 0.0
    tol = atol * max(1.0, float(np.max(np.abs(want))) if want.size else 1.0)
    if not diff <= tol:  # also catches NaN
        raise ExportMismatch(f"max |onnx - torch| = {diff:.3g} > {tol:.3g} on {n} observations")
    return diff


@dataclass(frozen=True)
class VerifiedExport:
    """An actor with its ONNX bytes, checked by `verify_onnx` to compute what it computes."""

    actor: Actor
    onnx: bytes


def export_verified(actor: Actor) -> VerifiedExport:
    """Export `actor` and check the export (ExportMismatch if ONNX Runtime disagrees)."""
    onnx_bytes = export_actor_onnx(actor, actor.obs_dim)
    verify_onnx(onnx_bytes, actor, actor.obs_dim)
    return VerifiedExport(actor, onnx_bytes)


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()
