"""LiDAR-time truth boxes of a recorded sweep: the training labels of the learned LiDAR detector.

Oracle code (it reads sim.truth); the auto-labelling pipeline never imports it.

A spinning LiDAR sees each vehicle at the moment its beam passes it, up to 0.1 s after the
sweep's start, and a vehicle closing at 30 m/s moves 3 m in that time. So a box at the sweep's
start time (truth/lidar tables) would miss the points of a fast mover. Here each vehicle's box
is taken at its own firing time:
  1. all vehicles' boxes at mid-sweep, linear between the 50 Hz truth rows of the radar table
     (as sim.truth.Truth.boxes_at does), mapped into the LiDAR frame with the true extrinsics;
  2. the sweep's non-ground returns (0.25 to 4.5 m above the ego frame's ground) inside each
     box enlarged by 15 % give the vehicle's firing time, the median of their timestamps;
  3. the box at that time, and the returns inside it counted again.
A vehicle whose returns span more than `max_time_spread` (0.05 s: the sweep's seam cuts it, and
its two parts were seen 0.1 s apart) is marked `split`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from geometry.boxes import enlarge_boxes, normalize_boxes, points_in_boxes, transform_boxes
from geometry.frames import apply, invert
from sim.truth import Truth
from store.drive import LidarSweep

__all__ = ["SweepTruth", "LidarTimeTruth", "MAX_Z"]

MAX_Z = 4.5  # m above the ego frame's ground: the tallest truck; higher returns are not vehicles


@dataclass
class SweepTruth:
    """Vehicles of one sweep, row-aligned: ids (M,), boxes (M, 5) LiDAR frame, normalised,
    at each one's firing time t (M,, LiDAR clock); n_points (M,) non-ground returns inside;
    split (M,) bool (the seam cuts it); cls (M,) 1 car, 2 van, 3 truck."""

    ids: np.ndarray
    boxes: np.ndarray
    t: np.ndarray
    n_points: np.ndarray
    split: np.ndarray
    cls: np.ndarray

    @classmethod
    def empty(cls) -> "SweepTruth":
        return cls(np.zeros(0, np.int64), np.zeros((0, 5)), np.zeros(0), np.zeros(0, np.int64),
                   np.zeros(0, bool), np.zeros(0, np.int8))


class LidarTimeTruth:
    """Per-vehicle truth tracks of one simulated drive, interpolated at any LiDAR-clock time."""

    def __init__(self, truth: Truth):
        self.truth = truth
        self.T_ego_lidar = truth.T_ego_lidar
        self.T_lidar_ego = invert(self.T_ego_lidar)
        self.offset = truth.clock_offset
        tab = truth.radar_table
        self.tracks: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}
        if not tab:
            return
        order = np.lexsort((tab["t_true"], tab["id"]))
        ids, t, box, cls = tab["id"][order], tab["t_true"][order], tab["ego_box"][order, :5], tab["cls"][order]
        cuts = np.flatnonzero(np.diff(ids)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(ids)], strict=True):
            yaw = np.unwrap(box[a:b, 4])
            bb = box[a:b].copy()
            bb[:, 4] = yaw
            self.tracks[int(ids[a])] = (t[a:b], bb, int(cls[a]))

    def boxes_at(self, t_lidar: float, ids: Iterable[int] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ids, boxes (M, 5) LiDAR frame, cls) of the vehicles tracked at that LiDAR-clock time."""
        t = float(t_lidar) - self.offset
        out_id, out_box, out_cls = [], [], []
        for vid in (self.tracks if ids is None else ids):
            tt, bb, c = self.tracks[int(vid)]
            if t < tt[0] - 0.021 or t > tt[-1] + 0.021:
                continue
            box = np.array([np.interp(t, tt, bb[:, k]) for k in range(5)])
            out_id.append(int(vid))
            out_box.append(box)
            out_cls.append(c)
        if not out_id:
            return np.zeros(0, np.int64), np.zeros((0, 5)), np.zeros(0, np.int8)
        ego = np.array(out_box)
        ego[:, 4] = np.mod(ego[:, 4] + math.pi, 2 * math.pi) - math.pi
        return (np.array(out_id, np.int64), normalize_boxes(transform_boxes(ego, self.T_lidar_ego)),
                np.array(out_cls, np.int8))

    def sweep(self, sweep: LidarSweep, ground_clearance: float = 0.25, enlarge: float = 1.15,
              max_time_spread: float = 0.05, max_range: float = 80.0) -> SweepTruth:
        """LiDAR-time boxes of the vehicles of one recorded sweep (store.drive.LidarSweep)."""
        pts = np.asarray(sweep.points, dtype=np.float64)
        t_pts = np.asarray(sweep.t, dtype=np.float64)
        if len(pts) == 0:
            return SweepTruth.empty()
        z_ego = apply(self.T_ego_lidar, pts[:, :3])[:, 2]
        ng = (z_ego > ground_clearance) & (z_ego < MAX_Z)
        p_ng, t_ng = pts[ng, :2], t_pts[ng]
        ids0, boxes0, _ = self.boxes_at(float(sweep.t_start) + 0.05)
        near = np.hypot(boxes0[:, 0], boxes0[:, 1]) < max_range
        ids0, boxes0 = ids0[near], boxes0[near]
        if len(ids0) == 0 or len(p_ng) == 0:
            return SweepTruth.empty()
        inside = points_in_boxes(p_ng, enlarge_boxes(boxes0, enlarge, enlarge))
        rows = []
        for k, vid in enumerate(ids0):
            hit = inside[:, k]
            if not hit.any():
                continue
            t_v = float(np.median(t_ng[hit]))
            i1, b1, c1 = self.boxes_at(t_v, ids=[vid])
            if len(i1) == 0:
                continue
            n1 = int(points_in_boxes(p_ng, b1)[:, 0].sum())
            spread = float(np.ptp(t_ng[hit]))
            rows.append((int(vid), b1[0], t_v, n1, spread > max_time_spread, int(c1[0])))
        if not rows:
            return SweepTruth.empty()
        return SweepTruth(np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows]),
                          np.array([r[2] for r in rows]), np.array([r[3] for r in rows], np.int64),
                          np.array([r[4] for r in rows], bool), np.array([r[5] for r in rows], np.int8))
