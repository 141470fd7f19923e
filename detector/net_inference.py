"""A prediction-only copy of a detector.net.DetectorNet that runs faster on a CPU.

Four changes, none of which alters the predictions (only float rounding, ~1e-6):
- every BatchNorm2d that follows a Conv2d (ConvNormReLU, a bottleneck's last conv, its
  shortcut) is folded into that convolution's weights and bias (eval mode: the norm is
  a fixed per-channel affine map) and replaced by nn.Identity: one pass over each feature
  map fewer;
- the weights are in channels_last memory format, which oneDNN's CPU convolutions and
  max-pooling run much faster on with this network's narrow layers (12 to 96 channels);
- the stem's 3x3 / stride 2 max-pool is `MaxPool3s2` (exact);
- without variance (DetectorConfig.use_variance False) the log-sigmas, which decoding then
  ignores, are not computed.
The input norm (before the zero-padded 7x7 stem) is not folded, which would change the
border pixels: `inference_network` hands it back as a module of its own. It is pointwise, so
it commutes with pixel permutations and can run once on an image whose permuted copies (the
LiDAR detector's TTA variants) then go through the rest. The original network is left
untouched (training, checkpoints).
"""
from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from detector.net import DetectorNet, HeadOutput

__all__ = ["MaxPool3s2", "PredictionNet", "fold_batchnorm", "inference_network"]


def _folded(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """conv followed by bn (eval) as one convolution with a bias."""
    assert bn.running_var is not None and bn.running_mean is not None  # eval-mode statistics
    scale = torch.ones_like(bn.running_var) if bn.weight is None else bn.weight.detach()
    shift = torch.zeros_like(bn.running_mean) if bn.bias is None else bn.bias.detach()
    s = scale / torch.sqrt(bn.running_var + bn.eps)
    out = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride,  # type: ignore[arg-type]
                    conv.padding, conv.dilation, conv.groups, bias=True,  # type: ignore[arg-type]
                    padding_mode=conv.padding_mode)
    bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(bn.running_mean)
    with torch.no_grad():
        out.weight.copy_(conv.weight.detach() * s[:, None, None, None])
        assert out.bias is not None
        out.bias.copy_((bias - bn.running_mean) * s + shift)
    return out


def fold_batchnorm(net: nn.Module) -> nn.Module:
    """A copy of `net` (eval mode) with each Conv2d -> BatchNorm2d pair of an nn.Sequential folded."""
    net = copy.deepcopy(net).eval()
    for mod in net.modules():
        if not isinstance(mod, nn.Sequential):
            continue
        names = list(mod._modules)
        for a, b in zip(names, names[1:], strict=False):
            conv, bn = mod._modules[a], mod._modules[b]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and bn.track_running_stats:
                mod._modules[a] = _folded(conv, bn)
                mod._modules[b] = nn.Identity()
    return net


class PredictionNet(nn.Module):
    """A folded DetectorNet without its input norm; log-sigmas only when the config has variance
    (decode_outputs never reads them otherwise: detector.net.DetectorNet.split_head)."""

    def __init__(self, net: DetectorNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> HeadOutput:
        return self.net.split_head(self.net.head_map(x), log_sigma=self.net.cfg.use_variance)


class MaxPool3s2(nn.Module):
    """nn.MaxPool2d(3, 2, 1) as two separable passes over even/odd rows and columns: the same
    maxima (bit for bit), without the index tensor torch's CPU kernel also writes. Odd sizes
    go to torch's kernel."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-2] % 2 or x.shape[-1] % 2:
            return F.max_pool2d(x, 3, 2, 1)
        # output i covers rows 2i-1, 2i, 2i+1: odd[i-1], even[i], odd[i] (row -1 is padding)
        ev, od = x[..., 0::2, :], x[..., 1::2, :]
        r = torch.maximum(ev, od)
        r[..., 1:, :] = torch.maximum(r[..., 1:, :], od[..., :-1, :])
        ev, od = r[..., 0::2], r[..., 1::2]
        c = torch.maximum(ev, od)
        c[..., 1:] = torch.maximum(c[..., 1:], od[..., :-1])
        return c


def _is_pool3s2(m: nn.Module) -> bool:
    return (isinstance(m, nn.MaxPool2d) and not m.ceil_mode and not m.return_indices
            and all(_pair(getattr(m, a)) == v for a, v in
                    (("kernel_size", (3, 3)), ("stride", (2, 2)), ("padding", (1, 1)), ("dilation", (1, 1)))))


def _pair(v: object) -> tuple:
    return tuple(v) if isinstance(v, (tuple, list)) else (v, v)


def inference_network(net: DetectorNet) -> tuple[nn.Module, PredictionNet]:
    """(input norm, the rest): fold_batchnorm(net) in channels_last without gradients, its
    input norm split off (nn.Identity in the rest). Feed the rest the input norm's output under
    torch.inference_mode(), as a plain (NCHW-contiguous) tensor: the stem convolution is faster
    on that than on channels_last input, and with channels_last weights its output, and so every
    later layer's, is channels_last."""
    fast = fold_batchnorm(net)
    assert isinstance(fast, DetectorNet)
    for mod in fast.modules():
        for name, child in mod._modules.items():
            if child is not None and _is_pool3s2(child):
                mod._modules[name] = MaxPool3s2()
    norm = fast.input_norm
    fast.input_norm = nn.Identity()  # type: ignore[assignment]
    fast = fast.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    for m in (norm, fast):
        for p in m.parameters():
            p.requires_grad_(False)
    return norm, PredictionNet(fast).eval()
