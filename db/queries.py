"""The queries every other package uses; the one import point of the database API.

Reads live here; the idempotent machine writes (db.ingest) and the human actions (db.actions) are
re-exported so `from db.queries import accept_box, next_unverified_frame` works. Nothing here loads
a whole table: lookups are LIMIT 1 on an index, iteration is keyset-paginated, and the progress
summary reads trigger-maintained counters (a few dozen rows) instead of scanning boxes.

Vocabulary (docs/database.md):
- live box: deleted_at IS NULL (not soft-deleted, superseded by a correction, or replaced);
- final labels of a verified frame: live auto/human boxes with review accepted, edited or added;
- current labels of any other frame: the same plus pending auto boxes (never rejected ones).
"""
from __future__ import annotations

from datetime import datetime
from typing import Any, Iterator, NamedTuple, Sequence

from sqlalchemy import exists, func, select, true
from sqlalchemy.orm import Session

from db.actions import (  # noqa: F401
    DEFAULT_LEASE_S,
    Lease,
    accept_all,
    accept_box,
    acquire_lease,
    add_box,
    adopt_prediction,
    assign_gold_review,
    delete_box,
    edit_box,
    lease_holder,
    mark_frame,
    record_gold_result,
    reject_box,
    release_lease,
    restore_box,
    revert_box,
    set_scene,
)
from db.errors import RecordNotFoundError
from db.ingest import (  # noqa: F401
    ReplaceResult,
    add_to_subset,
    count_human_labels,
    delete_drive,
    find_annotator_id,
    flag_geometry_changed,
    get_drive,
    get_or_create_annotator,
    replace_pending_auto_boxes,
    replace_predictions,
    set_drive_override,
    set_split,
    upsert_drive,
    upsert_frame,
    upsert_frames,
    upsert_model_run,
)
from db.models import (
    REVIEW_STATES,
    SCENES,
    SOURCES,
    SPLITS,
    AuditLog,
    Box,
    BoxCount,
    Drive,
    Frame,
    FrameCount,
    table,
    utcnow,
)

LABEL_SOURCES = ("auto", "human")
FINAL_REVIEW = ("accepted", "edited", "added")
CURRENT_REVIEW = ("pending", "accepted", "edited", "added")
TODO_STATES = ("unverified", "in_progress")
TRAINING_LABELS = ("verified", "auto", "both")


class FrameBoxes(NamedTuple):
    frame: Frame
    boxes: list[Box]


# ----------------------------------------------------------------------------- single rows
def get_frame(session: Session, frame_id: int) -> Frame:
    frame = session.get(Frame, frame_id)
    if frame is None:
        raise RecordNotFoundError(f"no frame with id {frame_id}")
    return frame


def get_box(session: Session, box_id: int) -> Box:
    box = session.get(Box, box_id)
    if box is None:
        raise RecordNotFoundError(f"no box with id {box_id}")
    return box


def frame_by_index(session: Session, drive_id: int, index: int) -> Frame | None:
    return session.scalar(select(Frame).where(Frame.drive_id == drive_id, Frame.index == index))


def frame_with_boxes(session: Session, frame_id: int, sources: Sequence[str] = LABEL_SOURCES, *,
                     include_deleted: bool = False, model_run_id: int | None = None) -> FrameBoxes:
    """One frame and its boxes of the given sources (live ones unless include_deleted), by id.

    Rejected auto boxes are live and included (the label tool shows them greyed out). With
    model_run_id, predictions are restricted to that run.
    """
    bad = set(sources) - set(SOURCES)
    if bad:
        raise ValueError(f"unknown box source(s) {', '.join(sorted(bad))}; expected {', '.join(SOURCES)}")
    frame = get_frame(session, frame_id)
    q = select(Box).where(Box.frame_id == frame_id, Box.source.in_(list(sources)))
    if not include_deleted:
        q = q.where(Box.deleted_at.is_(None))
    if model_run_id is not None:
        q = q.where((Box.source != "prediction") | (Box.model_run_id == model_run_id))
    return FrameBoxes(frame, list(session.scalars(q.order_by(Box.id))))


# ----------------------------------------------------------------------------- navigation
def _pending_exists():
    return exists().where(Box.frame_id == Frame.id, Box.review == "pending", Box.deleted_at.is_(None))


def next_unverified_frame(session: Session, after_frame_id: int | None = None, drive_id: int | None = None, *,
                          annotator: str | None = None, prefer_pending: bool = True,
                          now: datetime | None = None) -> Frame | None:
    """The first frame of the verification subset, in subset order, that still needs a person.

    Candidates: subset frames that are unverified or in progress, and subset frames flagged for a
    second look (geometry_changed). With prefer_pending (the label tool's "first unverified frame
    that has pending boxes") frames with pending boxes come first; only when none is left is a
    frame without pending boxes returned. after_frame_id starts after that frame's subset position
    (no wrap-around). With an annotator, frames leased to someone else are skipped. Each probe is
    a LIMIT 1 walk of the (in_subset, verification, subset_order) index.
    """
    now = now if now is not None else utcnow()
    after_order = None
    if after_frame_id is not None:
        after_order = session.scalar(select(Frame.subset_order).where(Frame.id == after_frame_id))
    me = find_annotator_id(session, annotator) if annotator is not None else None
    common = []
    if after_order is not None:
        common.append(Frame.subset_order > after_order)
    if drive_id is not None:
        common.append(Frame.drive_id == drive_id)
    if annotator is not None:
        free = Frame.lease_annotator_id.is_(None) | (Frame.lease_expires_at <= now)
        if me is not None:
            free = free | (Frame.lease_annotator_id == me)
        common.append(free)
    cols = (Frame.subset_order, Frame.id)  # covering-index probes; the winner is loaded once
    probes = [select(*cols).where(Frame.in_subset == true(), Frame.verification == state, *common)
              for state in TODO_STATES]
    probes.append(select(*cols).where(Frame.geometry_changed == true(), Frame.in_subset == true(), *common))
    for need_pending in ((True, False) if prefer_pending else (False,)):
        found = []
        for probe in probes:
            q = probe.where(_pending_exists()) if need_pending else probe
            hit = session.execute(q.order_by(Frame.subset_order).limit(1)).first()
            if hit is not None:
                found.append(tuple(hit))
        if found:
            return session.get(Frame, min(found)[1])
    return None


def _neighbour(session: Session, frame_id: int, step: int, subset_only: bool, drive_id: int | None) -> Frame | None:
    cur = get_frame(session, frame_id)
    if subset_only:
        q = select(Frame).where(Frame.in_subset == true())
        if drive_id is not None:
            q = q.where(Frame.drive_id == drive_id)
        if cur.subset_order is not None:
            q = q.where(Frame.subset_order > cur.subset_order if step > 0 else Frame.subset_order < cur.subset_order)
        order = Frame.subset_order.asc() if step > 0 else Frame.subset_order.desc()
        return session.scalars(q.order_by(order).limit(1)).first()
    same = select(Frame).where(Frame.drive_id == cur.drive_id,
                               Frame.index > cur.index if step > 0 else Frame.index < cur.index)
    f = session.scalars(same.order_by(Frame.index.asc() if step > 0 else Frame.index.desc()).limit(1)).first()
    if f is not None or drive_id is not None:
        return f
    other = select(Frame).where(Frame.drive_id > cur.drive_id if step > 0 else Frame.drive_id < cur.drive_id)
    by = (Frame.drive_id.asc(), Frame.index.asc()) if step > 0 else (Frame.drive_id.desc(), Frame.index.desc())
    return session.scalars(other.order_by(*by).limit(1)).first()


def next_frame(session: Session, frame_id: int, *, subset_only: bool = False,
               drive_id: int | None = None) -> Frame | None:
    """The frame after frame_id: by (drive, index), or by subset order with subset_only; None at the end."""
    return _neighbour(session, frame_id, +1, subset_only, drive_id)


def prev_frame(session: Session, frame_id: int, *, subset_only: bool = False,
               drive_id: int | None = None) -> Frame | None:
    """The frame before frame_id (see next_frame)."""
    return _neighbour(session, frame_id, -1, subset_only, drive_id)


def frame_place(session: Session, frame_id: int, *, subset_only: bool = False) -> tuple[int, int] | None:
    """(place, count), 1-based, of a frame in the order next_frame walks: among the subset by subset
    order, or among its drive's frames by index (time); None for a frame outside the subset with
    subset_only. Two indexed counts, so the panel can say "12 of 48 in the subset"."""
    cur = get_frame(session, frame_id)
    if subset_only:
        if not cur.in_subset or cur.subset_order is None:
            return None
        among = select(func.count()).select_from(Frame).where(Frame.in_subset == true())
        upto = among.where(Frame.subset_order <= cur.subset_order)
    else:
        among = select(func.count()).select_from(Frame).where(Frame.drive_id == cur.drive_id)
        upto = among.where(Frame.index <= cur.index)
    return int(session.scalar(upto) or 0), int(session.scalar(among) or 0)


def next_frames_of_drive(session: Session, frame_id: int, n: int) -> list[Frame]:
    """The n frames after frame_id in its drive (for "apply scene to the next N frames")."""
    cur = get_frame(session, frame_id)
    return list(session.scalars(select(Frame).where(Frame.drive_id == cur.drive_id, Frame.index > cur.index)
                                .order_by(Frame.index).limit(max(0, int(n)))))


# ----------------------------------------------------------------------------- iteration
def iter_frames(session: Session, *, drive_id: int | None = None, in_subset: bool | None = None,
                verification: str | Sequence[str] | None = None, split: str | None = None,
                batch_size: int = 1000) -> Iterator[Frame]:
    """Frames in id order, fetched in keyset pages of batch_size (bounded memory)."""
    q = select(Frame)
    if drive_id is not None:
        q = q.where(Frame.drive_id == drive_id)
    if in_subset is not None:
        q = q.where(Frame.in_subset == in_subset)
    if verification is not None:
        states = [verification] if isinstance(verification, str) else list(verification)
        q = q.where(Frame.verification.in_(states))
    if split is not None:
        q = q.where(Frame.split == split)
    last = 0
    while True:
        page = list(session.scalars(q.where(Frame.id > last).order_by(Frame.id).limit(batch_size)))
        if not page:
            return
        yield from page
        last = page[-1].id


def training_set(session: Session, labels: str = "verified", split: str | None = "train", *,
                 drive_id: int | None = None, batch_size: int = 512) -> Iterator[tuple[Frame, list[Box]]]:
    """(frame, boxes) pairs for training, streamed in pages of batch_size frames.

    labels='verified': verified frames with their final human-reviewed boxes (accepted, edited,
    added; never rejected, superseded or deleted ones).
    labels='auto': every other frame except flagged ones, with its current labels: the pending and
    accepted auto boxes plus any human corrections already made on it.
    labels='both': the union of the two (each frame once). split=None takes every split.
    """
    if labels not in TRAINING_LABELS:
        raise ValueError(f"labels must be one of {', '.join(TRAINING_LABELS)}, got {labels!r}")
    if split is not None and split not in SPLITS:
        raise ValueError(f"split {split!r} is not one of {', '.join(SPLITS)}")
    q = select(Frame)
    if split is not None:
        q = q.where(Frame.split == split)
    if drive_id is not None:
        q = q.where(Frame.drive_id == drive_id)
    if labels == "verified":
        q = q.where(Frame.verification == "verified")
    elif labels == "auto":
        q = q.where(Frame.verification.not_in(("verified", "flagged")))
    else:
        q = q.where(Frame.verification != "flagged")
    last = 0
    while True:
        frames = list(session.scalars(q.where(Frame.id > last).order_by(Frame.id).limit(batch_size)))
        if not frames:
            return
        last = frames[-1].id
        by_frame: dict[int, list[Box]] = {f.id: [] for f in frames}
        boxes = session.scalars(select(Box).where(
            Box.frame_id.in_(list(by_frame)), Box.deleted_at.is_(None), Box.source.in_(LABEL_SOURCES),
            Box.review.in_(CURRENT_REVIEW)).order_by(Box.frame_id, Box.id))
        for b in boxes:
            by_frame[b.frame_id].append(b)
        for f in frames:
            bs = by_frame[f.id]
            if f.verification == "verified":
                bs = [b for b in bs if b.review in FINAL_REVIEW]
            yield f, bs


# ----------------------------------------------------------------------------- summaries
def _empty_summary() -> dict[str, Any]:
    return {"drives": 0, "frames": 0,
            "boxes": {s: 0 for s in SOURCES},
            "review": {r: 0 for r in REVIEW_STATES},
            "verification": {"subset": 0, "verified": 0, "skipped": 0, "flagged": 0,
                             "in_progress": 0, "subset_verified": 0},
            "scenes": {s: 0 for s in SCENES}}


def _fill_frames(out: dict[str, Any], rows) -> None:  # noqa: ANN001 - (in_subset, verification, scene, n)
    for in_subset, verification, scene, n in rows:
        n = int(n or 0)
        out["frames"] += n
        if in_subset:
            out["verification"]["subset"] += n
            if verification == "verified":
                out["verification"]["subset_verified"] += n
        if verification in ("verified", "skipped", "flagged", "in_progress"):
            out["verification"][verification] += n
        if scene:
            out["scenes"][scene] = out["scenes"].get(scene, 0) + n


def _fill_boxes(out: dict[str, Any], rows) -> None:  # noqa: ANN001 - (source, review, n)
    for source, review, n in rows:
        n = int(n or 0)
        out["boxes"][source] = out["boxes"].get(source, 0) + n
        if source in LABEL_SOURCES and review:
            out["review"][review] = out["review"].get(review, 0) + n


def progress_summary(session: Session, *, exact: bool = False) -> dict[str, Any]:
    """The counts of `radarlabel status --json`.

    boxes: live boxes (deleted_at IS NULL) per source. A corrected auto box is superseded, so it
    is not counted; its correction counts as a human box. review: live auto + human boxes per
    review state (predictions have none); 'edited' counts corrections, 'rejected' rejected auto
    boxes. verification: 'subset' = frames in the verification subset; verified / skipped /
    flagged / in_progress = frames in that state anywhere; subset_verified = verified subset
    frames. scenes: frames tagged with each scene (all five keys, zeros included).
    exact=False reads the trigger-kept counters (constant time); exact=True recounts the tables
    with GROUP BY (a full scan; used to check the counters).
    """
    out = _empty_summary()
    out["drives"] = int(session.scalar(select(func.count()).select_from(Drive)) or 0)
    if exact:
        _fill_frames(out, session.execute(
            select(Frame.in_subset, Frame.verification, Frame.scene, func.count())
            .group_by(Frame.in_subset, Frame.verification, Frame.scene)))
        _fill_boxes(out, session.execute(
            select(Box.source, Box.review, func.count()).where(Box.deleted_at.is_(None))
            .group_by(Box.source, Box.review)))
    else:
        _fill_frames(out, session.execute(select(FrameCount.in_subset, FrameCount.verification, FrameCount.scene,
                                                 FrameCount.n).where(FrameCount.n != 0)))
        _fill_boxes(out, session.execute(select(BoxCount.source, BoxCount.review, BoxCount.n)
                                         .where(BoxCount.n != 0)))
    return out


def frame_state_counts(session: Session) -> list[dict[str, Any]]:
    """Frame counts per (in_subset, verification, scene), from the counters; e.g. the scene
    distribution of verified frames (the paper's Table 2) without a scan."""
    rows = session.execute(select(FrameCount.in_subset, FrameCount.verification, FrameCount.scene, FrameCount.n)
                           .where(FrameCount.n != 0).order_by(FrameCount.in_subset, FrameCount.verification,
                                                              FrameCount.scene))
    return [{"in_subset": bool(a), "verification": v, "scene": s or None, "n": int(n)} for a, v, s, n in rows]


def rebuild_counters(session: Session) -> None:
    """Recompute the counter tables from the data (after a bulk load that bypassed triggers)."""
    session.execute(table(BoxCount).update().values(n=0))
    session.execute(table(FrameCount).update().values(n=0))
    t = table(BoxCount)
    for source, review, n in session.execute(select(Box.source, Box.review, func.count())
                                             .where(Box.deleted_at.is_(None)).group_by(Box.source, Box.review)):
        session.execute(t.update().where(t.c.source == source, t.c.review == (review or "")).values(n=n))
    t = table(FrameCount)
    for in_subset, verification, scene, n in session.execute(
            select(Frame.in_subset, Frame.verification, Frame.scene, func.count())
            .group_by(Frame.in_subset, Frame.verification, Frame.scene)):
        session.execute(t.update().where(t.c.in_subset == bool(in_subset), t.c.verification == verification,
                                         t.c.scene == (scene or "")).values(n=n))


def audit_history(session: Session, frame_id: int, limit: int = 100) -> list[AuditLog]:
    """The newest audit rows of one frame (scene-tag and review history), newest first."""
    return list(session.scalars(select(AuditLog).where(AuditLog.frame_id == frame_id)
                                .order_by(AuditLog.id.desc()).limit(limit)))
