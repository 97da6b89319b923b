"""The hotspot forecaster network: a small convolutional encoder per frame, a transformer over
the time history at every location, a decoder back to the map's cells.

Tokens: the encoder cuts each frame into 4 x 4-cell patches (120 m on the 30 m map) and
describes each by a D-vector; the transformer attends over the T frames of one patch (T
tokens, a learned time embedding each), so the graph is the same for any map size and costs
O(H W T^2 D) -- a 1024 x 1024 map is as valid as a 96 x 96 crop. Spatial context comes from
the encoder and two 3 x 3 convolutions (one dilated) on the patch grid after the attention:
an output cell sees 21 cells (630 m) each way, which `phase1.forecast`'s window margin exceeds. The decoder upsamples the current frame's
output and joins it with the current frame's full-resolution features, so the forecast can
keep the cell-exact shape of what burns now. (A persistence prior -- the current map's
logits added to the output, the net learning a correction -- was tried and dropped: a steep
prior saturated the loss on cold cells and the net learnt to call every cell near the fire a
hotspot; a gentle one learnt the onset worse than the plain net in the same steps.) Attention is written with plain matmuls so the
ONNX export (TorchScript exporter, opset 17) is exact and needs no fused kernels.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from shared.forecast import CHANNELS

DEFAULT_DIM = 32
STEM = 16
"""Channels of the full-resolution features (every frame pays for them)."""


class TemporalAttention(nn.Module):
    """One pre-norm transformer block over the T tokens of each location: [B, T, D] -> [B, T, D]."""

    def __init__(self, dim: int, heads: int = 4, ff: int = 2) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError("dim must be a multiple of heads")
        self.heads, self.dh = heads, dim // heads
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.ff = nn.Sequential(nn.Linear(dim, ff * dim), nn.GELU(), nn.Linear(ff * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        q, k, v = self.qkv(self.norm1(x)).reshape(b, t, 3, self.heads, self.dh).permute(2, 0, 3, 1, 4)
        att = torch.softmax(q @ k.transpose(-1, -2) * (1.0 / math.sqrt(self.dh)), dim=-1)
        y = (att @ v).transpose(1, 2).reshape(b, t, d)
        x = x + self.proj(y)
        return x + self.ff(self.norm2(x))


class ForecastNet(nn.Module):
    """[n, T, C, H, W] -> logits [n, 2, H, W] (hotspot, intensity); H, W multiples of 4."""

    def __init__(self, history: int, dim: int = DEFAULT_DIM, layers: int = 1, hotspot_threshold: float = 0.6) -> None:
        super().__init__()
        self.hotspot_threshold = float(hotspot_threshold)
        c = len(CHANNELS)
        self.history, self.dim, self.layers = int(history), int(dim), int(layers)
        self.stem = nn.Sequential(nn.Conv2d(c, STEM, 3, padding=1), nn.ReLU())
        self.down = nn.Sequential(nn.Conv2d(STEM, 32, 3, stride=2, padding=1), nn.ReLU(),
                                  nn.Conv2d(32, dim, 3, stride=2, padding=1), nn.ReLU())
        self.time_embed = nn.Parameter(torch.zeros(1, self.history, dim))
        self.blocks = nn.ModuleList([TemporalAttention(dim) for _ in range(layers)])
        self.spatial = nn.Sequential(nn.Conv2d(dim, dim, 3, padding=1), nn.ReLU(),
                                     nn.Conv2d(dim, dim, 3, padding=2, dilation=2), nn.ReLU())
        self.head = nn.Sequential(nn.Conv2d(dim + STEM + c, 24, 3, padding=1), nn.ReLU(), nn.Conv2d(24, 2, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, t, c, h, w = x.shape
        flat = x.reshape(n * t, c, h, w)
        full = self.stem(flat)  # [n t, STEM, H, W]
        z = self.down(full)  # [n t, D, H/4, W/4]
        d, h4, w4 = z.shape[1], z.shape[2], z.shape[3]
        tok = z.reshape(n, t, d, h4 * w4).permute(0, 3, 1, 2).reshape(n * h4 * w4, t, d) + self.time_embed
        for blk in self.blocks:
            tok = blk(tok)
        now = tok[:, -1].reshape(n, h4 * w4, d).permute(0, 2, 1).reshape(n, d, h4, w4)
        now = self.spatial(now)
        up = F.interpolate(now, scale_factor=4.0, mode="bilinear", align_corners=False)
        cur_full = full.reshape(n, t, STEM, h, w)[:, -1]
        return self.head(torch.cat([up, cur_full, x[:, -1]], dim=1))


class ExportWrapper(nn.Module):
    """The deployed graph: probabilities, not logits."""

    def __init__(self, net: ForecastNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = torch.sigmoid(self.net(x))
        return out[:, 0], out[:, 1]


__all__ = ["DEFAULT_DIM", "ExportWrapper", "ForecastNet", "TemporalAttention"]
