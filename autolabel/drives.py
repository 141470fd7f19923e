"""Managing built drives: list them, store manual overrides and re-derive, remove them.

A manual clock offset or calibration is stored in the DB (db.ingest.set_drive_override) and wins
over the estimate from then on, in this and in every later build. Storing one re-derives the
drive at once: the frames are paired again and their arrays recomputed where anything changed.
A frame whose geometry moved (any frame after a new calibration; after a new offset, the frames
now paired with another radar frame) loses its pending auto boxes, so the auto-labeller redoes
them, and, where a human verified it or reviewed a box on it, is flagged for a second look;
human boxes are never changed (autolabel.build_commit.commit_frames).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

from sqlalchemy import func, select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from autolabel.build_commit import build_drive
from autolabel.buildup import BuildOptions
from autolabel.sync import SyncConfig
from db.engine import run_write, session_scope
from db.ingest import count_human_labels, delete_drive, get_drive, set_drive_override
from db.models import Drive, Frame
from store.data_folder import remove_drive_dir
from store.progress import Progress


def _options_of(meta: dict):
    """The BuildOptions a drive was built with (so a re-derivation reuses its estimates)."""
    o = (meta or {}).get("build_options") or {}
    kw = {k: o[k] for k in ("rate_hz", "resolution_m", "sweep_margin_m") if k in o}
    if "sync_window_s" in o:
        kw["sync"] = SyncConfig(window_s=float(o["sync_window_s"]))
    return BuildOptions(**kw)


def list_drives(engine: Engine) -> list[dict]:
    """One summary per drive: state, frames, calibration, clock offset, overrides, data folder."""
    out = []
    with session_scope(engine) as s:
        counts = dict(s.execute(select(Frame.drive_id, func.count()).group_by(Frame.drive_id)).all())
        for d in s.scalars(select(Drive).order_by(Drive.name)):
            meta = d.meta or {}
            sync = meta.get("sync", {})
            cal = d.effective_calibration
            res = d.calib_residuals or {}
            out.append({
                "drive": d.name, "id": d.id, "state": d.build_state, "error": d.build_error,
                "frames": int(counts.get(d.id, 0)), "human_labels": count_human_labels(s, d.id),
                "rig_id": d.rig_id, "source": d.source_path, "data_dir": d.data_dir,
                "calibration": None if cal is None else {"x": cal[0], "y": cal[1], "yaw": cal[2],
                                                         "yaw_deg": math.degrees(cal[2]),
                                                         "manual": d.override_calib_x is not None,
                                                         "rms_m": res.get("rms_m"),
                                                         "n_reflectors": d.calib_n_reflectors},
                "clock_offset_s": d.effective_clock_offset_s,
                "clock_offset_confidence": d.clock_offset_confidence,
                "clock_offset_manual": d.override_clock_offset_s is not None,
                "clock_offset_confident": (True if d.override_clock_offset_s is not None
                                           else bool(sync.get("confident", False))),
                "note": d.override_note})
    return out


def _drive(session: Session, name: str) -> Drive:
    return get_drive(session, name)


def rederive(engine: Engine, name: str, log: Callable[[str], None] | None = None, progress: bool = True) -> dict:
    """Build the drive again from its source folder with its stored overrides."""
    with session_scope(engine) as s:
        d = _drive(s, name)
        source, meta, drive_id = d.source_path, dict(d.meta or {}), d.id
    if not source or not Path(source).is_dir():
        raise FileNotFoundError(f"drive {name!r}: its source folder {source} is gone; cannot re-derive the frames")
    root = meta.get("data_root")
    if not root:
        raise ValueError(f"drive {name!r} has no data folder recorded; build it first")
    bar = None
    if progress:
        bar = Progress(f"re-derive {name}", "frame")

    def step(n: int) -> None:
        if bar is None:
            return
        if n < 0:
            bar.total = -n
        else:
            bar.update(n)

    try:
        rep = build_drive(source, engine, root, _options_of(meta), progress=step, log=log)
    finally:
        if bar is not None:
            bar.close()
    with session_scope(engine) as s:
        rep["frames_flagged"] = s.scalar(select(func.count()).select_from(Frame).where(
            Frame.drive_id == drive_id, Frame.geometry_changed.is_(True))) or 0
    return rep


def set_offset(engine: Engine, name: str, offset_s: float | None, note: str | None = None,
               log: Callable[[str], None] | None = None, progress: bool = True) -> dict:
    """Store (or clear, with None) the manual clock offset, then re-derive the drive."""
    if offset_s is not None and not (math.isfinite(offset_s) and abs(offset_s) < 10.0):
        raise ValueError(f"clock offset must be a finite number of seconds below 10 s, got {offset_s}")

    def write(session: Session) -> Any:
        d = _drive(session, name)
        set_drive_override(session, d.id, clock_offset_s=offset_s, note=note)

    run_write(engine, write)
    return rederive(engine, name, log, progress)


def set_calibration(engine: Engine, name: str, xyyaw: tuple[float, float, float] | None, note: str | None = None,
                    log: Callable[[str], None] | None = None, progress: bool = True) -> dict:
    """Store (or clear, with None) the manual calibration (x, y, yaw: LiDAR -> radar), re-derive."""
    if xyyaw is not None:
        x, y, yaw = (float(v) for v in xyyaw)
        if not all(math.isfinite(v) for v in (x, y, yaw)) or abs(x) > 20 or abs(y) > 20:
            raise ValueError(f"calibration must be finite with |x|, |y| <= 20 m, got x={x}, y={y}, yaw={yaw}")
        xyyaw = (x, y, yaw)

    def write(session: Session) -> Any:
        d = _drive(session, name)
        set_drive_override(session, d.id, calibration=xyyaw, note=note)

    run_write(engine, write)
    return rederive(engine, name, log, progress)


def remove_drive(engine: Engine, name: str, force: bool = False) -> dict:
    """Delete a drive, its frames, boxes and truth, and its data folder.

    Refused while the drive holds human labels (human boxes, or auto boxes a person reviewed)
    unless `force`: labels are exported by the label tool before a drive goes.
    """
    def write(session: Session) -> Any:
        d = _drive(session, name)
        n_human = count_human_labels(session, d.id)
        data_dir = d.data_dir
        frames = delete_drive(session, d.id, force=force)
        return frames, n_human, data_dir

    frames, n_human, data_dir = run_write(engine, write)
    removed = remove_drive_dir(data_dir, name) if data_dir else False
    return {"drive": name, "frames_removed": frames, "human_labels_removed": n_human if force else 0,
            "data_dir": data_dir, "data_removed": removed}


__all__ = ["list_drives", "rederive", "set_offset", "set_calibration", "remove_drive"]
