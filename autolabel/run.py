"""The full LiDAR auto-labelling of built frames (paper Sec. 3.3, issue 4): `radarlabel autolabel`.

Per frame (`label_sweep`; docs/autolabel.md "Full pipeline"):
1. the frame's re-packed sweep (stored in the radar frame by the buildup, with the 4x4
   T_radar_lidar it was transformed with) is mapped back into the LiDAR frame;
   a degenerate sweep (no points, no finite point, too few distinct returns, all at one spot)
   gives no boxes and a logged warning; non-finite rows are dropped;
2. the geometric detector runs once and counts as its 8 TTA sets (it is invariant to them);
   the learned BEV detector runs on the 8 variants (one batch of pixel-permuted images);
3. the 16 sets are fused by soft-NMS at IoU 0.9 (autolabel.fusion);
4. the fused boxes go into the radar frame with the same calibration (geometry.boxes.transform_boxes);
5. the false-positive filter keeps a box when its label score (a noisy-OR of the detectors'
   weighted per-detector fused scores, PipelineConfig.label_score) reaches pipeline.min_score
   and its radar response (AUC) on the frame's radar image (pipeline.radar_format) reaches
   radar_filter.auc_threshold; the weights and both thresholds are chosen on held-out drives
   and committed in autolabel/config.yaml;
6. the kept boxes replace the frame's pending auto boxes (db.ingest.replace_pending_auto_boxes:
   boxes a human reviewed are never touched; a verified frame is left alone; a new box on a box a
   human already decided, at IoU >= REVIEWED_IOU, is not added), with provenance:
   detectors and variants that found each, fused and per-detector scores, label score, AUC.
A stage file per frame (`<data_dir>/autolabel/<index>.npz`) keeps the intermediate sets for
the quality report (autolabel/quality.py): the geometric set, the BEV detector's 8
sets, the fused boxes with their AUC and whether the filter kept them.

Many frames, on one machine or a Dask cluster: autolabel.label_runner (`radarlabel autolabel`).
This module opens no DB.

This module never reads truth (neither sim.truth nor db.eval_truth).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from autolabel.config import AutolabelConfig
from autolabel.fusion import FusedDetections, fuse_detections
from autolabel.lidar_bev import LidarBEVDetector
from autolabel.lidar_geometric import GeometricDetector
from autolabel.point_checks import non_finite_rows, xyz_extent
from autolabel.radar_response import radar_response_auc
from autolabel.tta import run_tta
from geometry.boxes import points_in_boxes, transform_boxes
from geometry.frames import Pose2D, apply, invert
from radar.grid import DEFAULT_RESOLUTION, BEVGrid
from store.data_folder import array_kind, npz_bytes, write_atomic
from store.frame_files import frame_array_path, read_radar_array, read_sweep_arrays

__all__ = ["Detectors", "FrameLabels", "load_detectors", "sweep_problem", "label_sweep", "label_frame",
           "stage_path", "STAGE_DIR", "DETECTOR_NAMES", "config_key"]

log = logging.getLogger(__name__)

STAGE_DIR = "autolabel"
DETECTOR_NAMES = ("geometric", "bev")


@dataclass
class Detectors:
    """The two LiDAR detectors of one process (the BEV network is loaded once per worker)."""

    geometric: GeometricDetector
    bev: LidarBEVDetector


def load_detectors(cfg: AutolabelConfig) -> Detectors:
    # torch stays out of autolabel's imports (autolabel.config, read by the review layer, imports
    # autolabel.lidar_bev, which defers it too): it loads where a network is made.
    import torch

    torch.set_num_threads(1)
    return Detectors(GeometricDetector(cfg.geometric, with_height=True),
                     LidarBEVDetector.from_checkpoint(config=cfg.lidar_bev))


def config_key(cfg: AutolabelConfig, checkpoint_sha: str | None) -> str:
    """12 hex digits naming a configuration + checkpoint (the model run of the labels)."""
    payload = json.dumps({"config": cfg.to_dict(), "checkpoint": checkpoint_sha}, sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:12]


# ----------------------------------------------------------------------------- one frame

@dataclass
class FrameLabels:
    """What auto-labelling made of one frame. boxes (K, 5) radar frame, the kept ones; rows the
    DB dicts; stages the stage-file arrays; warning set for a degenerate sweep."""

    boxes: np.ndarray
    rows: list[dict]
    stages: dict[str, np.ndarray] = field(default_factory=dict)
    warning: str | None = None
    n_fused: int = 0
    timings: dict[str, float] = field(default_factory=dict)


def sweep_problem(points: ArrayLike, min_points: int = 100) -> tuple[np.ndarray | None, str | None]:
    """(clean points, None) or (None, reason) for a sweep (P, >=3) that cannot be labelled.

    Non-finite rows are dropped (the reason then says so only when too few remain), non-finite
    extra columns (intensity) set to 0. A float64 sweep that needs neither comes back as is.
    """
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        return None, "sweep is not numeric"
    if pts.ndim != 2 or pts.shape[1] < 3:
        return None, f"sweep has shape {pts.shape}, not (P, >=3)"
    if len(pts) == 0:
        return None, "sweep has no points"
    ok = non_finite_rows(pts)
    if ok is not None:
        if not ok.any():
            return None, f"sweep has no finite point ({len(pts)} rows of NaN/inf)"
        pts = pts[ok]
    if pts.shape[1] > 3 and not np.isfinite(pts[:, 3:]).all():
        pts = pts if ok is not None else pts.copy()   # never write into the caller's array
        pts[:, 3:] = np.nan_to_num(pts[:, 3:], nan=0.0, posinf=0.0, neginf=0.0)
    if xyz_extent(pts) < 1e-3:
        return None, f"all {len(pts)} points of the sweep lie at one spot"
    if len(pts) < min_points:
        return None, f"sweep has only {len(pts)} finite points (< {min_points})"
    return pts, None


def _rows(boxes_r: np.ndarray, fused: FusedDetections, keep: np.ndarray, auc: np.ndarray, label: np.ndarray,
          n_pts: np.ndarray, zs: np.ndarray | None, run_id: int | None, fmt: str) -> list[dict]:
    rows = []
    for i in np.flatnonzero(keep):
        prov = fused.provenance(int(i))
        prov.update({"auc": float(auc[i]), "radar_format": fmt, "label_score": float(label[i])})
        row = {"cx": float(boxes_r[i, 0]), "cy": float(boxes_r[i, 1]), "length": float(boxes_r[i, 2]),
               "width": float(boxes_r[i, 3]), "yaw": float(boxes_r[i, 4]), "score": float(label[i]),
               "auc": float(auc[i]), "provenance": prov}
        if n_pts[i] >= 0:
            row["lidar_points"] = int(n_pts[i])
        if zs is not None and np.isfinite(zs[i]).all():
            row["z"], row["height"] = float(zs[i, 0]), float(zs[i, 1])
        if run_id is not None:
            row["model_run_id"] = int(run_id)
        rows.append(row)
    return rows


def label_sweep(points_lidar: ArrayLike, T_radar_lidar: ArrayLike, radar_image_db: np.ndarray, detectors: Detectors,
                cfg: AutolabelConfig, grid: BEVGrid | None = None, run_id: int | None = None,
                name: str = "sweep") -> FrameLabels:
    """Auto labels of one frame: sweep (P, >=3; LiDAR frame), the calibration it came with,
    the radar BEV image (dB, grid.shape). See the module docstring. `name` goes into the warning."""
    t0 = time.perf_counter()
    grid = grid or BEVGrid()
    pts, problem = sweep_problem(points_lidar, cfg.pipeline.min_sweep_points)
    if problem is not None:
        problem = f"{name}: {problem}"
        log.warning("degenerate sweep, no boxes: %s", problem)
        return FrameLabels(np.zeros((0, 5)), [], {}, problem)
    assert pts is not None
    t1 = time.perf_counter()
    geo = detectors.geometric(pts)                       # (M, 8): box, score, z_min, z_max
    geo_sets = run_tta(lambda _p: geo[:, :6], pts, invariant=True)
    t2 = time.perf_counter()
    bev_sets = detectors.bev.detect_tta(pts, batched=cfg.lidar_bev.batch_tta)
    t3 = time.perf_counter()
    # All fused objects are kept here (and in the stage file); the score cut is applied with the
    # radar response below, as the two halves of the false-positive filter.
    fused = fuse_detections({"geometric": geo_sets, "bev": bev_sets}, replace(cfg.fusion, min_fused_score=0.0))
    t4 = time.perf_counter()
    pose = Pose2D.from_matrix(np.asarray(T_radar_lidar, dtype=np.float64))
    boxes_r = transform_boxes(fused.boxes, pose) if len(fused) else np.zeros((0, 5))
    rf = cfg.radar_filter
    floor = rf.frame_floor_db(radar_image_db)
    auc = radar_response_auc(radar_image_db, grid, boxes_r, rf.enlarge, floor) if len(fused) else np.zeros(0)
    det_score = fused.detector_score
    assert det_score is not None   # FusedDetections fills it on construction
    label = cfg.pipeline.label_score(det_score, fused.detectors)
    keep = (auc >= rf.auc_threshold) & (label >= cfg.pipeline.min_score)
    t5 = time.perf_counter()
    # LiDAR returns in each kept box (non-ground, LiDAR frame) and its vertical extent (radar frame).
    n_pts = np.full(len(fused), -1, np.int64)
    zs = np.full((len(fused), 2), np.nan)
    kept_idx = np.flatnonzero(keep)
    if len(kept_idx):
        ground = -cfg.geometric.sensor_height
        kb = fused.boxes[kept_idx]
        reach = 0.5 * np.hypot(kb[:, 2], kb[:, 3])
        sub = pts[(pts[:, 2] > ground + cfg.geometric.ground_threshold) & (pts[:, 2] < ground + 4.6)]
        near = np.zeros(len(sub), bool)
        for b, r in zip(kb, reach, strict=True):          # cheap bounding-circle pre-selection
            near |= (sub[:, 0] - b[0]) ** 2 + (sub[:, 1] - b[1]) ** 2 <= r * r
        sub = sub[near]
        inside = points_in_boxes(sub[:, :2], kb) if len(sub) else np.zeros((0, len(kb)), bool)
        n_pts[kept_idx] = inside.sum(axis=0)
        dz = float(np.asarray(T_radar_lidar)[2, 3])
        for k, i in enumerate(kept_idx):
            if n_pts[i] > 0:
                top = float(np.percentile(sub[inside[:, k], 2], 98)) + dz
                bottom = ground + dz
                if top - bottom > 0.3:
                    zs[i] = (0.5 * (top + bottom), top - bottom)
    rows = _rows(boxes_r, fused, keep, auc, label, n_pts, zs, run_id, cfg.pipeline.radar_format)
    stages = {}
    if cfg.pipeline.write_stages:
        geo_r = transform_boxes(geo[:, :6], pose) if len(geo) else np.zeros((0, 6))
        bev_r = [transform_boxes(s, pose) if len(s) else np.zeros((0, 6)) for s in bev_sets]
        stages = {"geometric": geo_r, "bev": np.concatenate(bev_r + [np.zeros((0, 6))]),
                  "bev_set": np.concatenate([np.full(len(s), k) for k, s in enumerate(bev_r)] + [np.zeros(0)]),
                  "fused": np.c_[boxes_r, fused.score].reshape(-1, 6), "support": fused.support.reshape(-1, 2),
                  "detector_score": det_score.reshape(-1, 2), "label_score": label,
                  "auc": auc, "kept": keep, "lidar_points": n_pts, "floor_db": np.float64(floor)}
    t6 = time.perf_counter()
    return FrameLabels(boxes_r[keep], rows, stages, None, len(fused),
                       {"check": t1 - t0, "geometric": t2 - t1, "bev": t3 - t2, "fusion": t4 - t3,
                        "filter": t5 - t4, "rows": t6 - t5, "total": t6 - t0})


def stage_path(data_dir: str | os.PathLike, index: int) -> Path:
    return Path(data_dir) / STAGE_DIR / f"{int(index):06d}.npz"


def _write_stages(path: Path, stages: dict, meta: dict) -> None:
    arrays = {k: np.asarray(v) for k, v in stages.items()}
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    write_atomic(path, npz_bytes(arrays))


def label_frame(frame: dict, detectors: Detectors, cfg: AutolabelConfig, run_id: int | None = None,
                grid: BEVGrid | None = None) -> FrameLabels:
    """Label a frame given as {id, index, data_dir, sweep_path, <kind>_path, <kind>_sha256}: load
    its sweep and radar image (store.frame_files: checksum-verified), label it, write its stage
    file. FileNotFoundError / ValueError (FrameDataError) for missing or unreadable arrays."""
    data_dir = Path(frame["data_dir"])
    fmt = cfg.pipeline.radar_format
    kind = array_kind(fmt)
    sweep_rel, img_rel = frame.get("sweep_path"), frame.get(f"{kind}_path")
    if not sweep_rel or not img_rel:
        raise FileNotFoundError(f"frame {frame['index']} has no stored sweep or {fmt} image")
    what = f"frame {frame['index']} of {frame.get('drive')}"
    sw = read_sweep_arrays(frame_array_path(sweep_rel, data_dir), frame.get("sweep_sha256"), f"{what}: sweep")
    img = read_radar_array(frame_array_path(img_rel, data_dir), fmt, frame.get(f"{kind}_sha256"),
                           f"{what}: {fmt}").astype(np.float32)
    T = np.asarray(sw.get("T_radar_lidar"), dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"frame {frame['index']}: sweep file has no valid T_radar_lidar")
    pts = np.asarray(sw.get("points", np.zeros((0, 4))), dtype=np.float64)
    if pts.ndim == 2 and pts.shape[1] >= 3 and len(pts):
        pts = apply(invert(T), pts)
    grid = grid or BEVGrid(float(frame.get("resolution") or DEFAULT_RESOLUTION))
    if img.ndim != 2 or img.shape != grid.shape:
        raise ValueError(f"frame {frame['index']}: {cfg.pipeline.radar_format} image has shape {img.shape}, "
                         f"the BEV grid at {grid.resolution} m/px needs {grid.shape}")
    res = label_sweep(pts, T, img, detectors, cfg, grid, run_id, name=f"frame {frame['index']} of {frame.get('drive')}")
    if cfg.pipeline.write_stages:
        meta = {"frame_id": frame["id"], "index": frame["index"], "run": frame.get("run_name"),
                "auc_threshold": cfg.radar_filter.auc_threshold, "radar_format": cfg.pipeline.radar_format,
                "warning": res.warning}
        _write_stages(stage_path(data_dir, frame["index"]), res.stages, meta)
    return res
