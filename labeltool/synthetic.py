"""A small review project on disk without the simulator: a DB with drives, frames, pending auto
boxes and a subset, and per frame an img-music and an img-fft image and a LiDAR sweep written
the way the dataset build stores them (store.data_folder' layout, paths relative to the drive's
data folder, sha256 in the frames table). For the label tool's tests, benchmark and docs when no built drive is at hand.

The arrays are made up but shaped like the real ones: a dB image (max 0) with a bright patch on
each vehicle's near side (and azimuth side lobes in img-fft), and a sweep with ground returns
about 0.5 m below the radar plus points on each vehicle's visible faces.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from db import queries as q
from db.engine import open_db, run_write
from geometry.boxes import box_corners
from radar.formats import RadarImage
from radar.grid import BEVGrid
from store.checksum import sha256_file
from store.data_folder import frame_relpath, npy_bytes, npz_bytes, write_atomic
from store.radar_images import save_radar_image

GROUND_Z = -0.5


@dataclass
class Fixture:
    db_url: str
    data_root: Path
    frame_ids: list[int]
    drive_names: list[str]


def _boxes_for(rng: np.random.Generator, k: int, t: float) -> np.ndarray:
    """k vehicles in the radar's field of view, drifting with time t so neighbouring frames differ."""
    out = []
    for i in range(k):
        x = 8.0 + 7.0 * i + 0.8 * t
        y = -6.0 + 9.0 * ((i * 7) % 3) - 0.3 * t
        yaw = -math.pi / 4 + 0.05 * rng.standard_normal()
        out.append([x, y, 4.5 + 0.3 * rng.standard_normal(), 1.85 + 0.1 * rng.standard_normal(), yaw])
    return np.array(out).reshape(-1, 5)


def synthetic_image(grid: BEVGrid, boxes: np.ndarray, rng: np.random.Generator, fmt: str) -> RadarImage:
    xx, yy = np.meshgrid(grid.x_m, grid.y_m, indexing="ij")
    power = 1e-6 * rng.exponential(1.0, grid.shape)
    for b in boxes:
        c = box_corners(b[None])[0]
        near = c[np.argsort(np.hypot(c[:, 0], c[:, 1]))[:2]].mean(axis=0)
        d2 = (xx - near[0]) ** 2 + (yy - near[1]) ** 2
        power += np.exp(-d2 / 1.5)
        if fmt == "img-fft":  # side lobes along the arc of the same range
            r0 = math.hypot(*near)
            rr = np.hypot(xx, yy)
            power += 0.05 * np.exp(-((rr - r0) ** 2) / 0.5)
    db = 10.0 * np.log10(power)
    db = (db - db.max()).astype(np.float32)
    db = np.maximum(db, -120.0)
    return RadarImage(fmt, db, x_m=grid.x_m, y_m=grid.y_m)


def synthetic_sweep(boxes: np.ndarray, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """(n_points, 4) float32 x, y, z, intensity in the radar frame."""
    per = min(n_points // 4, 400 * len(boxes)) // max(len(boxes), 1)
    n_ground = n_points - per * len(boxes)
    r = 55.0 * np.sqrt(rng.uniform(0.0, 1.0, n_ground))
    a = rng.uniform(-math.pi / 2, math.pi / 2, n_ground)
    ground = np.c_[r * np.cos(a), r * np.sin(a), GROUND_Z + 0.02 * rng.standard_normal(n_ground)]
    parts = [ground]
    for b in boxes:
        c = box_corners(b[None])[0]
        order = np.argsort(np.hypot(c[:, 0], c[:, 1]))
        near = c[order[0]]
        # the two faces that meet at the nearest corner
        faces = [(near, c[(order[0] + 1) % 4]), (near, c[(order[0] + 3) % 4])]
        for j in range(per):
            p0, p1 = faces[j % 2]
            t = rng.uniform(0, 1)
            xy = p0 + t * (p1 - p0) + 0.02 * rng.standard_normal(2)
            parts.append(np.array([[xy[0], xy[1], GROUND_Z + rng.uniform(0.25, 1.5)]]))
    pts = np.concatenate(parts)[:n_points]
    inten = rng.uniform(0, 1, (len(pts), 1))
    return np.c_[pts, inten].astype(np.float32)


def write_fixture(db_path: str | os.PathLike, data_root: str | os.PathLike, *, n_drives: int = 1,
                  n_frames: int = 6, boxes_per_frame: int = 3, n_points: int = 4000, seed: int = 0,
                  subset_every: int = 1, resolution: float = 0.25, layout: str = "build") -> Fixture:
    """Build the DB at db_path (a new SQLite file) and the arrays under data_root/<drive>/.

    layout "build": the dataset build's files (store.data_folder: frames/<index>/img_music.npy,
    sweep.npz ...); "store": store.radar_images .npz images with their axes and .npy sweeps."""
    if layout not in ("build", "store"):
        raise ValueError(f"layout must be 'build' or 'store', got {layout!r}")
    rng = np.random.default_rng(seed)
    data_root = Path(data_root)
    engine = open_db(db_path, create=True)
    grid = BEVGrid(resolution)
    frame_ids: list[int] = []
    names = []
    try:
        for d in range(n_drives):
            name = f"drive-{d:02d}"
            names.append(name)
            ddir = data_root / name
            ddir.mkdir(parents=True, exist_ok=True)
            rows, per_frame_boxes = [], []
            for i in range(n_frames):
                boxes = _boxes_for(rng, boxes_per_frame, 0.5 * i)
                per_frame_boxes.append(boxes)
                row: dict[str, Any] = {"index": i, "radar_t": 100.0 + 0.5 * i, "lidar_t": 100.004 + 0.5 * i}
                pts = synthetic_sweep(boxes, n_points, rng)
                for fmt, kind in (("img-music", "img_music"), ("img-fft", "img_fft")):
                    img = synthetic_image(grid, boxes, rng, fmt)
                    if layout == "build":
                        rel = frame_relpath(i, kind)
                        sha = write_atomic(ddir / rel, npy_bytes(img.image.astype(np.float32)))
                    else:
                        rel = f"{kind}/{i:06d}.npz"
                        (ddir / kind).mkdir(exist_ok=True)
                        save_radar_image(ddir / rel, img)
                        sha = sha256_file(ddir / rel)
                    row[f"{kind}_path"], row[f"{kind}_sha256"] = rel, sha
                if layout == "build":
                    rel = frame_relpath(i, "sweep")
                    sha = write_atomic(ddir / rel, npz_bytes({"points": pts, "dt": np.zeros(len(pts), np.float32)}))
                else:
                    rel = f"sweep/{i:06d}.npy"
                    (ddir / "sweep").mkdir(exist_ok=True)
                    np.save(ddir / rel, pts)
                    sha = sha256_file(ddir / rel)
                row["sweep_path"], row["sweep_sha256"], row["sweep_n_points"] = rel, sha, len(pts)
                rows.append(row)

            def build(s, name=name, ddir=ddir, rows=rows, per_frame_boxes=per_frame_boxes):  # noqa: ANN001
                drive = q.upsert_drive(s, name, rig_id="synthetic", data_dir=str(ddir), calib_x=1.2, calib_y=-0.8,
                                       calib_yaw=0.0, build_state="built",
                                       meta={"options": {"resolution_m": resolution}, "synthetic": True})
                q.upsert_frames(s, drive.id, rows)
                ids = [f.id for f in q.iter_frames(s, drive_id=drive.id)]
                for fid, boxes in zip(ids, per_frame_boxes, strict=True):
                    q.replace_pending_auto_boxes(s, fid, [
                        {"cx": b[0], "cy": b[1], "length": b[2], "width": b[3], "yaw": b[4],
                         "score": float(0.9 - 0.25 * k), "auc": float(0.7 - 0.2 * k), "z": GROUND_Z + 0.8,
                         "height": 1.5, "lidar_points": 100,
                         "provenance": {"detectors": ["geometric", "bev"] if k % 2 == 0 else ["geometric"],
                                        "variants": {"geometric": 8, "bev": 8 if k % 2 == 0 else 0},
                                        "fused_score": float(0.9 - 0.25 * k)}}
                        for k, b in enumerate(boxes)])
                return ids

            ids = run_write(engine, build)
            frame_ids.extend(ids)
        subset = frame_ids[::subset_every] if subset_every else []
        if subset:
            run_write(engine, q.add_to_subset, subset)
    finally:
        engine.dispose()
    return Fixture(str(db_path), data_root, frame_ids, names)
