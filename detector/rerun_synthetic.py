"""Synthetic `FrameView`s for the rerun tests, the docs screenshot and the benchmark.

Not a simulator (that is sim/): a few cars drive straight across the BEV area, a fake radar image
has a speckled noise floor and a bright blob on each car, the LiDAR is a ground plane plus points
on the cars' sides, and predictions are the truth perturbed by noise drawn from their own
covariance, with one car missed and one false alarm per frame, so TP, FP and FN all appear.
"""
from __future__ import annotations

import argparse
import math

import numpy as np

from detector.rerun_serve import capture_screenshot, free_port, start_viewer
from detector.rerun_view import CLASS_FN, CLASS_TP, CLASSES, FrameView, write_recording
from radar.grid import BEVGrid
from radar.scale import FLOOR_DB

__all__ = ["synthetic_frames"]


def _radar_image(grid: BEVGrid, boxes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """dB image: exponential (Rayleigh power) speckle around -45 dB, a blob at each box."""
    power = rng.exponential(10 ** (-4.5), size=grid.shape)
    xx, yy = np.meshgrid(grid.x_m, grid.y_m, indexing="ij")
    for cx, cy, length, width, yaw in boxes:
        c, s = math.cos(yaw), math.sin(yaw)
        u = (xx - cx) * c + (yy - cy) * s
        v = -(xx - cx) * s + (yy - cy) * c
        blob = np.exp(-0.5 * ((u / (0.35 * length)) ** 2 + (v / (0.35 * width)) ** 2))
        power += blob * rng.uniform(0.3, 1.0)
    db = 10.0 * np.log10(power / power.max())
    return np.maximum(db, FLOOR_DB).astype(np.float32)


def _lidar(boxes: np.ndarray, rng: np.random.Generator, ground_z: float = -0.5) -> np.ndarray:
    """(P, 3) float32: a ground plane ahead of the sensor and points on each car's sides."""
    n_ground = 6000
    r = 40.0 * np.sqrt(rng.uniform(0.0, 1.0, n_ground))
    a = rng.uniform(-0.5 * math.pi, 0.5 * math.pi, n_ground)
    ground = np.column_stack([r * np.cos(a), r * np.sin(a), ground_z + rng.normal(0, 0.02, n_ground)])
    cars = []
    for cx, cy, length, width, yaw in boxes:
        k = 400
        side = rng.integers(0, 4, k)
        t = rng.uniform(-0.5, 0.5, k)
        lx = np.where(side < 2, t * length, np.where(side == 2, 0.5, -0.5) * length)
        ly = np.where(side < 2, np.where(side == 0, 0.5, -0.5) * width, t * width)
        c, s = math.cos(yaw), math.sin(yaw)
        z = ground_z + rng.uniform(0.2, 1.5, k)
        cars.append(np.column_stack([cx + c * lx - s * ly, cy + s * lx + c * ly, z]))
    return np.vstack([ground, *cars]).astype(np.float32)


def synthetic_frames(n_frames: int = 8, seed: int = 0, grid: BEVGrid | None = None,
                     t0: float = 1_700_000_000.0, dt: float = 0.5) -> list[FrameView]:
    """n_frames frames at dt seconds from t0 (seconds since the epoch) on `grid` (default BEVGrid())."""
    grid = grid or BEVGrid()
    rng = np.random.default_rng(seed)
    # (x0, y0, vx, vy, length, width): two lanes crossing ahead, one parked car, one oncoming.
    cars = np.array([
        [12.0, 18.0, 0.0, -7.0, 4.6, 1.9],
        [22.0, -20.0, 0.0, 6.0, 4.8, 2.0],
        [30.0, 8.0, -4.0, 0.0, 4.4, 1.8],
        [8.0, -6.0, 0.0, 0.0, 4.5, 1.9],
    ])
    frames = []
    for i in range(n_frames):
        t = i * dt
        x = cars[:, 0] + cars[:, 2] * t
        y = cars[:, 1] + cars[:, 3] * t
        yaw = np.where(np.hypot(cars[:, 2], cars[:, 3]) > 0, np.arctan2(cars[:, 3], cars[:, 2]), 0.4)
        gt = np.column_stack([x, y, cars[:, 4], cars[:, 5], yaw])
        gt = gt[grid.contains(gt[:, 0], gt[:, 1])]
        # Uncertainty grows with range; a rotated position covariance along the line of sight.
        rng_m = np.hypot(gt[:, 0], gt[:, 1])
        along = (0.1 + 0.005 * rng_m) ** 2
        across = (0.15 + 0.012 * rng_m) ** 2
        los = np.arctan2(gt[:, 1], gt[:, 0])
        c, s = np.cos(los), np.sin(los)
        var_x = c * c * along + s * s * across
        var_y = s * s * along + c * c * across
        cov_xy = c * s * (along - across)
        sig_l = 0.1 + 0.005 * rng_m
        sig_w = 0.05 + 0.003 * rng_m
        sig_yaw = np.radians(1.5 + 0.1 * rng_m)
        preds, uncs = [], []
        for j, b in enumerate(gt):
            if j == (i % max(len(gt), 1)) and len(gt) > 1:
                continue                                  # one miss per frame (FN)
            cov = np.array([[var_x[j], cov_xy[j]], [cov_xy[j], var_y[j]]])
            dxy = rng.multivariate_normal(np.zeros(2), cov)
            p = [b[0] + dxy[0], b[1] + dxy[1], b[2] + rng.normal(0, sig_l[j]), b[3] + rng.normal(0, sig_w[j]),
                 b[4] + rng.normal(0, sig_yaw[j]), rng.uniform(0.6, 0.98)]
            preds.append(p)
            uncs.append([var_x[j], cov_xy[j], var_y[j], sig_l[j], sig_w[j], sig_yaw[j]])
        # One false alarm (FP) with a large, elongated covariance.
        fx, fy = 33.0, -28.0 + 3.0 * i
        preds.append([fx, fy, 4.0, 1.8, 0.3, 0.55])
        uncs.append([1.2, 0.5, 0.6, 0.8, 0.4, math.radians(20.0)])
        image = _radar_image(grid, np.vstack([gt, [[fx, fy, 3.0, 1.5, 0.3]]]), rng)
        frames.append(FrameView(
            index=i, sensor_time=t0 + t, radar_image_db=image, grid=grid, lidar_xyz=_lidar(gt, rng),
            gt_boxes=gt, gt_is_truth=True, preds=np.array(preds), pred_unc=np.array(uncs),
            scene="crossing"))
    return frames


def main(argv: list[str] | None = None) -> int:
    """`python -m detector.rerun_synthetic OUT.rrd [--frames N] [--screenshot PNG]`: write a
    synthetic recording and optionally a screenshot of it in the web viewer (the docs image)."""
    ap = argparse.ArgumentParser(prog="python -m detector.rerun_synthetic", description=main.__doc__)
    ap.add_argument("out", help="recording to write (.rrd)")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--screenshot", help="also save a web-viewer screenshot here (.png)")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=900)
    args = ap.parse_args(argv)
    path = write_recording(synthetic_frames(args.frames, args.seed), args.out)
    print(path)
    if args.screenshot:
        with start_viewer(path, free_port(), free_port()) as server:
            _, info = capture_screenshot(server.url, args.screenshot, timeout_s=120,
                                         viewport=(args.width, args.height), settle_s=5.0,
                                         expect_colours=[CLASSES[CLASS_TP][1][:3], CLASSES[CLASS_FN][1][:3]])
        if not info["drawn"]:
            print("warning: the viewer had not drawn the recording when the screenshot was taken")
        print(args.screenshot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
