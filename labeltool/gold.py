"""Gold frames (quality control): a share of verified frames is served again, blind, to a
different annotator. The gold annotator sees the frame's auto boxes as auto-labelling left them
and works on a private copy (the verified labels are final and are not touched); "Mark verified"
stores the gold boxes and the agreement with the original labels (matched IoU, missed and extra
boxes) in one transaction (db.actions.record_gold_result).

GoldMode is the session's mode during such a review: it holds the private copy and every rule
that differs from the usual review (no lease, no scene tags, no predictions, undo by snapshot)."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from db import queries as q
from db.engine import run_write, session_scope
from db.errors import ConflictError, DatabaseBusyError, InvalidEditError, RecordNotFoundError
from db.models import Annotator, GoldReview
from db.validation import validate_human_box
from detector.metrics import match_frame
from labeltool.history import Entry
from labeltool.session_base import Action, ReviewMode, SessionBase
from labeltool.views import BoxView, Result, name_frames
from review import queries as lq

Snapshot = tuple[dict[int, BoxView], set[int], int]


@dataclass
class GoldState:
    review_id: int
    original_annotator: str | None
    boxes: dict[int, BoxView]
    orig: dict[int, BoxView]
    deleted: set[int] = field(default_factory=set)
    next_id: int = -1

    @classmethod
    def read(cls, s: Session, review_id: int, frame_id: int) -> GoldState:
        """The private copy of a gold review: the frame's auto boxes as auto-labelling left them."""
        review = s.get(GoldReview, review_id)
        orig_name = s.scalar(select(Annotator.name).where(Annotator.id == review.original_annotator_id)) \
            if review is not None and review.original_annotator_id is not None else None
        boxes = {}
        for b in lq.original_auto_boxes(s, frame_id):
            v = replace(BoxView.of(b), review="pending", corrects_box_id=None, version=1)
            boxes[v.id] = v
        return cls(review_id, orig_name, dict(boxes), dict(boxes))

    def snapshot(self) -> Snapshot:
        return (dict(self.boxes), set(self.deleted), self.next_id)

    def restore(self, snap: Snapshot) -> None:
        self.boxes, self.deleted, self.next_id = dict(snap[0]), set(snap[1]), snap[2]

    def live_boxes(self) -> list[BoxView]:
        """The boxes shown: not deleted, in the order they were read and then added."""
        return [b for bid, b in sorted(self.boxes.items(), key=lambda kv: abs(kv[0])) if bid not in self.deleted]


class ScratchOps:
    """The same verdicts as labeltool.box_ops.DBOps on a gold review's private copy (no DB writes)."""

    def __init__(self, gold: GoldState) -> None:
        self.g = gold

    def _live(self, bid: int) -> BoxView:
        b = self.g.boxes.get(bid)
        if b is None or bid in self.g.deleted:
            raise InvalidEditError(f"box {bid} is not a live box of this gold review")
        return b

    def _put(self, b: BoxView) -> BoxView:
        b = replace(b, version=b.version + 1)
        self.g.boxes[b.id] = b
        return b

    def accept(self, bid: int, v: int) -> BoxView:
        b = self._live(bid)
        return b if b.review in ("accepted", "edited", "added") else self._put(replace(b, review="accepted"))

    def reject(self, bid: int, v: int) -> BoxView:
        b = self._live(bid)
        if b.source == "human":
            self.g.deleted.add(bid)
            return b
        return self._put(replace(b, review="rejected"))

    delete = reject

    def edit(self, bid: int, v: int, **vals: Any) -> BoxView:
        b = self._live(bid)
        cur: dict[str, Any] = {"cx": b.cx, "cy": b.cy, "length": b.length, "width": b.width, "yaw": b.yaw,
                               "z": b.z, "height": b.height}
        cur.update(vals)
        ok: dict[str, Any] = validate_human_box(**cur)
        return self._put(replace(b, review="edited" if b.source == "auto" else b.review, **ok))

    def add(self, **vals: Any) -> BoxView:
        ok: dict[str, Any] = validate_human_box(**vals)
        bid = self.g.next_id
        self.g.next_id -= 1
        b = BoxView(bid, "human", "added", **ok)
        self.g.boxes[bid] = b
        return b

    def accept_all(self, versions: dict[int, int]) -> list[BoxView]:
        out = []
        for bid, b in list(self.g.boxes.items()):
            if bid not in self.g.deleted and b.review == "pending":
                out.append(self._put(replace(b, review="accepted")))
        return out


class GoldSnapshot(Entry):
    """Gold reviews undo by restoring the private copy as it was."""

    def __init__(self, label: str, before: Snapshot) -> None:
        self.label, self.before = label, before


def gold_agreement(orig: Sequence[BoxView], gold_boxes: Sequence[BoxView], iou_threshold: float,
                   original_annotator: str | None) -> dict[str, Any]:
    """The stored result of a gold review: how the gold boxes match the original labels."""
    gt = np.array([b.params for b in orig]).reshape(-1, 5)
    pred = np.array([(*b.params, 1.0) for b in gold_boxes]).reshape(-1, 6)
    m = match_frame(gt, pred, iou_threshold)
    matched = int(m.tp.sum())
    return {"iou_threshold": iou_threshold, "n_original": len(orig), "n_gold": len(gold_boxes),
            "matched": matched, "missed": int(m.fn_mask.sum()), "extra": int(m.fp.sum()),
            "iou_sum": float(m.iou[m.tp].sum()),
            "mean_iou": float(m.iou[m.tp].mean()) if matched else None,
            "original_annotator": original_annotator,
            "boxes": [dict(b.values, review=b.review, auto_box_id=b.id if b.id > 0 else None)
                      for b in gold_boxes]}


class GoldMode(ReviewMode):
    """A blind gold review of the open frame, on the private copy in self.state."""

    holds_lease = False
    title = "GOLD re-review (blind)"
    refusals = {"scene": "scene tags are not part of a gold review",
                "adopt": "predictions are not part of a blind gold review",
                "predictions": "predictions are hidden during a blind gold review"}

    def __init__(self, state: GoldState) -> None:
        self.state = state

    def show(self, s: SessionBase) -> None:
        """The session shows the private copy's live boxes, never the DB's."""
        s.boxes = self.state.live_boxes()
        if s.box(s.selected) is None:
            s.selected = None

    def act(self, s: SessionBase, label: str, fn: Action) -> Result:
        before = self.state.snapshot()
        try:
            _entry, sel, msg = fn(ScratchOps(self.state))
        except (InvalidEditError, ValueError) as exc:
            self.state.restore(before)
            return s.record(Result(False, f"Invalid: {exc}", "warning"))
        if msg is None:  # nothing changed
            return s.record(Result(True, "nothing to do"))
        s.history.push(GoldSnapshot(label, before))
        self.show(s)
        s.keep_selection(sel)
        return s.record(Result(True, msg, changed=True))

    def step_history(self, s: SessionBase, verb: str) -> Result:
        src, dst = s.history.stacks(verb)
        entry = src.pop()
        assert isinstance(entry, GoldSnapshot), "a gold review's history holds snapshots"
        now = self.state.snapshot()
        self.state.restore(entry.before)
        dst.append(GoldSnapshot(entry.label, now))
        self.show(s)
        return s.record(Result(True, f"{verb}: {entry.label}", changed=True))

    def reread(self, s: SessionBase) -> None:
        assert s.frame is not None
        with session_scope(s.c.engine) as db:
            s.frame = s.frame_view(db, q.get_frame(db, s.frame.id))
        self.show(s)

    def finish(self, s: SessionBase, state: str, note: str | None) -> Result:
        """skipped: left for later in this session; flagged: refused; verified: scored and saved."""
        if state == "skipped":
            s.skipped_gold.add(self.state.review_id)
            r = s.next_unverified_after_gold()
            return s.record(Result(True, f"gold review left for later; {r.message}", frame_changed=r.frame_changed))
        if state == "flagged":
            return s.record(Result(False, "a gold review ends with Mark verified (or skip it)", "info"))
        pending = [b.id for b in s.boxes if b.review == "pending"]
        if pending:
            return s.record(Result(False, f"{len(pending)} box(es) still pending; accept or reject them first",
                                   "warning"))
        return self._save(s)

    def _save(self, s: SessionBase) -> Result:
        assert s.frame is not None
        gold_boxes = [b for b in s.boxes if b.review in ("accepted", "edited", "added")]
        fid = s.frame.id
        with session_scope(s.c.engine) as db:
            orig = [BoxView.of(b) for b in lq.final_labels(db, fid)]
        result = gold_agreement(orig, gold_boxes, s.c.config.gold_iou, self.state.original_annotator)
        review_id = self.state.review_id
        try:
            run_write(s.c.engine, lambda db: q.record_gold_result(db, review_id, annotator=s.annotator,
                                                                   result=result, now=s.c.clock()))
        except (InvalidEditError, RecordNotFoundError, DatabaseBusyError, ConflictError) as exc:
            with session_scope(s.c.engine) as db:
                why = name_frames(db, str(exc))   # frames as the panel names them
            return s.record(Result(False, f"gold result not saved: {why}", "error"))
        s.saved_actions += 1
        s.c.invalidate_progress()
        matched = result["matched"]
        mean = f", mean IoU {result['mean_iou']:.2f}" if matched else ""
        msg = (f"gold review saved: {matched} of {len(orig)} boxes matched{mean}, {result['missed']} missed, "
               f"{result['extra']} extra")
        r = s.next_unverified_after_gold()
        return s.record(Result(True, f"{msg}; {r.message}", frame_changed=r.frame_changed, changed=True))
