"""Platt scaling, the pure maths of the score calibration (detector/score_calibration.py is the
workflow that fits it on a split and stores it in a checkpoint; detector.decode applies it).

    calibrated = sigmoid(a * logit(p) + b)

is monotone in p, so the ranking (NMS order, AP over all detections) is unchanged.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.optimize import minimize
from scipy.special import expit

__all__ = ["fit_platt", "apply_calibration", "MIN_EACH"]

MIN_EACH = 20        # true and false positives a fit needs at least


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, dtype=np.float64), 1e-7, 1.0 - 1e-7)
    return np.log(p) - np.log1p(-p)


def apply_calibration(scores: np.ndarray, calibration: dict[str, Any] | None) -> np.ndarray:
    """sigmoid(a * logit(p) + b) of raw sigmoid scores p; the identity without a calibration."""
    p = np.asarray(scores, dtype=np.float64)
    if not calibration:
        return p
    return expit(float(calibration["a"]) * _logit(p) + float(calibration["b"]))


def fit_platt(scores: np.ndarray, is_tp: np.ndarray) -> tuple[float, float]:
    """(a, b) minimising the mean log loss of sigmoid(a * logit(score) + b) against is_tp."""
    x = _logit(scores)
    y = np.asarray(is_tp, dtype=np.float64)
    if y.sum() < MIN_EACH or (1 - y).sum() < MIN_EACH:
        raise ValueError(f"too few detections to calibrate scores ({int(y.sum())} true and {int((1 - y).sum())} "
                         f"false positives; need at least {MIN_EACH} of each): is the split verified, and is the "
                         "model trained?")

    def loss(theta: np.ndarray) -> tuple[float, np.ndarray]:
        z = theta[0] * x + theta[1]
        # log(1 + e^z) - y z, stably; gradient (sigmoid(z) - y) * (x, 1)
        val = np.logaddexp(0.0, z) - y * z
        r = expit(z) - y
        return float(val.mean()), np.array([(r * x).mean(), r.mean()])

    res = minimize(loss, np.array([1.0, 0.0]), jac=True, method="L-BFGS-B")
    a, b = (float(v) for v in res.x)
    if not (math.isfinite(a) and math.isfinite(b)) or a <= 0:
        raise ValueError(f"score calibration failed (a={a:.3g}, b={b:.3g}): the scores do not rank true "
                         "detections above false ones on this split")
    return a, b
