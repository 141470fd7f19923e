"""The kernel of a review session: the state one client sees (open frame, boxes, selection,
history, the predictions shown) and the one way an action runs, through the session's mode.

A mode says where actions land. LabelMode, the usual one, writes each action as one DB
transaction that also renews the frame's lease; labeltool.gold.GoldMode keeps a blind gold
review's boxes on a private copy. The session asks its mode instead of checking a flag, so the
gold rules live in one class. The action modules (navigation, box_actions, prediction_actions)
and the modes use the helpers here: act, blocked, record, refused, saved, transact, reread,
keep_selection.
"""
from __future__ import annotations

import threading
from typing import Any, Callable, ClassVar, Mapping

from sqlalchemy import select
from sqlalchemy.orm import Session

from db import queries as q
from db.engine import run_write, session_scope
from db.errors import ConflictError, DatabaseBusyError, InvalidEditError, LeaseHeldError, RecordNotFoundError
from db.models import Annotator, Box, Frame
from db.validation import annotator_name
from labeltool.box_ops import DBOps
from labeltool.config import SessionHost
from labeltool.history import Entry, History, MarkChange
from labeltool.predictions import frame_predictions
from labeltool.views import BoxView, FrameView, PredictionView, Result, name_frames
from review.fit import GroundModel

# an action: fn(ops) -> (undo entry, box to select, message; None: nothing changed). ops is a
# DBOps, or in a gold review a labeltool.gold.ScratchOps.
Outcome = tuple[Entry | None, int | None, str | None]
Action = Callable[[Any], Outcome]
REFUSED = (ConflictError, InvalidEditError, RecordNotFoundError, DatabaseBusyError)   # a refused write


class ReviewMode:
    """Where a session's actions land. Subclasses: LabelMode, labeltool.gold.GoldMode."""

    holds_lease: ClassVar[bool] = True        # the frame's lease is this session's while it is open
    title: ClassVar[str | None] = None        # shown instead of the frame's verification state
    refusals: ClassVar[Mapping[str, str]] = {}   # action -> why this mode refuses it

    def refusal(self, action: str) -> str | None:
        """Why this mode refuses `action` ("scene", "adopt", "predictions"), or None."""
        return self.refusals.get(action)

    def show(self, s: SessionBase) -> None:
        """Put the boxes this mode works on in s.boxes (a frame just opened: the DB's are there)."""

    def act(self, s: SessionBase, label: str, fn: Action) -> Result:  # pragma: no cover - interface
        raise NotImplementedError

    def step_history(self, s: SessionBase, verb: str) -> Result:  # pragma: no cover - interface
        raise NotImplementedError

    def reread(self, s: SessionBase) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def finish(self, s: SessionBase, state: str, note: str | None) -> Result:  # pragma: no cover - interface
        raise NotImplementedError


class LabelMode(ReviewMode):
    """The usual review: every action is one DB transaction at the moment it happens."""

    def act(self, s: SessionBase, label: str, fn: Action) -> Result:
        try:
            entry, sel, msg = s.transact(fn)
        except REFUSED as exc:
            return s.refused(exc)
        if msg is None:  # nothing changed (the lease was renewed)
            return s.record(Result(True, "nothing to do"))
        if entry is not None:
            s.history.push(entry)
        return s.record(s.saved(sel, msg or label))

    def step_history(self, s: SessionBase, verb: str) -> Result:
        src, dst = s.history.stacks(verb)
        entry = src[-1]
        try:
            sel = s.transact(lambda ops: (entry.undo if verb == "undo" else entry.redo)(ops), history=True)
        except REFUSED as exc:
            return s.refused(exc)   # it stays on its stack
        src.pop()
        dst.append(entry)
        return s.record(s.saved(sel, f"{verb}: {entry.label}"))

    def reread(self, s: SessionBase) -> None:
        assert s.frame is not None
        with session_scope(s.c.engine) as db:
            fb = q.frame_with_boxes(db, s.frame.id)
            s.frame = s.frame_view(db, fb.frame)
            s.boxes = [BoxView.of(b) for b in fb.boxes]
            s.read_predictions(db)
        if s.box(s.selected) is None:
            s.selected = None

    def finish(self, s: SessionBase, state: str, note: str | None) -> Result:
        f = s.frame
        assert f is not None
        before = (f.verification, f.note)

        def fn(ops: DBOps) -> Outcome:
            v = ops.mark(state, note, f.version)
            return MarkChange(f"mark {state}", before, (state, note), v), s.selected, \
                f"{f.name} marked {state}"

        r = s.act(f"mark {state}", fn)
        if r.ok and s.c.config.advance_after_finish:
            nxt = s.next_unverified()
            return s.record(Result(True, f"{r.message}; {nxt.message}", nxt.level if not nxt.ok else "info",
                                   frame_changed=nxt.frame_changed, changed=True))
        return r


class SessionBase:
    """One client's review state; thread-safe (viser runs callbacks on a pool), every public
    action takes self.lock."""

    def __init__(self, host: SessionHost, annotator: str) -> None:
        self.c = host
        self.annotator = annotator_name(annotator)
        self.frame: FrameView | None = None
        self.boxes: list[BoxView] = []
        self.selected: int | None = None
        self.history = History()
        self.mode: ReviewMode = LabelMode()
        self.lease_note: str | None = None     # why this client's frame is read-only, if it is
        self.saved_actions = 0                  # actions committed by this session (acknowledged)
        self.last_result = Result(True, "")
        self.lock = threading.RLock()
        self._ground_cache: tuple[int, GroundModel] | None = None   # labeltool.box_actions: the fitter's
        self.skipped_gold: set[int] = set()     # gold reviews skipped in this session (served later)
        # the predictions layer: a model run's predictions on the open frame (never labels)
        self.run_id: int | None = None          # None: the newest radar-detector run, on first use
        self.show_predictions = False
        self.predictions: list[PredictionView] = []
        self.selected_prediction: int | None = None

    # ------------------------------------------------------------------ state
    def box(self, bid: int | None) -> BoxView | None:
        return next((b for b in self.boxes if b.id == bid), None) if bid is not None else None

    @property
    def selected_box(self) -> BoxView | None:
        return self.box(self.selected)

    @property
    def read_only(self) -> bool:
        return self.lease_note is not None and self.mode.holds_lease

    def keep_selection(self, bid: int | None) -> None:
        """Select bid if it is still one of the boxes shown, else nothing."""
        self.selected = bid if self.box(bid) is not None else None

    def blocked(self, action: str) -> Result | None:
        """The refusal of `action` when no frame is open or the mode refuses it (recorded), else None."""
        if self.frame is None:
            return self.record(Result(False, "no frame is open", "warning"))
        why = self.mode.refusal(action)
        return self.record(Result(False, why, "info")) if why is not None else None

    def prediction(self, pid: int | None) -> PredictionView | None:
        return next((p for p in self.predictions if p.id == pid), None) if pid is not None else None

    # ------------------------------------------------------------------ running actions
    def record(self, r: Result) -> Result:
        """Keep r as the last result (the status panel shows it) and return it."""
        self.last_result = r
        return r

    def refused(self, exc: BaseException) -> Result:
        """A refused write: the message says why (frames named as the panel names them, and who
        changed a row first), and the frame is re-read to show what is stored."""
        seen = ({b.id: b.version for b in self.boxes}, self.frame.version if self.frame else None)
        try:
            self.reread()
        except Exception:  # noqa: BLE001 - keep the refusal message even if the re-read fails
            pass
        try:
            with session_scope(self.c.engine) as s:
                text = name_frames(s, str(exc))
                who = self._changed_by(s, *seen) if isinstance(exc, ConflictError) else set()
        except Exception:  # noqa: BLE001 - the message as the DB gave it
            text, who = str(exc), set()
        if isinstance(exc, LeaseHeldError):
            msg = f"Refused: {text}"
        elif isinstance(exc, ConflictError):
            others = sorted(who - {self.annotator})
            if others:
                msg = f"Refused, {' and '.join(others)} changed it first: {text}"
            elif who:
                msg = f"Refused, the frame changed elsewhere under your own name (another window?): {text}"
            else:
                msg = f"Refused, the frame changed elsewhere: {text}"
        elif isinstance(exc, InvalidEditError):
            msg = f"Invalid: {text}"
        elif isinstance(exc, DatabaseBusyError):
            msg = f"Not saved, the database is busy: {text}"
        else:
            msg = f"Not saved: {text}"
        level = "warning" if isinstance(exc, InvalidEditError) else "error"
        return self.record(Result(False, msg, level))

    def _changed_by(self, s: Session, box_versions: dict[int, int], frame_version: int | None) -> set[str]:
        """Who wrote the open frame's rows that changed since this session last read them (the
        boxes' last writers; the frame's last audited writer when the frame row changed)."""
        changed = [b.id for b in self.boxes if box_versions.get(b.id) != b.version]
        gone = [bid for bid in box_versions if self.box(bid) is None]
        ids = changed + gone
        who: set[str] = set()
        if ids:
            rows = s.execute(select(Box.updated_by_id, Annotator.name)
                             .outerjoin(Annotator, Annotator.id == Box.updated_by_id).where(Box.id.in_(ids))).all()
            who |= {name if a is not None else "the auto-labeller" for a, name in rows}
        if self.frame is not None and frame_version is not None and self.frame.version != frame_version:
            last = q.audit_history(s, self.frame.id, limit=1)
            if last and last[0].annotator_id is not None:
                who.add(s.scalar(select(Annotator.name).where(Annotator.id == last[0].annotator_id)) or "")
        return who - {""}

    def saved(self, sel: int | None, message: str) -> Result:
        """After a committed write: count it, re-read the frame, select sel if it is still there."""
        self.saved_actions += 1
        self.c.invalidate_progress()
        self.reread()
        self.keep_selection(sel)
        return Result(True, message, changed=True)

    def transact(self, fn: Callable[[DBOps], Any], *, history: bool = False) -> Any:
        """Run fn(ops) as one write transaction that also renews this session's lease. The row
        versions it leaves go to the history once it commits; history: an undo or redo, which
        expects the rows this session wrote at the versions its own last write left."""
        frame = self.frame
        assert frame is not None
        now = self.c.clock()
        last: list[DBOps] = []

        def work(s: Session) -> Any:
            q.acquire_lease(s, frame.id, annotator=self.annotator, ttl_s=self.c.config.lease_ttl_s, now=now)
            ops = DBOps(s, self.annotator, frame.id, now, own=self.history.versions if history else None)
            last[:] = [ops]   # a retried transaction starts again
            return fn(ops)

        out = run_write(self.c.engine, work)
        self.history.versions.update(last[0].written)
        self.lease_note = None
        return out

    def act(self, label: str, fn: Action) -> Result:
        """Run an action on the open frame, where the mode puts it (see Action)."""
        with self.lock:
            if self.frame is None:
                return self.record(Result(False, "no frame is open", "warning"))
            return self.mode.act(self, label, fn)

    # ------------------------------------------------------------------ reading
    def frame_view(self, s: Session, frame: Frame) -> FrameView:
        """The view of a frame row, its files found from this server's data folder."""
        return FrameView.read(s, frame, self.c.data_base_dir)

    def read_predictions(self, s: Session) -> None:
        """The chosen run's predictions of the open frame (none where the mode hides them)."""
        assert self.frame is not None
        if self.mode.refusal("predictions") is None:
            self.run_id, self.predictions = frame_predictions(s, self.frame.id, self.run_id)
        else:
            self.predictions = []
        if self.prediction(self.selected_prediction) is None:
            self.selected_prediction = None

    def reread(self) -> None:
        """Re-read the open frame from the DB (the mode says where its boxes come from)."""
        if self.frame is not None:
            self.mode.reread(self)

    def reload(self) -> Result:
        """Re-read the open frame (another window or person may have changed it)."""
        with self.lock:
            self.reread()
            return self.record(Result(True, "frame reloaded"))

    # ------------------------------------------------------------------ navigation (labeltool.navigation)
    def next_unverified(self, *, from_start: bool = False) -> Result:  # pragma: no cover - navigation's
        raise NotImplementedError

    def next_unverified_after_gold(self) -> Result:
        """Leave the gold review (back to the usual mode) and open the next unverified frame."""
        self.mode = LabelMode()
        return self.next_unverified()
