"""Moving between frames: opening one (with its lease, in one transaction with the release of the
previous one), next / previous, the next unverified frame or a due gold review, the race for the
next frame's lease between reviewers working in step, and giving the lease up."""
from __future__ import annotations

from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from db import queries as q
from db.engine import run_write, session_scope
from db.errors import ConflictError, DatabaseBusyError, InvalidEditError, LeaseHeldError, RecordNotFoundError
from db.models import Frame
from db.validation import annotator_name
from labeltool.gold import GoldMode, GoldState
from labeltool.predictions import frame_predictions
from labeltool.session_base import LabelMode, ReviewMode, SessionBase
from labeltool.views import BoxView, Result, name_frames
from review import queries as lq

GOLD_MESSAGE = "gold frame: review it blind; your boxes are compared with the verified labels"
FRAME_ORDERS = ("subset", "time")   # what N / P walk: the subset's review order, or the drive's frames in time


class Navigation(SessionBase):
    order = "subset"                                  # the order this client chose for N / P
    places: dict[str, tuple[int, int] | None] = {}    # the open frame's (place, count) in each order

    @property
    def active_order(self) -> str:
        """The order N / P follow now: the chosen one, except that a frame outside the subset has
        no place in the subset order, so there they walk time."""
        subset = self.c.config.subset_navigation and self.frame is not None and self.frame.in_subset
        return "subset" if self.order == "subset" and subset else "time"

    def set_order(self, order: str) -> Result:
        """Choose the order of N / P (FRAME_ORDERS); the panel says which one is active."""
        with self.lock:
            if order not in FRAME_ORDERS:
                return self.record(Result(False, f"unknown frame order {order!r}", "warning"))
            self.order = order
            return self.record(Result(True, f"N / P now follow the {order} order"))

    def toggle_order(self) -> Result:
        return self.set_order("time" if self.order == "subset" else "subset")

    def open_frame(self, frame_id: int, *, gold_review_id: int | None = None, message: str = "") -> Result:
        """Open a frame: release the lease on the previous one and take this one's, in one
        transaction. A frame leased to someone else opens read-only."""
        with self.lock:
            old = self.frame
            now = self.c.clock()

            def swap(s: Session) -> str | None:
                if old is not None and old.id != frame_id:
                    q.release_lease(s, old.id, annotator=self.annotator)
                if gold_review_id is not None:
                    return None
                try:
                    q.acquire_lease(s, frame_id, annotator=self.annotator, ttl_s=self.c.config.lease_ttl_s, now=now)
                except LeaseHeldError as exc:
                    return str(exc)
                return None

            try:
                lease_note = run_write(self.c.engine, swap)
                with session_scope(self.c.engine) as s:
                    fb = q.frame_with_boxes(s, frame_id)
                    view = self.frame_view(s, fb.frame)
                    lease_note = name_frames(s, lease_note) if lease_note else None
                    boxes = [BoxView.of(b) for b in fb.boxes]
                    places = {o: q.frame_place(s, frame_id, subset_only=o == "subset") for o in FRAME_ORDERS}
                    mode: ReviewMode = LabelMode() if gold_review_id is None \
                        else GoldMode(GoldState.read(s, gold_review_id, frame_id))
                    run_id, preds = (frame_predictions(s, frame_id, self.run_id) if mode.refusal("predictions") is None
                                     else (self.run_id, []))
            except (RecordNotFoundError, DatabaseBusyError) as exc:
                return self.record(Result(False, f"cannot open frame (database id {frame_id}): {exc}", "error"))
            self.frame, self.boxes, self.mode = view, boxes, mode
            self.run_id, self.predictions, self.selected_prediction = run_id, preds, None
            self.lease_note, self.places = lease_note, places
            self.selected = None
            self.history.clear()
            self._ground_cache = None
            mode.show(self)
            msg = message or view.name
            if lease_note:
                msg = f"{msg} (read-only: {lease_note})"
            return self.record(Result(True, msg, "warning" if lease_note else "info", frame_changed=True))

    def open_first(self) -> Result:
        """The first unverified subset frame with pending boxes (or the next best)."""
        r = self.next_unverified(from_start=True)
        if r.ok:
            return r
        with session_scope(self.c.engine) as s:
            fid = s.scalar(select(Frame.id).order_by(Frame.in_subset.desc(), Frame.subset_order, Frame.id).limit(1))
        if fid is None:
            return self.record(Result(False, "the database holds no frames; run `radarlabel build` first", "warning"))
        return self.open_frame(fid, message=f"{r.message}; showing the first frame")

    def step_frame(self, step: int) -> Result:
        """Next (+1) or previous (-1) frame in the active order: the subset's, or the drive's
        frames in time."""
        with self.lock:
            if self.frame is None:
                return self.open_first()
            subset = self.active_order == "subset"
            with session_scope(self.c.engine) as s:
                f = (q.next_frame if step > 0 else q.prev_frame)(s, self.frame.id, subset_only=subset)
                fid = f.id if f is not None else None
            if fid is None:
                return self.record(Result(False, "no " + ("next" if step > 0 else "previous") + " frame"
                                          + (" in the subset" if subset else " in time"), "warning"))
            return self.open_frame(fid)

    def next_unverified(self, *, from_start: bool = False) -> Result:
        """The next subset frame that needs a person (frames with pending boxes first), or a gold
        frame when this annotator is due one."""
        with self.lock:
            now = self.c.clock()
            with session_scope(self.c.engine) as s:
                gold = self._due_gold(s)
                after = None if from_start or self.frame is None else self.frame.id
                f = q.next_unverified_frame(s, after_frame_id=after, annotator=self.annotator, now=now)
                if f is None and after is not None:
                    f = q.next_unverified_frame(s, annotator=self.annotator, now=now)
                fid = f.id if f is not None else None
            if gold is not None and gold[0] is None:
                gold = self._assign_gold(gold[1])
            if gold is not None and gold[0] is not None:
                return self.open_frame(gold[1], gold_review_id=gold[0], message=GOLD_MESSAGE)
            if fid is None:
                return self.record(Result(False, "no unverified frame left in the subset", "info"))
            if self.frame is not None and fid == self.frame.id and self.mode.holds_lease:
                return self.record(Result(False, "this is the only unverified frame left", "info"))
            return self.open_frame(self._claim_from(fid, now))

    def _due_gold(self, s: Session) -> tuple[int | None, int] | None:
        """(gold review id, its frame) of a pending gold review of this annotator; (None, frame) of
        a verified frame to re-review when one is due; else None."""
        pending = lq.pending_gold_review(s, self.annotator, exclude=self.skipped_gold)
        if pending is not None:
            return pending.id, pending.frame_id
        if not lq.gold_due(s, self.annotator, self.c.config.gold_share):
            return None
        cand = lq.gold_candidate(s, self.annotator)
        return (None, cand) if cand is not None else None

    def _assign_gold(self, frame_id: int) -> tuple[int | None, int] | None:
        """Assign a gold review of frame_id to this annotator; None when that fails."""
        try:
            gid = run_write(self.c.engine,
                            lambda s: q.assign_gold_review(s, frame_id, gold_annotator=self.annotator).id)
        except (InvalidEditError, ConflictError, DatabaseBusyError):
            return None
        return gid, frame_id

    def _claim_from(self, fid: int, now: datetime, tries: int = 8) -> int:
        """Take the lease of `fid`, or of the next unverified frames when another reviewer took
        it between the query and now (reviewers working in step race for the same frame); the
        frame to open. Its lease is taken again, in the same transaction as the old one's release,
        by open_frame; when every try loses, `fid` opens read-only as before."""
        first = fid
        for _ in range(tries):
            try:
                run_write(self.c.engine, lambda s, f=fid: q.acquire_lease(
                    s, f, annotator=self.annotator, ttl_s=self.c.config.lease_ttl_s, now=now))
                return fid
            except LeaseHeldError:
                with session_scope(self.c.engine) as s:
                    f = q.next_unverified_frame(s, after_frame_id=fid, annotator=self.annotator, now=now)
                    nxt = f.id if f is not None else None
                if nxt is None or nxt in (fid, first) or (self.frame is not None and nxt == self.frame.id):
                    return first
                fid = nxt
            except DatabaseBusyError:
                return fid
        return first

    def close(self) -> None:
        """Give up this session's lease (a browser closed)."""
        with self.lock:
            if self.frame is not None and self.mode.holds_lease:
                fid = self.frame.id
                try:
                    run_write(self.c.engine, lambda s: q.release_lease(s, fid, annotator=self.annotator))
                except Exception:  # noqa: BLE001 - the lease expires on its own
                    pass

    def set_annotator(self, name: str) -> Result:
        """Switch this client's annotator name (created in the DB on its first action)."""
        with self.lock:
            try:
                new = annotator_name(name)
            except InvalidEditError as exc:
                return self.record(Result(False, f"Invalid: {exc}", "warning"))
            if new == self.annotator:
                return self.record(Result(True, f"annotator {new}"))
            self.close()
            self.annotator = new
            if self.frame is None:
                return self.record(Result(True, f"annotator {new}"))
            return self.open_frame(self.frame.id, message=f"annotator {new}")
