"""From network outputs to boxes with uncertainty.

Inference: sigmoid scores, keep those >= score_threshold (0.5), at most pre_nms_top_k per frame,
decode against their anchors (detector.anchors.decode), rotated NMS at IoU 0.0001
(geometry.boxes.nms_rotated: any real overlap suppresses, since cars do not overlap in BEV),
then geometry.boxes.normalize_boxes (length >= width, yaw in [-pi/2, pi/2)).

The error density the loss implies, its coverage shares and the propagation of the raw sigmas
to the radar frame (var_x, cov_xy, var_y, sigma_length, sigma_width, sigma_yaw) are
detector.uncertainty (torch-free, so that evaluation need not load torch).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from detector.anchors import AnchorSet, anchor_grid, decode
from detector.config import DetectorConfig
from detector.net import HeadOutput
from detector.platt import apply_calibration
from detector.uncertainty import box_uncertainty
from geometry.boxes import nms_rotated_groups, normalize_boxes

__all__ = ["Detections", "UNCERTAINTY_COLUMNS", "RAW_SIGMA_COLUMNS", "decode_outputs"]

UNCERTAINTY_COLUMNS = ("var_x", "cov_xy", "var_y", "sigma_length", "sigma_width", "sigma_yaw")
RAW_SIGMA_COLUMNS = ("x_o", "y_o", "w_o", "h_o", "cos", "sin")


# ----------------------------------------------------------------------------- decoding

@dataclass
class Detections:
    """One frame's detections, all arrays aligned, in descending score.

    boxes (N, 5) stored form; scores (N,); raw_sigmas (N, 6) sigma of x_o, y_o, w_o, h_o, cos, sin;
    uncertainty (N, 6) UNCERTAINTY_COLUMNS; anchors (N, 5) and offsets (N, 6) they came from.
    Without variance (use_variance False) raw_sigmas and uncertainty are NaN.
    """

    boxes: np.ndarray
    scores: np.ndarray
    raw_sigmas: np.ndarray
    uncertainty: np.ndarray
    anchors: np.ndarray
    offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.boxes)

    def with_scores(self) -> np.ndarray:
        """(N, 6) boxes + score, the layout detector.metrics.average_precision takes."""
        return np.concatenate([self.boxes, self.scores[:, None]], axis=1)


def decode_outputs(out: HeadOutput, cfg: DetectorConfig, anchors: AnchorSet | None = None, *,
                   score_threshold: float | None = None, nms_iou: float | None = None,
                   calibration: dict | None = None) -> list[Detections]:
    """Network output (detector.net.HeadOutput, batched) -> one Detections per frame.

    calibration: a checkpoint's `score_calibration` (detector.score_calibration); the scores are
    mapped through it before the threshold, so the threshold applies to calibrated scores."""
    anchors = anchors or AnchorSet.from_config(cfg)
    thr = cfg.score_threshold if score_threshold is None else score_threshold
    iou = cfg.nms_iou if nms_iou is None else nms_iou
    grid = cfg.head_grid()
    anc = anchor_grid(anchors, grid).reshape(-1, 5)
    with torch.no_grad():
        scores_all = torch.sigmoid(out.obj.detach().float()).flatten(1).cpu().numpy()
        reg_all = out.reg.detach().float().permute(0, 1, 3, 4, 2).flatten(1, 3).cpu().numpy()
        sig_all = (torch.exp(out.log_sigma.detach().float()).permute(0, 1, 3, 4, 2).flatten(1, 3).cpu().numpy()
                   if cfg.use_variance else None)
    cands = []
    for b in range(scores_all.shape[0]):
        sc = apply_calibration(scores_all[b], calibration)
        idx = np.nonzero(sc >= thr)[0]
        if len(idx) > cfg.pre_nms_top_k:
            idx = idx[np.argsort(-sc[idx], kind="stable")[:cfg.pre_nms_top_k]]
        offs = reg_all[b, idx].astype(np.float64)
        cands.append((idx, sc[idx], offs, anc[idx], decode(offs, anc[idx])))
    kept = nms_rotated_groups([(c[4], c[1]) for c in cands], iou)   # one clipping batch for all frames
    result = []
    for b, ((idx, sc_i, offs, a, boxes), keep) in enumerate(zip(cands, kept, strict=True)):
        boxes, offs, a, sc_k = boxes[keep], offs[keep], a[keep], sc_i[keep]
        if sig_all is not None:
            raw = sig_all[b, idx][keep].astype(np.float64)
            unc = box_uncertainty(offs, raw, a, cfg.sl1_beta)
        else:
            raw = np.full((len(keep), 6), np.nan)
            unc = np.full((len(keep), 6), np.nan)
        swap = boxes[:, 3] > boxes[:, 2]  # normalize_boxes swaps these: swap their size sigmas too
        unc[swap, 3], unc[swap, 4] = unc[swap, 4], unc[swap, 3].copy()
        result.append(Detections(normalize_boxes(boxes), sc_k, raw, unc, a, offs))
    return result
