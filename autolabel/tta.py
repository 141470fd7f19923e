"""8-way test-time augmentation of a LiDAR sweep (paper Sec. 3.3).

The variants are the dihedral group of the square acting about the sensor's vertical axis:
rotations by k * 90 deg about z (k = 0..3), each with and without mirroring about the x axis
(y -> -y: left-right with respect to the ego's heading, the paper's "mirroring around the y
axis"). Variant (k, m) maps a point p to R(k) M^m p: mirror first, then rotate. A detector
runs on each variant's points and its boxes are mapped back by the inverse, M^m R(-k), so
all 8 sets are in the original frame. z and any extra point columns (intensity, ...) are
unchanged; box columns beyond the first five (score, z_min, z_max, ...) pass through.

The transforms are geometry.boxes' exact integer rotations and reflection, so the round
trip is exact up to float rounding.
"""
from __future__ import annotations

import logging
from typing import Callable

import numpy as np

from geometry.boxes import mirror_boxes_y, mirror_points_y, rotate_boxes_90, rotate_points_90

__all__ = ["TTA_VARIANTS", "augment_points", "unaugment_boxes", "run_tta"]

log = logging.getLogger(__name__)

# (k quarter turns counter-clockwise, mirrored); variant 0 is the identity.
TTA_VARIANTS: tuple[tuple[int, bool], ...] = tuple((k, m) for m in (False, True) for k in range(4))


def augment_points(points: np.ndarray, variant: tuple[int, bool]) -> np.ndarray:
    """The points (P, >=2) of one variant: mirrored (y -> -y) if asked, then rotated k * 90 deg."""
    k, mirrored = variant
    pts = np.asarray(points, dtype=np.float64)
    if mirrored:
        pts = mirror_points_y(pts)
    return rotate_points_90(pts, k)


def unaugment_boxes(boxes: np.ndarray, variant: tuple[int, bool]) -> np.ndarray:
    """Boxes (M, >=5) found in a variant's frame, mapped back to the original frame
    (rotated by -k * 90 deg, then mirrored) and normalised. Extra columns pass through."""
    k, mirrored = variant
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.size == 0:
        return arr.reshape(0, arr.shape[1] if arr.ndim == 2 else 6)
    out = rotate_boxes_90(arr, -k)
    if mirrored:
        out = mirror_boxes_y(out)
    return out


def run_tta(detector_fn: Callable[[np.ndarray], np.ndarray], points: np.ndarray, invariant: bool = False
            ) -> list[np.ndarray]:
    """The 8 detection sets of `detector_fn` over the TTA variants, all in the original frame.

    detector_fn maps points (P, >=3) to boxes (M, >=6: cx, cy, length, width, yaw, score, ...)
    in the same frame. With `invariant=True` (a detector that commutes with these transforms,
    such as autolabel.lidar_geometric) it runs once on the original points and that result is
    returned as all 8 sets (the issue allows this: running it 8 times would only repeat the
    same boxes up to float rounding), so fusion still sees 8 sets per detector. The list
    then holds 8 references to one read-only array.
    """
    if invariant:
        out = np.asarray(detector_fn(points), dtype=np.float64)
        out = out.reshape(0, 6) if out.size == 0 and out.ndim < 2 else out
        out.setflags(write=False)
        return [out] * len(TTA_VARIANTS)
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        pts = None
    if pts is None or pts.ndim != 2 or pts.shape[1] < 3 or pts.size == 0:
        # Bad input: nothing to transform; the detector handles (and logs) it once.
        log.debug("TTA on a sweep that is not (P, >=3) numbers: running the detector once")
        out = np.asarray(detector_fn(points), dtype=np.float64)
        return [out.reshape(0, 6) if out.size == 0 else out for _ in TTA_VARIANTS]
    sets = []
    for variant in TTA_VARIANTS:
        found = detector_fn(augment_points(pts, variant))
        sets.append(unaugment_boxes(found, variant))
    return sets
