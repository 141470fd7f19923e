"""The detector's loss (paper Eq. 1-2): focal objectness + w0 * variance-attenuated smooth-L1.

    L_tot = L_obj + w0 * sum_a L_a,     a in {x_o, y_o, w_o, h_o, cos_o, sin_o}
    L_obj = sum over anchors of focal(alpha=0.25, gamma=2) / max(1, N_pos)
    L_a   = sum over positive anchors of [SL1(a_pred - a_gt) / sigma_a + log sigma_a] / max(1, N_pos)

sigma parameterisation: the network predicts s = log sigma (soft-clamped to
[log_sigma_min, log_sigma_max] by detector.net.soft_clamp), and the term is SL1 * exp(-s) + s:
smooth in s, minimal at sigma = SL1, no division by zero, and the soft lower bound keeps a
perfectly fitted value from driving the loss to -inf. Both sums are normalised by the batch's
number of positives (RetinaNet's normalisation; the paper's Eq. 1 sums per image).

Gradient weighting (`nll_weighting`). With w0 = 100, Eq. 1's gradient on a prediction is
w0 / sigma times the SL1 gradient; as sigma shrinks this swamps the objectness loss in the
shared layers (on the overfit toy in tests/ the objectness stalls and boxes are missed).
"sigma" (default) multiplies each term by sigma with the gradient stopped (beta-NLL with
beta = 1, Seitzer et al. 2022): the stationary points in (prediction, sigma) are exactly Eq. 1's,
but the prediction's gradient becomes the plain SL1 gradient and sigma's is w0 (sigma - SL1).
"none" back-propagates Eq. 1 literally. The logged "nll" is always Eq. 1's value.
With use_variance=False the term is the plain SL1 (s ignored): the paper's ablation.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from detector.anchors import Targets
from detector.config import DetectorConfig
from detector.net import HeadOutput

__all__ = ["focal_loss", "regression_loss", "detection_loss"]


def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0,
               weight: torch.Tensor | None = None) -> torch.Tensor:
    """Summed sigmoid focal loss (Lin et al. 2017): -alpha_t (1 - p_t)^gamma log p_t, not normalised."""
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p = torch.sigmoid(logits)
    p_t = p * target + (1 - p) * (1 - target)
    a_t = alpha * target + (1 - alpha) * (1 - target)
    loss = a_t * (1 - p_t).pow(gamma) * ce
    if weight is not None:
        loss = loss * weight
    return loss.sum()


def regression_loss(pred: torch.Tensor, target: torch.Tensor, log_sigma: torch.Tensor | None,
                    beta: float, weighting: str = "sigma") -> torch.Tensor:
    """(P, 6) per-value loss to back-propagate.

    log_sigma None: plain SL1. Otherwise SL1 * exp(-s) + s, times stop-gradient(sigma) when
    weighting == "sigma" (see the module docstring).
    """
    sl1 = F.smooth_l1_loss(pred, target, reduction="none", beta=beta)
    if log_sigma is None:
        return sl1
    nll = sl1 * torch.exp(-log_sigma) + log_sigma
    if weighting == "sigma":
        return nll * torch.exp(log_sigma).detach()
    if weighting == "none":
        return nll
    raise ValueError(f"nll_weighting must be 'sigma' or 'none', got {weighting!r}")


def detection_loss(out: HeadOutput, targets: Targets, cfg: DetectorConfig) -> dict[str, torch.Tensor]:
    """Loss parts: total (to back-propagate) = obj + reg; obj (focal / N_pos); reg (w0 included);
    nll (w0 * Eq. 1 value, no gradient); sl1 (mean plain SL1, no gradient); num_pos."""
    pos = targets.pos
    npos = pos.sum()
    norm = npos.clamp(min=1).to(out.obj.dtype)
    l_obj = focal_loss(out.obj, targets.cls, cfg.focal_alpha, cfg.focal_gamma, targets.weight) / norm
    # (B, A, 6, H, W) -> (P, 6) at positive anchors
    sel = lambda t: t.permute(0, 1, 3, 4, 2)[pos]  # noqa: E731
    pred, tgt = sel(out.reg), sel(targets.reg)
    s = sel(out.log_sigma) if cfg.use_variance else None
    l_reg = cfg.w0 * regression_loss(pred, tgt, s, cfg.sl1_beta, cfg.nll_weighting).sum() / norm
    with torch.no_grad():
        sl1 = F.smooth_l1_loss(pred, tgt, reduction="none", beta=cfg.sl1_beta)
        nll = cfg.w0 * (sl1 * torch.exp(-s) + s if s is not None else sl1).sum() / norm
        sl1_mean = sl1.mean() if len(pred) else torch.zeros((), dtype=out.obj.dtype)
    return {"total": l_obj + l_reg, "obj": l_obj, "reg": l_reg, "nll": nll, "sl1": sl1_mean, "num_pos": npos}
