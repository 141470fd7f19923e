"""Shadowing in the radar model: which convex object outlines a line of sight crosses."""
from __future__ import annotations

import numpy as np

__all__ = ["segments_blocked"]


def segments_blocked(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray, polys: np.ndarray,
                     poly_ids: np.ndarray, seg_ids: np.ndarray, exclude2: np.ndarray | None = None,
                     shrink: float = 0.02, from_origin: bool = False) -> np.ndarray:
    """Which convex polygons each segment a->b crosses (M segments, O polygons); the caller
    turns the crossings into a power transmission.

    polys: (O, 4, 2) corners; poly_ids (O,); seg_ids (M,) the id whose polygon a segment may
    touch (its own object); exclude2 an optional second id per segment to ignore. Returns, per
    segment, the list of crossed polygon indices as a boolean (M, O) matrix.
    """
    m, o = ax.size, polys.shape[0]
    if m == 0 or o == 0:
        return np.zeros((m, o), dtype=bool)
    c = polys.mean(axis=1, keepdims=True)
    p = c + (polys - c) * (1.0 - shrink / np.maximum(np.linalg.norm(polys - c, axis=2, keepdims=True), 1e-6))
    lo = p.min(axis=1)
    hi = p.max(axis=1)
    a = None
    if from_origin:
        # Rays from the radar: a polygon can only block a ray inside its azimuth interval and
        # beyond its nearest possible range.
        paz = np.arctan2(p[..., 1], p[..., 0])
        a0, a1 = paz.min(axis=1), paz.max(axis=1)
        wraps = (a1 - a0) > np.pi          # straddles the -x axis: keep it (conservative)
        r_lb = np.hypot(c[:, 0, 0], c[:, 0, 1]) - np.linalg.norm(p - c, axis=2).max(axis=1)
        saz = np.arctan2(by, bx)
        sr = np.hypot(bx, by)
        cand = (((saz[:, None] >= a0[None, :]) & (saz[:, None] <= a1[None, :])) | wraps[None, :])
        cand &= sr[:, None] > r_lb[None, :]
    else:
        sx0, sx1 = np.minimum(ax, bx), np.maximum(ax, bx)
        sy0, sy1 = np.minimum(ay, by), np.maximum(ay, by)
        cand = ((sx1[:, None] >= lo[None, :, 0]) & (sx0[:, None] <= hi[None, :, 0])
                & (sy1[:, None] >= lo[None, :, 1]) & (sy0[:, None] <= hi[None, :, 1]))
    cand &= seg_ids[:, None] != poly_ids[None, :]
    if exclude2 is not None:
        cand &= exclude2[:, None] != poly_ids[None, :]
    si, oi = np.nonzero(cand)
    hit = np.zeros((m, o), dtype=bool)
    if si.size == 0:
        return hit
    a = np.stack([ax[si], ay[si]], axis=1)
    d = np.stack([bx[si] - ax[si], by[si] - ay[si]], axis=1)
    crossed = np.zeros(si.size, dtype=bool)
    for e in range(4):
        p0 = p[oi, e]
        p1 = p[oi, (e + 1) % 4]
        f = p1 - p0
        den = d[:, 0] * f[:, 1] - d[:, 1] * f[:, 0]
        w = p0 - a
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = (w[:, 0] * f[:, 1] - w[:, 1] * f[:, 0]) / den
            ll = (w[:, 0] * d[:, 1] - w[:, 1] * d[:, 0]) / den
        crossed |= (np.abs(den) > 1e-12) & (tt > 0.0) & (tt < 1.0) & (ll >= 0.0) & (ll <= 1.0)
    hit[si[crossed], oi[crossed]] = True
    return hit
