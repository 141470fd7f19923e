"""The detection network of the paper's Fig. 5, with configurable width, for any input channels.

    input (C_in x H x W; BEV grid, or range x azimuth for data-fft / data-music)
      -> input BatchNorm (makes dB radar images and LiDAR height/density/intensity alike)
    encoder, adapted from ResNet-18, five stages:
      stem   conv7x7 stride 2 (+ maxpool 3x3 stride 2 when output_stride = 4)   -> base
      stage1 2 bottleneck blocks                                               -> 1 base
      stage2 2 bottleneck blocks, the first downsampling by a stride-2 conv3x3 -> 2 base
      stage3 idem                                                              -> 4 base
      stage4 idem                                                              -> 8 base
    decoder, four stages from the deepest up: bilinear upsampling to the next encoder
      stage's size + a conv1x1 lateral from that encoder stage, then two conv3x3
      (stage 4's lateral feeds the first decoder stage directly); ends at stage1's resolution,
      which is the output stride.
    polar formats: PolarToBEV resamples the decoder output onto the head grid.
    neck: two conv3x3.   head: conv1x1 -> per anchor 1 objectness logit, 6 offsets
      (x_o, y_o, w_o, h_o, cos_o, sin_o), 6 log-sigmas (s = log sigma, soft-clamped).

Output stride 4 by default: at 0.25 m/px a head cell is 1 m, a car (4.6 x 1.9 m, 18 x 8 px)
spans 4.6 x 1.9 cells, and two cars cannot put their centres in one cell (their centres are
at least a car width, 1.9 m, apart, more than a cell's 1.41 m diagonal). Stride 8 (2 m cells)
would let side-by-side parked cars collide; stride 2 quadruples head cost and negatives for no
gain in separability. The paper preset (0.125 m/px) keeps stride 4, i.e. 0.5 m cells.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from detector.config import DetectorConfig
from detector.polar_layer import PolarToBEV

__all__ = ["HeadOutput", "DetectorNet", "build_network", "NUM_REG", "soft_clamp"]

NUM_REG = 6  # x_o, y_o, w_o, h_o, cos_o, sin_o
PRIOR_PROB = 0.01  # RetinaNet's objectness prior at initialisation


class HeadOutput(NamedTuple):
    """Network output: obj (B, A, H, W) logits; reg and log_sigma (B, A, 6, H, W)."""

    obj: torch.Tensor
    reg: torch.Tensor
    log_sigma: torch.Tensor


def soft_clamp(s: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """Smoothly keep s in (lo, hi): identity well inside, softplus-bent near the bounds.

    Unlike torch.clamp it never zeroes the gradient, so a log-sigma pushed against a bound
    can come back.
    """
    s = lo + F.softplus(s - lo)
    return hi - F.softplus(hi - s)


def _norm(kind: str, c: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(c)
    groups = next(g for g in (8, 4, 2, 1) if c % g == 0)
    return nn.GroupNorm(groups, c)


class ConvNormReLU(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1, norm: str = "batch") -> None:
        super().__init__(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), _norm(norm, cout), nn.ReLU(inplace=True))


class Bottleneck(nn.Module):
    """ResNet bottleneck: 1x1 reduce, 3x3 (carries the stride), 1x1 expand, plus shortcut."""

    def __init__(self, cin: int, cout: int, stride: int, expansion: int, norm: str) -> None:
        super().__init__()
        mid = max(1, cout // expansion)
        self.body = nn.Sequential(
            ConvNormReLU(cin, mid, 1, 1, norm),
            ConvNormReLU(mid, mid, 3, stride, norm),
            nn.Conv2d(mid, cout, 1, bias=False), _norm(norm, cout))
        # Zero-init the last norm's scale: each block starts as the identity (Goyal et al. 2017).
        nn.init.zeros_(self.body[-1].weight)  # type: ignore[arg-type]  # the norm layer's scale, a Parameter
        self.short = (nn.Identity() if cin == cout and stride == 1 else
                      nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _norm(norm, cout)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.short(x), inplace=True)


class Encoder(nn.Module):
    def __init__(self, cfg: DetectorConfig) -> None:
        super().__init__()
        b, e, n = cfg.base_channels, cfg.bottleneck_expansion, cfg.norm
        self.widths = (b, 2 * b, 4 * b, 8 * b)
        stem: list[nn.Module] = [ConvNormReLU(cfg.in_channels, b, 7, min(cfg.output_stride, 2), n)]
        if cfg.output_stride == 4:
            stem.append(nn.MaxPool2d(3, 2, 1))
        self.stem = nn.Sequential(*stem)
        stages, cin = [], b
        for i, w in enumerate(self.widths):
            stages.append(nn.Sequential(Bottleneck(cin, w, 1 if i == 0 else 2, e, n), Bottleneck(w, w, 1, e, n)))
            cin = w
        self.stages = nn.ModuleList(stages)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x)
        feats = []
        for st in self.stages:
            x = st(x)
            feats.append(x)
        return feats


class Decoder(nn.Module):
    def __init__(self, widths: tuple[int, ...], norm: str) -> None:
        super().__init__()
        c1, c2, c3, c4 = widths
        # laterals: encoder stage k -> channels of the decoder signal arriving at level k
        self.lat = nn.ModuleList([nn.Conv2d(c1, c2, 1), nn.Conv2d(c2, c3, 1), nn.Conv2d(c3, c4, 1),
                                  nn.Conv2d(c4, c4, 1)])
        self.convs = nn.ModuleList([
            nn.Sequential(ConvNormReLU(c2, c1, 3, 1, norm), ConvNormReLU(c1, c1, 3, 1, norm)),
            nn.Sequential(ConvNormReLU(c3, c2, 3, 1, norm), ConvNormReLU(c2, c2, 3, 1, norm)),
            nn.Sequential(ConvNormReLU(c4, c3, 3, 1, norm), ConvNormReLU(c3, c3, 3, 1, norm)),
            nn.Sequential(ConvNormReLU(c4, c4, 3, 1, norm), ConvNormReLU(c4, c4, 3, 1, norm))])

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        x = self.convs[3](self.lat[3](feats[3]))
        for k in (2, 1, 0):
            skip = feats[k]
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = self.convs[k](x + self.lat[k](skip))
        return x


class DetectorNet(nn.Module):
    """Backbone (encoder-decoder) -> [polar-to-BEV] -> neck -> per-anchor head."""

    def __init__(self, cfg: DetectorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.num_anchors = cfg.num_anchors
        self.input_norm = nn.BatchNorm2d(cfg.in_channels)
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(self.encoder.widths, cfg.norm)
        head_grid = cfg.head_grid()
        self.head_shape = head_grid.shape
        self.polar = PolarToBEV(cfg.polar_grid(), head_grid, cfg.output_stride) if cfg.is_polar else None
        nk = cfg.neck_width
        self.neck = nn.Sequential(ConvNormReLU(self.encoder.widths[0], nk, 3, 1, cfg.norm),
                                  ConvNormReLU(nk, nk, 3, 1, cfg.norm))
        self.head = nn.Conv2d(nk, self.num_anchors * (1 + 2 * NUM_REG), 1)
        self._init_head()

    def _init_head(self) -> None:
        a = self.num_anchors
        nn.init.normal_(self.head.weight, std=0.01)
        bias = torch.zeros(a, 1 + 2 * NUM_REG)
        bias[:, 0] = -torch.log(torch.tensor((1 - PRIOR_PROB) / PRIOR_PROB))
        bias[:, 1 + 4] = 1.0  # cos_o starts at 1: "anchor orientation is right"
        assert self.head.bias is not None  # the head convolution has a bias
        with torch.no_grad():
            self.head.bias.copy_(bias.reshape(-1))

    def forward(self, x: torch.Tensor) -> HeadOutput:
        return self.split_head(self.head_map(x))

    def head_map(self, x: torch.Tensor) -> torch.Tensor:
        """The head's raw output (B, A, 1 + 2 * NUM_REG, H, W) for input x (B, C, ...)."""
        want = self.cfg.input_shape
        if x.ndim != 4 or tuple(x.shape[1:]) != want:
            raise ValueError(f"{self.cfg.data_format} input must be (B, {want[0]}, {want[1]}, {want[2]}), "
                             f"got {tuple(x.shape)}")
        f = self.decoder(self.encoder(self.input_norm(x)))
        if self.polar is not None:
            f = self.polar(f)
        if tuple(f.shape[-2:]) != self.head_shape:  # cannot happen for a valid config; guards edits
            raise RuntimeError(f"head features {tuple(f.shape[-2:])} do not match the head grid {self.head_shape}")
        y = self.head(self.neck(f))
        b, _, h, w = y.shape
        return y.view(b, self.num_anchors, 1 + 2 * NUM_REG, h, w)

    def split_head(self, y: torch.Tensor, log_sigma: bool = True) -> HeadOutput:
        """head_map's output as HeadOutput. log_sigma False (prediction without variance, which
        never reads it) skips its soft clamp: HeadOutput.log_sigma is then empty (B, A, 6, 0, 0)."""
        if log_sigma:
            s = soft_clamp(y[:, :, 1 + NUM_REG:], self.cfg.log_sigma_min, self.cfg.log_sigma_max)
        else:
            s = y.new_empty((y.shape[0], y.shape[1], NUM_REG, 0, 0))
        return HeadOutput(y[:, :, 0], y[:, :, 1:1 + NUM_REG], s)


def build_network(cfg: DetectorConfig) -> DetectorNet:
    return DetectorNet(cfg)
