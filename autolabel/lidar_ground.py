"""Steps 1 and 3 of the geometric LiDAR detector (autolabel.lidar_geometric): the ground plane
(seeded RANSAC, least-squares refinement, the prior plane as fallback) and DBSCAN clustering of the
occupied BEV cells above it."""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from autolabel.lidar_geometric_config import GeometricDetectorConfig

__all__ = ["GroundPlane", "remove_ground", "cluster_points", "subsample"]

log = logging.getLogger("autolabel.lidar_geometric")  # the detector logs under one name, whichever part speaks

_KEY = 1 << 32  # packs a BEV cell (i, j), |j| < 2**31, into one int64: i * _KEY + j


@dataclass(frozen=True)
class GroundPlane:
    """z = a x + b y + c in the input frame; `fitted` False when the prior plane was used."""

    a: float
    b: float
    c: float
    fitted: bool

    def height(self, pts: np.ndarray) -> np.ndarray:
        return pts[:, 2] - (self.a * pts[:, 0] + self.b * pts[:, 1] + self.c)

    def z_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        return self.a * np.asarray(x) + self.b * np.asarray(y) + self.c


def subsample(n: int, k: int) -> np.ndarray:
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
        sub = pts[cand[subsample(len(cand), cfg.ransac_max_points)], :3]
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
    # open3d takes seconds to import; the label tool's box fit (review.fit) imports this package
    # and never clusters, so it is imported where DBSCAN runs.
    import open3d as o3d

    centres = np.c_[(cells + 0.5) * cfg.cell_size, np.zeros(len(cells))]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centres))
    lab = np.asarray(pc.cluster_dbscan(cfg.cluster_eps, int(cfg.dbscan_min_points)), dtype=np.int64)
    return lab[inv.reshape(-1)]


