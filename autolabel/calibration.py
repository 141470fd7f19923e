"""Radar <-> LiDAR spatial calibration from trihedral corner reflectors (paper Sec. 3.2).

The radar measures range and azimuth but no elevation, so only the ground-plane part of the
transform (x, y, yaw) is observable; height, roll and pitch come from the documented mount.
The estimate is `T_radar_lidar` as a Pose2D: LiDAR ground-plane points -> radar frame.

Steps: reflector peaks in the radar's time-averaged polar power, reflector clusters in the
LiDAR sweeps, association seeded by the nominal (CAD) mount, then a least-squares rigid fit
(2D Kabsch/Umeyama without scale) inside a RANSAC loop that rejects outliers.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import maximum_filter
from scipy.spatial import cKDTree

from radar.frames import Pose2D


@dataclass
class CalibrationResult:
    pose: Pose2D                      # T_radar_lidar in the ground plane
    residuals_m: list[float]          # per inlier pair, after the fit
    n_radar: int
    n_lidar: int
    n_inliers: int
    radar_points: np.ndarray = field(repr=False)   # (K, 2) inlier reflector positions, radar frame
    lidar_points: np.ndarray = field(repr=False)   # (K, 2) matching LiDAR positions, LiDAR frame

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.residuals_m)))) if self.residuals_m else float("nan")

    def to_dict(self) -> dict:
        return {"x": self.pose.x, "y": self.pose.y, "yaw": self.pose.yaw,
                "residuals_m": [float(r) for r in self.residuals_m], "rms_m": self.rms_m,
                "n_radar": self.n_radar, "n_lidar": self.n_lidar, "n_inliers": self.n_inliers}


def rigid_fit_2d(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> Pose2D:
    """Least-squares rigid transform (rotation + translation, no scale) with dst ~ T(src)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2 or len(src) < 2:
        raise ValueError(f"rigid_fit_2d needs two (N>=2, 2) arrays of equal shape, got {src.shape} and {dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    cov = (dst - mu_d).T @ ((src - mu_s) * w[:, None])
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    rot = u @ np.diag([1.0, d]) @ vt
    t = mu_d - rot @ mu_s
    return Pose2D(float(t[0]), float(t[1]), math.atan2(rot[1, 0], rot[0, 0]))


def ransac_rigid_2d(radar_xy: np.ndarray, lidar_xy: np.ndarray, init: Pose2D,
                    gate_m: float = 1.5, inlier_m: float = 0.25, seed: int = 0) -> tuple[Pose2D, np.ndarray]:
    """Associate reflectors and fit T_radar_lidar, rejecting outliers.

    Candidate correspondences are every (radar, LiDAR) pair closer than `gate_m` once the LiDAR
    points are mapped with the nominal mount `init`. Every pair of candidate pairs proposes a
    transform; the one with the most one-to-one inliers within `inlier_m` wins and is refined by
    least squares on its inliers. Returns the pose and an (K, 2) array of (radar_idx, lidar_idx).
    """
    radar_xy = np.asarray(radar_xy, dtype=np.float64).reshape(-1, 2)
    lidar_xy = np.asarray(lidar_xy, dtype=np.float64).reshape(-1, 2)
    if len(radar_xy) < 2 or len(lidar_xy) < 2:
        raise ValueError(f"calibration needs at least 2 reflectors seen by each sensor, found radar={len(radar_xy)}, lidar={len(lidar_xy)}")
    guess = init.apply_xy(lidar_xy)
    d = np.linalg.norm(radar_xy[:, None, :] - guess[None, :, :], axis=2)
    cand = np.argwhere(d < gate_m)
    if len(cand) < 2:
        raise ValueError(f"calibration: fewer than 2 radar/LiDAR reflector pairs lie within {gate_m} m of the nominal mount; check the mount or the calibration sequence")

    def inliers_of(pose: Pose2D) -> np.ndarray:
        mapped = pose.apply_xy(lidar_xy)
        tree = cKDTree(mapped)
        dist, j = tree.query(radar_xy, k=1)
        pairs = [(i, jj) for i, (dd, jj) in enumerate(zip(dist, j)) if dd < inlier_m]
        # one-to-one: keep the closest radar point per LiDAR point
        best: dict[int, tuple[float, int]] = {}
        for i, jj in pairs:
            if jj not in best or dist[i] < best[jj][0]:
                best[jj] = (dist[i], i)
        return np.array(sorted((i, jj) for jj, (_, i) in best.items()), dtype=int).reshape(-1, 2)

    best_pose, best_in = init, inliers_of(init)
    combos = list(itertools.combinations(range(len(cand)), 2))
    rng = np.random.default_rng(seed)
    if len(combos) > 2000:
        combos = [combos[i] for i in rng.choice(len(combos), 2000, replace=False)]
    for a, b in combos:
        (ia, ja), (ib, jb) = cand[a], cand[b]
        if ia == ib or ja == jb:
            continue
        pose = rigid_fit_2d(lidar_xy[[ja, jb]], radar_xy[[ia, ib]])
        inl = inliers_of(pose)
        if len(inl) > len(best_in):
            best_pose, best_in = pose, inl
    if len(best_in) < 2:
        raise ValueError("calibration: no consistent set of at least 2 reflector pairs found")
    for _ in range(3):  # refine on the inliers, re-associate
        best_pose = rigid_fit_2d(lidar_xy[best_in[:, 1]], radar_xy[best_in[:, 0]])
        new_in = inliers_of(best_pose)
        if len(new_in) < 2 or np.array_equal(new_in, best_in):
            break
        best_in = new_in
    return best_pose, best_in


def radar_peaks_polar(power_db: np.ndarray, range_m: np.ndarray, azimuth_rad: np.ndarray,
                      min_db: float = -25.0, min_range_m: float = 2.0, neighbourhood: int = 9,
                      max_peaks: int = 40) -> np.ndarray:
    """Strong isolated peaks of a polar dB image -> (K, 2) points (x, y) in the radar frame.

    Each peak is refined to sub-bin accuracy by a parabola through its neighbours in range and
    in azimuth, which is what makes centimetre-level calibration possible from 0.15 m bins.
    """
    img = np.asarray(power_db, dtype=np.float64)
    is_max = (img == maximum_filter(img, size=neighbourhood, mode="nearest")) & (img >= min_db)
    is_max &= (range_m[:, None] >= min_range_m)
    rows, cols = np.nonzero(is_max)
    order = np.argsort(img[rows, cols])[::-1][:max_peaks]
    pts = []
    for r, c in zip(rows[order], cols[order]):
        if r <= 0 or r >= img.shape[0] - 1 or c <= 0 or c >= img.shape[1] - 1:
            continue
        dr = _parabola_offset(img[r - 1, c], img[r, c], img[r + 1, c])
        dc = _parabola_offset(img[r, c - 1], img[r, c], img[r, c + 1])
        rng = np.interp(r + dr, np.arange(len(range_m)), range_m)
        az = np.interp(c + dc, np.arange(len(azimuth_rad)), azimuth_rad)
        pts.append((rng * math.cos(az), rng * math.sin(az)))
    return np.array(pts, dtype=np.float64).reshape(-1, 2)


def _parabola_offset(left: float, mid: float, right: float) -> float:
    den = left - 2 * mid + right
    if den >= 0 or not np.isfinite(den):
        return 0.0
    return float(np.clip(0.5 * (left - right) / den, -0.5, 0.5))


def lidar_reflector_clusters(points: np.ndarray, ground_z: float, min_height: float = 0.25,
                             eps: float = 0.35, min_points: int = 3, max_extent_m: float = 0.6,
                             max_range_m: float = 40.0) -> np.ndarray:
    """Small isolated clusters above the ground -> (K, 2) centres (x, y) in the LiDAR frame.

    A reflector on a thin pole is a compact blob; walls, vehicles and the ground are rejected by
    their extent. Clustering is open3d's DBSCAN.
    """
    import open3d as o3d

    pts = np.asarray(points, dtype=np.float64)[:, :3]
    keep = (pts[:, 2] > ground_z + min_height) & (np.hypot(pts[:, 0], pts[:, 1]) < max_range_m)
    pts = pts[keep]
    if len(pts) < min_points:
        return np.zeros((0, 2))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    labels = np.asarray(pcd.cluster_dbscan(eps=eps, min_points=min_points))
    centres = []
    for lab in np.unique(labels[labels >= 0]):
        p = pts[labels == lab]
        ext = p[:, :2].max(0) - p[:, :2].min(0)
        if np.all(ext <= max_extent_m):
            centres.append(p[:, :2].mean(0))
    return np.array(centres, dtype=np.float64).reshape(-1, 2)
