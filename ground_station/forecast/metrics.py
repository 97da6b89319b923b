"""Hotspot-forecast metrics (numpy only), pooled over cells of every evaluated window.

A hotspot cell is one whose intensity is at or above the decompose hotspot threshold (0.6)
at the horizon. Three cell sets are scored, each by precision/recall/F1 (and IoU for the first):

* `all`: the hotspot cells at the horizon. Persistence (the future equals now) does well here
  when hotspots last longer than the horizon, so this alone is not informative;
* `new`: cells that are hotspots at the horizon but not now (a prediction counts where it says
  "hotspot" on a cell that is not one now). Persistence and the threshold ablation predict no
  new cell, so they score 0: the question is how much of the onset a model catches;
* `changed`: cells whose hotspot state differs between now and the horizon (flaring or dying
  down), predicted as changed where the prediction differs from now.

`new_regions_hit`: of the hotspot regions (8-connected, >= `min_cells`) at the horizon that
touch no hotspot cell now, the share the prediction overlaps -- what item 3 needs (a hotspot
that will flare gets an activity before it does).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

_EIGHT = np.ones((3, 3), dtype=bool)


def threshold_hotspots(intensity: np.ndarray, threshold: float, min_cells: int) -> np.ndarray:
    """Today's decomposition (the threshold ablation): cells of 8-connected blobs at or above
    the threshold with at least `min_cells` cells."""
    hot = intensity >= np.float32(threshold)
    lab, n = ndimage.label(hot, structure=_EIGHT)
    if n == 0:
        return hot
    size = np.bincount(lab.ravel(), minlength=n + 1)
    keep = size >= min_cells
    keep[0] = False
    return keep[lab]


class Counter:
    """Accumulates true/false positives and negatives per cell set over many windows."""

    def __init__(self) -> None:
        self.c = {k: np.zeros(3, np.int64) for k in ("all", "new", "changed")}
        self.regions = np.zeros(2, np.int64)  # hit, total
        self.abs_err = 0.0
        self.err_cells = 0

    @staticmethod
    def _tfp(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
        return np.array([np.count_nonzero(pred & true), np.count_nonzero(pred & ~true), np.count_nonzero(~pred & true)])

    def add(self, pred: np.ndarray, now_hot: np.ndarray, future_hot: np.ndarray, min_cells: int = 3,
            pred_intensity: np.ndarray | None = None, future_intensity: np.ndarray | None = None,
            burning: np.ndarray | None = None) -> None:
        self.c["all"] += self._tfp(pred, future_hot)
        self.c["new"] += self._tfp(pred & ~now_hot, future_hot & ~now_hot)
        self.c["changed"] += self._tfp(pred != now_hot, future_hot != now_hot)
        lab, n = ndimage.label(future_hot, structure=_EIGHT)
        if n:
            size = np.bincount(lab.ravel(), minlength=n + 1)
            old = np.zeros(n + 1, bool)
            old[np.unique(lab[now_hot])] = True
            hit = np.zeros(n + 1, bool)
            hit[np.unique(lab[pred])] = True
            new = (size >= min_cells) & ~old
            new[0] = False
            self.regions += [int((new & hit).sum()), int(new.sum())]
        if pred_intensity is not None and future_intensity is not None and burning is not None:
            self.abs_err += float(np.abs(pred_intensity[burning] - future_intensity[burning]).sum())
            self.err_cells += int(burning.sum())

    def result(self) -> dict:
        out: dict = {}
        for k, (tp, fp, fn) in self.c.items():
            p = tp / (tp + fp) if tp + fp else 0.0
            r = tp / (tp + fn) if tp + fn else 0.0
            out[f"{k}_precision"], out[f"{k}_recall"] = float(p), float(r)
            out[f"{k}_f1"] = float(2 * p * r / (p + r)) if p + r else 0.0
            if k == "all":
                out["all_iou"] = float(tp / (tp + fp + fn)) if tp + fp + fn else 0.0
            out[f"{k}_cells"] = int(tp + fn)
        hit, total = self.regions
        out["new_regions"] = int(total)
        out["new_regions_hit"] = float(hit / total) if total else 0.0
        if self.err_cells:
            out["intensity_mae"] = self.abs_err / self.err_cells
        return out


__all__ = ["Counter", "threshold_hotspots"]
