"""Idempotent writes of the machine side: drives, frames, auto labels, predictions, model runs.

Every function takes a Session and only flushes; the caller owns the transaction (use
db.engine.run_write). Re-running any of them with the same input leaves the same rows:
frames are upserted on (drive, index), and a re-run of auto-labelling replaces only the pending
auto boxes no human has looked at. Human-owned columns (scene, verification, subset, split,
leases, overrides) are never written here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping, Sequence

from sqlalchemy import Float, Integer, and_, column, delete, exists, func, or_, select, update
from sqlalchemy import table as sa_table
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session, aliased
from sqlalchemy.sql.expression import FromClause

from db.engine import id_filters, pg_array, rowcount
from db.errors import HumanLabelsExistError, RecordNotFoundError
from db.models import (
    ARRAY_KINDS,
    BUILD_STATES,
    MODEL_KINDS,
    SPLITS,
    Annotator,
    Box,
    Drive,
    Frame,
    ModelRun,
    table,
    utcnow,
)
from db.validation import annotator_name, finite, validate_machine_box

FRAME_BUILD_FIELDS = ("radar_t", "lidar_t", "sweep_n_points",
                      *(f"{k}_path" for k in ARRAY_KINDS), *(f"{k}_sha256" for k in ARRAY_KINDS))
DRIVE_BUILD_FIELDS = ("rig_id", "source_path", "data_dir", "calib_x", "calib_y", "calib_yaw", "calib_residuals",
                      "calib_n_reflectors", "clock_offset_s", "clock_offset_confidence", "build_state",
                      "build_error", "meta")
MODEL_RUN_FIELDS = ("kind", "config", "checkpoint_path", "checkpoint_sha256", "data_format", "metrics", "notes")
_CHUNK = 500


def dialect_insert(session: Session) -> Callable[..., Any]:
    """The dialect's INSERT construct with ON CONFLICT support (SQLite or PostgreSQL)."""
    name = session.get_bind().dialect.name
    if name == "sqlite":
        return sqlite_insert
    if name == "postgresql":
        return pg_insert
    raise NotImplementedError(f"upserts need SQLite or PostgreSQL, not {name}")  # the migrations refuse others


def plain(value: Any) -> Any:
    """numpy scalars -> Python scalars (sqlite3 cannot bind numpy.int64)."""
    item = getattr(value, "item", None)
    if callable(item) and not isinstance(value, (str, bytes)) and getattr(value, "ndim", 1) == 0:
        return item()
    return value


def _chunks(seq: Sequence[Any], n: int = _CHUNK) -> Iterable[Sequence[Any]]:
    for i in range(0, len(seq), n):
        yield seq[i:i + n]


# ----------------------------------------------------------------------------- annotators
def get_or_create_annotator(session: Session, name: str) -> Annotator:
    """The annotator of that name, created on first use (safe against a concurrent creation)."""
    name = annotator_name(name)
    found = session.scalar(select(Annotator).where(Annotator.name == name))
    if found is not None:
        return found
    insert = dialect_insert(session)
    session.execute(insert(Annotator).values(name=name, created_at=utcnow())
                    .on_conflict_do_nothing(index_elements=["name"]))
    return session.scalars(select(Annotator).where(Annotator.name == name)).one()


def find_annotator_id(session: Session, name: str | None) -> int | None:
    """The id of an existing annotator name, else None (never creates)."""
    if name is None:
        return None
    return session.scalar(select(Annotator.id).where(Annotator.name == name.strip()))


# ----------------------------------------------------------------------------- drives
def upsert_drive(session: Session, name: str, **fields: Any) -> Drive:
    """Create the drive `name` or update its build fields (overrides are never touched here)."""
    bad = set(fields) - set(DRIVE_BUILD_FIELDS)
    if bad:
        raise ValueError(f"upsert_drive cannot set {', '.join(sorted(bad))} "
                         "(manual overrides go through set_drive_override)")
    if "build_state" in fields and fields["build_state"] not in BUILD_STATES:
        raise ValueError(f"build_state {fields['build_state']!r} is not one of {', '.join(BUILD_STATES)}")
    if not isinstance(name, str) or not name.strip():
        raise ValueError("drive name must be a non-empty string")
    insert = dialect_insert(session)
    now = utcnow()
    session.execute(insert(Drive).values(name=name, created_at=now, updated_at=now)
                    .on_conflict_do_nothing(index_elements=["name"]))
    drive = session.scalars(select(Drive).where(Drive.name == name)
                            .execution_options(populate_existing=True)).one()
    for k, v in fields.items():
        setattr(drive, k, v)
    session.flush()
    return drive


def get_drive(session: Session, drive: int | str) -> Drive:
    """A drive by id or name."""
    q = select(Drive).where(Drive.id == drive) if isinstance(drive, int) else select(Drive).where(Drive.name == drive)
    found = session.scalar(q)
    if found is None:
        raise RecordNotFoundError(f"no drive {drive!r} in the database")
    return found


_UNSET: Any = object()


def set_drive_override(session: Session, drive_id: int, *, clock_offset_s: float | None = _UNSET,
                       calibration: tuple[float, float, float] | None = _UNSET, note: str | None = None) -> Drive:
    """Store a manual clock offset and/or calibration (x, y, yaw) that win over the estimates.

    Pass None to clear an override. Re-deriving the frames is the caller's job (autolabel).
    """
    drive = session.get(Drive, drive_id)
    if drive is None:
        raise RecordNotFoundError(f"no drive with id {drive_id}")
    if clock_offset_s is not _UNSET:
        drive.override_clock_offset_s = None if clock_offset_s is None else finite("clock offset", clock_offset_s)
    if calibration is not _UNSET:
        if calibration is None:
            drive.override_calib_x = drive.override_calib_y = drive.override_calib_yaw = None
        else:
            x, y, yaw = (finite(n, v) for n, v in zip(("calibration x", "calibration y", "calibration yaw"),
                                                      calibration, strict=True))
            drive.override_calib_x, drive.override_calib_y, drive.override_calib_yaw = x, y, yaw
    if note is not None:
        drive.override_note = note
    session.flush()
    return drive


def count_human_labels(session: Session, drive_id: int) -> int:
    """Boxes of the drive that carry human work: human boxes and auto boxes a person reviewed."""
    return session.scalar(
        select(func.count()).select_from(Box).join(Frame, Frame.id == Box.frame_id)
        .where(Frame.drive_id == drive_id,
               or_(Box.source == "human", and_(Box.source == "auto", Box.review != "pending"),
                   Box.updated_by_id.is_not(None)))) or 0


def delete_drive(session: Session, drive_id: int, *, force: bool = False) -> int:
    """Delete a drive with its frames and boxes; refused while human labels exist unless force.

    Returns the number of frames removed. The audit log keeps its rows (it holds ids, not keys).
    """
    n_human = count_human_labels(session, drive_id)
    if n_human and not force:
        drive = session.get(Drive, drive_id)
        raise HumanLabelsExistError(
            f"drive {drive.name if drive else drive_id!r} holds {n_human} human-reviewed boxes; "
            "export them first or pass --force")
    n_frames = session.scalar(select(func.count()).select_from(Frame).where(Frame.drive_id == drive_id)) or 0
    session.execute(delete(Drive).where(Drive.id == drive_id))
    session.expire_all()
    return n_frames


# ----------------------------------------------------------------------------- frames
def _frame_row(drive_id: int, row: Mapping[str, Any], now) -> dict[str, Any]:  # noqa: ANN001
    if "index" not in row or "radar_t" not in row:
        raise ValueError("each frame row needs 'index' and 'radar_t'")
    bad = set(row) - {"index", *FRAME_BUILD_FIELDS}
    if bad:
        raise ValueError(f"frame upsert cannot set {', '.join(sorted(bad))} (human-owned or unknown)")
    index = row["index"]
    if isinstance(index, bool) or not isinstance(index, int) and not hasattr(index, "__index__"):
        raise ValueError(f"frame index must be an integer, got {index!r}")
    out: dict[str, Any] = {"drive_id": drive_id, "frame_index": int(index)}
    for k, v in row.items():
        if k == "index":
            continue
        v = plain(v)
        if k in ("radar_t", "lidar_t") and v is not None:
            v = finite(k, v)
        out[k] = v
    out["updated_at"] = now
    return out


def upsert_frames(session: Session, drive_id: int, rows: Iterable[Mapping[str, Any]]) -> int:
    """Insert frames or update their build fields, keyed on (drive_id, index). Returns the row count.

    Each row holds 'index', 'radar_t' and any of FRAME_BUILD_FIELDS; fields a row leaves out keep
    their stored value. Building the same drive twice therefore creates no duplicate and touches no
    human column.
    """
    now = utcnow()
    prepared = [_frame_row(drive_id, r, now) for r in rows]
    if not prepared:
        return 0
    insert = dialect_insert(session)
    groups: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for r in prepared:
        groups.setdefault(tuple(sorted(r)), []).append(r)
    for keys, group in groups.items():
        for chunk in _chunks(group):
            values = [dict(r, created_at=now) for r in chunk]
            stmt = insert(table(Frame)).values(values)
            stmt = stmt.on_conflict_do_update(
                index_elements=["drive_id", "frame_index"],
                set_={k: stmt.excluded[k] for k in keys if k not in ("drive_id", "frame_index")})
            session.execute(stmt)
    return len(prepared)


def upsert_frame(session: Session, drive_id: int, index: int, **fields: Any) -> Frame:
    """Upsert one frame and return it."""
    upsert_frames(session, drive_id, [{"index": index, **fields}])
    return session.scalars(select(Frame).where(Frame.drive_id == drive_id, Frame.index == index)
                           .execution_options(populate_existing=True)).one()


def add_to_subset(session: Session, frame_ids: Sequence[int], priorities: Sequence[float] | None = None) -> int:
    """Put frames into the verification subset, in the given order, after the ones already there.

    Frames already in the subset keep their place (a re-run never reshuffles finished work).
    Returns how many frames were added. Bookkeeping only: the frames' row versions do not change.
    """
    if priorities is not None and len(priorities) != len(frame_ids):
        raise ValueError("priorities must have one value per frame id")
    prio = dict(zip(frame_ids, priorities, strict=True)) if priorities is not None else {}
    already: set[int] = set()
    for where in id_filters(session.get_bind(), Frame.id, frame_ids):
        already.update(session.scalars(select(Frame.id).where(where, Frame.in_subset.is_(True))))
    start = (session.scalar(select(func.max(Frame.subset_order))) or 0) + 1
    seen: set[int] = set()
    rows: list[tuple[int, int, float | None]] = []   # (frame id, subset_order, subset_priority)
    for fid in frame_ids:
        if fid in already or fid in seen:
            continue
        seen.add(fid)
        p = prio.get(fid)
        rows.append((int(fid), start + len(rows), None if p is None else float(p)))
    rows.sort()   # id order: the table and the primary-key index are visited in order
    if rows:
        _write_subset(session, rows)
    return len(rows)


_SUBSET_DRAW = "radarlabel_subset_draw"   # SQLite: the connection's temp table of the rows to write


def _write_subset(session: Session, rows: list[tuple[int, int, float | None]]) -> None:
    """Set (in_subset, subset_order, subset_priority) of many frames with one UPDATE ... FROM: the
    rows come from unnest(three arrays) on PostgreSQL (three bound parameters, nothing rendered
    per row, one run of the statement-level counter triggers of 0004), from a temp table filled by
    one executemany on SQLite (half the time of one UPDATE per frame; 0001's row triggers still
    count each frame)."""
    t = table(Frame)
    cols = (column("b_id", Integer), column("b_order", Integer), column("b_prio", Float))
    conn = session.connection()
    v: FromClause
    if conn.dialect.name == "postgresql":
        arrays = (pg_array((r[k] for r in rows), c.type) for k, c in enumerate(cols))
        v = func.unnest(*arrays).table_valued(*cols).render_derived(name="v")
    else:
        conn.exec_driver_sql(f"CREATE TEMP TABLE IF NOT EXISTS {_SUBSET_DRAW} "
                             "(b_id INTEGER PRIMARY KEY, b_order INTEGER NOT NULL, b_prio REAL)")
        conn.exec_driver_sql(f"DELETE FROM temp.{_SUBSET_DRAW}")
        conn.exec_driver_sql(f"INSERT INTO temp.{_SUBSET_DRAW} VALUES (?, ?, ?)", rows)
        v = sa_table(_SUBSET_DRAW, *cols, schema="temp")
    session.execute(t.update().where(t.c.id == v.c.b_id)
                    .values(in_subset=True, subset_order=v.c.b_order, subset_priority=v.c.b_prio))
    if conn.dialect.name != "postgresql":
        conn.exec_driver_sql(f"DROP TABLE temp.{_SUBSET_DRAW}")


def set_split(session: Session, frame_ids: Sequence[int], split: str | None) -> int:
    """Assign frames to train / val / test (or None). Returns the number of rows updated."""
    if split is not None and split not in SPLITS:
        raise ValueError(f"split {split!r} is not one of {', '.join(SPLITS)}")
    t = table(Frame)
    n = 0
    for chunk in _chunks([int(i) for i in frame_ids], 1000):
        n += rowcount(session.execute(t.update().where(t.c.id.in_(chunk)).values(split=split)))
    return n


def flag_geometry_changed(session: Session, drive_id: int, frame_ids: Sequence[int] | None = None) -> int:
    """Flag the drive's frames whose human work needs a second look after the geometry moved.

    A frame is flagged when a person verified, skipped or flagged it, or reviewed any of its boxes.
    next_unverified_frame serves flagged frames again; mark_frame(..., 'verified') clears the flag.
    `frame_ids` limits the flagging to those frames (the ones whose geometry moved); None means all.
    """
    human_touched = exists().where(Box.frame_id == Frame.id, Box.deleted_at.is_(None),
                                   Box.review.in_(("accepted", "rejected", "edited", "added")))
    t = table(Frame)
    base = (update(t).where(t.c.drive_id == drive_id)
            .where(or_(t.c.verification.in_(("verified", "skipped", "flagged")), human_touched))
            .values(geometry_changed=True))
    if frame_ids is None:
        return rowcount(session.execute(base))
    n = 0
    for chunk in _chunks([int(i) for i in frame_ids], 1000):
        n += rowcount(session.execute(base.where(t.c.id.in_(chunk))))
    return n


# ----------------------------------------------------------------------------- auto labels
@dataclass(frozen=True)
class ReplaceResult:
    """What replace_pending_auto_boxes did on one frame."""

    removed: int         # pending auto boxes no human touched, deleted
    retired: int         # pending auto boxes a human had touched (e.g. reverted), kept as 'replaced'
    added: int           # new pending auto boxes
    kept_reviewed: int   # auto boxes a human reviewed (accepted, rejected, corrected), left as they were
    skipped_verified: bool  # the frame is verified: its labels are final, nothing was changed


def replace_pending_auto_boxes(session: Session, frame_id: int, new_boxes: Iterable[Mapping[str, Any]],
                               *, model_run_id: int | None = None) -> ReplaceResult:
    """Replace the frame's pending auto boxes by `new_boxes`; never touch a box a human reviewed.

    Each new box is a mapping with cx, cy, length, width, yaw and optionally z, height, score,
    auc, provenance, lidar_points. The deletes are single conditional statements, so a human
    accept that commits first on another connection wins (its box is no longer pending). A
    verified frame is left alone: its human-reviewed labels are final.
    """
    frame = session.get(Frame, frame_id)
    if frame is None:
        raise RecordNotFoundError(f"no frame with id {frame_id}")
    boxes = [validate_machine_box(b) for b in new_boxes]
    kept = session.scalar(select(func.count()).select_from(Box).where(
        Box.frame_id == frame_id, Box.source == "auto", Box.review != "pending")) or 0
    if frame.verification == "verified":
        return ReplaceResult(0, 0, 0, kept, True)
    pending = and_(Box.frame_id == frame_id, Box.source == "auto", Box.review == "pending",
                   Box.deleted_at.is_(None))
    corrector = aliased(Box)
    removed = rowcount(session.execute(
        delete(Box).where(pending, Box.updated_by_id.is_(None),
                          ~exists().where(corrector.corrects_box_id == Box.id))
        .execution_options(synchronize_session="fetch")))
    now = utcnow()
    retired = rowcount(session.execute(
        update(table(Box)).where(table(Box).c.frame_id == frame_id, table(Box).c.source == "auto",
                                    table(Box).c.review == "pending", table(Box).c.deleted_at.is_(None))
        .values(deleted_at=now, deleted_reason="replaced", updated_at=now,
                version=table(Box).c.version + 1)))
    for b in boxes:
        session.add(Box(frame_id=frame_id, source="auto", review="pending",
                        model_run_id=b.pop("model_run_id", model_run_id), created_at=now, updated_at=now, **b))
    session.flush()
    if retired:
        session.expire_all()
    return ReplaceResult(removed, retired, len(boxes), kept, False)


def replace_predictions(session: Session, model_run_id: int, frame_id: int,
                        boxes: Iterable[Mapping[str, Any]]) -> int:
    """Replace one model run's predictions on one frame (no human ever edits predictions)."""
    rows = [validate_machine_box(b, prediction=True) for b in boxes]
    session.execute(delete(Box).where(Box.model_run_id == model_run_id, Box.frame_id == frame_id,
                                      Box.source == "prediction").execution_options(synchronize_session="fetch"))
    now = utcnow()
    for r in rows:
        r.pop("model_run_id", None)
        session.add(Box(frame_id=frame_id, source="prediction", review=None, model_run_id=model_run_id,
                        created_at=now, updated_at=now, **r))
    session.flush()
    return len(rows)


def upsert_model_run(session: Session, name: str, **fields: Any) -> ModelRun:
    """Create or update a model run by name (config, checkpoint path + sha256, metrics ...)."""
    bad = set(fields) - set(MODEL_RUN_FIELDS)
    if bad:
        raise ValueError(f"unknown model run field(s) {', '.join(sorted(bad))}")
    if "kind" in fields and fields["kind"] not in MODEL_KINDS:
        raise ValueError(f"model run kind {fields['kind']!r} is not one of {', '.join(MODEL_KINDS)}")
    insert = dialect_insert(session)
    session.execute(insert(ModelRun).values(name=name, kind=fields.get("kind", "radar_detector"),
                                            created_at=utcnow())
                    .on_conflict_do_nothing(index_elements=["name"]))
    run = session.scalars(select(ModelRun).where(ModelRun.name == name)
                          .execution_options(populate_existing=True)).one()
    for k, v in fields.items():
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"model run field {k} must be finite")
        setattr(run, k, v)
    session.flush()
    return run
