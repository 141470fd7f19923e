"""LiDAR auto-labelling parts: the geometric detector per sweep, and fusion + radar-response
strength per frame, each against a naive baseline measured in the same run."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import open3d as o3d
import shapely

from autolabel.fusion import fuse_detections
from autolabel.lidar_geometric import GeometricDetector
from autolabel.radar_response import radar_response_auc
from autolabel.tta import run_tta
from benchmarks.common import median_time, row
from detector.metrics import precision_recall_iou
from geometry.boxes import box_polygons, enlarge_boxes, rotated_iou
from geometry.frames import invert, pose_matrix
from radar.grid import BEVGrid
from sim.lidar import LidarConfig, cast_sweep, count_points_per_object
from sim.world import (
    BARRIER,
    CAR,
    CONCRETE,
    GUARDRAIL,
    METAL_POLE,
    POLE,
    TRUCK,
    VEHICLE,
    WALL,
    ObjectTable,
    StaticWorld,
    cuboids_to_frame,
)

T_LIDAR_Z = 1.95


def _street_world(seed: int):
    """~18 parked / standing vehicles (some vans and trucks) around the ego, a guardrail, a
    3 m wall and poles: a sweep of about 115k points."""
    rng = np.random.default_rng(seed)
    tab = ObjectTable()
    placed: list[np.ndarray] = []
    while len(placed) < 18:
        x, y = rng.uniform(-45, 55), rng.uniform(-25, 25)
        if abs(y) < 2.5 and -3 < x < 6:
            continue
        big = rng.random() < 0.15
        if big:
            L, W, H = rng.uniform(6, 11), rng.uniform(2.3, 2.6), rng.uniform(2.8, 3.8)
        else:
            L, W, H = rng.uniform(3.8, 5.0), rng.uniform(1.7, 2.0), rng.uniform(1.4, 1.7)
        yaw = (rng.uniform(-math.pi, math.pi) if rng.random() < 0.4
               else rng.choice([0, math.pi / 2]) + rng.normal(0, 0.05))
        if placed and rotated_iou(np.array([[x, y, L + 1.2, W + 1.2, yaw]]), np.array(placed)).max() > 0:
            continue
        placed.append(np.array([x, y, L, W, yaw]))
        tab.add(x, y, L, W, yaw, 0.0, H, VEHICLE, 0.5, TRUCK if big else CAR)
    tab.add_segmented(-40, -28, 60, -28, 0.3, 0.0, 0.75, BARRIER, 0.4, GUARDRAIL)
    tab.add_segmented(-40, 29, 60, 29, 0.3, 0.0, 3.0, WALL, 0.4, CONCRETE)
    for _ in range(10):
        tab.add(rng.uniform(-40, 50), rng.choice([-27.0, 27.0]), 0.25, 0.25, 0.0, 0.0, 7.0, POLE, 0.4, METAL_POLE)
    return StaticWorld(tab)


def _sweeps(n: int):
    T = pose_matrix(1.30, 0.0, T_LIDAR_Z)
    out = []
    for seed in range(n):
        world = _street_world(100 + seed)
        sw = cast_sweep(world, 0.0, T, math.pi, LidarConfig(), np.random.default_rng(seed))
        snap = world.snapshot(0.0)
        cub = cuboids_to_frame(snap.cuboids, invert(T))
        counts = count_points_per_object(sw)
        seen = np.array([counts.get(int(i), 0) >= 20 for i in snap.ids])
        veh = snap.kinds == VEHICLE
        near = np.hypot(cub[:, 0], cub[:, 1]) < 45
        out.append({"points": sw.points, "gt": cub[veh & seen & near, :5], "ignore": cub[veh & ~(seen & near), :5]})
    return out


def _naive_detector(points: np.ndarray) -> np.ndarray:
    """The textbook pipeline: open3d RANSAC on the whole sweep, point-level open3d DBSCAN on
    what is above it, one cv2.minAreaRect per cluster with a size gate; no priors."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.utility.random.seed(0)
    (a, b, c, d), _ = pc.segment_plane(0.1, 3, 100)
    h = (a * pts[:, 0] + b * pts[:, 1] + c * pts[:, 2] + d) / math.copysign(math.sqrt(a * a + b * b + c * c), c)
    rng = np.hypot(pts[:, 0], pts[:, 1])
    band = pts[(h > 0.2) & (h < 4.6) & (rng > 1.5) & (rng < 70.0)]
    hb = h[(h > 0.2) & (h < 4.6) & (rng > 1.5) & (rng < 70.0)]
    lab = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.c_[band[:, :2], np.zeros(len(band))])).cluster_dbscan(0.6, 3))
    rows = []
    for k in range(lab.max() + 1 if len(lab) else 0):
        m = lab == k
        if m.sum() < 10 or not 1.2 <= hb[m].max() <= 4.3:
            continue
        (cx, cy), (w, ln), ang = cv2.minAreaRect(band[m, :2].astype(np.float32))
        L, W = max(w, ln), min(w, ln)
        if not (0.9 <= L <= 13.0 and W <= 3.0):
            continue
        yaw = math.radians(ang) + (0.0 if w >= ln else math.pi / 2)
        rows.append([cx, cy, max(L, 0.1), max(W, 0.1), yaw, 1.0])
    return np.asarray(rows, dtype=np.float64).reshape(-1, 6)


def _shapely_auc(image_db, grid, boxes, enlarge=1.2, floor_db=-40.0):
    """Baseline strength: a shapely containment test of every pixel centre per box."""
    norm = np.clip((np.asarray(image_db, dtype=np.float64) - floor_db) / -floor_db, 0, 1).ravel()
    rr, cc = np.meshgrid(np.arange(grid.rows), np.arange(grid.cols), indexing="ij")
    x, y = grid.rc_to_xy(rr.ravel(), cc.ravel())
    out = []
    for poly in box_polygons(enlarge_boxes(boxes[:, :5], enlarge, enlarge)):
        v = norm[shapely.contains_xy(poly, x, y)]
        out.append(v.mean() if v.size else 0.0)
    return np.array(out)


def run(quick: bool = False) -> dict:
    reps = 3 if quick else 7
    sweeps = _sweeps(2 if quick else 6)
    det = GeometricDetector()
    n_pts = float(np.median([len(s["points"]) for s in sweeps]))

    ours = float(np.median([median_time(lambda s=s: det(s["points"]), repeats=reps) for s in sweeps]))
    naive = float(np.median([median_time(lambda s=s: _naive_detector(s["points"]), repeats=max(1, reps // 2))
                             for s in sweeps]))
    rows = [row(f"geometric detector, one sweep (~{n_pts / 1e3:.0f}k points)", ours * 1e3, "ms",
                naive * 1e3, "open3d RANSAC + point DBSCAN + minAreaRect")]

    gts = [s["gt"] for s in sweeps]
    ign = [s["ignore"] for s in sweeps]
    ours_boxes = [det(s["points"]) for s in sweeps]
    naive_boxes = [_naive_detector(s["points"]) for s in sweeps]
    def keep(b):
        return b[np.hypot(b[:, 0], b[:, 1]) < 48]

    pr = precision_recall_iou(gts, [keep(b) for b in ours_boxes], 0.5, ignore=ign)
    prn = precision_recall_iou(gts, [keep(b) for b in naive_boxes], 0.5, ignore=ign)
    rows.append(row("geometric detector recall at IoU 0.5 (vehicles within 45 m)", pr["recall"], "",
                    prn["recall"], "naive pipeline", higher_is_better=True))
    rows.append(row("geometric detector precision at IoU 0.5", pr["precision"], "",
                    prn["precision"], "naive pipeline", higher_is_better=True))

    # One frame of fusion + filter: the geometric sets (run once, invariant) and 8 jittered
    # copies standing in for the learned detector's TTA sets; a radar image of the same size
    # as the default BEV grid. The boxes are in the LiDAR frame here; only the cost matters.
    rng = np.random.default_rng(0)
    boxes = ours_boxes[0]
    geo_sets = run_tta(det, sweeps[0]["points"], invariant=True)
    bev_sets = []
    for _ in range(8):
        b = boxes.copy()
        b[:, :5] += rng.normal(0, 1, (len(b), 5)) * [0.15, 0.15, 0.1, 0.05, 0.03]
        b[:, 5] = rng.uniform(0.4, 1.0, len(b))
        bev_sets.append(b)
    sets = {"geometric": geo_sets, "bev": bev_sets}
    grid = BEVGrid()
    image = (-60.0 + 10.0 * rng.standard_normal(grid.shape)).astype(np.float32)
    in_grid = lambda b: b[(b[:, 0] > 0) & (b[:, 0] < 40) & (np.abs(b[:, 1]) < 40)]  # noqa: E731
    fused = fuse_detections(sets)
    fb = in_grid(fused.as_array())

    def frame():
        f = fuse_detections(sets)
        return radar_response_auc(image, grid, in_grid(f.as_array()))

    def frame_baseline():
        f = fuse_detections(sets)
        return _shapely_auc(image, grid, in_grid(f.as_array()))

    t_frame = median_time(frame, repeats=reps)
    t_frame_base = median_time(frame_baseline, repeats=reps)
    t_fuse = median_time(lambda: fuse_detections(sets), repeats=reps)
    t_auc = median_time(lambda: radar_response_auc(image, grid, fb), repeats=reps)
    t_auc_base = median_time(lambda: _shapely_auc(image, grid, fb), repeats=reps)
    err = float(np.abs(radar_response_auc(image, grid, fb) - _shapely_auc(image, grid, fb)).max()) if len(fb) else 0.0
    n_in = sum(len(s) for s in geo_sets) + sum(len(s) for s in bev_sets)
    rows += [
        row(f"fusion + AUC, one frame (16 sets, {n_in} boxes -> {len(fused)}; {len(fb)} in the grid)",
            t_frame * 1e3, "ms", t_frame_base * 1e3, "same fusion + shapely pixel masks"),
        row("fusion alone (soft-NMS 0.9 + merge)", t_fuse * 1e3, "ms"),
        row(f"radar response AUC, {len(fb)} boxes on {grid.shape[0]}x{grid.shape[1]}", t_auc * 1e3, "ms",
            t_auc_base * 1e3, "shapely contains_xy over the grid"),
    ]
    notes = (f"{len(sweeps)} simulated street sweeps (sim.lidar on a StaticWorld of parked cars, "
             "trucks, a guardrail, a 3 m wall and poles), median over sweeps of the median over "
             f"{reps} repeats; one thread (run with OMP_NUM_THREADS=1). Precision/recall: vehicles "
             "with >= 20 LiDAR points within 45 m are truth, other vehicles are ignored, boxes "
             f"beyond 48 m are not counted. AUC agrees with the shapely baseline to {err:.1e}. "
             "The machine is shared; timings vary with its load.")
    return {"title": "LiDAR auto-labelling parts (geometric detector, fusion, radar response)",
            "command": "OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.run --only bench_autolabel_parts",
            "rows": rows, "notes": notes}


if __name__ == "__main__":
    print(json.dumps(run(quick=True), indent=1))
