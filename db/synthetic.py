"""Fill a DB with synthetic rows fast (bulk inserts), for scale benchmarks and load tests.

The rows look like a real project mid-review: frames at 2 Hz spread over drives, ~5 auto boxes per
frame, a verification subset in random order, part of it verified (accepted, rejected and
corrected boxes, added boxes, scene tags in the paper's 22/47/22/7/2 % shares), train/val/test
splits and predictions of one model run on the test split. It goes through the real schema
(migrations, CHECK constraints and counter triggers), only skipping the per-action Python path.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from datetime import datetime, timedelta
from typing import Any, Callable

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.engine import Connection, Engine

from db.engine import driver_connection, is_sqlite
from db.models import SCENES, Annotator, Box, Drive, Frame, ModelRun, table, utcnow

PAPER_FRAMES = 102_544
SCENE_SHARES = (0.22, 0.47, 0.22, 0.07, 0.02)  # highway, local, crossing, parking-lot, other (paper Table 2)


@dataclass
class FillStats:
    frames: int
    drives: int
    boxes: int
    subset: int
    verified: int
    seconds: float


@dataclass
class _Plan:
    """Per-frame draws of a fill: drive and index, subset order, review state, scene, split, box count."""

    drive_of: np.ndarray
    index_in_drive: np.ndarray
    n_subset: int
    subset_order: np.ndarray
    verified: np.ndarray
    in_progress: np.ndarray
    scene: np.ndarray
    split: np.ndarray
    n_boxes: np.ndarray


def _fixed_rows(conn: Connection, now: datetime, n_drives: int) -> None:
    """Two annotators, one model run, the drives."""
    with conn.begin():
        conn.execute(table(Annotator).insert(), [{"id": 1, "name": "synthetic-a", "created_at": now},
                                                 {"id": 2, "name": "synthetic-b", "created_at": now}])
        conn.execute(table(ModelRun).insert(), [{"id": 1, "name": "synthetic-net", "kind": "radar_detector",
                                                 "created_at": now, "data_format": "img_music",
                                                 "config": {"synthetic": True}}])
        conn.execute(table(Drive).insert(), [
            {"id": d + 1, "name": f"synthetic-{d:03d}", "rig_id": "rig-synthetic", "source_path": f"/rec/{d:03d}",
             "data_dir": "/data/synthetic", "calib_x": 0.8, "calib_y": -0.5, "calib_yaw": 0.02,
             "calib_residuals": {"rms_m": 0.03}, "calib_n_reflectors": 6, "clock_offset_s": 0.021,
             "clock_offset_confidence": 0.9, "build_state": "built", "created_at": now, "updated_at": now}
            for d in range(n_drives)])


def _plan(rng: np.random.Generator, n_frames: int, n_drives: int, subset_fraction: float,
          verified_fraction: float, boxes_per_frame: float) -> _Plan:
    drive_of = np.sort(rng.integers(0, n_drives, n_frames))
    index_in_drive = np.zeros(n_frames, dtype=np.int64)
    for d in range(n_drives):
        sel = np.flatnonzero(drive_of == d)
        index_in_drive[sel] = np.arange(sel.size)
    n_subset = int(round(subset_fraction * n_frames))
    subset = rng.choice(n_frames, n_subset, replace=False)        # subset position -> frame row
    subset_order = np.full(n_frames, -1, dtype=np.int64)
    subset_order[subset] = np.arange(1, n_subset + 1)
    verified = np.zeros(n_frames, dtype=bool)
    verified[rng.choice(subset, int(verified_fraction * n_subset), replace=False)] = True
    in_progress = np.zeros(n_frames, dtype=bool)
    rest = subset[~verified[subset]]
    in_progress[rng.choice(rest, max(1, rest.size // 50), replace=False)] = True
    scene = np.full(n_frames, -1)
    scene[verified] = rng.choice(len(SCENES), int(verified.sum()), p=SCENE_SHARES)
    split = rng.choice(3, n_frames, p=(0.8, 0.1, 0.1))
    n_boxes = rng.poisson(boxes_per_frame, n_frames)
    return _Plan(drive_of, index_in_drive, n_subset, subset_order, verified, in_progress, scene, split, n_boxes)


def _frame_rows(conn: Connection, plan: _Plan, now: datetime, chunk: int) -> None:
    splits = ("train", "val", "test")
    rows: list[dict[str, Any]] = []
    with conn.begin():
        for i in range(plan.drive_of.size):
            d, k = int(plan.drive_of[i]), int(plan.index_in_drive[i])
            verified, order = bool(plan.verified[i]), int(plan.subset_order[i])
            stem = f"{d:03d}/{k:06d}"
            row = {"id": i + 1, "drive_id": d + 1, "frame_index": k, "radar_t": 1000.0 + 0.5 * k,
                   "lidar_t": 1000.021 + 0.5 * k, "sweep_n_points": 110_000,
                   "scene": SCENES[plan.scene[i]] if plan.scene[i] >= 0 else None,
                   "verification": "verified" if verified else ("in_progress" if plan.in_progress[i] else "unverified"),
                   "verified_by_id": 1 if verified else None,
                   "verified_at": now if verified else None,
                   "in_subset": order > 0, "subset_order": order if order > 0 else None,
                   "split": splits[plan.split[i]], "geometry_changed": False, "version": 2 if verified else 1,
                   "created_at": now, "updated_at": now}
            for kind in ("data_fft", "img_fft", "data_music", "img_music", "sweep"):
                row[f"{kind}_path"] = f"{stem}_{kind}.npy"
                row[f"{kind}_sha256"] = f"{(i * 7919 + len(kind)) % 16**16:016x}" * 4
            rows.append(row)
            if len(rows) >= chunk:
                conn.execute(table(Frame).insert(), rows)
                rows.clear()
        if rows:
            conn.execute(table(Frame).insert(), rows)


def _label_rows(rng: np.random.Generator, i: int, m: int, verified: bool, box_id: int, now: datetime,
                later: datetime) -> tuple[list[dict[str, Any]], int, tuple[np.ndarray, ...]]:
    """A frame's auto boxes (reviewed on a verified frame) and its added human box; returns the
    rows, the last box id and the drawn geometry (cx, cy, yaw, length, width)."""
    rows: list[dict[str, Any]] = []
    cx = rng.uniform(3.0, 38.0, m)
    cy = rng.uniform(-35.0, 35.0, m)
    yaw = rng.uniform(-np.pi / 2, np.pi / 2, m)
    ln = rng.uniform(3.8, 5.2, m)
    wd = rng.uniform(1.6, 2.0, m)
    verdict = rng.choice(3, m, p=(0.8, 0.1, 0.1)) if verified else np.full(m, -1)
    for j in range(m):
        box_id += 1
        base = {"id": box_id, "frame_id": i + 1, "cx": float(cx[j]), "cy": float(cy[j]),
                "length": float(ln[j]), "width": float(wd[j]), "yaw": float(yaw[j]),
                "created_at": now, "updated_at": now, "model_run_id": None, "corrects_box_id": None,
                "score": 0.5 + 0.5 * float(rng.random()), "auc": float(rng.random()),
                "provenance": None, "created_by_id": None, "updated_by_id": None,
                "deleted_at": None, "deleted_reason": None, "version": 1}
        if verdict[j] < 0:
            rows.append(dict(base, source="auto", review="pending"))
        elif verdict[j] < 2:
            rows.append(dict(base, source="auto", review=("accepted", "rejected")[verdict[j]],
                             updated_by_id=1, version=2))
        else:
            auto_id = box_id
            rows.append(dict(base, source="auto", review="edited", updated_by_id=1, version=2,
                             deleted_at=later, deleted_reason="superseded"))
            box_id += 1
            rows.append(dict(base, id=box_id, source="human", review="edited", corrects_box_id=auto_id,
                             cx=float(cx[j]) + 0.3, created_by_id=1, updated_by_id=1, score=None, auc=None))
    if verified and rng.random() < 0.3:
        box_id += 1
        rows.append({"id": box_id, "frame_id": i + 1, "source": "human", "review": "added",
                     "cx": 20.0, "cy": 0.0, "length": 4.5, "width": 1.8, "yaw": 0.0,
                     "created_at": now, "updated_at": now, "model_run_id": None, "corrects_box_id": None,
                     "score": None, "auc": None, "provenance": None, "created_by_id": 1,
                     "updated_by_id": 1, "deleted_at": None, "deleted_reason": None, "version": 1})
    return rows, box_id, (cx, cy, yaw, ln, wd)


def _prediction_rows(i: int, geometry: tuple[np.ndarray, ...], box_id: int,
                     now: datetime) -> tuple[list[dict[str, Any]], int]:
    """Predictions of the one model run on a test frame: its auto boxes, shifted, with variances."""
    cx, cy, yaw, ln, wd = geometry
    rows = []
    for j in range(cx.size):
        box_id += 1
        rows.append({"id": box_id, "frame_id": i + 1, "source": "prediction", "review": None,
                     "cx": float(cx[j]) + 0.2, "cy": float(cy[j]), "length": float(ln[j]),
                     "width": float(wd[j]), "yaw": float(yaw[j]), "created_at": now, "updated_at": now,
                     "model_run_id": 1, "corrects_box_id": None, "score": 0.7, "auc": None,
                     "provenance": None, "created_by_id": None, "updated_by_id": None,
                     "deleted_at": None, "deleted_reason": None, "version": 1,
                     "var_x": 0.1, "cov_xy": 0.01, "var_y": 0.2, "sigma_length": 0.3,
                     "sigma_width": 0.15, "sigma_yaw": 0.05})
    return rows, box_id


def _box_rows(conn: Connection, rng: np.random.Generator, plan: _Plan, now: datetime, chunk: int) -> int:
    """Every frame's boxes, in chunks of executemany; returns how many were written."""
    box_id = 0
    total = 0
    later = now + timedelta(minutes=5)
    rows: list[dict[str, Any]] = []
    with conn.begin():
        for i in range(plan.drive_of.size):
            labels, box_id, geometry = _label_rows(rng, i, int(plan.n_boxes[i]), bool(plan.verified[i]), box_id,
                                                   now, later)
            rows.extend(labels)
            if plan.split[i] == 2:
                preds, box_id = _prediction_rows(i, geometry, box_id, now)
                rows.extend(preds)
            if len(rows) >= chunk:
                total += len(rows)
                _insert_boxes(conn, rows)
                rows.clear()
        if rows:
            total += len(rows)
            _insert_boxes(conn, rows)
    return total


def fill_synthetic(engine: Engine, n_frames: int = PAPER_FRAMES, boxes_per_frame: float = 5.0, *,
                   n_drives: int = 40, subset_fraction: float = 0.25, verified_fraction: float = 0.4,
                   seed: int = 0, chunk: int = 20_000,
                   progress: Callable[[str], None] | None = None) -> FillStats:
    """Insert n_frames frames with Poisson(boxes_per_frame) auto boxes each into an empty DB.

    verified_fraction of the subset is verified; their boxes are 80 % accepted, 10 % rejected and
    10 % corrected (auto box superseded + human 'edited' box), with 0.3 added boxes per frame.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    say = progress or (lambda _msg: None)
    with engine.connect() as conn:
        if is_sqlite(engine):  # a throw-away fill: no fsync per commit (set outside a transaction)
            driver_connection(conn).execute("PRAGMA synchronous=OFF")
        if conn.execute(select(func.count()).select_from(Frame)).scalar():
            raise ValueError("fill_synthetic needs a DB without frames")
        conn.commit()
        now = utcnow()
        _fixed_rows(conn, now, n_drives)
        plan = _plan(rng, n_frames, n_drives, subset_fraction, verified_fraction, boxes_per_frame)
        say(f"fill: {n_frames} frames in {n_drives} drives")
        _frame_rows(conn, plan, now, chunk)
        say(f"fill: ~{int(plan.n_boxes.sum())} auto boxes")
        total = _box_rows(conn, rng, plan, now, chunk)
        if is_sqlite(engine):
            conn.exec_driver_sql("ANALYZE")
            conn.commit()
            driver_connection(conn).execute("PRAGMA synchronous=FULL")
    return FillStats(frames=n_frames, drives=n_drives, boxes=total, subset=plan.n_subset,
                     verified=int(plan.verified.sum()), seconds=time.perf_counter() - t0)


_PRED_COLS = ("var_x", "cov_xy", "var_y", "sigma_length", "sigma_width", "sigma_yaw")


def _insert_boxes(conn: Connection, rows: list[dict[str, Any]]) -> None:
    """executemany needs one key set: label rows get NULL uncertainty."""
    for r in rows:
        for c in _PRED_COLS:
            r.setdefault(c, None)
    conn.execute(table(Box).insert(), rows)


def stats_dict(stats: FillStats) -> dict[str, Any]:
    """The fill's numbers as a JSON-ready dict."""
    return asdict(stats)
