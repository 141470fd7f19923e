"""Radar response strength of a box: the auto-labeller's false-positive filter (paper Sec. 3.3).

For each box (radar frame), take the BEV radar image's pixels whose centres fall inside the
box enlarged by 20 % in length and width (the radar return of a vehicle sits mostly on its
boundary), normalise their values to [0, 1], sort them in descending order and take the area
under that curve with x normalised to [0, 1]. That area equals 1 minus the area under the
values' empirical cumulative distribution (the paper's formulation), and both equal the mean
of the normalised values: the step curve has n steps of width 1/n. A stronger return scores
higher.

Normalisation: the images are dB below the frame's maximum (radar/scale.py: the brightest
pixel is 0 dB). A fixed floor maps them linearly, v = clip((dB - floor_db) / -floor_db, 0, 1),
so 0 dB -> 1 and floor_db or less -> 0. A fixed scale (rather than each box's or each frame's
min/max) keeps strengths comparable across frames: a box is judged by how far its pixels
stand above a floor tied to the frame peak, not by the contrast within the box.

Boxes with no pixel centre inside the grid get strength 0 (nothing to support them); boxes
partly outside use the pixels that are inside.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from geometry.boxes import box_corners, enlarge_boxes, points_in_boxes, validate_boxes
from radar.grid import BEVGrid

__all__ = ["RadarFilterConfig", "normalise_db", "sorted_response_auc", "box_pixel_values",
           "radar_response_auc", "f1_curve", "pick_threshold", "DEFAULT_FLOOR_DB"]

DEFAULT_FLOOR_DB = -40.0


@dataclass(frozen=True)
class RadarFilterConfig:
    enlarge: float = 1.2               # the paper's 20 % in length and width
    floor_db: float = DEFAULT_FLOOR_DB
    auc_threshold: float = 0.3         # keep a box when its strength >= this
    # "peak": the floor is floor_db below the frame maximum (0 dB). "noise": the floor is the
    # frame's median pixel (its noise level) plus noise_offset_db (`frame_floor_db`).
    floor_reference: str = "peak"
    noise_offset_db: float = 0.0

    def frame_floor_db(self, image_db: np.ndarray) -> float:
        """The floor (dB, below the frame maximum) that maps to 0 for this frame's image."""
        if self.floor_reference == "peak":
            return self.floor_db
        level = float(np.median(np.asarray(image_db, dtype=np.float64))) + self.noise_offset_db
        return min(level, -1.0) if math.isfinite(level) else self.floor_db

    def __post_init__(self) -> None:
        if self.floor_reference not in ("peak", "noise"):
            raise ValueError(f"radar filter floor_reference must be 'peak' or 'noise', got {self.floor_reference!r}")
        if not math.isfinite(self.noise_offset_db):
            raise ValueError(f"radar filter noise_offset_db must be finite, got {self.noise_offset_db!r}")
        if not (math.isfinite(self.enlarge) and self.enlarge > 0):
            raise ValueError(f"radar filter enlarge must be positive, got {self.enlarge!r}")
        if not (math.isfinite(self.floor_db) and self.floor_db < 0):
            raise ValueError(f"radar filter floor_db must be a negative number of dB, got {self.floor_db!r}")
        if not 0.0 <= self.auc_threshold <= 1.0:
            raise ValueError(f"radar filter auc_threshold must be in [0, 1], got {self.auc_threshold!r}")


def normalise_db(image_db: np.ndarray, floor_db: float = DEFAULT_FLOOR_DB) -> np.ndarray:
    """Map a dB image (0 dB = frame maximum) to [0, 1]: floor_db -> 0, 0 dB -> 1, linear in dB.
    Non-finite pixels count as the floor."""
    if not floor_db < 0:
        raise ValueError(f"floor_db must be negative, got {floor_db!r}")
    img = np.asarray(image_db, dtype=np.float64)
    v = (img - floor_db) / (-floor_db)
    return np.clip(np.nan_to_num(v, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)


def sorted_response_auc(values: np.ndarray) -> float:
    """Area under the descending-sorted values in [0, 1] with x normalised to [0, 1].

    The curve is a step function with n steps of width 1/n, so the area is sum(v) / n; this
    equals 1 - integral_0^1 F(t) dt for the values' empirical CDF F. Empty -> 0.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        return 0.0
    y = np.sort(v)[::-1]
    widths = np.full(v.size, 1.0 / v.size)
    return float(np.dot(y, widths))


def box_pixel_values(image: np.ndarray, grid: BEVGrid, box: np.ndarray, enlarge: float = 1.2) -> np.ndarray:
    """Values of `image` (grid.shape) at the pixels whose centres lie in `box` (5,) enlarged by
    `enlarge` in length and width (edges count in). Only the box's bounding window is tested."""
    b = validate_boxes(np.asarray(box, dtype=np.float64).reshape(1, -1)[:, :5])
    corners = box_corners(enlarge_boxes(b, enlarge, enlarge))[0]
    r, c = grid.xy_to_rc(corners[:, 0], corners[:, 1])
    r0, r1 = max(int(math.floor(r.min())), 0), min(int(math.ceil(r.max())), grid.rows - 1)
    c0, c1 = max(int(math.floor(c.min())), 0), min(int(math.ceil(c.max())), grid.cols - 1)
    if r0 > r1 or c0 > c1:
        return np.zeros(0)
    rr, cc = np.meshgrid(np.arange(r0, r1 + 1), np.arange(c0, c1 + 1), indexing="ij")
    x, y = grid.rc_to_xy(rr.ravel(), cc.ravel())
    inside = points_in_boxes(np.c_[x, y], b, scale=enlarge)[:, 0]
    return np.asarray(image)[rr.ravel()[inside], cc.ravel()[inside]]


def radar_response_auc(image_db: np.ndarray, grid: BEVGrid, boxes: np.ndarray, enlarge: float = 1.2,
                       floor_db: float = DEFAULT_FLOOR_DB) -> np.ndarray:
    """(M,) radar response strength in [0, 1] of each box (M, >=5, radar frame) on a BEV dB
    image of shape grid.shape; see the module docstring."""
    img = np.asarray(image_db)
    if img.shape != grid.shape:
        raise ValueError(f"radar image has shape {img.shape}, the BEV grid needs {grid.shape}")
    b = validate_boxes(boxes, allow_extra=True)
    if len(b) == 0:
        return np.zeros(0)
    norm = normalise_db(img, floor_db)
    return np.array([sorted_response_auc(box_pixel_values(norm, grid, bx[:5], enlarge)) for bx in b])


# ----------------------------------------------------------------------------- the threshold

def f1_curve(strengths: np.ndarray, is_true: np.ndarray, n_missed: int = 0) -> dict[str, np.ndarray]:
    """Precision, recall and F1 of the rule "keep a box when strength >= t" for every distinct
    strength t (ascending). `is_true` marks the boxes that match truth; `n_missed` counts truth
    objects no box matched (they lower recall at every t and leave the best t unchanged)."""
    s = np.asarray(strengths, dtype=np.float64).reshape(-1)
    y = np.asarray(is_true, dtype=bool).reshape(-1)
    if s.shape != y.shape:
        raise ValueError(f"need one is_true flag per strength: {s.size} strengths, {y.size} flags")
    if not np.isfinite(s).all():
        raise ValueError("strengths contain non-finite values")
    n_true = int(y.sum()) + int(n_missed)
    t = np.unique(s)
    order = np.argsort(s, kind="stable")
    s_sorted, y_sorted = s[order], y[order]
    first = np.searchsorted(s_sorted, t, side="left")        # boxes kept at t: first..end
    tp_suffix = np.concatenate([np.cumsum(y_sorted[::-1])[::-1], [0]])
    kept = len(s) - first
    tp = tp_suffix[first]
    fp = kept - tp
    precision = np.where(kept > 0, tp / np.maximum(kept, 1), 0.0)
    recall = tp / n_true if n_true else np.zeros(len(t))
    f1 = np.where(tp > 0, 2 * tp / np.maximum(2 * tp + fp + (n_true - tp), 1), 0.0)
    return {"thresholds": t, "precision": precision, "recall": recall, "f1": f1,
            "tp": tp, "fp": fp}


def pick_threshold(strengths: np.ndarray, is_true: np.ndarray, n_missed: int = 0) -> float:
    """The strength threshold that maximises F1 of the kept boxes (keep when strength >= thr).

    Procedure (run on held-out drives, docs/autolabel.md): pool the fused boxes of all held-out
    frames, mark each as true when it matches a truth vehicle (IoU >= 0.5, detector.metrics),
    evaluate F1 at every distinct strength and take the best; ties go to the lowest threshold
    (the most recall). The returned value is the midpoint between that strength and the next
    lower one (0 when all boxes are kept), so float noise in a re-run does not flip a box.
    """
    curve = f1_curve(strengths, is_true, n_missed)
    t = curve["thresholds"]
    if len(t) == 0:
        raise ValueError("pick_threshold needs at least one box")
    if not np.asarray(is_true, dtype=bool).any():
        raise ValueError("pick_threshold needs at least one true box")
    j = int(np.argmax(curve["f1"]))  # first maximum: lowest threshold
    return 0.0 if j == 0 else float(0.5 * (t[j] + t[j - 1]))
