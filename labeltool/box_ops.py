"""Box operations: the verdicts and edits a session's actions are written against. DBOps binds the
db.actions primitives to one write transaction; labeltool.gold.ScratchOps runs the same verdicts on
a gold review's private copy. Both return detached BoxViews, so an action reads the same in either."""
from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Callable, Protocol, Sequence

from sqlalchemy import select
from sqlalchemy.orm import Session

from db import queries as q
from db.models import Box, Frame
from labeltool.views import BoxView


class BoxOps(Protocol):
    """The verdicts and edits both DBOps and ScratchOps offer."""

    def accept(self, bid: int, v: int) -> BoxView: ...
    def reject(self, bid: int, v: int) -> BoxView: ...
    def delete(self, bid: int, v: int) -> BoxView: ...
    def edit(self, bid: int, v: int, **vals: Any) -> BoxView: ...
    def add(self, **vals: Any) -> BoxView: ...
    def accept_all(self, versions: dict[int, int]) -> list[BoxView]: ...


@dataclass
class RowVersions:
    """Row versions by id: boxes and frames. In a session's history, the version each row had
    after this session's own last write of it (what an undo or redo expects: a person's
    consecutive edits of one box never conflict with each other, anyone else's change does)."""

    boxes: dict[int, int] = field(default_factory=dict)
    frames: dict[int, int] = field(default_factory=dict)
    moved: dict[int, int] = field(default_factory=dict)   # box id -> the box that carries its label now
                                                          # (a redone edit of an auto box makes a new one)

    def update(self, other: RowVersions) -> None:
        self.boxes.update(other.boxes)
        self.frames.update(other.frames)
        self.moved.update(other.moved)

    def clear(self) -> None:
        self.boxes.clear()
        self.frames.clear()
        self.moved.clear()

    def current(self, bid: int) -> int:
        """The box that carries bid's label now (bid itself unless it was replaced)."""
        seen = {bid}
        while bid in self.moved and self.moved[bid] not in seen:
            bid = self.moved[bid]
            seen.add(bid)
        return bid


class DBOps:
    """The db.actions primitives bound to one transaction, returning detached views. `written`
    collects the version each write left; with `own` (an undo or redo) a row this session wrote
    before is expected at the version its own last write left, not the one the entry first saw."""

    def __init__(self, session: Session, annotator: str, frame_id: int, now: datetime,
                 own: RowVersions | None = None) -> None:
        self.s, self.who, self.frame_id, self.now = session, annotator, frame_id, now
        self.own = own
        self.written = RowVersions()

    def _kw(self, bid: int, v: int) -> dict[str, Any]:
        if self.own is not None:
            v = self.written.boxes.get(bid, self.own.boxes.get(bid, v))
        return {"annotator": self.who, "expected_version": v, "now": self.now}

    def _frame_v(self, fid: int, v: int) -> int:
        return self.written.frames.get(fid, self.own.frames.get(fid, v)) if self.own is not None else v

    def _id(self, bid: int) -> int:
        return self.own.current(bid) if self.own is not None else bid

    def _wrote(self, b: Any) -> BoxView:
        self.s.flush()   # a row changed after the action's own flush gets its new version here
        view = BoxView.of(b)
        self.written.boxes[view.id] = view.version
        return view

    def accept(self, bid: int, v: int) -> BoxView:
        bid = self._id(bid)
        return self._wrote(q.accept_box(self.s, bid, **self._kw(bid, v)))

    def reject(self, bid: int, v: int) -> BoxView:
        bid = self._id(bid)
        return self._wrote(q.reject_box(self.s, bid, **self._kw(bid, v)))

    def delete(self, bid: int, v: int) -> BoxView:
        bid = self._id(bid)
        return self._wrote(q.delete_box(self.s, bid, **self._kw(bid, v)))

    def revert(self, bid: int, v: int) -> BoxView:
        bid = self._id(bid)
        return self._wrote(q.revert_box(self.s, bid, **self._kw(bid, v)))

    def restore(self, bid: int, v: int) -> BoxView:
        bid = self._id(bid)
        return self._wrote(q.restore_box(self.s, bid, **self._kw(bid, v)))

    def edit(self, bid: int, v: int, **vals: Any) -> BoxView:
        bid = self._id(bid)
        out = self._wrote(q.edit_box(self.s, bid, **self._kw(bid, v), **vals))
        if out.id != bid:   # an auto box, superseded by the new correction: its version moved too
            self._wrote(self.s.get(Box, bid))
        return out

    def add(self, **vals: Any) -> BoxView:
        return self._wrote(q.add_box(self.s, self.frame_id, annotator=self.who, now=self.now, **vals))

    def adopt(self, prediction_id: int) -> BoxView:
        return self._wrote(q.adopt_prediction(self.s, prediction_id, annotator=self.who, frame_id=self.frame_id,
                                              now=self.now))

    def accept_all(self, versions: dict[int, int]) -> list[BoxView]:
        return [self._wrote(b) for b in q.accept_all(self.s, self.frame_id, annotator=self.who,
                                                     expected_versions=versions, now=self.now)]

    def set_review(self, bid: int, state: str | None, v: int) -> BoxView:
        table: dict[str | None, Callable[[int, int], BoxView]] = {
            "pending": self.revert, "accepted": self.accept, "rejected": self.reject}
        return table[state](bid, v)

    def mark(self, state: str, note: str | None, v: int | None) -> int:
        state = "unverified" if state == "in_progress" else state
        if v is not None:
            v = self._frame_v(self.frame_id, v)
        out = q.mark_frame(self.s, self.frame_id, state, annotator=self.who, note=note, expected_version=v,
                           now=self.now).version
        self.written.frames[self.frame_id] = out
        return out

    def set_scene(self, frame_ids: Sequence[int], scene: str | None, versions: dict[int, int] | None) -> dict[int, int]:
        if versions is not None:
            versions = {i: self._frame_v(i, v) for i, v in versions.items()}
        q.set_scene(self.s, frame_ids, scene, annotator=self.who, expected_versions=versions, now=self.now)
        out = {f.id: f.version for f in self.s.scalars(select(Frame).where(Frame.id.in_(list(frame_ids))))}
        self.written.frames.update(out)
        return out
