"""Display shapes of a predicted box's uncertainty, in metres in the radar frame.

One implementation for every viewer: the rerun recordings (detector/rerun_view.py) and the label
tool's predictions layer both draw these polylines, so the two always show the same thing.

The uncertainty of a prediction has the DESIGN.md form (var_x, cov_xy, var_y, sigma_length,
sigma_width, sigma_yaw):
- the k-sigma position region is the Mahalanobis ellipse d^2 = k^2 of the 2x2 covariance, drawn
  from its eigen-decomposition (semi-axes k * sqrt(eigenvalue) along the eigenvectors);
- the yaw wedge is the fan yaw +- sigma_yaw around the box's length axis, drawn on both ends,
  since a BEV box has no front (yaw and yaw + pi are the same box);
- the size outlines are the box with length and width shrunk / grown by one sigma, and the size
  band is the region between them, as one thick stroke per box edge.

Viewers draw with a visible minimum (MIN_ELLIPSE_SEMI_AXIS_M, MIN_WEDGE_HALF_ANGLE_RAD,
MIN_BAND_HALF_WIDTH_M): a 0.1 m position sigma is a 0.2 m ellipse, a dot at a view of the whole
field, so a display shape is never drawn smaller than these (the numbers stay true in the panels).

numpy only; corners come from geometry.boxes. Every shape is a closed polyline (first point
repeated at the end) so it can be drawn as a single line strip.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from geometry.boxes import box_corners, validate_boxes

__all__ = [
    "UNCERTAINTY_COLUMNS", "MIN_SIZE_M", "covariance_matrix", "validate_covariance",
    "covariance_ellipse", "ellipse_axes", "yaw_wedge", "size_outlines", "closed_box_outlines",
    "validate_uncertainty", "PredictionShapes", "prediction_shapes", "size_band",
    "MIN_ELLIPSE_SEMI_AXIS_M", "MIN_WEDGE_HALF_ANGLE_RAD", "MIN_BAND_HALF_WIDTH_M", "MINIMUMS_TEXT",
]

UNCERTAINTY_COLUMNS = ("var_x", "cov_xy", "var_y", "sigma_length", "sigma_width", "sigma_yaw")
MIN_SIZE_M = 1e-3
"""Smallest side of an inner size outline: a box shrunk by more than its size stays visible."""

MIN_ELLIPSE_SEMI_AXIS_M = 0.4
"""Displayed k-sigma ellipses have semi-axes of at least k times this (1-sigma >= 0.8 m across)."""
MIN_WEDGE_HALF_ANGLE_RAD = math.radians(4.0)
"""Displayed yaw wedges open at least +-4 deg, so a 1 deg sigma is not a single line."""
MIN_BAND_HALF_WIDTH_M = 0.2
"""Displayed size bands are at least 0.4 m wide on every edge."""
MINIMUMS_TEXT = (f"ellipse {2 * MIN_ELLIPSE_SEMI_AXIS_M:g} m across per sigma, "
                 f"yaw wedge +-{math.degrees(MIN_WEDGE_HALF_ANGLE_RAD):g} deg, "
                 f"size band {2 * MIN_BAND_HALF_WIDTH_M:g} m wide")
"""The display minimums in words, for legends."""

# Relative tolerance for symmetry and for eigenvalues slightly below zero (float rounding).
_PSD_RTOL = 1e-9


def covariance_matrix(var_x: float, cov_xy: float, var_y: float) -> np.ndarray:
    """The (2, 2) position covariance from its three stored entries."""
    return np.array([[var_x, cov_xy], [cov_xy, var_y]], dtype=np.float64)


def validate_covariance(cov: ArrayLike, what: str = "covariance") -> np.ndarray:
    """Return `cov` as a float64 (2, 2) symmetric PSD matrix, or raise ValueError naming the problem."""
    c = np.asarray(cov, dtype=np.float64)
    if c.shape != (2, 2):
        raise ValueError(f"{what} must have shape (2, 2), got {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError(f"{what} contains non-finite values: {c.tolist()}")
    scale = max(float(np.abs(c).max()), np.finfo(np.float64).tiny)
    if abs(c[0, 1] - c[1, 0]) > _PSD_RTOL * scale:
        raise ValueError(f"{what} is not symmetric: {c.tolist()}")
    c = 0.5 * (c + c.T)
    lam = np.linalg.eigvalsh(c)
    if lam[0] < -_PSD_RTOL * scale:
        raise ValueError(f"{what} is not positive semi-definite (eigenvalues {lam.tolist()}): "
                         f"need var_x >= 0, var_y >= 0 and cov_xy^2 <= var_x * var_y")
    return c


def _eig(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (ascending, clipped at 0) and eigenvectors (columns) of a validated covariance."""
    lam, vec = np.linalg.eigh(cov)
    return np.maximum(lam, 0.0), vec


def _check_positive(value: float, what: str, allow_zero: bool = False) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        need = "a finite number >= 0" if allow_zero else "a finite number > 0"
        raise ValueError(f"{what} must be {need}, got {value!r}")
    return v


def _check_count(n: int, what: str, least: int) -> int:
    if int(n) != n or n < least:
        raise ValueError(f"{what} must be an integer >= {least}, got {n!r}")
    return int(n)


def _check_centre(center: ArrayLike) -> np.ndarray:
    c = np.asarray(center, dtype=np.float64)
    if c.shape != (2,):
        raise ValueError(f"ellipse centre must have shape (2,), got {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError(f"ellipse centre is not finite: {c.tolist()}")
    return c


def covariance_ellipse(center: ArrayLike, cov: ArrayLike, k_sigma: float, n: int = 64,
                       min_semi_axis: float = 0.0) -> np.ndarray:
    """(n + 1, 2) closed polyline of the k-sigma ellipse {p : (p - c)^T cov^-1 (p - c) = k^2}.

    Points are center + V diag(k sqrt(lambda)) [cos t, sin t] for n angles t evenly spaced over
    a full turn (V, lambda: eigenvectors and eigenvalues of cov), and the first point again. A
    singular covariance gives a degenerate (flat or point) ellipse, which is still well defined.
    min_semi_axis (metres, for display): each semi-axis is at least k * min_semi_axis, so a
    small ellipse keeps its orientation but stays visible.
    """
    c = _check_centre(center)
    cv = validate_covariance(cov)
    k = _check_positive(k_sigma, "k_sigma")
    n = _check_count(n, "n", 3)
    lam, vec = _eig(cv)
    semi = k * np.maximum(np.sqrt(lam), _check_positive(min_semi_axis, "min_semi_axis", allow_zero=True))
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    unit = np.stack([np.cos(t), np.sin(t)], axis=0)                 # (2, n)
    pts = c[:, None] + vec @ (semi[:, None] * unit)                  # (2, n)
    pts = pts.T
    return np.vstack([pts, pts[:1]])


def ellipse_axes(cov: ArrayLike) -> tuple[float, float, float]:
    """(major, minor, angle) of the 1-sigma ellipse: semi-axes sqrt(eigenvalues), and the major
    axis direction counter-clockwise from +x, in [-pi/2, pi/2) (an axis has no sign).

    For an isotropic covariance every direction is a major axis; the angle is then 0.
    """
    cv = validate_covariance(cov)
    lam, vec = _eig(cv)
    major, minor = math.sqrt(lam[1]), math.sqrt(lam[0])
    if lam[1] - lam[0] <= _PSD_RTOL * max(lam[1], np.finfo(np.float64).tiny):
        return major, minor, 0.0
    angle = math.atan2(vec[1, 1], vec[0, 1])
    angle = (angle + 0.5 * math.pi) % math.pi - 0.5 * math.pi
    if angle >= 0.5 * math.pi:
        angle -= math.pi
    return major, minor, angle


def _one_box(box: ArrayLike) -> np.ndarray:
    b = validate_boxes(np.asarray(box, dtype=np.float64).reshape(1, -1)[:, :5], "box")
    return b[0]


def yaw_wedge(box: ArrayLike, sigma_yaw: float, radius: float | None = None, n: int = 16,
              min_half_angle: float = 0.0) -> np.ndarray:
    """(2n + 3, 2) closed polyline of the +-1-sigma yaw fan around the box's length axis.

    From the box centre, out to an arc of `radius` spanning yaw - sigma_yaw .. yaw + sigma_yaw
    (n points), back to the centre, then the same on the opposite end (yaw + pi), and back to
    the centre. Both ends are drawn because a BEV box has no front. sigma_yaw is clipped to
    pi/2, where the two fans meet and cover the full circle. radius defaults to 0.75 * length,
    so the fan reaches past the box's ends. min_half_angle (radians, for display): the fan opens
    at least this much either side.
    """
    b = _one_box(box)
    s = max(_check_positive(sigma_yaw, "sigma_yaw", allow_zero=True),
            _check_positive(min_half_angle, "min_half_angle", allow_zero=True))
    s = min(s, 0.5 * math.pi)
    r = 0.75 * b[2] if radius is None else _check_positive(radius, "radius")
    n = _check_count(n, "n", 2)
    c = b[:2]
    parts = [c[None, :]]
    for end in (0.0, math.pi):
        a = b[4] + end + np.linspace(-s, s, n)
        parts.append(c + r * np.stack([np.cos(a), np.sin(a)], axis=1))
        parts.append(c[None, :])
    return np.vstack(parts)


def closed_box_outlines(boxes: ArrayLike) -> np.ndarray:
    """(N, 5, 2) closed outlines of boxes (N, >=5): the four corners of geometry.boxes.box_corners
    and the first again."""
    b = validate_boxes(boxes, allow_extra=True)
    corners = box_corners(b[:, :5])
    return np.concatenate([corners, corners[:, :1]], axis=1)


def size_outlines(box: ArrayLike, sigma_length: float, sigma_width: float) -> tuple[np.ndarray, np.ndarray]:
    """(inner, outer): (5, 2) closed outlines of the box with length -/+ sigma_length and width
    -/+ sigma_width, same centre and yaw. Inner sides never go below MIN_SIZE_M."""
    b = _one_box(box)
    sl = _check_positive(sigma_length, "sigma_length", allow_zero=True)
    sw = _check_positive(sigma_width, "sigma_width", allow_zero=True)
    inner = b.copy()
    outer = b.copy()
    inner[2], inner[3] = max(b[2] - sl, MIN_SIZE_M), max(b[3] - sw, MIN_SIZE_M)
    outer[2], outer[3] = b[2] + sl, b[3] + sw
    both = closed_box_outlines(np.stack([inner, outer]))
    return both[0], both[1]


def size_band(box: ArrayLike, sigma_length: float, sigma_width: float,
              min_half_width: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(edges (4, 2, 2), half_widths (4,)): the +-1-sigma size band as one thick stroke per box
    edge, the region swept between size_outlines' inner and outer outline.

    Each edge of the nominal box moves by sigma / 2 either way (length +- sigma_length moves
    both ends by sigma_length / 2), so a stroke of half-width sigma / 2 centred on the edge
    covers the band; the two end edges (across the box) get sigma_length / 2, the two sides
    sigma_width / 2, at least min_half_width. Each stroke is lengthened by its neighbours'
    half-width at both ends so the corners are covered. Edges in box_corners order.
    """
    b = _one_box(box)
    sl = _check_positive(sigma_length, "sigma_length", allow_zero=True)
    sw = _check_positive(sigma_width, "sigma_width", allow_zero=True)
    floor = _check_positive(min_half_width, "min_half_width", allow_zero=True)
    h_end, h_side = max(0.5 * sl, floor), max(0.5 * sw, floor)
    c = box_corners(b.reshape(1, 5))[0]                      # CCW from (-l/2, -w/2)
    edges = np.stack([c, np.roll(c, -1, axis=0)], axis=1)    # (4, 2, 2): 0-1 side, 1-2 end, 2-3 side, 3-0 end
    half = np.array([h_side, h_end, h_side, h_end])
    grow = np.array([h_end, h_side, h_end, h_side])          # the perpendicular neighbours' half-width
    d = edges[:, 1] - edges[:, 0]
    u = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), np.finfo(np.float64).tiny)
    edges = np.stack([edges[:, 0] - grow[:, None] * u, edges[:, 1] + grow[:, None] * u], axis=1)
    return edges, half


def validate_uncertainty(unc: ArrayLike, n_boxes: int, what: str = "prediction uncertainty") -> np.ndarray:
    """Return `unc` as float64 (M, 6) in UNCERTAINTY_COLUMNS order, or raise ValueError naming
    the problem (shape, row count, non-finite values, negative sigmas, non-PSD covariance)."""
    u = np.asarray(unc, dtype=np.float64)
    if u.size == 0 and n_boxes == 0:
        return np.zeros((0, 6))
    if u.ndim != 2 or u.shape[1] != 6:
        raise ValueError(f"{what} must have shape (M, 6) {UNCERTAINTY_COLUMNS}, got {u.shape}")
    if len(u) != n_boxes:
        raise ValueError(f"{what} has {len(u)} rows for {n_boxes} predictions")
    if not np.isfinite(u).all():
        bad = int(np.nonzero(~np.isfinite(u).all(axis=1))[0][0])
        raise ValueError(f"{what} contains non-finite values (row {bad}: {u[bad].tolist()})")
    if (u[:, 3:] < 0).any():
        bad = int(np.nonzero((u[:, 3:] < 0).any(axis=1))[0][0])
        raise ValueError(f"{what} has a negative sigma (row {bad}: {u[bad].tolist()})")
    for i, row in enumerate(u):
        validate_covariance(covariance_matrix(row[0], row[1], row[2]), f"{what} position covariance of row {i}")
    return u


@dataclass
class PredictionShapes:
    """Per-prediction closed polylines (metres, radar frame), one array per prediction."""

    boxes: list[np.ndarray]
    ellipse_1sigma: list[np.ndarray]
    ellipse_2sigma: list[np.ndarray]
    yaw_wedge: list[np.ndarray]
    size_inner: list[np.ndarray]
    size_outer: list[np.ndarray]
    size_band: list[tuple[np.ndarray, np.ndarray]]   # size_band's (edges (4, 2, 2), half-widths (4,))


def prediction_shapes(boxes: ArrayLike, unc: ArrayLike, n_ellipse: int = 64, n_wedge: int = 16,
                      visible: bool = False, wedge_reach: float | None = None) -> PredictionShapes:
    """Every display shape of M predictions: boxes (M, >=5), unc (M, 6) as validate_uncertainty.
    visible: apply the display minimums (MIN_*); False draws the sigmas exactly. wedge_reach: the
    yaw wedge reaches this far past the box's ends (None: yaw_wedge's default radius)."""
    b = validate_boxes(boxes, "prediction boxes", allow_extra=True)
    u = validate_uncertainty(unc, len(b))
    out = PredictionShapes([], [], [], [], [], [], [])
    outlines = closed_box_outlines(b)
    e_min = MIN_ELLIPSE_SEMI_AXIS_M if visible else 0.0
    w_min = MIN_WEDGE_HALF_ANGLE_RAD if visible else 0.0
    for i in range(len(b)):
        cov = covariance_matrix(u[i, 0], u[i, 1], u[i, 2])
        inner, outer = size_outlines(b[i, :5], u[i, 3], u[i, 4])
        radius = None if wedge_reach is None else 0.5 * b[i, 2] + wedge_reach
        out.boxes.append(outlines[i])
        out.ellipse_1sigma.append(covariance_ellipse(b[i, :2], cov, 1.0, n_ellipse, e_min))
        out.ellipse_2sigma.append(covariance_ellipse(b[i, :2], cov, 2.0, n_ellipse, e_min))
        out.yaw_wedge.append(yaw_wedge(b[i, :5], u[i, 5], radius, n_wedge, w_min))
        out.size_inner.append(inner)
        out.size_outer.append(outer)
        out.size_band.append(size_band(b[i, :5], u[i, 3], u[i, 4], MIN_BAND_HALF_WIDTH_M if visible else 0.0))
    return out
