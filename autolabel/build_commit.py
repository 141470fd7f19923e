"""The DB writer's side of `radarlabel build` (docs/buildup.md): what the client commits for the
drives that workers plan and build.

autolabel.buildup computes without a DB (a Dask worker may run it on another machine); this module
holds every write of a build, done by one process: reading a drive's stored row before it is
planned (`read_stored`), upserting it with its plan (`commit_plan`) or its failure
(`record_plan_failure`), committing a batch of frame rows (`commit_frames`, idempotent: an upsert
by drive and index), and finishing the drive (`finish_drive`). `plan_drive` and `build_drive` put
the stages together in one process.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

from sqlalchemy import select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from autolabel.buildup import (
    BuildOptions,
    DrivePlan,
    PlanFailure,
    PlannedDrive,
    StoredDrive,
    build_frames,
    compute_plan,
    drive_name_of,
)
from autolabel.pairing import Pair
from db.engine import run_write, session_scope
from db.ingest import flag_geometry_changed, replace_pending_auto_boxes, upsert_drive, upsert_frames
from db.models import ARRAY_KINDS, Drive, Frame
from store.checksum import sha256_file_or_none

__all__ = ["read_stored", "commit_plan", "record_plan_failure", "commit_frames", "finish_drive", "plan_drive",
           "build_drive"]


def read_stored(engine: Engine, path: str | Path) -> StoredDrive:
    """The drive row's overrides and estimates; ValueError when its name belongs to another folder."""
    path = Path(path).resolve()
    name = drive_name_of(path)
    with session_scope(engine) as s:
        row = s.scalar(select(Drive).where(Drive.name == name))
        if row is None:
            return StoredDrive(name, None, None)
        if row.source_path and Path(row.source_path).resolve() != path:
            raise ValueError(f"drive name {name!r} is already used by {row.source_path}; "
                             "rename the drive folder or remove the other drive first")
        stored = {"calibration": row.effective_calibration if row.override_calib_x is not None else None,
                  "offset": row.override_clock_offset_s, "meta": dict(row.meta or {}),
                  "estimate_offset": row.clock_offset_s, "estimate_conf": row.clock_offset_confidence,
                  "estimate_calib": row.calib_x is not None}
        return StoredDrive(name, stored, row.id)


def record_plan_failure(engine: Engine, failure: PlanFailure) -> None:
    """The 'failed' state of a drive that could not be planned, where its row is kept."""
    if failure.keep_row:
        run_write(engine, upsert_drive, failure.name, rig_id=failure.rig_id, source_path=failure.path,
                  build_state="failed", build_error=failure.msg)


def commit_plan(engine: Engine, p: PlannedDrive) -> DrivePlan:
    """Upsert the drive row (state 'building') and list the frames that still need building."""
    drive_id, rows = run_write(engine, _upsert_building, p)
    existing = {int(r[1]): {"id": int(r[0]), "radar_t": r[2]} for r in rows}
    todo = frames_to_build(p.pairs, {int(r[1]): r for r in rows}, Path(p.data_dir), p.derivation_changed)
    summary = {"drive": p.name, "path": p.path, "drive_id": drive_id, "frames_planned": len(p.pairs),
               "frames_to_build": len(todo), "calibration": p.calib_info, "sync": p.sync_info,
               "problems": len(p.problems), "derivation_changed": p.derivation_changed}
    return DrivePlan(p.name, p.path, p.data_dir, drive_id, p.problems, p.T, p.geometry, p.cut, p.ref,
                     p.offset, p.derivation, p.derivation_changed, p.pairs, todo, existing, p.notes, summary, p.options)


def _upsert_building(session: Session, p: PlannedDrive) -> tuple[int, Sequence[Any]]:
    """Upsert the drive row (state 'building'); returns its id and its stored frames' paths and
    checksums."""
    d = upsert_drive(session, p.name, rig_id=p.rig_id, source_path=p.path, data_dir=p.data_dir,
                     build_state="building", build_error=None, meta=p.meta_out, **p.fields)
    rows = session.execute(select(Frame.id, Frame.index, Frame.radar_t, Frame.lidar_t,
                                  *[getattr(Frame, f"{k}_path") for k in ARRAY_KINDS],
                                  *[getattr(Frame, f"{k}_sha256") for k in ARRAY_KINDS])
                           .where(Frame.drive_id == d.id)).all()
    return d.id, rows


def frames_to_build(pairs: list[Pair], stored: dict[int, Any], data_dir: Path,
                     derivation_changed: bool) -> list[Pair]:
    """The pairs whose frame is not stored as it would be built now (same times, same derivation,
    every array on disk with its checksum)."""
    n = len(ARRAY_KINDS)
    todo = []
    for p in pairs:
        r = stored.get(p.index)
        if r is not None and not derivation_changed and r[2] == p.radar_t and r[3] == p.lidar_t \
                and all(r[4 + i] and r[4 + n + i] and sha256_file_or_none(data_dir / r[4 + i]) == r[4 + n + i]
                        for i in range(n)):
            continue
        todo.append(p)
    return todo


def commit_frames(engine: Engine, plan: DrivePlan, rows: list[dict]) -> int:
    """Upsert frame rows in one transaction; re-derived frames lose pending auto boxes and, where
    a human worked, get flagged for a second look."""
    if not rows:
        return 0
    moved = [plan.existing[r["index"]]["id"] for r in rows if r["index"] in plan.existing
             and (plan.derivation_changed or plan.existing[r["index"]]["radar_t"] != r["radar_t"])]

    def write(session: Session) -> int:
        n = upsert_frames(session, plan.drive_id, rows)
        for fid in moved:
            replace_pending_auto_boxes(session, fid, [])
        if moved:
            flag_geometry_changed(session, plan.drive_id, moved)
        return n

    return run_write(engine, write)


def finish_drive(engine: Engine, plan: DrivePlan, built: int, errors: list[str]) -> dict:
    """Mark the drive built (or failed when frames could not be built) and return its report."""
    state = "built" if not errors else "failed"
    msg = None if not errors else f"{len(errors)} batch(es) failed: {errors[0]}"

    def write(session: Session) -> int:
        d = upsert_drive(session, plan.name, build_state=state, build_error=msg)
        m = dict(d.meta or {})
        m["frames_built_last_run"] = built
        d.meta = m
        return d.id

    run_write(engine, write)
    rep = dict(plan.summary)
    rep.update({"state": state, "frames_built": built, "frames_unchanged": len(plan.pairs) - len(plan.todo),
                "frames": len(plan.pairs), "offset_s": plan.offset_s, "notes": plan.notes[:20]})
    if msg:
        rep["error"] = msg
    return rep


def build_drive(path: str | Path, engine: Engine, data_root: str | Path, options: BuildOptions = BuildOptions(),
                batch: int = 4, progress: Callable[[int], None] | None = None,
                log: Callable[[str], None] | None = None) -> dict:
    """All stages of one drive in this process (the serial path of `radarlabel build`)."""
    plan = plan_drive(path, engine, data_root, options, log)
    if progress:
        progress(-len(plan.todo))   # announce the amount of work
    built, errors = 0, []
    for i in range(0, len(plan.todo), batch):
        chunk = plan.todo[i:i + batch]
        try:
            built += commit_frames(engine, plan, build_frames(plan, chunk))
        except Exception as exc:  # noqa: BLE001 - a failed batch is reported, the rest goes on
            errors.append(f"frames {chunk[0].index}..{chunk[-1].index}: {type(exc).__name__}: {exc}")
        if progress:
            progress(len(chunk))
    return finish_drive(engine, plan, built, errors)


def plan_drive(path: str | Path, engine: Engine, data_root: str | Path, options: BuildOptions = BuildOptions(),
               log: Callable[[str], None] | None = None) -> DrivePlan:
    """Validate, calibrate, sync and pair a drive; upsert its row; list the frames to build.

    Raises ValueError / FileNotFoundError with a one-line message when the drive cannot be built
    (then nothing of it is written, except a 'failed' state on a drive row that already existed
    or whose calibration failed, so a manual calibration can be stored for it).
    """
    known = read_stored(engine, path)
    try:
        planned = compute_plan(path, known, data_root, options, log)
    except PlanFailure as failure:
        record_plan_failure(engine, failure)
        raise
    return commit_plan(engine, planned)
