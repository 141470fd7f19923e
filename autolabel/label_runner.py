"""`radarlabel autolabel` over many frames, on the executor of cluster.executor.

The frames to label (unverified, with a stored sweep, not yet committed by this model run from
the same inputs) go out in batches as tasks. A task labels its frames (autolabel.run.label_frame:
detectors, TTA, fusion, radar-response filter; the stage files are written atomically into the
data folder) and returns the box rows; it opens no DB. Its detectors are built once per worker
process (cluster.worker_state), not once per task. This process, the only DB writer, commits each
batch as it arrives in one transaction: the boxes (db.ingest.replace_pending_auto_boxes, which
never touches a box a human reviewed) and, for each frame, the run's mark with the checksum of the
frame's inputs (db.runs.mark_labelled). A rerun after a killed client or a failed batch skips the
marked frames and labels the rest; a batch that Dask ran twice (its worker died) commits the same
rows again, which replaces them: nothing is duplicated or lost.

This module never reads truth (neither sim.truth nor db.eval_truth).
"""
from __future__ import annotations

import errno
import hashlib
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from sqlalchemy import and_, or_, select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from autolabel.config import AutolabelConfig, load_autolabel_config
from autolabel.run import config_key, label_frame, load_detectors
from cluster.executor import open_executor
from cluster.spec import ClusterSpec
from cluster.worker_state import worker_cached
from db.engine import normalize_url, open_db, run_write, session_scope, sqlite_path
from db.ingest import replace_pending_auto_boxes, upsert_model_run
from db.models import Box, Drive, Frame
from db.runs import labelled_frames, mark_labelled
from geometry.boxes import rotated_iou
from store.checksum import sha256_file
from store.data_folder import array_kind
from store.frame_files import resolve_data_dir
from store.progress import Progress

__all__ = ["run_autolabel", "select_frames", "label_batch", "inputs_key", "REVIEWED_IOU"]

log = logging.getLogger(__name__)

# A stage file that cannot be written fails the run (these errors hit every frame alike), while a
# frame whose arrays cannot be read is skipped and reported.
_WRITE_FAILURES = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT}
REVIEWED_IOU = 0.3   # a new auto box this close to a reviewed box is that box again (vehicles do not overlap)


def inputs_key(frame: dict, radar_format: str) -> str:
    """Checksum of what a frame is labelled from: its sweep's and its radar image's sha256."""
    kind = array_kind(radar_format)
    payload = f"{frame.get('sweep_sha256')}|{radar_format}|{frame.get(f'{kind}_sha256')}"
    return hashlib.sha256(payload.encode()).hexdigest()


def run_autolabel(db_url: str, cluster: ClusterSpec | None = None, config_path: str | os.PathLike | None = None,
                  drives: Sequence[str] | None = None, batch: int = 6, progress: bool = True,
                  log_fn: Callable[[str], None] | None = None, redo: bool = False) -> dict:
    """Auto-label every unverified frame with a stored sweep (of `drives`, or all) that this
    configuration and checkpoint have not labelled from the same inputs yet (all of them with
    `redo`); returns a report. `wall_s` includes the cluster's start-up (`cluster_startup_s`)."""
    t0 = time.perf_counter()
    cfg_path = None if config_path is None else str(Path(config_path).resolve())
    cfg = load_autolabel_config(cfg_path)
    ckpt = cfg.lidar_bev.checkpoint_path()
    if not ckpt.is_file():
        raise FileNotFoundError(f"LiDAR BEV checkpoint not found: {ckpt} (train one with `radarlabel train-lidar`)")
    sha = sha256_file(ckpt)
    url = normalize_url(db_url)
    run_name = f"autolabel-{config_key(cfg, sha)}"
    engine = open_db(url)
    say = log_fn or (lambda m: None)
    try:
        run, frames, done = _open_run(engine, cfg, run_name, ckpt, sha, drives, redo)
        chunks = [frames[i:i + batch] for i in range(0, len(frames), batch)]
        spec = cluster if cluster is not None and chunks else ClusterSpec("in-process")   # no work: no cluster
        tally = _Tally(len(frames), done, say, progress)
        try:
            with open_executor(spec, say, preload=("autolabel.label_runner",)) as ex:
                quiet = spec.kind != "in-process"
                for c in chunks:
                    ex.submit(label_batch, c, cfg_path, sha, run, quiet, tag=c)
                for task in ex.completed():
                    if task.error is not None:
                        raise task.error
                    t1 = time.perf_counter()
                    counts = _commit_batch(engine, run, cfg.pipeline.radar_format, task.tag, task.result())
                    tally.totals["commit_s"] += time.perf_counter() - t1
                    tally.add(counts, in_process=not quiet)
                startup, label, n_workers = ex.startup_s, ex.label, ex.workers
        finally:
            tally.close()
    finally:
        engine.dispose()
    wall = time.perf_counter() - t0
    return {"db": url, "model_run": run_name, "model_run_id": run, "checkpoint": str(ckpt), "cluster": label,
            "workers": n_workers, "cluster_startup_s": startup,
            **tally.totals, "warnings": len(tally.warnings), "warning_messages": tally.warnings[:50],
            "errors": len(tally.errors), "error_messages": tally.errors[:50],
            "auc_threshold": cfg.radar_filter.auc_threshold, "radar_format": cfg.pipeline.radar_format,
            "wall_s": wall, "frames_per_s": tally.totals["labelled"] / wall if wall > 0 else math.nan}


def _open_run(engine: Engine, cfg: AutolabelConfig, run_name: str, ckpt: Path, sha: str,
              drives: Sequence[str] | None, redo: bool) -> tuple[int, list[dict], int]:
    """The labels' model run (created once per config and checkpoint), the frames to label, and
    how many were left out because this run already committed them from the same inputs."""
    run = run_write(engine, lambda s: upsert_model_run(
        s, run_name, kind="autolabel", config=cfg.to_dict(), checkpoint_path=str(ckpt),
        checkpoint_sha256=sha, data_format="lidar-bev",
        notes="LiDAR auto-labelling: geometric + BEV detectors, 8-way TTA, soft-NMS 0.9, radar AUC filter").id)
    frames = select_frames(engine, drives, run_name)
    if redo:
        return run, frames, 0
    with session_scope(engine) as s:
        marks = labelled_frames(s, run)
    fmt = cfg.pipeline.radar_format
    todo = [f for f in frames if marks.get(f["id"]) != inputs_key(f, fmt)]
    return run, todo, len(frames) - len(todo)


def select_frames(engine: Engine, drives: Sequence[str] | None, run_name: str) -> list[dict]:
    """The unverified frames with a stored sweep (of `drives`, or all), as task payloads."""
    with session_scope(engine) as s:
        q = (select(Frame.id, Frame.index, Frame.sweep_path, Frame.img_music_path, Frame.img_fft_path,
                    Frame.sweep_sha256, Frame.img_music_sha256, Frame.img_fft_sha256,
                    Drive.data_dir, Drive.name, Drive.meta)
             .join(Drive, Drive.id == Frame.drive_id)
             .where(Frame.verification != "verified", Frame.sweep_path.is_not(None))
             .order_by(Drive.id, Frame.index))
        if drives:
            q = q.where(Drive.name.in_(list(drives)))
        rows = s.execute(q).all()
        if drives:
            known = set(s.scalars(select(Drive.name).where(Drive.name.in_(list(drives)))))
            missing = sorted(set(drives) - known)
            if missing:
                raise LookupError(f"no drive {missing[0]!r} in the database")
    db_file = sqlite_path(str(engine.url))   # a relative data folder lies beside the SQLite file
    base = db_file.parent if db_file is not None else None
    out = []
    for r in rows:
        meta = r.meta if isinstance(r.meta, dict) else {}
        data_dir = resolve_data_dir(r.data_dir, base)
        # r[1] is Frame.index (to a type checker, r.index is the tuple method)
        out.append({"id": int(r.id), "index": int(r[1]), "sweep_path": r.sweep_path,
                    "img_music_path": r.img_music_path, "img_fft_path": r.img_fft_path,
                    "sweep_sha256": r.sweep_sha256, "img_music_sha256": r.img_music_sha256,
                    "img_fft_sha256": r.img_fft_sha256, "data_dir": str(data_dir) if data_dir else None,
                    "drive": r.name, "run_name": run_name,
                    "resolution": (meta.get("options") or {}).get("resolution_m")})
    return out


def _worker_detectors(cfg_path: str | None, checkpoint_sha: str, quiet: bool) -> tuple[AutolabelConfig, Any]:
    """The config and detectors of this worker process, built by its first task."""
    def make() -> tuple[AutolabelConfig, Any]:
        if quiet:   # a worker's warnings travel back with its results; the client logs them
            logging.getLogger("autolabel").setLevel(logging.ERROR)
        cfg = load_autolabel_config(cfg_path)
        return cfg, load_detectors(cfg)

    return worker_cached(("autolabel-detectors", cfg_path, checkpoint_sha), make)


def label_batch(frames: list[dict], cfg_path: str | None, checkpoint_sha: str, run_id: int, quiet: bool) -> dict:
    """The task: label frames (no DB); returns their box rows, warnings and errors."""
    cfg, detectors = _worker_detectors(cfg_path, checkpoint_sha, quiet)
    results, errors = [], []
    seconds = 0.0
    for fr in frames:
        t0 = time.perf_counter()
        try:
            res = label_frame(fr, detectors, cfg, run_id)
        except (OSError, ValueError) as exc:
            if isinstance(exc, OSError) and exc.errno in _WRITE_FAILURES:
                raise   # the data folder cannot be written (full, read-only): stop, do not skip every frame
            errors.append(str(exc).splitlines()[0])
            continue
        seconds += time.perf_counter() - t0
        results.append({"frame_id": fr["id"], "rows": res.rows, "n_fused": res.n_fused, "warning": res.warning})
    return {"frames": len(frames), "results": results, "errors": errors, "label_seconds": seconds}


def _commit_batch(engine: Engine, run_id: int, radar_format: str, frames: list[dict], out: dict) -> dict:
    """One batch's boxes and marks in one transaction; returns its counts for the tally."""
    keys = {f["id"]: inputs_key(f, radar_format) for f in frames}
    on_reviewed = [0]

    def write(session: Session) -> list:
        reps = []
        on_reviewed[0] = 0
        for r in out["results"]:
            rows = _off_reviewed_labels(session, r["frame_id"], r["rows"])
            on_reviewed[0] += len(r["rows"]) - len(rows)
            rep = replace_pending_auto_boxes(session, r["frame_id"], rows, model_run_id=run_id)
            mark_labelled(session, r["frame_id"], run_id, keys[r["frame_id"]], rep.added)
            reps.append(rep)
        return reps

    reps = run_write(engine, write) if out["results"] else []
    res = out["results"]
    return {"frames": out["frames"], "labelled": len(res), "errors": out["errors"],
            "warnings": [r["warning"] for r in res if r["warning"]],
            "added": sum(r.added for r in reps), "removed": sum(r.removed for r in reps),
            "retired": sum(r.retired for r in reps), "kept_reviewed": sum(r.kept_reviewed for r in reps),
            "skipped_verified": sum(1 for r in reps if r.skipped_verified),
            "fused": sum(r["n_fused"] for r in res),
            "dropped_by_filter": sum(r["n_fused"] - len(r["rows"]) for r in res),
            "dropped_on_reviewed": on_reviewed[0], "label_seconds": out["label_seconds"]}


def _off_reviewed_labels(session: Session, frame_id: int, rows: list[dict]) -> list[dict]:
    """The rows that do not lie on a box a human already decided on this frame (a live human box,
    an accepted or a rejected auto box) at rotated IoU >= REVIEWED_IOU: a re-run (after a killed
    run, or with a new config) must not put a new pending copy of a vehicle on top of its reviewed
    label, nor ask again about a box the reviewer rejected. Read in the write transaction."""
    if not rows:
        return rows
    reviewed = session.execute(
        select(Box.cx, Box.cy, Box.length, Box.width, Box.yaw)
        .where(Box.frame_id == frame_id, Box.deleted_at.is_(None),
               or_(Box.source == "human", and_(Box.source == "auto", Box.review.in_(("accepted", "rejected")))))
    ).all()
    if not reviewed:
        return rows
    new = np.array([[r[k] for k in ("cx", "cy", "length", "width", "yaw")] for r in rows], dtype=np.float64)
    iou = rotated_iou(new, np.array(reviewed, dtype=np.float64))
    return [r for r, m in zip(rows, iou.max(axis=1), strict=True) if m < REVIEWED_IOU]


class _Tally:
    """The run's counts, warnings and errors, summed over the batches as they are committed."""

    def __init__(self, n_frames: int, done: int, say: Callable[[str], None], progress: bool):
        self.totals: dict[str, float] = {
            "frames": n_frames, "already_labelled": done, "labelled": 0, "added": 0, "removed": 0, "retired": 0,
            "kept_reviewed": 0, "skipped_verified": 0, "fused": 0, "dropped_by_filter": 0,
            "dropped_on_reviewed": 0, "label_seconds": 0.0, "commit_s": 0.0}
        self.warnings: list[str] = []
        self.errors: list[str] = []
        self.say = say
        if done:
            say(f"autolabel: {done} frame(s) already labelled by this run from the same inputs are left out "
                "(--redo labels them again)")
        self.bar = Progress("autolabel", "frame", n_frames) if progress else None

    def add(self, r: dict, in_process: bool) -> None:
        """One batch's counts; a worker's warnings are logged here (the worker's logging is quiet)."""
        for k in self.totals:
            if k not in ("frames", "already_labelled", "commit_s"):
                self.totals[k] += r[k]
        if not in_process:
            for w in r["warnings"]:
                log.warning("degenerate sweep, no boxes: %s", w)
        self.warnings.extend(r["warnings"])
        self.errors.extend(r["errors"])
        for e in r["errors"]:
            self.say(f"warning: {e}")
        if self.bar is not None:
            self.bar.update(r["frames"])

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
