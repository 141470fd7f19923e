"""The human-action primitives the label tool calls: verdicts, edits, frame states, scenes, leases.

Rules every primitive follows (docs/database.md, "label safety"):
- It only flushes; run it as its own transaction with db.engine.run_write, so an action is on disk
  the moment it returns.
- It writes audit_log rows (one per action and frame) holding the rows before and after.
- It checks the row version the client read (`expected_version`) and raises StaleEditError when the
  row changed since; the ORM's version_id_col guards the UPDATE itself, so a change that commits
  between our read and our write is refused too.
- It refuses to act on a frame leased to another annotator (LeaseHeldError).
- A box a human touched is never physically deleted.

Edits of an auto box create a human box (review 'edited', corrects_box_id -> the auto box) and mark
the auto box superseded (review 'edited', deleted_at set), so the auto box keeps its numbers and the
auto-label error stays measurable. Edits of a human box update it in place.

Adopting a model prediction as a label (adopt_prediction) creates a human box (review 'added',
derived_from_box_id -> the prediction, model_run_id -> its run); the prediction itself is never
changed.
"""
from __future__ import annotations

import uuid
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, Mapping, Sequence

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session
from sqlalchemy.orm.attributes import set_committed_value
from sqlalchemy.orm.exc import StaleDataError

from db.engine import rowcount
from db.errors import InvalidEditError, LeaseHeldError, RecordNotFoundError, StaleEditError
from db.ingest import get_or_create_annotator
from db.models import SCENES, Annotator, AuditLog, Box, Frame, GoldReview, ModelRun, table, utcnow
from db.validation import note_text, validate_human_box

DEFAULT_LEASE_S = 600.0
MAX_LEASE_S = 24 * 3600.0
MARK_STATES = ("verified", "skipped", "flagged", "unverified")
_BOX_SNAPSHOT = ("id", "frame_id", "source", "review", "cx", "cy", "length", "width", "yaw", "z", "height",
                 "score", "auc", "corrects_box_id", "derived_from_box_id", "model_run_id", "deleted_reason",
                 "version")
_PREDICTION_SNAPSHOT = ("var_x", "cov_xy", "var_y", "sigma_length", "sigma_width", "sigma_yaw")
_FRAME_SNAPSHOT = ("id", "drive_id", "index", "scene", "verification", "verification_note", "geometry_changed",
                   "version")


# ----------------------------------------------------------------------------- helpers
def _now(now: datetime | None) -> datetime:
    return now if now is not None else utcnow()


def _snap_box(box: Box) -> dict[str, Any]:
    d = {k: getattr(box, k) for k in _BOX_SNAPSHOT}
    d["deleted_at"] = box.deleted_at.isoformat() if box.deleted_at else None
    return d


def _snap_frame(frame: Frame) -> dict[str, Any]:
    return {k: getattr(frame, k) for k in _FRAME_SNAPSHOT}


def _who(session: Session, annotator_id: int | None) -> str:
    if annotator_id is None:
        return "the auto-labeller"
    return session.scalar(select(Annotator.name).where(Annotator.id == annotator_id)) or f"annotator {annotator_id}"


def _flush(session: Session, what: str) -> None:
    try:
        session.flush()
    except StaleDataError as exc:
        raise StaleEditError(f"{what} was changed by someone else while this action ran; "
                             "reload the frame and redo it") from exc


def _audit(session: Session, action_id: str, annotator: Annotator, action: str, frame_id: int | None,
           box_id: int | None, before: Any, after: Any, now: datetime) -> None:
    session.add(AuditLog(action_id=action_id, at=now, annotator_id=annotator.id, action=action,
                         frame_id=frame_id, box_id=box_id, before=before, after=after))


def _load_box(session: Session, box_id: int, expected_version: int) -> Box:
    box = session.get(Box, box_id, populate_existing=True, with_for_update=True)
    if box is None:
        raise StaleEditError(f"box {box_id} no longer exists (a re-run of auto-labelling replaced it); "
                             "reload the frame")
    if box.source == "prediction":
        raise InvalidEditError(f"box {box_id} is a model prediction; predictions are not reviewed")
    if box.version != expected_version:
        raise StaleEditError(
            f"box {box_id} changed since you read it (your version {expected_version}, now {box.version}, "
            f"last change by {_who(session, box.updated_by_id)} at {box.updated_at:%Y-%m-%d %H:%M:%S} UTC); "
            "reload the frame and redo the action")
    return box


def _require_live(session: Session, box: Box) -> None:
    if box.deleted_at is None:
        return
    if box.deleted_reason == "superseded":
        corr = session.scalar(select(Box.id).where(Box.corrects_box_id == box.id, Box.deleted_at.is_(None)))
        raise InvalidEditError(f"box {box.id} was corrected by box {corr}; act on box {corr} instead")
    raise InvalidEditError(f"box {box.id} was {box.deleted_reason} and is no longer a live label")


def _frame(session: Session, frame_id: int, *, lock: bool = True) -> Frame:
    frame = session.get(Frame, frame_id, populate_existing=True, with_for_update=lock)
    if frame is None:
        raise RecordNotFoundError(f"no frame with id {frame_id}")
    return frame


def _check_lease(session: Session, frame: Frame, annotator: Annotator, now: datetime) -> None:
    if (frame.lease_annotator_id is not None and frame.lease_annotator_id != annotator.id
            and frame.lease_expires_at is not None and frame.lease_expires_at > now):
        raise LeaseHeldError(f"frame {frame.id} is being reviewed by {_who(session, frame.lease_annotator_id)} "
                             f"until {frame.lease_expires_at:%H:%M:%S} UTC; pick another frame")


def _mark_in_progress(session: Session, frame: Frame) -> None:
    """unverified -> in_progress on the first human action; bookkeeping, so no version bump."""
    if frame.verification != "unverified":
        return
    t = table(Frame)
    session.execute(update(t).where(t.c.id == frame.id, t.c.verification == "unverified")
                    .values(verification="in_progress"))
    set_committed_value(frame, "verification", "in_progress")


def _check_frame_version(session: Session, frame: Frame, expected_version: int | None) -> None:
    if expected_version is not None and frame.version != expected_version:
        raise StaleEditError(
            f"frame {frame.id} changed since you read it (your version {expected_version}, now {frame.version}, "
            f"last updated {frame.updated_at:%Y-%m-%d %H:%M:%S} UTC); reload the frame and redo the action")


def _begin(session: Session, annotator: str, now: datetime | None) -> tuple[Annotator, datetime, str]:
    return get_or_create_annotator(session, annotator), _now(now), uuid.uuid4().hex


def _begin_on_box(session: Session, box_id: int, annotator: str, expected_version: int,
                  now: datetime | None) -> tuple[Annotator, datetime, str, Box, Frame]:
    """The opening of every action on one live box: the annotator, the clock and the audit id,
    the box at the expected version, and its frame, leased to this annotator."""
    ann, now_, aid = _begin(session, annotator, now)
    box = _load_box(session, box_id, expected_version)
    _require_live(session, box)
    frame = _frame(session, box.frame_id)
    _check_lease(session, frame, ann, now_)
    return ann, now_, aid, box, frame


# ----------------------------------------------------------------------------- box verdicts
def accept_box(session: Session, box_id: int, *, annotator: str, expected_version: int,
               now: datetime | None = None) -> Box:
    """Accept an auto box (pending or rejected). A human box is already a label: no-op."""
    ann, now, aid, box, frame = _begin_on_box(session, box_id, annotator, expected_version, now)
    if box.source == "human" or box.review == "accepted":
        return box
    before = _snap_box(box)
    box.review, box.updated_by_id, box.updated_at = "accepted", ann.id, now
    _flush(session, f"box {box_id}")
    _audit(session, aid, ann, "accept_box", frame.id, box.id, {"boxes": [before]}, {"boxes": [_snap_box(box)]}, now)
    _mark_in_progress(session, frame)
    session.flush()
    return box


def _revive_superseded(session: Session, box: Box, review: str, ann: Annotator, now: datetime,
                       before: list[dict]) -> Box | None:
    """The auto box that the human correction `box` superseded, live again as `review` (its
    snapshot goes to `before`); None when `box` corrects nothing or that box is not superseded."""
    if box.corrects_box_id is None:
        return None
    original = session.get(Box, box.corrects_box_id, populate_existing=True, with_for_update=True)
    if original is None or original.deleted_reason != "superseded":
        return None
    before.append(_snap_box(original))
    original.review, original.deleted_at, original.deleted_reason = review, None, None
    original.updated_by_id, original.updated_at = ann.id, now
    return original


def _remove(session: Session, box_id: int, annotator: str, expected_version: int, now: datetime | None,
            action: str) -> Box:
    ann, now, aid, box, frame = _begin_on_box(session, box_id, annotator, expected_version, now)
    before, after = [_snap_box(box)], []
    if box.source == "auto":
        if box.review == "rejected":
            return box
        box.review, box.updated_by_id, box.updated_at = "rejected", ann.id, now
        _flush(session, f"box {box_id}")
        after.append(_snap_box(box))
    else:  # a human box: soft delete; a deleted correction means the auto box it replaced was wrong
        original = _revive_superseded(session, box, "rejected", ann, now, before)
        box.deleted_at, box.deleted_reason, box.updated_by_id, box.updated_at = now, "deleted", ann.id, now
        _flush(session, f"box {box_id}")
        after.append(_snap_box(box))
        if original is not None:
            after.append(_snap_box(original))
    _audit(session, aid, ann, action, frame.id, box.id, {"boxes": before}, {"boxes": after}, now)
    _mark_in_progress(session, frame)
    session.flush()
    return box


def reject_box(session: Session, box_id: int, *, annotator: str, expected_version: int,
               now: datetime | None = None) -> Box:
    """Reject an auto box (kept, review 'rejected'). On a human box this is delete_box."""
    return _remove(session, box_id, annotator, expected_version, now, "reject_box")


def delete_box(session: Session, box_id: int, *, annotator: str, expected_version: int,
               now: datetime | None = None) -> Box:
    """Remove a box from the labels without losing it: a human box is soft-deleted (and an auto box it
    corrected becomes 'rejected'); an auto box is rejected."""
    return _remove(session, box_id, annotator, expected_version, now, "delete_box")


def edit_box(session: Session, box_id: int, *, annotator: str, expected_version: int,
             cx: float | None = None, cy: float | None = None, length: float | None = None,
             width: float | None = None, yaw: float | None = None, z: float | None = None,
             height: float | None = None, now: datetime | None = None) -> Box:
    """Change a box's parameters (only those given). Returns the box that now carries the label.

    An auto box is kept unchanged as 'edited' + superseded and a new human box (review 'edited',
    corrects_box_id = the auto box) carries the edit. A human box is updated in place. Values are
    checked (finite, 0.3 m < size < 30 m, |x|,|y| <= 200 m) and stored canonically (length >= width).
    """
    ann, now, aid, box, frame = _begin_on_box(session, box_id, annotator, expected_version, now)
    vals = validate_human_box(
        box.cx if cx is None else cx, box.cy if cy is None else cy,
        box.length if length is None else length, box.width if width is None else width,
        box.yaw if yaw is None else yaw, box.z if z is None else z, box.height if height is None else height)
    before = [_snap_box(box)]
    if box.source == "auto":
        box.review, box.deleted_at, box.deleted_reason = "edited", now, "superseded"
        box.updated_by_id, box.updated_at = ann.id, now
        result = Box(frame_id=box.frame_id, source="human", review="edited", corrects_box_id=box.id,
                     created_by_id=ann.id, updated_by_id=ann.id, created_at=now, updated_at=now,
                     lidar_points=None, provenance={"edited_from": box.id}, **vals)
        session.add(result)
        _flush(session, f"box {box_id}")
        after = [_snap_box(result), _snap_box(box)]
    else:
        for k, v in vals.items():
            setattr(box, k, v)
        box.updated_by_id, box.updated_at = ann.id, now
        result = box
        _flush(session, f"box {box_id}")
        after = [_snap_box(box)]
    _audit(session, aid, ann, "edit_box", frame.id, result.id, {"boxes": before}, {"boxes": after}, now)
    _mark_in_progress(session, frame)
    session.flush()
    return result


def add_box(session: Session, frame_id: int, *, annotator: str, cx: float, cy: float, length: float,
            width: float, yaw: float, z: float | None = None, height: float | None = None,
            now: datetime | None = None) -> Box:
    """A box a person drew where the auto-labeller found nothing (source 'human', review 'added')."""
    ann, now, aid = _begin(session, annotator, now)
    frame = _frame(session, frame_id)
    _check_lease(session, frame, ann, now)
    vals = validate_human_box(cx, cy, length, width, yaw, z, height)
    box = Box(frame_id=frame_id, source="human", review="added", created_by_id=ann.id, updated_by_id=ann.id,
              created_at=now, updated_at=now, **vals)
    session.add(box)
    _flush(session, f"frame {frame_id}")
    _audit(session, aid, ann, "add_box", frame_id, box.id, None, {"boxes": [_snap_box(box)]}, now)
    _mark_in_progress(session, frame)
    session.flush()
    return box


def _live_adoption(session: Session, prediction_id: int, *, exclude: int | None = None) -> int | None:
    """The id of a live human box adopted from this prediction, if there is one."""
    stmt = select(Box.id).where(Box.derived_from_box_id == prediction_id, Box.source == "human",
                                Box.deleted_at.is_(None))
    if exclude is not None:
        stmt = stmt.where(Box.id != exclude)
    return session.scalar(stmt.order_by(Box.id).limit(1))


def adopt_prediction(session: Session, prediction_id: int, *, annotator: str, frame_id: int | None = None,
                     now: datetime | None = None) -> Box:
    """Turn a model prediction into a label: a new human box (review 'added') with the prediction's
    position, size and yaw, derived_from_box_id -> the prediction and model_run_id -> its run; the
    provenance keeps a copy of the prediction (score, run, uncertainty) in case a later predict
    replaces the prediction row. The prediction is not changed. Refused when the box is not a
    prediction, is not on `frame_id` (when given), or is adopted already by a live box."""
    ann, now, aid = _begin(session, annotator, now)
    pred = session.get(Box, prediction_id, populate_existing=True)
    if pred is None:
        raise RecordNotFoundError(f"no prediction with id {prediction_id} (a new predict of its run may have "
                                  "replaced it); reload the frame")
    if pred.source != "prediction":
        what = {"auto": "an auto label", "human": "a human label"}.get(pred.source, f"a {pred.source} box")
        raise InvalidEditError(f"box {prediction_id} is {what}, not a model prediction; only predictions are adopted")
    if frame_id is not None and pred.frame_id != frame_id:
        raise InvalidEditError(f"prediction {prediction_id} belongs to frame {pred.frame_id}, not frame {frame_id}")
    frame = _frame(session, pred.frame_id)
    _check_lease(session, frame, ann, now)
    done = _live_adoption(session, prediction_id)
    if done is not None:
        raise InvalidEditError(f"prediction {prediction_id} was already adopted as box {done}")
    vals = validate_human_box(pred.cx, pred.cy, pred.length, pred.width, pred.yaw, pred.z, pred.height)
    run_name = session.scalar(select(ModelRun.name).where(ModelRun.id == pred.model_run_id)) \
        if pred.model_run_id is not None else None
    pred_snap = _snap_box(pred)
    pred_snap.update({k: getattr(pred, k) for k in _PREDICTION_SNAPSHOT})
    box = Box(frame_id=pred.frame_id, source="human", review="added", derived_from_box_id=pred.id,
              model_run_id=pred.model_run_id, created_by_id=ann.id, updated_by_id=ann.id, created_at=now,
              updated_at=now,
              provenance={"adopted_from": {"box_id": pred.id, "model_run_id": pred.model_run_id,
                                           "model_run": run_name, "score": pred.score,
                                           **{k: getattr(pred, k) for k in _PREDICTION_SNAPSHOT}}},
              **vals)
    session.add(box)
    _flush(session, f"frame {pred.frame_id}")
    _audit(session, aid, ann, "adopt_prediction", pred.frame_id, box.id, {"boxes": [], "prediction": pred_snap},
           {"boxes": [_snap_box(box)], "prediction": pred_snap}, now)
    _mark_in_progress(session, frame)
    session.flush()
    return box


def accept_all(session: Session, frame_id: int, *, annotator: str,
               expected_versions: Mapping[int, int] | None = None, now: datetime | None = None) -> list[Box]:
    """Accept every pending auto box of the frame in one action; returns the boxes accepted.

    With expected_versions ({box_id: version} as the client saw them) the action is refused when a
    pending box is one the client has not seen, or a listed box changed since.
    """
    ann, now, aid = _begin(session, annotator, now)
    frame = _frame(session, frame_id)
    _check_lease(session, frame, ann, now)
    pending = list(session.scalars(
        select(Box).where(Box.frame_id == frame_id, Box.source == "auto", Box.review == "pending",
                          Box.deleted_at.is_(None)).order_by(Box.id)
        .with_for_update().execution_options(populate_existing=True)))
    if expected_versions is not None:
        unseen = [b.id for b in pending if b.id not in expected_versions]
        if unseen:
            raise StaleEditError(f"frame {frame_id} has pending boxes you have not seen "
                                 f"({', '.join(map(str, unseen))}); reload the frame")
        listed = {b.id: b.version for b in session.scalars(select(Box).where(Box.id.in_(list(expected_versions))))}
        changed = [bid for bid, v in expected_versions.items() if listed.get(bid) != v]
        if changed:
            raise StaleEditError(f"boxes {', '.join(map(str, changed))} of frame {frame_id} changed since you read "
                                 "them; reload the frame")
    if not pending:
        return []
    before = [_snap_box(b) for b in pending]
    for b in pending:
        b.review, b.updated_by_id, b.updated_at = "accepted", ann.id, now
    _flush(session, f"boxes of frame {frame_id}")
    _audit(session, aid, ann, "accept_all", frame_id, None, {"boxes": before},
           {"boxes": [_snap_box(b) for b in pending]}, now)
    _mark_in_progress(session, frame)
    session.flush()
    return pending


def revert_box(session: Session, box_id: int, *, annotator: str, expected_version: int,
               now: datetime | None = None) -> Box:
    """Undo a verdict: back to what auto-labelling left. Returns the box that is now live.

    An accepted/rejected auto box becomes pending; a human correction is soft-deleted and its auto
    box becomes pending again; an added box is soft-deleted.
    """
    ann, now, aid, box, frame = _begin_on_box(session, box_id, annotator, expected_version, now)
    before, after = [_snap_box(box)], []
    result = box
    if box.source == "auto":
        if box.review == "pending":
            return box
        box.review, box.updated_by_id, box.updated_at = "pending", ann.id, now
    else:
        box.deleted_at, box.deleted_reason, box.updated_by_id, box.updated_at = now, "deleted", ann.id, now
        original = _revive_superseded(session, box, "pending", ann, now, before)
        if original is not None:
            result = original
    _flush(session, f"box {box_id}")
    after = [_snap_box(box)] + ([_snap_box(result)] if result is not box else [])
    _audit(session, aid, ann, "revert_box", frame.id, box.id, {"boxes": before}, {"boxes": after}, now)
    session.flush()
    return result


def restore_box(session: Session, box_id: int, *, annotator: str, expected_version: int,
                now: datetime | None = None) -> Box:
    """Undo delete_box of a human box: it becomes live again (its auto box superseded again)."""
    ann, now, aid = _begin(session, annotator, now)
    box = _load_box(session, box_id, expected_version)
    if box.source != "human" or box.deleted_reason != "deleted":
        raise InvalidEditError(f"box {box_id} is not a deleted human box; nothing to restore")
    frame = _frame(session, box.frame_id)
    _check_lease(session, frame, ann, now)
    if box.derived_from_box_id is not None:
        other = _live_adoption(session, box.derived_from_box_id, exclude=box.id)
        if other is not None:
            raise InvalidEditError(f"prediction {box.derived_from_box_id} was adopted again as box {other}; "
                                   f"box {box_id} stays deleted")
    before, after = [_snap_box(box)], []
    original = None
    if box.corrects_box_id is not None:
        original = session.get(Box, box.corrects_box_id, populate_existing=True, with_for_update=True)
        if original is not None and original.deleted_at is None and original.source == "auto":
            before.append(_snap_box(original))
            original.review, original.deleted_at, original.deleted_reason = "edited", now, "superseded"
            original.updated_by_id, original.updated_at = ann.id, now
        else:
            original = None
    box.deleted_at, box.deleted_reason, box.updated_by_id, box.updated_at = None, None, ann.id, now
    _flush(session, f"box {box_id}")
    after = [_snap_box(box)] + ([_snap_box(original)] if original is not None else [])
    _audit(session, aid, ann, "restore_box", frame.id, box.id, {"boxes": before}, {"boxes": after}, now)
    session.flush()
    return box


# ----------------------------------------------------------------------------- frames
def mark_frame(session: Session, frame_id: int, state: str, *, annotator: str, note: str | None = None,
               expected_version: int | None = None, now: datetime | None = None) -> Frame:
    """Finish a frame: 'verified', 'skipped' or 'flagged' (a note is required), or reopen it
    ('unverified'). Verified needs every box decided (no pending box left) and clears
    geometry_changed. Bumps the frame's row version."""
    if state not in MARK_STATES:
        raise InvalidEditError(f"frame state {state!r} is not one of {', '.join(MARK_STATES)}")
    note = note_text(note)
    if state == "flagged" and not note:
        raise InvalidEditError("flagging a frame needs a note that says what is wrong")
    ann, now, aid = _begin(session, annotator, now)
    frame = _frame(session, frame_id)
    _check_frame_version(session, frame, expected_version)
    _check_lease(session, frame, ann, now)
    if state == "verified":
        n_pending = session.scalar(select(func.count()).select_from(Box).where(
            Box.frame_id == frame_id, Box.review == "pending", Box.deleted_at.is_(None))) or 0
        if n_pending:
            raise InvalidEditError(f"frame {frame_id} still has {n_pending} pending box(es); accept or reject "
                                   "them before marking it verified")
    before = _snap_frame(frame)
    frame.verification = state
    frame.verification_note = note
    frame.verified_by_id = None if state == "unverified" else ann.id
    frame.verified_at = None if state == "unverified" else now
    if state == "verified":
        frame.geometry_changed = False
    _flush(session, f"frame {frame_id}")
    _audit(session, aid, ann, "mark_frame", frame_id, None, {"frame": before}, {"frame": _snap_frame(frame)}, now)
    session.flush()
    return frame


def set_scene(session: Session, frame_ids: Sequence[int], scene: str | None, *, annotator: str,
              expected_versions: Mapping[int, int] | None = None, now: datetime | None = None) -> list[Frame]:
    """Tag frames with a scene (highway, local, crossing, parking-lot, other) or clear it (None).

    One transaction; one audit row per frame whose tag changed, all with the same action_id. Refused
    as a whole if any frame is leased to someone else or changed since the client read it.
    """
    if scene is not None and scene not in SCENES:
        raise InvalidEditError(f"scene {scene!r} is not one of {', '.join(SCENES)}")
    ids = list(dict.fromkeys(frame_ids))
    if not ids:
        return []
    ann, now, aid = _begin(session, annotator, now)
    frames = {f.id: f for f in session.scalars(select(Frame).where(Frame.id.in_(ids)).with_for_update()
                                               .execution_options(populate_existing=True))}
    missing = [i for i in ids if i not in frames]
    if missing:
        raise RecordNotFoundError(f"no frame with id {', '.join(map(str, missing[:5]))}")
    for fid in ids:
        _check_lease(session, frames[fid], ann, now)
        if expected_versions is not None and fid in expected_versions:
            _check_frame_version(session, frames[fid], expected_versions[fid])
    changed = []
    for fid in ids:
        f = frames[fid]
        if f.scene == scene:
            continue
        before = _snap_frame(f)
        f.scene = scene
        changed.append((f, before))
    _flush(session, "a frame")
    for f, before in changed:
        _audit(session, aid, ann, "set_scene", f.id, None, {"frame": before}, {"frame": _snap_frame(f)}, now)
    session.flush()
    return [f for f, _ in changed]


# ----------------------------------------------------------------------------- leases
@dataclass(frozen=True)
class Lease:
    frame_id: int
    annotator: str
    expires_at: datetime


def acquire_lease(session: Session, frame_id: int, *, annotator: str, ttl_s: float = DEFAULT_LEASE_S,
                  now: datetime | None = None) -> Lease:
    """Lease a frame to one annotator for ttl_s seconds (renews the caller's own lease).

    One conditional UPDATE, so two annotators racing for a frame cannot both win. Raises
    LeaseHeldError while someone else's lease runs. Leases are bookkeeping: no row-version bump.
    """
    if not (1.0 <= float(ttl_s) <= MAX_LEASE_S):
        raise InvalidEditError(f"lease time {ttl_s} s is outside 1..{MAX_LEASE_S:.0f} s")
    ann = get_or_create_annotator(session, annotator)
    now = _now(now)
    expires = now + timedelta(seconds=float(ttl_s))
    t = table(Frame)
    stmt = (update(t).where(t.c.id == frame_id)
            .where(t.c.lease_annotator_id.is_(None) | (t.c.lease_annotator_id == ann.id)
                   | (t.c.lease_expires_at <= now))
            .values(lease_annotator_id=ann.id, lease_expires_at=expires))
    if rowcount(session.execute(stmt)) != 1:
        frame = session.get(Frame, frame_id, populate_existing=True)
        if frame is None:
            raise RecordNotFoundError(f"no frame with id {frame_id}")
        _check_lease(session, frame, ann, now)  # raises with the holder's name
        raise LeaseHeldError(f"frame {frame_id} could not be leased; try again")  # pragma: no cover
    frame = session.get(Frame, frame_id)
    if frame is not None:
        set_committed_value(frame, "lease_annotator_id", ann.id)
        set_committed_value(frame, "lease_expires_at", expires)
    return Lease(frame_id, ann.name, expires)


def release_lease(session: Session, frame_id: int, *, annotator: str) -> bool:
    """Give up the caller's lease on a frame; False if the caller held none."""
    ann = get_or_create_annotator(session, annotator)
    t = table(Frame)
    stmt = (update(t).where(t.c.id == frame_id, t.c.lease_annotator_id == ann.id)
            .values(lease_annotator_id=None, lease_expires_at=None))
    released = rowcount(session.execute(stmt)) == 1
    frame = session.get(Frame, frame_id)
    if released and frame is not None:
        set_committed_value(frame, "lease_annotator_id", None)
        set_committed_value(frame, "lease_expires_at", None)
    return released


def lease_holder(session: Session, frame_id: int, now: datetime | None = None) -> Lease | None:
    """The running lease on a frame, or None when it is free or the lease expired."""
    row = session.execute(select(Annotator.name, Frame.lease_expires_at)
                          .join(Annotator, Annotator.id == Frame.lease_annotator_id)
                          .where(Frame.id == frame_id)).first()
    if row is None or row[1] is None or row[1] <= _now(now):
        return None
    return Lease(frame_id, row[0], row[1])


# ----------------------------------------------------------------------------- gold re-reviews
def assign_gold_review(session: Session, frame_id: int, *, gold_annotator: str) -> GoldReview:
    """Serve a verified frame again, blind, to a different annotator."""
    frame = _frame(session, frame_id, lock=False)
    if frame.verification != "verified":
        raise InvalidEditError(f"frame {frame_id} is not verified; only verified frames become gold frames")
    gold = get_or_create_annotator(session, gold_annotator)
    if frame.verified_by_id == gold.id:
        raise InvalidEditError(f"{gold.name} verified frame {frame_id}; a gold review needs a different annotator")
    found = session.scalar(select(GoldReview).where(GoldReview.frame_id == frame_id,
                                                    GoldReview.gold_annotator_id == gold.id))
    if found is not None:
        return found
    review = GoldReview(frame_id=frame_id, original_annotator_id=frame.verified_by_id,
                        gold_annotator_id=gold.id, state="assigned", created_at=utcnow())
    session.add(review)
    session.flush()
    return review


def record_gold_result(session: Session, gold_review_id: int, *, annotator: str, result: Mapping[str, Any],
                       now: datetime | None = None) -> GoldReview:
    """Store the gold annotator's boxes and agreement figures; audited like every human action."""
    ann, now, aid = _begin(session, annotator, now)
    review = session.get(GoldReview, gold_review_id, with_for_update=True)
    if review is None:
        raise RecordNotFoundError(f"no gold review with id {gold_review_id}")
    if review.gold_annotator_id != ann.id:
        raise InvalidEditError(f"gold review {gold_review_id} is assigned to "
                               f"{_who(session, review.gold_annotator_id)}, not {ann.name}")
    before = {"state": review.state, "result": review.result}
    review.state, review.result, review.completed_at = "done", dict(result), now
    session.flush()
    _audit(session, aid, ann, "gold_result", review.frame_id, None, before,
           {"state": review.state, "result": review.result}, now)
    session.flush()
    return review
