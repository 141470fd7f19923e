"""Fixed, differentiable polar -> Cartesian resampling of feature maps (paper Sec. 5.1).

For data-fft / data-music the backbone runs on the range x azimuth image; this layer then
bilinearly samples its feature map at every BEV cell centre, so the neck and head see
Cartesian features on the head grid. The sample positions come from radar.grid.polar_lookup,
the same mapping radar/ feeds to cv2.remap, so a stride-1 layer reproduces cv2.remap
(INTER_LINEAR, BORDER_CONSTANT 0) of the image exactly up to cv2's 1/32-pixel fixed-point
weights. torch.nn.functional.grid_sample provides the gradient with respect to the features.

Strided features: a feature map at stride s has feature (i, j) centred on polar pixel
(s*i + offset, s*j + offset). The network's stem (conv7x7 stride 2 padding 3, then
maxpool 3x3 stride 2 padding 1) centres feature i on input pixel s*i, hence offset 0 by default.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from radar.grid import BEVGrid, PolarGrid, polar_lookup

__all__ = ["PolarToBEV", "sampling_grid"]


def feature_shape(polar: PolarGrid, stride: int) -> tuple[int, int]:
    """Shape of a stride-`stride` feature map of a polar image (ceil division, as our convs)."""
    return (math.ceil(polar.n_range / stride), math.ceil(polar.n_azimuth / stride))


def sampling_grid(polar: PolarGrid, bev: BEVGrid, stride: int = 1, offset: float = 0.0) -> np.ndarray:
    """(H_bev, W_bev, 2) float32 grid_sample coordinates (x = azimuth, y = range) in [-1, 1].

    align_corners=False convention: normalised u maps to pixel ((u + 1) * size - 1) / 2.
    """
    row, col = polar_lookup(bev, polar)
    h, w = feature_shape(polar, stride)
    row_f = (row.astype(np.float64) - offset) / stride
    col_f = (col.astype(np.float64) - offset) / stride
    gx = (2.0 * col_f + 1.0) / w - 1.0
    gy = (2.0 * row_f + 1.0) / h - 1.0
    return np.stack([gx, gy], axis=-1).astype(np.float32)


class PolarToBEV(nn.Module):
    """Resample (B, C, H_p/s, W_p/s) polar features to (B, C, H_bev, W_bev) on `bev`.

    `bev` is the output grid: for the detector, the head grid (BEV resolution * stride).
    The sampling grid is a non-persistent buffer: it is rebuilt from the grids, never stored
    in checkpoints, and moves with .to(device).
    """

    grid: torch.Tensor   # the sampling grid, a non-persistent buffer

    def __init__(self, polar: PolarGrid, bev: BEVGrid, stride: int = 1, offset: float = 0.0) -> None:
        super().__init__()
        self.polar, self.bev, self.stride, self.offset = polar, bev, int(stride), float(offset)
        self.in_shape = feature_shape(polar, self.stride)
        self.register_buffer("grid", torch.from_numpy(sampling_grid(polar, bev, stride, offset))[None],
                             persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if tuple(x.shape[-2:]) != self.in_shape:
            raise ValueError(f"polar features must be {self.in_shape[0]} x {self.in_shape[1]} "
                             f"(polar grid {self.polar.shape} at stride {self.stride}), got {tuple(x.shape[-2:])}")
        g = self.grid.to(dtype=x.dtype).expand(x.shape[0], -1, -1, -1)
        return F.grid_sample(x, g, mode="bilinear", padding_mode="zeros", align_corners=False)

    def extra_repr(self) -> str:
        return f"polar={self.polar.shape}, stride={self.stride}, bev={self.bev.shape}"
