"""Automatic radar <-> LiDAR clock-offset estimation (beyond the paper's manual offset).

The LiDAR clock reads `t_lidar = t_radar + offset`. For a candidate offset, LiDAR points of
objects are moved to the instant of a radar frame using the object's velocity (estimated by
tracking LiDAR clusters across sweeps), and the radar BEV response is read at the moved points.
The offset that maximises the summed response over the drive wins. Motion makes the offset
observable: with nothing moving relative to the sensors every candidate scores the same, the
curve is flat, and the confidence says so.

Confidence in [0, 1] combines how far the peak stands above the curve's spread (a peak that
stands out by several standard deviations is trustworthy) with how much relative motion was
seen: `confidence = clip((prominence - 2) / 6, 0, 1) * clip(motion / motion_ref, 0, 1)`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from radar.grid import BEVGrid


@dataclass
class ObjectPoints:
    """Non-ground LiDAR points of one sweep in the radar frame with per-point times and velocities."""

    xy: np.ndarray          # (P, 2) radar frame
    t: np.ndarray           # (P,) LiDAR clock
    v: np.ndarray           # (P, 2) velocity in the radar frame, m/s


@dataclass
class SyncResult:
    offset_s: float
    confidence: float
    prominence: float
    motion_m_s: float
    offsets_s: np.ndarray = field(repr=False)
    scores: np.ndarray = field(repr=False)

    def to_dict(self) -> dict:
        return {"offset_s": self.offset_s, "confidence": self.confidence,
                "prominence": self.prominence, "motion_m_s": self.motion_m_s}


def cluster_velocities(sweeps_xy: list[np.ndarray], sweep_times: list[float], eps: float = 0.8,
                       min_points: int = 4, gate_m: float = 4.0) -> list[np.ndarray]:
    """Per-point velocity (P, 2) for each sweep, from nearest-centroid tracking of DBSCAN clusters.

    Velocities are relative to the sensor (so static objects seen from a moving ego move too,
    which is exactly the motion that makes the offset observable).
    """
    import open3d as o3d

    labels_all, cents_all = [], []
    for xy in sweeps_xy:
        if len(xy) < min_points:
            labels_all.append(np.full(len(xy), -1))
            cents_all.append(np.zeros((0, 2)))
            continue
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.c_[xy, np.zeros(len(xy))]))
        lab = np.asarray(pcd.cluster_dbscan(eps=eps, min_points=min_points))
        labs = np.unique(lab[lab >= 0])
        cents = np.array([xy[lab == k].mean(0) for k in labs]).reshape(-1, 2)
        remap = np.full(lab.max() + 2 if len(lab) else 1, -1)
        remap[labs] = np.arange(len(labs))
        labels_all.append(np.where(lab >= 0, remap[lab], -1))
        cents_all.append(cents)
    out = []
    n = len(sweeps_xy)
    for i in range(n):
        vel_c = np.full((len(cents_all[i]), 2), np.nan)
        for j, sign in ((i + 1, 1.0), (i - 1, -1.0)):
            if not (0 <= j < n) or len(cents_all[j]) == 0 or len(cents_all[i]) == 0:
                continue
            dt = sweep_times[j] - sweep_times[i]
            d, k = cKDTree(cents_all[j]).query(cents_all[i])
            ok = (d < gate_m) & np.isnan(vel_c[:, 0])
            vel_c[ok] = (cents_all[j][k[ok]] - cents_all[i][ok]) / dt
        vel_c = np.nan_to_num(vel_c)
        lab = labels_all[i]
        v = np.zeros((len(lab), 2))
        v[lab >= 0] = vel_c[lab[lab >= 0]]
        out.append(v)
    return out


def estimate_offset(radar_times: np.ndarray, radar_power: np.ndarray, grid: BEVGrid,
                    objects: list[ObjectPoints], window_s: float = 0.15, step_s: float = 0.001,
                    motion_ref_m_s: float = 2.0) -> SyncResult:
    """Search offsets in [-window, +window] maximising radar response at time-aligned LiDAR points.

    radar_times: (F,) radar-clock frame times; radar_power: (F, H, W) linear power BEV images
    normalised per frame. Each LiDAR point is compared with the radar frame nearest to its
    radar-clock time t - offset, after moving it by v * (t_frame - (t - offset)).
    """
    radar_times = np.asarray(radar_times, dtype=np.float64)
    if len(radar_times) < 2 or len(objects) == 0:
        raise ValueError("clock sync needs at least 2 radar frames and 1 LiDAR sweep")
    xy = np.concatenate([o.xy for o in objects]) if objects else np.zeros((0, 2))
    t = np.concatenate([o.t for o in objects]) if objects else np.zeros(0)
    v = np.concatenate([o.v for o in objects]) if objects else np.zeros((0, 2))
    offsets = np.arange(-window_s, window_s + step_s / 2, step_s)
    scores = np.zeros(len(offsets))
    motion = float(np.mean(np.hypot(v[:, 0], v[:, 1]))) if len(v) else 0.0
    if len(xy) == 0:
        return SyncResult(0.0, 0.0, 0.0, 0.0, offsets, scores)
    for i, off in enumerate(offsets):
        tr = t - off
        k = np.clip(np.searchsorted(radar_times, tr), 1, len(radar_times) - 1)
        k = np.where(np.abs(radar_times[k - 1] - tr) < np.abs(radar_times[k] - tr), k - 1, k)
        dt = radar_times[k] - tr
        ok = np.abs(dt) < 0.03
        p = xy[ok] + v[ok] * dt[ok, None]
        r, c = grid.xy_to_rc(p[:, 0], p[:, 1])
        inside = (r >= 0) & (r <= grid.rows - 1) & (c >= 0) & (c <= grid.cols - 1)
        vals = map_coordinates(radar_power, np.vstack([k[ok][inside], r[inside], c[inside]]), order=1, mode="nearest")
        scores[i] = vals.sum() / max(len(xy), 1)
    best = int(np.argmax(scores))
    off = offsets[best]
    if 0 < best < len(scores) - 1:
        l, m, rr = scores[best - 1:best + 2]
        den = l - 2 * m + rr
        if den < 0:
            off += step_s * float(np.clip(0.5 * (l - rr) / den, -0.5, 0.5))
    spread = float(np.std(scores))
    prominence = float((scores[best] - np.median(scores)) / spread) if spread > 0 else 0.0
    conf = float(np.clip((prominence - 2.0) / 6.0, 0, 1) * np.clip(motion / motion_ref_m_s, 0, 1))
    return SyncResult(float(off), conf, prominence, motion, offsets, scores)
