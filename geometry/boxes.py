"""Oriented BEV boxes: the one place for box corners, rotated IoU, NMS, soft-NMS and box transforms.

A box is `(cx, cy, length, width, yaw)` in metres / radians (docs/conventions.md). Stored boxes
have length >= width and yaw in [-pi/2, pi/2) (`normalize_boxes`), because a BEV box has no
front. Every geometry function here accepts any finite yaw and any positive sizes (width >
length allowed): a box is just a rectangle, so (l, w, yaw), (w, l, yaw + pi/2) and
(l, w, yaw + pi) are the same box.

numpy only (shapely is imported lazily, for `box_polygons`). All arrays are float64 and every
function is vectorised over boxes; the method is described in docs/metrics.md.
"""
from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from geometry.angles import HALF_PI, wrap_half_pi
from geometry.frames import Pose2D, range_azimuth

__all__ = [
    "validate_boxes", "normalize_boxes", "box_corners", "box_polygons", "box_areas",
    "rotated_iou", "rotated_iou_pairs", "nms_rotated", "nms_rotated_groups", "soft_nms_rotated",
    "points_in_boxes", "enlarge_boxes", "transform_boxes", "mirror_boxes_y", "rotate_boxes_90",
    "mirror_points_y", "rotate_points_90", "boxes_range_azimuth",
]

# Pairs per vectorised clipping batch: small enough that the temporaries stay in cache.
_PAIR_CHUNK = 4096
# Pairs per prefilter block (the dense N x M distance test).
_PREFILTER_BLOCK = 4_000_000


# ----------------------------------------------------------------------------- validation

def validate_boxes(boxes: ArrayLike, what: str = "boxes", allow_extra: bool = False) -> np.ndarray:
    """Return `boxes` as a float64 (N, 5) array, or raise ValueError naming the problem.

    An empty input (`[]`, shape (0,)) is an empty (0, 5) array. With `allow_extra`, (N, >5)
    arrays pass (the extra columns, e.g. scores, are returned unchanged); only the first five are
    checked. Checks: 2-D shape with 5 columns, finite values, strictly positive length and width.
    """
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.size == 0 and arr.ndim <= 1:
        return np.zeros((0, 5))
    if arr.ndim != 2 or arr.shape[1] < 5 or (arr.shape[1] != 5 and not allow_extra):
        want = "(N, >=5)" if allow_extra else "(N, 5)"
        raise ValueError(f"{what} must have shape {want} (cx, cy, length, width, yaw), got {arr.shape}")
    core = arr[:, :5]
    if not np.isfinite(core).all():
        bad = int(np.nonzero(~np.isfinite(core).all(axis=1))[0][0])
        raise ValueError(f"{what} contain non-finite values (first at row {bad}: {core[bad].tolist()})")
    sizes = core[:, 2:4]
    if (sizes <= 0).any():
        bad = int(np.nonzero((sizes <= 0).any(axis=1))[0][0])
        raise ValueError(f"{what} need positive length and width (row {bad}: {core[bad].tolist()})")
    return arr


def normalize_boxes(boxes: ArrayLike) -> np.ndarray:
    """Canonical form: length >= width (swap and add pi/2 where not), yaw wrapped to [-pi/2, pi/2).

    The rectangle is unchanged. Extra columns (N, >5) pass through unchanged.
    """
    arr = validate_boxes(boxes, allow_extra=True).copy()
    swap = arr[:, 3] > arr[:, 2]
    arr[swap, 2], arr[swap, 3] = arr[swap, 3], arr[swap, 2].copy()
    arr[swap, 4] += HALF_PI
    arr[:, 4] = wrap_half_pi(arr[:, 4])
    return arr


def box_areas(boxes: ArrayLike) -> np.ndarray:
    b = validate_boxes(boxes)
    return b[:, 2] * b[:, 3]


# ----------------------------------------------------------------------------- corners

_UNIT_CORNERS = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])  # CCW in box frame


def box_corners(boxes: ArrayLike) -> np.ndarray:
    """(N, 4, 2) corners, counter-clockwise, starting at the (-length/2, -width/2) corner."""
    b = validate_boxes(boxes)
    c, s = np.cos(b[:, 4])[:, None], np.sin(b[:, 4])[:, None]
    dx = _UNIT_CORNERS[None, :, 0] * (0.5 * b[:, 2:3])
    dy = _UNIT_CORNERS[None, :, 1] * (0.5 * b[:, 3:4])
    x = b[:, 0:1] + c * dx - s * dy
    y = b[:, 1:2] + s * dx + c * dy
    return np.stack([x, y], axis=-1)


def box_polygons(boxes: ArrayLike) -> list:
    """shapely Polygons of the boxes (for display and tests; the IoU here does not use shapely)."""
    import shapely  # deferred: only displays and tests draw polygons, and shapely costs ~100 ms to load

    return list(shapely.polygons(box_corners(boxes)))


# ----------------------------------------------------------------------------- rotated IoU

def _next_index(count: np.ndarray, k: int) -> np.ndarray:
    """Flat index of each slot's successor in a (P, k) polygon array with `count` valid slots."""
    idx = np.arange(k)[None, :]
    nxt = np.where(idx + 1 < count[:, None], idx + 1, 0)
    return nxt + (np.arange(len(count)) * k)[:, None]


def _clip_halfplane(x: np.ndarray, y: np.ndarray, count: np.ndarray, axis: int, sign: float,
                    h: np.ndarray, tol: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One Sutherland-Hodgman step, batched: keep the part of each polygon with sign*coord <= h
    (coord = x for axis 0, y for axis 1).

    x, y (P, K) hold `count` (P,) valid vertices per row, in order, then padding. Vertices
    within `tol` of the line count as inside, so shared edges and touching corners are stable.
    The output is compacted (valid vertices first, in polygon order) to the widest row.
    """
    P, K = x.shape
    valid = np.arange(K)[None, :] < count[:, None]
    nidx = _next_index(count, K)
    xn, yn = x.ravel()[nidx], y.ravel()[nidx]
    c, cn = (x, xn) if axis == 0 else (y, yn)
    d = h[:, None] - sign * c
    dn = h[:, None] - sign * cn
    inside = d >= -tol[:, None]
    keep = inside & valid
    cross = (inside != (dn >= -tol[:, None])) & valid
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip(np.where(cross, d / (d - dn), 0.0), 0.0, 1.0)
    xc, yc = x + t * (xn - x), y + t * (yn - y)
    if axis == 0:
        xc = np.where(cross, sign * h[:, None], xc)  # exactly on the clip line
    else:
        yc = np.where(cross, sign * h[:, None], yc)
    # Output slots: vertex i (if inside) then the crossing on edge i (if any), in order.
    mask = np.stack([keep, cross], axis=2).reshape(P, 2 * K)
    new_count = mask.sum(axis=1)
    width = max(int(new_count.max(initial=0)), 1)
    rows, cols = np.nonzero(mask)
    pos = np.cumsum(mask, axis=1)[rows, cols] - 1
    src = cols >> 1
    is_cross = (cols & 1).astype(bool)
    ox = np.zeros((P, width))
    oy = np.zeros((P, width))
    ox[rows, pos] = np.where(is_cross, xc[rows, src], x[rows, src])
    oy[rows, pos] = np.where(is_cross, yc[rows, src], y[rows, src])
    return ox, oy, new_count


def _polygon_area(x: np.ndarray, y: np.ndarray, count: np.ndarray) -> np.ndarray:
    P, K = x.shape
    valid = np.arange(K)[None, :] < count[:, None]
    nidx = _next_index(count, K)
    cross = x * y.ravel()[nidx] - x.ravel()[nidx] * y
    return 0.5 * np.abs(np.where(valid, cross, 0.0).sum(axis=1))


def _intersection_area_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact intersection area of aligned box pairs a[i], b[i] ((P, 5) each, validated).

    Box a is expressed in b's frame, where b is the axis-aligned rectangle
    [-lb/2, lb/2] x [-wb/2, wb/2]; a's four corners are clipped by b's four half-planes
    (Sutherland-Hodgman; a convex quadrilateral gains at most one vertex per clip) and the
    area of what is left is the shoelace sum. Working in b's frame keeps the numbers small
    (well conditioned far from the origin) and b's edges exact.
    """
    out = np.empty(len(a))
    for s in range(0, len(a), _PAIR_CHUNK):
        pa, pb = a[s:s + _PAIR_CHUNK], b[s:s + _PAIR_CHUNK]
        cb, sb = np.cos(pb[:, 4]), np.sin(pb[:, 4])
        dx, dy = pa[:, 0] - pb[:, 0], pa[:, 1] - pb[:, 1]
        cx, cy = cb * dx + sb * dy, -sb * dx + cb * dy
        rel = pa[:, 4] - pb[:, 4]
        cr, sr = np.cos(rel)[:, None], np.sin(rel)[:, None]
        ux = _UNIT_CORNERS[None, :, 0] * (0.5 * pa[:, 2:3])
        uy = _UNIT_CORNERS[None, :, 1] * (0.5 * pa[:, 3:4])
        x = cx[:, None] + cr * ux - sr * uy
        y = cy[:, None] + sr * ux + cr * uy
        count = np.full(len(pa), 4)
        hl, hw = 0.5 * pb[:, 2], 0.5 * pb[:, 3]
        tol = 1e-12 * (pa[:, 2] + pa[:, 3] + pb[:, 2] + pb[:, 3])
        for axis, sign, h in ((0, 1.0, hl), (0, -1.0, hl), (1, 1.0, hw), (1, -1.0, hw)):
            x, y, count = _clip_halfplane(x, y, count, axis, sign, h, tol)
        out[s:s + _PAIR_CHUNK] = np.where(count >= 3, _polygon_area(x, y, count), 0.0)
    return out


def _iou_from_inter(inter: np.ndarray, area_a: np.ndarray, area_b: np.ndarray) -> np.ndarray:
    union = area_a + area_b - inter
    return np.clip(inter / union, 0.0, 1.0)


class _Reach:
    """What the IoU prefilter needs of a set of boxes (N, 5): centres, bounding-circle radii,
    axis-aligned half extents, areas."""

    def __init__(self, boxes: np.ndarray) -> None:
        self.xy = boxes[:, 0:2]
        self.r = 0.5 * np.hypot(boxes[:, 2], boxes[:, 3])
        c, s = np.abs(np.cos(boxes[:, 4])), np.abs(np.sin(boxes[:, 4]))
        self.e = 0.5 * np.stack([c * boxes[:, 2] + s * boxes[:, 3], s * boxes[:, 2] + c * boxes[:, 3]], 1)
        self.area = boxes[:, 2] * boxes[:, 3]

    def near(self, blk: slice, other: "_Reach") -> np.ndarray:
        """(rows of blk, M) bool: the pairs whose bounding circles and axis-aligned boxes overlap."""
        dx = self.xy[blk, 0:1] - other.xy[None, :, 0]
        dy = self.xy[blk, 1:2] - other.xy[None, :, 1]
        rsum = self.r[blk, None] + other.r[None, :]
        near = (dx * dx + dy * dy) < rsum * rsum
        near &= np.abs(dx) < self.e[blk, 0:1] + other.e[None, :, 0]
        near &= np.abs(dy) < self.e[blk, 1:2] + other.e[None, :, 1]
        return near


def rotated_iou(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """(N, M) float64 intersection-over-union of every box in `a` with every box in `b`.

    Exact up to float rounding (polygon clipping, see `_intersection_area_pairs`). Pairs whose
    bounding circles (radius = half diagonal) do not overlap, or whose axis-aligned bounding
    boxes do not, are 0 without any clipping, so sparse scenes cost little more than the
    O(N*M) distance test.
    """
    a = validate_boxes(a, "boxes a")
    b = validate_boxes(b, "boxes b")
    n, m = len(a), len(b)
    out = np.zeros((n, m))
    if n == 0 or m == 0:
        return out
    ra, rb = _Reach(a), _Reach(b)
    rows = max(1, _PREFILTER_BLOCK // m)
    for s in range(0, n, rows):
        ii, jj = np.nonzero(ra.near(slice(s, min(n, s + rows)), rb))
        if len(ii) == 0:
            continue
        ii += s
        inter = _intersection_area_pairs(a[ii], b[jj])
        out[ii, jj] = _iou_from_inter(inter, ra.area[ii], rb.area[jj])
    return out


def rotated_iou_pairs(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """(N,) IoU of aligned pairs a[i], b[i] (same method as `rotated_iou`)."""
    a = validate_boxes(a, "boxes a")
    b = validate_boxes(b, "boxes b")
    if len(a) != len(b):
        raise ValueError(f"rotated_iou_pairs needs as many boxes in a as in b, got {len(a)} and {len(b)}")
    out = np.zeros(len(a))
    if len(a) == 0:
        return out
    d2 = (a[:, 0] - b[:, 0]) ** 2 + (a[:, 1] - b[:, 1]) ** 2
    rsum = 0.5 * (np.hypot(a[:, 2], a[:, 3]) + np.hypot(b[:, 2], b[:, 3]))
    near = np.nonzero(d2 < rsum * rsum)[0]
    if len(near):
        inter = _intersection_area_pairs(a[near], b[near])
        out[near] = _iou_from_inter(inter, a[near, 2] * a[near, 3], b[near, 2] * b[near, 3])
    return out


# ----------------------------------------------------------------------------- NMS

def _scores(scores: ArrayLike, n: int) -> np.ndarray:
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(s) != n:
        raise ValueError(f"need one score per box: {n} boxes, {len(s)} scores")
    if not np.isfinite(s).all():
        raise ValueError("scores contain non-finite values")
    return s


def nms_rotated(boxes: ArrayLike, scores: ArrayLike, iou_threshold: float) -> np.ndarray:
    """Greedy rotated NMS: indices of the kept boxes, in descending score.

    A box is suppressed when its IoU with an already kept, higher-scoring box is greater than
    `iou_threshold` (strictly, as in torchvision). Ties in score keep input order. Inference
    uses 0.0001: any real overlap suppresses, boxes that merely touch (IoU 0) both stay.
    """
    return nms_rotated_groups([(boxes, scores)], iou_threshold)[0]


def nms_rotated_groups(groups: Sequence[tuple[ArrayLike, ArrayLike]], iou_threshold: float) -> list[np.ndarray]:
    """nms_rotated of each (boxes, scores) group, e.g. the images of a batch: the groups' box
    pairs are clipped in one batch (for a few boxes per group, numpy's per-call cost dominates)."""
    prepared = []
    for boxes, scores in groups:
        b = validate_boxes(boxes)
        order = np.argsort(-_scores(scores, len(b)), kind="stable")
        prepared.append((b[order], order))
    # Only a higher-scoring box suppresses, so only the pairs (i, j > i) in score order are
    # clipped (as rotated_iou(bo, bo) would, IoU of i with j): most boxes overlap nothing.
    pairs = []
    for g, (bo, _) in enumerate(prepared):
        n = len(bo)
        if n < 2:
            continue
        reach = _Reach(bo)
        rows = max(1, _PREFILTER_BLOCK // n)
        for r0 in range(0, n, rows):
            r1 = min(n, r0 + rows)
            ii, jj = np.nonzero(reach.near(slice(r0, r1), reach) & (np.arange(n)[None, :] > np.arange(r0, r1)[:, None]))
            if len(ii):
                pairs.append((g, ii + r0, jj, reach.area))
    suppress = [np.zeros((len(bo), len(bo)), dtype=bool) for bo, _ in prepared]
    if pairs:
        a = np.concatenate([prepared[g][0][ii] for g, ii, _, _ in pairs])
        b = np.concatenate([prepared[g][0][jj] for g, _, jj, _ in pairs])
        area_a = np.concatenate([area[ii] for _, ii, _, area in pairs])
        area_b = np.concatenate([area[jj] for _, _, jj, area in pairs])
        over = _iou_from_inter(_intersection_area_pairs(a, b), area_a, area_b) > iou_threshold
        at = 0
        for g, ii, jj, _ in pairs:
            suppress[g][ii, jj] = over[at:at + len(ii)]
            at += len(ii)
    out = []
    for (bo, order), sup in zip(prepared, suppress, strict=True):
        alive = np.ones(len(bo), dtype=bool)
        keep = []
        for i in range(len(bo)):
            if not alive[i]:
                continue
            keep.append(i)
            alive &= ~sup[i]
            alive[i] = False
        out.append(order[np.array(keep, dtype=np.int64)])
    return out


def soft_nms_rotated(boxes: ArrayLike, scores: ArrayLike, iou_threshold: float = 0.9, sigma: float = 0.5,
                     method: str = "gaussian", score_threshold: float = 1e-3, iou: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Soft-NMS (Bodla et al., 2017) on rotated IoU: decay overlapping scores instead of deleting.

    Repeatedly take the remaining box with the highest (decayed) score, keep it, and multiply
    the score of every other remaining box i whose IoU with it exceeds `iou_threshold` by
      linear:   1 - IoU_i
      gaussian: exp(-IoU_i**2 / sigma)
    Boxes whose score drops below `score_threshold` are discarded. `iou_threshold=0` gives
    Bodla's Gaussian exactly (every overlapping box decays); the paper fuses its 16 LiDAR
    detection sets at threshold 0.9, where only near-duplicates decay. `iou`: the boxes'
    rotated_iou(boxes, boxes), when the caller has it already.

    Returns (kept_indices, new_scores): indices into the input in the order they were picked
    (descending decayed score) and their decayed scores, aligned with kept_indices.
    """
    if method not in ("gaussian", "linear"):
        raise ValueError(f"soft-NMS method must be 'gaussian' or 'linear', got {method!r}")
    if method == "gaussian" and not sigma > 0:
        raise ValueError(f"soft-NMS sigma must be positive, got {sigma}")
    b = validate_boxes(boxes)
    s = _scores(scores, len(b)).copy()
    n = len(b)
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    if iou is None:
        iou = rotated_iou(b, b)
    elif iou.shape != (n, n):
        raise ValueError(f"soft-NMS iou must be ({n}, {n}) for {n} boxes, got {iou.shape}")
    remaining = s >= score_threshold
    kept, kept_scores = [], []
    while remaining.any():
        cand = np.where(remaining, s, -np.inf)
        i = int(np.argmax(cand))  # first of equal scores: input order
        kept.append(i)
        kept_scores.append(s[i])
        remaining[i] = False
        hit = remaining & (iou[i] > iou_threshold)
        if hit.any():
            ov = iou[i, hit]
            s[hit] *= (1.0 - ov) if method == "linear" else np.exp(-(ov * ov) / sigma)
            remaining &= s >= score_threshold
    return np.array(kept, dtype=np.int64), np.array(kept_scores)


# ----------------------------------------------------------------------------- points

def points_in_boxes(points_xy: ArrayLike, boxes: ArrayLike, scale: float = 1.0) -> np.ndarray:
    """(P, M) bool: point p lies in box m enlarged by `scale` in length and width (edges count in)."""
    pts = np.asarray(points_xy, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"points must have shape (P, >=2), got {pts.shape}")
    b = validate_boxes(boxes)
    if not scale > 0:
        raise ValueError(f"scale must be positive, got {scale}")
    out = np.zeros((len(pts), len(b)), dtype=bool)
    if len(pts) == 0 or len(b) == 0:
        return out
    c, s = np.cos(b[:, 4]), np.sin(b[:, 4])
    hl, hw = 0.5 * scale * b[:, 2], 0.5 * scale * b[:, 3]
    rows = max(1, _PREFILTER_BLOCK // len(b))
    for st in range(0, len(pts), rows):
        p = pts[st:st + rows, :2]
        dx = p[:, 0:1] - b[None, :, 0]
        dy = p[:, 1:2] - b[None, :, 1]
        u = dx * c + dy * s
        v = -dx * s + dy * c
        out[st:st + rows] = (np.abs(u) <= hl) & (np.abs(v) <= hw)
    return out


def enlarge_boxes(boxes: ArrayLike, factor_length: float, factor_width: float) -> np.ndarray:
    """Scale column 2 (length) and column 3 (width) about the centre; yaw and extras unchanged.

    Not re-normalised, so the factors always apply to the given columns.
    """
    if not (factor_length > 0 and factor_width > 0):
        raise ValueError(f"enlarge factors must be positive, got {factor_length}, {factor_width}")
    arr = validate_boxes(boxes, allow_extra=True).copy()
    arr[:, 2] *= factor_length
    arr[:, 3] *= factor_width
    return arr


# ----------------------------------------------------------------------------- transforms

def _rot90_matrix(k: int) -> np.ndarray:
    """Exact integer rotation by k * 90 deg counter-clockwise (no cos(pi/2) = 6e-17 noise)."""
    c, s = ((1, 0), (0, 1), (-1, 0), (0, -1))[int(k) % 4]
    return np.array([[c, -s], [s, c]], dtype=np.float64)


_MIRROR_Y = np.array([[1.0, 0.0], [0.0, -1.0]])


def _transform_xy(xy: np.ndarray, lin: np.ndarray, t: Iterable[float]) -> np.ndarray:
    out = np.array(xy, dtype=np.float64, copy=True)
    out[:, :2] = xy[:, :2] @ lin.T + np.asarray(t, dtype=np.float64)
    return out


def _transform(boxes: ArrayLike, lin: np.ndarray, t: Iterable[float]) -> np.ndarray:
    """The one box-transform path: x' = lin @ x + t for an orthogonal 2x2 `lin` (rotation or
    reflection). Sizes are kept, the length direction is mapped by `lin`, then normalised."""
    arr = validate_boxes(boxes, allow_extra=True)
    out = _transform_xy(arr, lin, t)
    d = np.stack([np.cos(arr[:, 4]), np.sin(arr[:, 4])], axis=1) @ lin.T
    out[:, 4] = np.arctan2(d[:, 1], d[:, 0])
    return normalize_boxes(out)


def _as_pose2d(pose: Pose2D | ArrayLike) -> Pose2D:
    if isinstance(pose, Pose2D):
        return pose
    m = np.asarray(pose, dtype=np.float64)
    if m.shape == (4, 4):
        return Pose2D.from_matrix(m)
    raise ValueError(f"pose must be a geometry.frames.Pose2D or a 4x4 matrix, got {type(pose).__name__} {m.shape}")


def transform_boxes(boxes: ArrayLike, pose: Pose2D | ArrayLike) -> np.ndarray:
    """Boxes given in frame b, mapped into frame a by pose T_a_b (a Pose2D, or a 4x4 matrix whose
    ground-plane part is used). Centres go through `pose.apply_xy`, yaw gains pose.yaw, and the
    result is normalised. Extra columns (scores) pass through; they are not rotated."""
    p = _as_pose2d(pose)
    c, s = math.cos(p.yaw), math.sin(p.yaw)
    return _transform(boxes, np.array([[c, -s], [s, c]]), (p.x, p.y))


def mirror_boxes_y(boxes: ArrayLike) -> np.ndarray:
    """Mirror about the x axis (y -> -y, yaw -> -yaw): the left-right flip used by augmentation."""
    return _transform(boxes, _MIRROR_Y, (0.0, 0.0))


def rotate_boxes_90(boxes: ArrayLike, k: int) -> np.ndarray:
    """Rotate about the origin by k * 90 deg counter-clockwise (any integer k; exact)."""
    return _transform(boxes, _rot90_matrix(k), (0.0, 0.0))


def mirror_points_y(points: ArrayLike) -> np.ndarray:
    """The point counterpart of `mirror_boxes_y` on (P, >=2) arrays; extra columns pass through."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"points must have shape (P, >=2), got {pts.shape}")
    return _transform_xy(pts, _MIRROR_Y, (0.0, 0.0))


def rotate_points_90(points: ArrayLike, k: int) -> np.ndarray:
    """The point counterpart of `rotate_boxes_90` on (P, >=2) arrays; extra columns pass through."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"points must have shape (P, >=2), got {pts.shape}")
    return _transform_xy(pts, _rot90_matrix(k), (0.0, 0.0))


def boxes_range_azimuth(boxes: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Ground range and azimuth of the box centres (radar frame), via geometry.frames.range_azimuth."""
    b = validate_boxes(boxes, allow_extra=True)
    return range_azimuth(b[:, 0], b[:, 1])
