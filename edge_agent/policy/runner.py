"""Runs one ONNX policy for a batch of observations (one call for all agents sharing it)."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort

from shared.errors import PolicyRejected
from shared.messages import PolicyManifest


def _session_options(threads: int) -> ort.SessionOptions:
    so = ort.SessionOptions()
    # One thread: on a Pi the detector and the link need the other cores; in the swarm the
    # batch is already large enough that threading buys little for a 2x128 MLP.
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    return so


class PolicyRunner:
    def __init__(self, onnx_bytes: bytes, manifest: PolicyManifest, threads: int = 1) -> None:
        try:
            self.session = ort.InferenceSession(onnx_bytes, _session_options(threads), providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for corrupt models
            raise PolicyRejected(f"onnxruntime cannot load policy v{manifest.version}: {e}", "onnx_load") from None
        inputs = [i.name for i in self.session.get_inputs()]
        outputs = [o.name for o in self.session.get_outputs()]
        if manifest.input_name not in inputs or manifest.output_name not in outputs:
            raise PolicyRejected(
                f"policy io names {inputs}->{outputs} do not match manifest {manifest.input_name}->{manifest.output_name}"
            )
        self.manifest = manifest

    def logits(self, obs: np.ndarray) -> np.ndarray:
        out = self.session.run([self.manifest.output_name], {self.manifest.input_name: obs.astype(np.float32, copy=False)})
        return out[0]

    def sample(self, obs: np.ndarray, rng: np.random.Generator, greedy: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Actions int64[N] and their log-probabilities float32[N] under the policy."""
        logits = self.logits(obs).astype(np.float64)
        logits -= logits.max(axis=1, keepdims=True)
        logp_all = logits - np.log(np.exp(logits).sum(axis=1, keepdims=True))
        if greedy:
            actions = np.argmax(logp_all, axis=1)
        else:  # Gumbel-max: one vectorised draw for the whole batch
            actions = np.argmax(logp_all + rng.gumbel(size=logp_all.shape), axis=1)
        return actions.astype(np.int64), logp_all[np.arange(len(actions)), actions].astype(np.float32)
