"""Step 4 of the geometric LiDAR detector (autolabel.lidar_geometric): one oriented vehicle box
per cluster by the L-shape fit (Zhang et al. 2017), vehicle-size priors for what is not seen,
the sweep's occlusion and free space to choose among completions, and the score."""
from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from autolabel.lidar_geometric_config import GeometricDetectorConfig
from autolabel.lidar_ground import subsample
from autolabel.lidar_sweep_maps import FreeSpaceMap, OcclusionMap, SweepContext
from geometry.angles import HALF_PI
from geometry.boxes import normalize_boxes

__all__ = ["ClusterFit", "fit_cluster_box", "lshape_yaw"]

_SENSOR = np.zeros(2)  # the sensor's projection on a cluster's axes: it sits at the origin


@dataclass
class ClusterFit:
    """The outcome of fitting one cluster: a box (5,) with its score, or why there is none."""

    box: np.ndarray | None
    score: float
    reason: str                 # "ok" or one of REASONS
    n_points: int
    observed: tuple[float, float] = (0.0, 0.0)   # visible (length, width) before priors
    height: float = 0.0
    filled: tuple[bool, bool] = (False, False)   # (length, width) set from priors
    parts: dict = field(default_factory=dict)    # s_count, s_fit, s_size




def _closeness(xy: np.ndarray, thetas: np.ndarray, d0: float) -> np.ndarray:
    """Zhang et al.'s closeness criterion for each yaw (higher is better).

    Along each rectangle axis the points are measured from the boundary (min or max) that the
    whole set is closer to (the visible edge); a point's distance is the smaller of its two
    axis distances, floored at d0, and the criterion sums 1 / distance.
    """
    c, s = np.cos(thetas)[None, :], np.sin(thetas)[None, :]
    x, y = xy[:, 0:1], xy[:, 1:2]
    out = []
    for C in (x * c + y * s, -x * s + y * c):   # (n, T); written in place from here on (fewer temporaries)
        to_max = C.max(axis=0) - C
        to_min = np.subtract(C, C.min(axis=0), out=C)
        use_min = (to_min * to_min).sum(axis=0) <= (to_max * to_max).sum(axis=0)
        out.append(np.where(use_min[None, :], to_min, to_max))
    d = np.maximum(np.minimum(out[0], out[1], out=out[0]), d0, out=out[0])
    return np.divide(1.0, d, out=d).sum(axis=0)


def lshape_yaw(xy: np.ndarray, coarse_steps: int = 45, refine_steps: int = 8, d0: float = 0.05) -> float:
    """Yaw in [0, pi/2) of the rectangle axes that best fit the points (closeness criterion).

    A coarse grid of `coarse_steps` yaws over [0, pi/2), then `2 * refine_steps + 1` yaws over
    +-1 coarse step around the best. Both grids are symmetric under 90 deg rotations and
    mirroring, so the fit commutes with the test-time augmentations.
    """
    pts = np.asarray(xy, dtype=np.float64)[:, :2]
    pts = pts - pts.mean(axis=0)
    step = HALF_PI / coarse_steps
    coarse = np.arange(coarse_steps) * step
    best = coarse[int(np.argmax(_closeness(pts, coarse, d0)))]
    if refine_steps > 0:
        fine = best + np.arange(-refine_steps, refine_steps + 1) * (step / refine_steps)
        best = fine[int(np.argmax(_closeness(pts, fine, d0)))]
    return float(np.mod(best, HALF_PI))

def _extend(lo: float, hi: float, size: float, mode: str) -> tuple[float, float]:
    """Grow [lo, hi] to `size`: "up" keeps lo, "down" keeps hi, "both" keeps the middle."""
    if mode == "up":
        return lo, lo + size
    if mode == "down":
        return hi - size, hi
    mid = 0.5 * (lo + hi)
    return mid - 0.5 * size, mid + 0.5 * size


def _fill_modes(lo: float, hi: float, sensor: float, cut_lo: bool, cut_hi: bool) -> list[str]:
    """Ways to complete a dimension, preferred first: away from the sensor (its visible edge is
    the near one) when the sensor's projection lies outside [lo, hi]; otherwise (a side seen
    broadside) toward the end cut off by an occluder, else symmetric, then the others."""
    if sensor <= lo:
        return ["up"]
    if sensor >= hi:
        return ["down"]
    first = "up" if (cut_hi and not cut_lo) else "down" if (cut_lo and not cut_hi) else "both"
    return [first] + [m for m in ("both", "up", "down") if m != first]


def _soft_interval(v: float, lo_hi: tuple[float, float], softness: float) -> float:
    lo, hi = lo_hi
    excess = max(lo - v, 0.0, v - hi)
    return math.exp(-0.5 * (excess / softness) ** 2)


def _cut_ends(proj: np.ndarray, lo: np.ndarray, hi: np.ndarray, sensor: np.ndarray, ends: np.ndarray,
              occluded: tuple[bool, bool], thin_axis: int | None) -> np.ndarray:
    """(2, 2) bool cut[axis, 0 = lo / 1 = hi]: which rectangle edge a cut-off side ends at.

    The visible corner is the near edge on both axes; each azimuth end belongs to the leg
    along which it lies farther from that corner (for a single visible face, its axis)."""
    cut = np.zeros((2, 2), dtype=bool)
    near = np.where(np.abs(sensor - lo) <= np.abs(sensor - hi), lo, hi)
    for p, occ in zip(ends, occluded, strict=True):
        if not occ:
            continue
        axis = thin_axis if thin_axis is not None else int(np.argmax(np.abs(p - near)))
        cut[axis, int(p[axis] > 0.5 * (lo[axis] + hi[axis]))] = True
    return cut


def _follow(t: np.ndarray, c: np.ndarray, shadowed: Callable[[float, float], bool],
            cfg: GeometricDetectorConfig) -> float:
    """How far a line goes on from 0 over along-line distances `t` (> 0, sorted) of the
    corridor's returns, `c` their offsets across the line.

    Pieces (runs without a 0.5 m gap) that run along the line (at least 0.5 m long and three
    times longer than wide; something crossing the line is short and wide) extend it when they
    start within `line_max_gap` of its current end and the LiDAR could not see through the gap
    before them (`shadowed(a, b)`: the gap from a to b lies in an occluder's shadow); other
    pieces are stepped over. A gap the sensor saw through is a real end: cars parked in a row
    have such gaps, a wall behind traffic does not.
    """
    end = 0.0
    if len(t) == 0:
        return end
    breaks = np.flatnonzero(np.diff(t) > 0.5)
    for i0, i1 in zip(np.r_[0, breaks + 1], np.r_[breaks, len(t) - 1], strict=True):
        if t[i0] - end > cfg.line_max_gap:
            break
        length = t[i1] - t[i0]
        if length < 0.5 or length < 3.0 * np.ptp(c[i0:i1 + 1]):
            continue
        if t[i0] - end > 0.5 and not shadowed(end, t[i0]):
            break
        end = t[i1]
    return end


def _line_span(xy: np.ndarray, hint: np.ndarray, cut: np.ndarray, band_xy: np.ndarray,
               occlusion: OcclusionMap, cfg: GeometricDetectorConfig) -> float:
    """Length of the straight structure a thin face belongs to, followed through its cut ends.

    A wall seen behind traffic falls apart into face-like pieces whose ends are cut by the
    vehicles' shadows; behind each shadow the same line goes on. The face's line is its
    principal axis (oriented like `hint`, so `cut` = (low end cut, high end cut) refers to
    it). From each cut end, returns within `line_corridor` of the line (widening by
    `line_widen` per metre, for the direction's error) are followed outward (`_follow`).
    Uncut ends are real ends and are not followed.
    """
    m = xy.mean(axis=0)
    _, vec = np.linalg.eigh(np.cov((xy - m).T))
    d = vec[:, 1] if np.dot(vec[:, 1], hint) >= 0 else -vec[:, 1]
    nrm = np.array([-d[1], d[0]])
    a_piece = (xy - m) @ d
    lo, hi = float(a_piece.min()), float(a_piece.max())
    rel = band_xy - m
    along, across = rel @ d, rel @ nrm
    beyond = np.maximum(np.maximum(along - hi, lo - along), 0.0)
    on_line = np.abs(across) < cfg.line_corridor + cfg.line_widen * beyond
    line_t = np.sort(along[on_line])

    def shadowed_between(a: float, b: float) -> bool:
        t = np.arange(a + 0.25, b, 0.25)
        # where the line itself was seen (a short piece crossing or lying on it) is no gap
        k = np.searchsorted(line_t, t)
        d_t = (np.minimum(np.abs(t - line_t[np.clip(k, 0, len(line_t) - 1)]),
                          np.abs(t - line_t[np.clip(k - 1, 0, len(line_t) - 1)])) if len(line_t)
               else np.full(len(t), np.inf))
        t = t[d_t > 0.2]
        return occlusion.fraction_shadowed(m + t[:, None] * d) >= 0.9

    end, start = hi, lo
    if cut[1]:
        sel = on_line & (along > hi)
        o = np.argsort(along[sel])
        end = hi + _follow(along[sel][o] - hi, across[sel][o],
                           lambda a, b: shadowed_between(hi + a, hi + b), cfg)
    if cut[0]:
        sel = on_line & (along < lo)
        o = np.argsort(-along[sel])
        start = lo - _follow(lo - along[sel][o], across[sel][o],
                             lambda a, b: shadowed_between(lo - b, lo - a), cfg)
    return float(end - start)


def fit_cluster_box(xy: np.ndarray, height: float, config: GeometricDetectorConfig | None = None,
                    context: SweepContext | None = None) -> ClusterFit:
    """Fit one oriented vehicle box to a cluster's BEV points (n, 2), sensor at the origin;
    `height` is the cluster's top above the ground, `occlusion` (optional) the sweep's map of
    nearest returns. Returns the box with its score, or the reason it is not a vehicle.

    Which visible side is the length: one at least `length_split` long is. Shorter ones: a
    single thin face is a front or rear (the width) unless it is cut off by an occluder and
    wider than a car; of two short legs, the one cut off by an occluder is the length, else
    the longer one.
    """
    cfg = config or GeometricDetectorConfig()
    xy = np.asarray(xy, dtype=np.float64)[:, :2]
    n = len(xy)
    reason = _reject_cluster(xy, height, cfg)
    if reason:
        return ClusterFit(None, 0.0, reason, n, height=height)
    ext = _extent(xy, cfg)
    observed = (ext.long_obs, ext.short_obs)
    reason = _reject_extent(ext, height, cfg)
    if reason:
        return ClusterFit(None, 0.0, reason, n, observed, height)
    cut, reason = _cut_sides(xy, ext, context, cfg)
    if reason:
        return ClusterFit(None, 0.0, reason, n, observed, height)
    free_space = context.free_space if context is not None else None
    cand, lo, hi, len_i, filled = _best_completion(ext, cut, _length_axes(ext, cut, cfg), free_space, cfg)
    wid_i = 1 - len_i
    length, width = float(cand[2]), float(cand[3])
    box = normalize_boxes(cand[None])[0]
    parts = _score(ext.proj, lo, hi, n, length, width, height, cfg)
    score = (parts["s_count"] * parts["s_fit"] * parts["s_size"]) ** (1.0 / 3.0)
    return ClusterFit(box, float(score), "ok", n, (float(ext.obs[len_i]), float(ext.obs[wid_i])), height,
                      (bool(filled[0]), bool(filled[1])), parts)


@dataclass
class _Extent:
    """A cluster's points on the axes of its L-shape fit; the sensor sits at the origin."""

    theta: float
    axes: np.ndarray      # (2, 2): rows e1, e2
    proj: np.ndarray      # (n, 2): coordinates along e1, e2
    lo: np.ndarray        # (2,)
    hi: np.ndarray        # (2,)
    long_i: int           # the axis of the longer visible extent

    @property
    def obs(self) -> np.ndarray:
        return self.hi - self.lo

    @property
    def long_obs(self) -> float:
        return float(self.obs[self.long_i])

    @property
    def short_obs(self) -> float:
        return float(self.obs[1 - self.long_i])

    def thin(self, cfg: GeometricDetectorConfig) -> bool:
        """A single visible face (front, rear or side), not an L."""
        return self.short_obs < cfg.thin_width


def _reject_cluster(xy: np.ndarray, height: float, cfg: GeometricDetectorConfig) -> str | None:
    """Why a cluster cannot be a vehicle before any fit (too few points, too low or tall, too small)."""
    if len(xy) < cfg.min_points:
        return "few_points"
    if height < cfg.min_height:
        return "too_low"
    if height > cfg.max_height:
        return "too_tall"
    # the longest rotated side is at most the diagonal (np.ptp per column: numpy reduces an (n, 2)
    # array along its rows several times slower)
    if math.hypot(np.ptp(xy[:, 0]), np.ptp(xy[:, 1])) < cfg.min_extent:
        return "too_small"
    return None


def _extent(xy: np.ndarray, cfg: GeometricDetectorConfig) -> _Extent:
    """The L-shape axes (on a subsample) and the points' extent along them."""
    fit_xy = xy[subsample(len(xy), cfg.max_fit_points)]
    theta = lshape_yaw(fit_xy, cfg.lshape_coarse_steps, cfg.lshape_refine_steps, cfg.lshape_d0)
    axes = np.array([[math.cos(theta), math.sin(theta)], [-math.sin(theta), math.cos(theta)]])
    proj = xy @ axes.T
    lo, hi = proj.min(axis=0), proj.max(axis=0)
    return _Extent(theta, axes, proj, lo, hi, int(np.argmax(hi - lo)))


def _reject_extent(ext: _Extent, height: float, cfg: GeometricDetectorConfig) -> str | None:
    """Why the visible rectangle is no vehicle (too small, long or wide; a long thin low face)."""
    long_obs, short_obs = ext.long_obs, ext.short_obs
    if long_obs < cfg.min_extent:
        return "too_small"
    if long_obs > cfg.max_length:
        return "too_long"
    if short_obs > cfg.max_width:
        return "too_wide"
    if ext.thin(cfg) and long_obs > cfg.thin_max_length and height < cfg.tall_vehicle_height:
        return "long_thin"
    return None


def _cut_sides(xy: np.ndarray, ext: _Extent, context: SweepContext | None,
               cfg: GeometricDetectorConfig) -> tuple[np.ndarray, str | None]:
    """(cut (2, 2), reason): which rectangle edges a nearer return cuts off, and "wall_piece" when a
    thin face continues through occluders' shadows into a structure longer than a vehicle."""
    cut = np.zeros((2, 2), dtype=bool)
    occlusion = context.occlusion if context is not None else None
    if context is None or occlusion is None:
        return cut, None
    thin = ext.thin(cfg)
    occluded, ends = occlusion.ends_occluded(xy)
    cut = _cut_ends(ext.proj, ext.lo, ext.hi, _SENSOR, ends @ ext.axes.T, occluded, ext.long_i if thin else None)
    if thin and context.band_xy is not None and any(occluded):
        span = _line_span(xy, ext.axes[ext.long_i], cut[ext.long_i], context.band_xy, occlusion, cfg)
        if span > cfg.max_length:
            return cut, "wall_piece"
    return cut, None


def _length_axes(ext: _Extent, cut: np.ndarray, cfg: GeometricDetectorConfig) -> list[int]:
    """The axes that may be the length, preferred first (see fit_cluster_box)."""
    long_i = ext.long_i
    if ext.long_obs >= cfg.length_split:
        return [long_i]
    if ext.thin(cfg):
        len_first = long_i if (cut[long_i].any() and ext.long_obs > cfg.typical_width[1]) else 1 - long_i
    elif cut[long_i].any() != cut[1 - long_i].any():
        len_first = long_i if cut[long_i].any() else 1 - long_i
    else:
        len_first = long_i
    return [len_first, 1 - len_first]


def _best_completion(ext: _Extent, cut: np.ndarray, len_options: list[int], free_space: FreeSpaceMap | None,
                     cfg: GeometricDetectorConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, tuple]:
    """Every completion the priors allow, preferred first; the sweep's free space picks one.

    Returns (box (5,), lo, hi, length axis, (length filled, width filled)) of the first completion
    that covers no seen ground, else of the one that covers least."""
    obs, lo, hi = ext.obs, ext.lo, ext.hi
    best = None
    for len_i in len_options:
        wid_i = 1 - len_i
        need = [(axis, prior) for axis, minimum, prior in ((len_i, cfg.min_length, cfg.prior_length),
                                                           (wid_i, cfg.min_width, cfg.prior_width))
                if obs[axis] < minimum]
        mode_lists = [_fill_modes(lo[a], hi[a], _SENSOR[a], *cut[a]) for a, _ in need]
        for modes in itertools.product(*mode_lists):
            blo, bhi = lo.copy(), hi.copy()
            for (axis, prior), mode in zip(need, modes, strict=True):
                blo[axis], bhi[axis] = _extend(blo[axis], bhi[axis], prior, mode)
            centre = 0.5 * (blo + bhi) @ ext.axes
            yaw = ext.theta if len_i == 0 else ext.theta + HALF_PI
            cand = np.array([centre[0], centre[1], bhi[len_i] - blo[len_i], bhi[wid_i] - blo[wid_i], yaw])
            bad = free_space.violations(cand) if free_space is not None else 0
            if best is None or bad < best[0]:
                best = (bad, cand, blo, bhi, len_i, (obs[len_i] < cfg.min_length, obs[wid_i] < cfg.min_width))
            if bad == 0 or free_space is None:
                break
        assert best is not None  # itertools.product of no lists still yields one empty tuple
        if best[0] == 0 or free_space is None:
            break
    assert best is not None
    return best[1:]


def _score(proj: np.ndarray, lo: np.ndarray, hi: np.ndarray, n: int, length: float, width: float,
           height: float, cfg: GeometricDetectorConfig) -> dict:
    """The three score terms, each in [0, 1].

    s_count = 1 - exp(-n / score_points_scale): few returns, little evidence.
    s_fit   = fraction of points within fit_tolerance of the box boundary: LiDAR sees surfaces,
              so a vehicle's points lie on its edges; a bush or a crowd fills the inside.
    s_size  = product over length, width, height of exp(-excess^2 / (2 softness^2)), excess
              being the distance outside the typical interval (0 inside it).
    """
    d = np.minimum(proj - lo, hi - proj).min(axis=1)
    s_fit = float(np.mean(d <= cfg.fit_tolerance))
    s_count = 1.0 - math.exp(-n / cfg.score_points_scale)
    sl, sw, sh = cfg.size_softness
    s_size = (_soft_interval(length, cfg.typical_length, sl) * _soft_interval(width, cfg.typical_width, sw)
              * _soft_interval(height, cfg.typical_height, sh))
    return {"s_count": s_count, "s_fit": s_fit, "s_size": s_size}


