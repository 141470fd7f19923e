"""The geometric LiDAR vehicle detector (issue 4a): ground removal, clustering, L-shape boxes.

No learning, so it is complementary to the learned BEV detector and invariant (up to float
rounding) to the 8 test-time augmentations, which rotate / mirror about the sensor's vertical
axis. The method, its parameters and the score are documented in docs/autolabel.md.

Input: points (P, >=3) x, y, z (extra columns ignored) in a ground-aligned frame whose origin
is the sensor: the LiDAR frame with z up, ground near z = -sensor_height. Output: boxes
(M, 6) cx, cy, length, width, yaw, score in that frame, normalised (length >= width, yaw in
[-pi/2, pi/2)), optionally with z_min, z_max (M, 8).

Steps:
1. Ground: a seeded numpy RANSAC plane (reproducible, unlike open3d's parallel
   segment_plane) on a subsample of the points near the expected ground, refined by least
   squares on its inliers; a tilted plane or one far from the mount's height is replaced by
   the prior plane z = -sensor_height. A point is ground when it lies less than
   `ground_threshold` above the plane.
2. Height band: non-ground points up to `band_max` above the ground (overhanging structures,
   trees and bridges are dropped) and within [min_range, max_range] of the sensor.
3. Clustering: the band's points are binned into `cell_size` BEV cells, and the occupied
   cells' centres are clustered with open3d DBSCAN (eps = `cluster_eps`); each point takes its
   cell's label. Cells instead of points keep DBSCAN's cost bounded (a vehicle covers far
   fewer cells than it has points) and the grid is symmetric under the augmentations.
4. Box per cluster (`fit_cluster_box`): the L-shape fit of Zhang et al. (2017), closeness
   criterion, searched over yaw in [0, pi/2) (coarse grid, then a finer one around the best),
   gives the rectangle's axes; the points' extents along them give the visible rectangle.
   Non-vehicles are rejected by size and height (`_REASONS`). Vehicle-size priors fill what is
   not seen: a dimension shorter than its plausible minimum is set to the prior and extended
   away from the sensor, keeping the visible (near) edge. When that is ambiguous (which
   visible side is the length, which way a side seen broadside continues), the sweep decides:
   a side whose end is cut off by a nearer return (`OcclusionMap`) is the one that may go on,
   and a completion that would cover ground the LiDAR saw (`FreeSpaceMap`) is ruled out.
   A thin face whose cut-off ends continue, through occluders' shadows, into a straight
   structure longer than a vehicle is a wall piece and is rejected (`_line_span`).
5. Fragments: a vehicle that fell apart into several clusters (a roof hit by rings metres
   apart, a side cut by a pole's shadow) is re-assembled: clusters and DBSCAN noise inside an
   accepted box join it and the union is refitted (`GeometricDetector._absorb`); rotated NMS at
   IoU `self_nms_iou` removes what duplicates remain.
6. Score in [0, 1]: geometric mean of a point-count term, a fit term (fraction of points on the
   box boundary) and a size-plausibility term (`_score`).

Bad input (empty, not (P, >=3), no finite point, all points at one spot) gives no boxes and a
logged warning, never an exception; non-finite rows are dropped (warned) and the rest is used.
"""
from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from geometry.boxes import nms_rotated, normalize_boxes, points_in_boxes

__all__ = ["GeometricDetectorConfig", "GroundPlane", "ClusterFit", "GeometricDetector",
           "detect_vehicles", "remove_ground", "cluster_points", "lshape_yaw", "fit_cluster_box",
           "OcclusionMap", "FreeSpaceMap", "SweepContext"]

log = logging.getLogger(__name__)

_HALF_PI = 0.5 * math.pi
_KEY = 1 << 32  # packs a BEV cell (i, j), |j| < 2**31, into one int64: i * _KEY + j

# Why a cluster gives no box of its own (keys of the diagnostics counters).
_REASONS = ("absorbed", "few_points", "too_small", "too_long", "too_wide", "long_thin", "wall_piece",
            "too_low", "too_tall")


@dataclass(frozen=True)
class GeometricDetectorConfig:
    """Parameters of the geometric detector (metres unless named otherwise)."""

    sensor_height: float = 1.95          # ground expected at z = -sensor_height
    min_range: float = 1.5               # ignore returns closer than this (own vehicle)
    max_range: float = 70.0              # beyond the radar grid's reach (about 57 m): ignored
    # ground plane
    ground_threshold: float = 0.2        # a point lower than this above the plane is ground
    ransac_band: float = 0.5             # plane candidates: within this of the prior plane
    ransac_distance: float = 0.1         # RANSAC inlier distance
    ransac_iterations: int = 60
    ransac_max_points: int = 6000        # subsample of candidates given to RANSAC
    ransac_seed: int = 0
    plane_min_normal_z: float = 0.995    # tilt limit (about 5.7 deg) of an accepted plane
    plane_max_offset: float = 0.5        # |plane height - prior| limit at the sensor
    # height band and clustering
    band_max: float = 4.6                # points higher than this above the ground are dropped
    cell_size: float = 0.15              # BEV cell of the clustering
    cluster_eps: float = 0.6             # DBSCAN radius between cell centres
    dbscan_min_points: int = 3           # DBSCAN core cells need this many cells within eps
    # cluster acceptance (observed, before priors)
    min_points: int = 10
    min_extent: float = 0.9              # longest visible side below this: pole, sign, person
    max_length: float = 13.0             # longest visible side above this: wall, guardrail
    max_width: float = 3.0               # shorter visible side above this: building, hedge
    thin_width: float = 0.5              # a visible side this thin ...
    thin_max_length: float = 7.0         # ... and longer than this ...
    tall_vehicle_height: float = 2.4     # ... is a wall or fence unless at least this tall
    line_corridor: float = 0.35          # a thin face with a cut-off end is followed along its
    line_widen: float = 0.02             # line (corridor this wide, widening this per metre)
    line_max_gap: float = 50.0           # across shadows up to this long; a line longer than
                                         # max_length is a wall, not a vehicle side
    min_height: float = 1.2              # guardrails, kerbs, low walls are lower
    max_height: float = 4.3              # taller: building, tree, lamp post
    # fragments inside a vehicle box join it; duplicates left after that are suppressed
    absorb_scale: float = 1.15           # box enlargement for the containment test
    absorb_fraction: float = 0.5         # share of a fragment's points inside the box
    absorb_reach: float = 2.5            # noise points this far beyond a box's ends join it
    absorb_rounds: int = 8               # refits per box at most
    self_nms_iou: float = 0.3            # NMS among this detector's own boxes
    # vehicle-size priors
    length_split: float = 2.5            # a visible side at least this long is the length axis
    min_length: float = 3.4              # a shorter visible length is filled to prior_length
    min_width: float = 1.5               # a narrower visible width is filled to prior_width
    prior_length: float = 4.5
    prior_width: float = 1.85
    # L-shape search
    lshape_coarse_steps: int = 45        # yaw grid over [0, pi/2): 2 deg
    lshape_refine_steps: int = 8         # finer grid over +-1 coarse step: 0.25 deg
    lshape_d0: float = 0.05              # closeness floor (Zhang et al.'s d0), m
    max_fit_points: int = 500            # larger clusters are subsampled (evenly) for the fit
    # score
    score_points_scale: float = 40.0     # s_count = 1 - exp(-n / scale)
    fit_tolerance: float = 0.2           # a point within this of the box boundary fits
    typical_length: tuple[float, float] = (3.4, 6.0)
    typical_width: tuple[float, float] = (1.5, 2.2)
    typical_height: tuple[float, float] = (1.2, 2.2)
    size_softness: tuple[float, float, float] = (2.0, 0.3, 0.8)  # length, width, height

    def __post_init__(self) -> None:
        positive = ("cell_size", "cluster_eps", "ground_threshold", "ransac_distance",
                    "band_max", "max_range", "prior_length", "prior_width", "lshape_d0",
                    "score_points_scale", "fit_tolerance")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"geometric detector {name} must be a positive number, got {v!r}")
        for name in ("lshape_coarse_steps", "ransac_iterations", "ransac_max_points", "min_points",
                     "dbscan_min_points", "max_fit_points"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"geometric detector {name} must be at least 1, got {getattr(self, name)!r}")
        if self.band_max <= self.max_height:
            raise ValueError(f"band_max ({self.band_max}) must exceed max_height ({self.max_height}) "
                             "so that a structure cut by the band top reads as too tall")
        if self.min_range >= self.max_range:
            raise ValueError(f"min_range ({self.min_range}) must be below max_range ({self.max_range})")


@dataclass(frozen=True)
class GroundPlane:
    """z = a x + b y + c in the input frame; `fitted` False when the prior plane was used."""

    a: float
    b: float
    c: float
    fitted: bool

    def height(self, pts: np.ndarray) -> np.ndarray:
        return pts[:, 2] - (self.a * pts[:, 0] + self.b * pts[:, 1] + self.c)

    def z_at(self, x, y):
        return self.a * np.asarray(x) + self.b * np.asarray(y) + self.c


@dataclass
class ClusterFit:
    """The outcome of fitting one cluster: a box (5,) with its score, or why there is none."""

    box: np.ndarray | None
    score: float
    reason: str                 # "ok" or one of _REASONS
    n_points: int
    observed: tuple[float, float] = (0.0, 0.0)   # visible (length, width) before priors
    height: float = 0.0
    filled: tuple[bool, bool] = (False, False)   # (length, width) set from priors
    parts: dict = field(default_factory=dict)    # s_count, s_fit, s_size


# ----------------------------------------------------------------------------- ground

def _subsample(n: int, k: int) -> np.ndarray:
    """Evenly spaced indices (deterministic, so the augmented variants pick the same points)."""
    if n <= k:
        return np.arange(n)
    return np.linspace(0, n - 1, k).astype(np.int64)


def _ransac_plane_inliers(sub: np.ndarray, cfg: GeometricDetectorConfig) -> np.ndarray:
    """Inliers (k, 3) of the best near-horizontal RANSAC plane through `sub` (n, 3).

    Vectorised over hypotheses, with a seeded generator: the same sweep always gives the same
    plane (open3d's segment_plane runs its hypotheses in parallel and is not reproducible), and
    the augmented variants draw the same point triples, so the fit commutes with them.
    """
    rng = np.random.default_rng(cfg.ransac_seed)
    tri = sub[rng.integers(0, len(sub), (int(cfg.ransac_iterations), 3))]     # (I, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = normal / np.maximum(norm, 1e-12)
    ok = (norm[:, 0] > 1e-9) & (np.abs(normal[:, 2]) >= cfg.plane_min_normal_z)  # ground-like only
    normal, p0 = normal[ok], tri[ok, 0]
    if len(normal) == 0:
        return np.zeros((0, 3))
    dist = np.abs(sub @ normal.T - (normal * p0).sum(axis=1))           # (n, I')
    best = int(np.argmax((dist < cfg.ransac_distance).sum(axis=0)))
    return sub[dist[:, best] < cfg.ransac_distance]


def remove_ground(points: np.ndarray, config: GeometricDetectorConfig | None = None
                  ) -> tuple[np.ndarray, np.ndarray, GroundPlane]:
    """(is_ground (P,), height above ground (P,), plane) for finite points (P, >=3).

    RANSAC (seeded, numpy) on the points within `ransac_band` of the prior plane, least-squares
    refinement on the inliers, fallback to the prior plane when the fit is implausible.
    """
    cfg = config or GeometricDetectorConfig()
    pts = np.asarray(points, dtype=np.float64)
    prior = GroundPlane(0.0, 0.0, -cfg.sensor_height, False)
    plane = prior
    cand = np.flatnonzero(np.abs(pts[:, 2] + cfg.sensor_height) < cfg.ransac_band) if len(pts) else np.zeros(0, int)
    if len(cand) >= 50:
        sub = pts[cand[_subsample(len(cand), cfg.ransac_max_points)], :3]
        inl = _ransac_plane_inliers(sub, cfg)
        if len(inl) >= 30:
            A = np.c_[inl[:, 0], inl[:, 1], np.ones(len(inl))]
            (a, b, c), *_ = np.linalg.lstsq(A, inl[:, 2], rcond=None)
            nz = 1.0 / math.sqrt(1.0 + a * a + b * b)
            if nz >= cfg.plane_min_normal_z and abs(c + cfg.sensor_height) <= cfg.plane_max_offset:
                plane = GroundPlane(float(a), float(b), float(c), True)
            else:
                log.debug("ground plane implausible (normal z %.4f, height %.2f); using the prior", nz, c)
    h = plane.height(pts) if len(pts) else np.zeros(0)
    return h < cfg.ground_threshold, h, plane


# ----------------------------------------------------------------------------- clustering

def cluster_points(xy: np.ndarray, config: GeometricDetectorConfig | None = None) -> np.ndarray:
    """(P,) int cluster label per point (-1: noise) from DBSCAN on occupied BEV cells."""
    cfg = config or GeometricDetectorConfig()
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) == 0:
        return np.zeros(0, dtype=np.int64)
    ij = np.floor(xy[:, :2] / cfg.cell_size).astype(np.int64)
    keys, inv = np.unique(ij[:, 0] * _KEY + ij[:, 1], return_inverse=True)
    cells = np.c_[np.floor_divide(keys + _KEY // 2, _KEY), np.mod(keys + _KEY // 2, _KEY) - _KEY // 2]
    import open3d as o3d

    centres = np.c_[(cells + 0.5) * cfg.cell_size, np.zeros(len(cells))]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centres))
    lab = np.asarray(pc.cluster_dbscan(cfg.cluster_eps, int(cfg.dbscan_min_points)), dtype=np.int64)
    return lab[inv.reshape(-1)]


# ----------------------------------------------------------------------------- L-shape

def _closeness(xy: np.ndarray, thetas: np.ndarray, d0: float) -> np.ndarray:
    """Zhang et al.'s closeness criterion for each yaw (higher is better).

    Along each rectangle axis the points are measured from the boundary (min or max) that the
    whole set is closer to (the visible edge); a point's distance is the smaller of its two
    axis distances, floored at d0, and the criterion sums 1 / distance.
    """
    c, s = np.cos(thetas)[None, :], np.sin(thetas)[None, :]
    x, y = xy[:, 0:1], xy[:, 1:2]
    out = []
    for C in (x * c + y * s, -x * s + y * c):
        to_max = C.max(axis=0) - C
        to_min = C - C.min(axis=0)
        use_min = (to_min * to_min).sum(axis=0) <= (to_max * to_max).sum(axis=0)
        out.append(np.where(use_min[None, :], to_min, to_max))
    d = np.maximum(np.minimum(out[0], out[1]), d0)
    return (1.0 / d).sum(axis=0)


def lshape_yaw(xy: np.ndarray, coarse_steps: int = 45, refine_steps: int = 8, d0: float = 0.05) -> float:
    """Yaw in [0, pi/2) of the rectangle axes that best fit the points (closeness criterion).

    A coarse grid of `coarse_steps` yaws over [0, pi/2), then `2 * refine_steps + 1` yaws over
    +-1 coarse step around the best. Both grids are symmetric under 90 deg rotations and
    mirroring, so the fit commutes with the test-time augmentations.
    """
    pts = np.asarray(xy, dtype=np.float64)[:, :2]
    pts = pts - pts.mean(axis=0)
    step = _HALF_PI / coarse_steps
    coarse = np.arange(coarse_steps) * step
    best = coarse[int(np.argmax(_closeness(pts, coarse, d0)))]
    if refine_steps > 0:
        fine = best + np.arange(-refine_steps, refine_steps + 1) * (step / refine_steps)
        best = fine[int(np.argmax(_closeness(pts, fine, d0)))]
    return float(np.mod(best, _HALF_PI))


class OcclusionMap:
    """Nearest non-ground return per azimuth bin, to tell a cut-off side from a real end.

    A visible side of a vehicle ends either at the vehicle's corner (beyond it, in azimuth, the
    sensor sees farther things or nothing) or where something nearer hides the rest (beyond it
    is a nearer return). `ends_occluded` answers that for the two azimuth extremes of a cluster.
    The sensor is at the origin of the points' frame.
    """

    def __init__(self, xy: np.ndarray, bin_deg: float = 0.25, window_bins: int = 4, margin: float = 0.3):
        self.n_bins = int(round(360.0 / bin_deg))
        self.bin = 2.0 * math.pi / self.n_bins
        self.window = int(window_bins)
        self.margin = float(margin)
        self.nearest = np.full(self.n_bins, np.inf)
        xy = np.asarray(xy, dtype=np.float64)
        if len(xy):
            np.minimum.at(self.nearest, self._bins(np.arctan2(xy[:, 1], xy[:, 0])), np.hypot(xy[:, 0], xy[:, 1]))

    def _bins(self, az: np.ndarray) -> np.ndarray:
        return np.floor((np.asarray(az) + math.pi) / self.bin).astype(np.int64) % self.n_bins

    def fraction_shadowed(self, xy: np.ndarray) -> float:
        """Share of the points (n, 2) behind a nearer return (in their own azimuth bin or a
        neighbour): places the sensor could not have seen. 1 for no points."""
        if len(xy) == 0:
            return 1.0
        b = self._bins(np.arctan2(xy[:, 1], xy[:, 0]))
        r = np.hypot(xy[:, 0], xy[:, 1]) - self.margin
        near = np.minimum(np.minimum(self.nearest[b], self.nearest[(b + 1) % self.n_bins]),
                          self.nearest[(b - 1) % self.n_bins])
        return float(np.mean(near < r))

    def ends_occluded(self, xy: np.ndarray) -> tuple[tuple[bool, bool], np.ndarray]:
        """((occluded beyond the clockwise end, beyond the counter-clockwise end), the two end
        points (2, 2)) of a cluster's points (n, 2)."""
        az = np.arctan2(xy[:, 1], xy[:, 0])
        ref = math.atan2(xy[:, 1].mean(), xy[:, 0].mean())
        rel = np.mod(az - ref + math.pi, 2 * math.pi) - math.pi
        ends = (int(np.argmin(rel)), int(np.argmax(rel)))
        out = []
        for end, sign in zip(ends, (-1.0, 1.0)):
            r_end = math.hypot(xy[end, 0], xy[end, 1])
            beyond = az[end] + sign * self.bin * np.arange(1, self.window + 1)
            out.append(bool((self.nearest[self._bins(beyond)] < r_end - self.margin).any()))
        return (out[0], out[1]), xy[list(ends)]


class FreeSpaceMap:
    """BEV cells where the sensor saw the ground: a vehicle box cannot cover them.

    A ray that reached the ground inside a box's footprint passed through where the vehicle's
    body would be, so a hypothesis box over such cells is contradicted by the sweep. Used to
    choose between the ways of completing a partly seen vehicle (`fit_cluster_box`). The grid
    is aligned to the sensor origin, so it commutes with the test-time augmentations.
    """

    def __init__(self, ground_xy: np.ndarray, half_extent: float, cell: float = 0.2, margin: float = 0.3):
        self.cell = float(cell)
        self.margin = float(margin)
        self.n = int(math.ceil(half_extent / self.cell)) + 1      # cells per half axis
        self.hit = np.zeros((2 * self.n, 2 * self.n), dtype=bool)
        i, j = self._index(np.asarray(ground_xy, dtype=np.float64).reshape(-1, 2)[:, 0],
                           np.asarray(ground_xy, dtype=np.float64).reshape(-1, 2)[:, 1])
        ok = (i >= 0) & (i < 2 * self.n) & (j >= 0) & (j < 2 * self.n)
        self.hit[i[ok], j[ok]] = True

    def _index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (np.floor(x / self.cell).astype(np.int64) + self.n,
                np.floor(y / self.cell).astype(np.int64) + self.n)

    def violations(self, box: np.ndarray) -> int:
        """Ground-hit cells inside `box` (cx, cy, length, width, yaw) shrunk by `margin` per side."""
        hl, hw = 0.5 * box[2] - self.margin, 0.5 * box[3] - self.margin
        if hl <= 0 or hw <= 0:
            return 0
        u = np.arange(-hl, hl + 1e-9, 0.5 * self.cell)
        v = np.arange(-hw, hw + 1e-9, 0.5 * self.cell)
        uu, vv = np.meshgrid(u, v, indexing="ij")
        c, s = math.cos(box[4]), math.sin(box[4])
        i, j = self._index(box[0] + c * uu - s * vv, box[1] + s * uu + c * vv)
        ok = (i >= 0) & (i < 2 * self.n) & (j >= 0) & (j < 2 * self.n)
        key = np.unique(i[ok] * (2 * self.n) + j[ok])
        return int(self.hit.reshape(-1)[key].sum())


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
    for p, occ in zip(ends, occluded):
        if not occ:
            continue
        axis = thin_axis if thin_axis is not None else int(np.argmax(np.abs(p - near)))
        cut[axis, int(p[axis] > 0.5 * (lo[axis] + hi[axis]))] = True
    return cut


def _follow(t: np.ndarray, c: np.ndarray, shadowed, cfg: GeometricDetectorConfig) -> float:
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
    for i0, i1 in zip(np.r_[0, breaks + 1], np.r_[breaks, len(t) - 1]):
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
        d_t = np.minimum(np.abs(t - line_t[np.clip(k, 0, len(line_t) - 1)]),
                         np.abs(t - line_t[np.clip(k - 1, 0, len(line_t) - 1)])) if len(line_t) else np.full(len(t), np.inf)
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


@dataclass
class SweepContext:
    """What a cluster fit may consult about the rest of the sweep (all optional)."""

    occlusion: OcclusionMap | None = None     # nearest return per azimuth
    free_space: FreeSpaceMap | None = None    # where the ground was seen
    band_xy: np.ndarray | None = None         # every non-ground point in the height band


def fit_cluster_box(xy: np.ndarray, height: float, config: GeometricDetectorConfig | None = None,
                    context: "SweepContext | None" = None) -> ClusterFit:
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
    if n < cfg.min_points:
        return ClusterFit(None, 0.0, "few_points", n, height=height)
    if height < cfg.min_height:
        return ClusterFit(None, 0.0, "too_low", n, height=height)
    if height > cfg.max_height:
        return ClusterFit(None, 0.0, "too_tall", n, height=height)
    span = np.ptp(xy, axis=0)
    if math.hypot(*span) < cfg.min_extent:  # the longest rotated side is at most the diagonal
        return ClusterFit(None, 0.0, "too_small", n, height=height)
    fit_xy = xy[_subsample(n, cfg.max_fit_points)]
    theta = lshape_yaw(fit_xy, cfg.lshape_coarse_steps, cfg.lshape_refine_steps, cfg.lshape_d0)
    axes = np.array([[math.cos(theta), math.sin(theta)], [-math.sin(theta), math.cos(theta)]])
    proj = xy @ axes.T                                   # (n, 2): coordinates along e1, e2
    lo, hi = proj.min(axis=0), proj.max(axis=0)
    obs = hi - lo
    long_i = int(np.argmax(obs))
    long_obs, short_obs = float(obs[long_i]), float(obs[1 - long_i])
    if long_obs < cfg.min_extent:
        return ClusterFit(None, 0.0, "too_small", n, (long_obs, short_obs), height)
    if long_obs > cfg.max_length:
        return ClusterFit(None, 0.0, "too_long", n, (long_obs, short_obs), height)
    if short_obs > cfg.max_width:
        return ClusterFit(None, 0.0, "too_wide", n, (long_obs, short_obs), height)
    thin = short_obs < cfg.thin_width
    if thin and long_obs > cfg.thin_max_length and height < cfg.tall_vehicle_height:
        return ClusterFit(None, 0.0, "long_thin", n, (long_obs, short_obs), height)
    sensor = np.zeros(2)  # the sensor's projection on the axes: it sits at the origin
    cut = np.zeros((2, 2), dtype=bool)
    occlusion = context.occlusion if context is not None else None
    free_space = context.free_space if context is not None else None
    if occlusion is not None:
        occluded, ends = occlusion.ends_occluded(xy)
        cut = _cut_ends(proj, lo, hi, sensor, ends @ axes.T, occluded, long_i if thin else None)
        if thin and context.band_xy is not None and any(occluded):
            span = _line_span(xy, axes[long_i], cut[long_i], context.band_xy, occlusion, cfg)
            if span > cfg.max_length:
                return ClusterFit(None, 0.0, "wall_piece", n, (long_obs, short_obs), height)
    if long_obs >= cfg.length_split:
        len_first = long_i
    elif thin:
        len_first = long_i if (cut[long_i].any() and long_obs > cfg.typical_width[1]) else 1 - long_i
    elif cut[long_i].any() != cut[1 - long_i].any():
        len_first = long_i if cut[long_i].any() else 1 - long_i
    else:
        len_first = long_i
    len_options = [len_first] if long_obs >= cfg.length_split else [len_first, 1 - len_first]
    # Every completion the priors allow, preferred first; the sweep's free space picks one.
    best = None
    for len_i in len_options:
        wid_i = 1 - len_i
        need = [(axis, prior) for axis, minimum, prior in ((len_i, cfg.min_length, cfg.prior_length),
                                                           (wid_i, cfg.min_width, cfg.prior_width))
                if obs[axis] < minimum]
        mode_lists = [_fill_modes(lo[a], hi[a], sensor[a], *cut[a]) for a, _ in need]
        for modes in itertools.product(*mode_lists):
            blo, bhi = lo.copy(), hi.copy()
            for (axis, prior), mode in zip(need, modes):
                blo[axis], bhi[axis] = _extend(blo[axis], bhi[axis], prior, mode)
            centre = 0.5 * (blo + bhi) @ axes
            yaw = theta if len_i == 0 else theta + _HALF_PI
            cand = np.array([centre[0], centre[1], bhi[len_i] - blo[len_i], bhi[wid_i] - blo[wid_i], yaw])
            bad = free_space.violations(cand) if free_space is not None else 0
            if best is None or bad < best[0]:
                best = (bad, cand, blo, bhi, len_i, (obs[len_i] < cfg.min_length, obs[wid_i] < cfg.min_width))
            if bad == 0 or free_space is None:
                break
        if best[0] == 0 or free_space is None:
            break
    _, cand, lo, hi, len_i, filled = best
    wid_i = 1 - len_i
    length, width = float(cand[2]), float(cand[3])
    box = normalize_boxes(cand[None])[0]
    parts = _score(proj, lo, hi, n, length, width, height, cfg)
    score = (parts["s_count"] * parts["s_fit"] * parts["s_size"]) ** (1.0 / 3.0)
    return ClusterFit(box, float(score), "ok", n, (float(obs[len_i]), float(obs[wid_i])), height,
                      (bool(filled[0]), bool(filled[1])), parts)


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


# ----------------------------------------------------------------------------- the detector

def _clean(points) -> np.ndarray | None:
    """Finite (P, >=3) float64 points, or None (with a warning) when there is nothing usable."""
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        log.warning("LiDAR sweep is not a numeric array (%s): no boxes", exc)
        return None
    if arr.size == 0:
        log.warning("LiDAR sweep is empty: no boxes")
        return None
    if arr.ndim != 2 or arr.shape[1] < 3:
        log.warning("LiDAR sweep must have shape (P, >=3), got %s: no boxes", arr.shape)
        return None
    finite = np.isfinite(arr[:, :3]).all(axis=1)
    if not finite.all():
        bad = int((~finite).sum())
        if bad == len(arr):
            log.warning("LiDAR sweep has no finite point (%d non-finite): no boxes", bad)
            return None
        log.warning("LiDAR sweep has %d non-finite points of %d; they are dropped", bad, len(arr))
        arr = arr[finite]
    if float(np.ptp(arr[:, :3], axis=0).max()) < 1e-3:
        log.warning("LiDAR sweep is degenerate (all %d points at one spot): no boxes", len(arr))
        return None
    return arr


class GeometricDetector:
    """Callable detector: `GeometricDetector(config)(points) -> (M, 6)`; see the module doc.

    `last_diagnostics` holds, after each call, the number of clusters and of rejections by
    reason, and the ground plane used (for logs and the quality report).
    """

    invariant = True  # commutes with the test-time augmentations (autolabel.tta)

    def __init__(self, config: GeometricDetectorConfig | None = None, with_height: bool = False):
        self.config = config or GeometricDetectorConfig()
        self.with_height = with_height
        self.last_diagnostics: dict = {}

    def __call__(self, points) -> np.ndarray:
        return self.detect(points)

    def detect(self, points) -> np.ndarray:
        cfg = self.config
        ncol = 8 if self.with_height else 6
        diag = {"clusters": 0, "boxes": 0, **{r: 0 for r in _REASONS}, "plane": None}
        self.last_diagnostics = diag
        pts = _clean(points)
        if pts is None:
            return np.zeros((0, ncol))
        is_ground, h, plane = remove_ground(pts, cfg)
        diag["plane"] = plane
        rng = np.hypot(pts[:, 0], pts[:, 1])
        keep = (~is_ground) & (h <= cfg.band_max) & (rng >= cfg.min_range) & (rng <= cfg.max_range)
        band = pts[keep]
        hb = h[keep]
        if len(band) == 0:
            return np.zeros((0, ncol))
        labels = cluster_points(band[:, :2], cfg)
        context = SweepContext(OcclusionMap(band[:, :2]),
                               FreeSpaceMap(pts[is_ground & (rng <= cfg.max_range), :2], cfg.max_range),
                               band[:, :2])
        order = np.argsort(labels, kind="stable")
        uniq, starts, counts = np.unique(labels[order], return_index=True, return_counts=True)
        members, fits = [], []
        for lab, st, cnt in zip(uniq, starts, counts):
            if lab < 0:
                continue
            idx = order[st:st + cnt]
            members.append(idx)
            fits.append(fit_cluster_box(band[idx, :2], float(hb[idx].max()), cfg, context))
        diag["clusters"] = len(fits)
        self._absorb(band, hb, members, fits, context, np.flatnonzero(labels < 0))
        rows = []
        for fit in fits:
            if fit.box is None:
                diag[fit.reason] += 1
                continue
            row = [*fit.box, fit.score]
            if self.with_height:
                z0 = float(plane.z_at(fit.box[0], fit.box[1]))
                row += [z0, z0 + fit.height]
            rows.append(row)
        out = np.asarray(rows, dtype=np.float64).reshape(-1, ncol)
        if len(out) > 1:
            out = out[np.sort(nms_rotated(out[:, :5], out[:, 5], cfg.self_nms_iou))]
        diag["boxes"] = len(out)
        log.debug("geometric detector: %s", diag)
        return out

    def _absorb(self, band: np.ndarray, hb: np.ndarray, members: list, fits: list,
                context: SweepContext, noise: np.ndarray) -> None:
        """Merge fragments into the vehicle box that contains them, then refit (in place).

        A vehicle can fall apart into several clusters: a roof seen past an occluder is hit by
        rings metres apart, an occluder's shadow cuts a side. Largest accepted cluster first,
        any other cluster (except walls and tall structures) with at least `absorb_fraction` of
        its points inside the box enlarged by `absorb_scale` joins it, as do DBSCAN's noise
        points (`noise`: their indices) inside it or up to `absorb_reach` beyond its ends (the
        sparse rings on a long side seen at a grazing angle), and the union is refitted;
        repeated while the box keeps growing (at most `absorb_rounds` times).
        """
        cfg = self.config
        absorbable = {"ok", "few_points", "too_small", "too_low"}
        centroids = np.array([band[m, :2].mean(axis=0) for m in members]).reshape(-1, 2)
        free = np.ones(len(noise), dtype=bool)
        order = sorted((i for i, f in enumerate(fits) if f.box is not None), key=lambda i: -fits[i].n_points)
        for i in order:
            if fits[i].box is None:  # absorbed by an earlier box
                continue
            for _ in range(cfg.absorb_rounds):
                box = fits[i].box
                radius = 0.5 * math.hypot(box[2], box[3]) + 2.0
                near = np.flatnonzero(np.hypot(*(centroids - box[:2]).T) < radius)
                take = [j for j in near if j != i and fits[j].reason in absorbable
                        and points_in_boxes(band[members[j], :2], box[None], cfg.absorb_scale).mean()
                        >= cfg.absorb_fraction]
                loose = np.flatnonzero(free)
                grown = box.copy()   # noise may also extend the length (a side at a grazing angle)
                grown[2] += 2.0 * cfg.absorb_reach
                grown[3] *= cfg.absorb_scale
                loose = loose[points_in_boxes(band[noise[loose], :2], grown[None])[:, 0]]
                if not take and not len(loose):
                    break
                union = np.concatenate([members[i], noise[loose]] + [members[j] for j in take])
                refit = fit_cluster_box(band[union, :2], float(hb[union].max()), cfg, context)
                if refit.box is None:
                    break
                fits[i], members[i] = refit, union
                free[loose] = False
                for j in take:
                    fits[j] = ClusterFit(None, 0.0, "absorbed", fits[j].n_points)


def detect_vehicles(points, config: GeometricDetectorConfig | None = None,
                    with_height: bool = False) -> np.ndarray:
    """Vehicle boxes (M, 6) cx, cy, length, width, yaw, score [+ z_min, z_max] of one sweep."""
    return GeometricDetector(config, with_height=with_height).detect(points)
