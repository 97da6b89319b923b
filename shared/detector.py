"""The detector release format on disk <-> the wire `DetectorManifest`.

`firefleet ground train-detector` writes one directory per version
(`v00001/detector.onnx` + `manifest.json`, the manifest last: the version exists once it
does). The station reads those releases and ships them as `DetectorBlob`s; an agent with a
cache writes what it received back in the same layout, so `load_detector` reads the
trainer's output and the agent's cache alike. Both conversions live here, next to each
other, so the two sides cannot drift apart.

Only the fields the agent verifies travel; the trainer's extras (metrics, dataset,
training) stay in the release directory.
"""

from __future__ import annotations

from collections.abc import Mapping

import msgspec

from shared.messages import DetectorManifest
from shared.version_dirs import VERSION_DIR, version_dir_name  # noqa: F401  (this module's names since schema 1.2)

MANIFEST_KIND = "detector"
MANIFEST_FILE = "manifest.json"
ONNX_FILE = "detector.onnx"


class ManifestMalformed(ValueError):
    """A release manifest lacks a field the wire manifest needs, or has one of the wrong type."""


def manifest_from_release(d: Mapping) -> DetectorManifest:
    """The wire manifest of a trainer-written manifest dict; ManifestMalformed if it cannot be."""
    try:
        spec = d.get("preprocessing") or {}
        shape = list(d["input_shape"])
        raw = {
            "version": d["version"],
            "sha256": d["sha256"],
            "size_bytes": d["size_bytes"],
            "input_name": d["input_name"],
            "output_names": list(d["output_names"]),
            "input_size_px": [shape[1], shape[2]],
            "input_layout": d.get("input_layout", ""),
            "input_dtype": d.get("input_dtype", ""),
            "color_order": d.get("color_order", ""),
            "output_stride": d["output_stride"],
            "threshold": float(d.get("threshold", 0.5)),
            "pixel_scale": float(spec["pixel_scale"]),
            "mean_rgb": [float(x) for x in spec["mean_rgb"]],
            "std_rgb": [float(x) for x in spec["std_rgb"]],
            "created_s": float(d.get("created_s", 0.0)),
            "kind": d.get("kind", ""),
            "precision": d.get("precision", "fp32"),
            "architecture": d.get("architecture", ""),
            "signature": d.get("signature", ""),
        }
        return msgspec.convert(raw, DetectorManifest)
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, msgspec.ValidationError) as e:
        raise ManifestMalformed(f"detector manifest malformed: {e!r}") from None


def release_from_manifest(m: DetectorManifest, file: str = ONNX_FILE) -> dict:
    """A manifest dict in the trainer's layout (what `DetectorInfo.from_mapping` reads)."""
    h, w = m.input_size_px
    return {
        "kind": m.kind,
        "version": m.version,
        "architecture": m.architecture,
        "precision": m.precision,
        "file": file,
        "sha256": m.sha256,
        "size_bytes": m.size_bytes,
        "created_s": m.created_s,
        "input_name": m.input_name,
        "input_shape": ["n", h, w, 3],
        "input_dtype": m.input_dtype,
        "input_layout": m.input_layout,
        "color_order": m.color_order,
        "output_names": list(m.output_names),
        "output_stride": m.output_stride,
        "threshold": m.threshold,
        "preprocessing": {
            "input_size_px": [h, w],
            "layout": m.input_layout,
            "dtype": m.input_dtype,
            "color_order": m.color_order,
            "pixel_scale": m.pixel_scale,
            "mean_rgb": list(m.mean_rgb),
            "std_rgb": list(m.std_rgb),
            "output_stride": m.output_stride,
        },
        "signature": m.signature,
    }
