"""Box operations: the verdicts and edits a session's actions are written against. DBOps binds the
db.actions primitives to one write transaction; labeltool.gold.ScratchOps runs the same verdicts on
a gold review's private copy. Both return detached BoxViews, so an action reads the same in either."""
from __future__ import annotations

from datetime import datetime
from typing import Any, Callable, Protocol, Sequence

from sqlalchemy import select
from sqlalchemy.orm import Session

from db import queries as q
from db.models import Frame
from labeltool.views import BoxView


class BoxOps(Protocol):
    """The verdicts and edits both DBOps and ScratchOps offer."""

    def accept(self, bid: int, v: int) -> BoxView: ...
    def reject(self, bid: int, v: int) -> BoxView: ...
    def delete(self, bid: int, v: int) -> BoxView: ...
    def edit(self, bid: int, v: int, **vals: Any) -> BoxView: ...
    def add(self, **vals: Any) -> BoxView: ...
    def accept_all(self, versions: dict[int, int]) -> list[BoxView]: ...


class DBOps:
    """The db.actions primitives bound to one transaction, returning detached views."""

    def __init__(self, session: Session, annotator: str, frame_id: int, now: datetime) -> None:
        self.s, self.who, self.frame_id, self.now = session, annotator, frame_id, now

    def _kw(self, v: int) -> dict[str, Any]:
        return {"annotator": self.who, "expected_version": v, "now": self.now}

    def accept(self, bid: int, v: int) -> BoxView:
        return BoxView.of(q.accept_box(self.s, bid, **self._kw(v)))

    def reject(self, bid: int, v: int) -> BoxView:
        return BoxView.of(q.reject_box(self.s, bid, **self._kw(v)))

    def delete(self, bid: int, v: int) -> BoxView:
        return BoxView.of(q.delete_box(self.s, bid, **self._kw(v)))

    def revert(self, bid: int, v: int) -> BoxView:
        return BoxView.of(q.revert_box(self.s, bid, **self._kw(v)))

    def restore(self, bid: int, v: int) -> BoxView:
        return BoxView.of(q.restore_box(self.s, bid, **self._kw(v)))

    def edit(self, bid: int, v: int, **vals: Any) -> BoxView:
        return BoxView.of(q.edit_box(self.s, bid, **self._kw(v), **vals))

    def add(self, **vals: Any) -> BoxView:
        return BoxView.of(q.add_box(self.s, self.frame_id, annotator=self.who, now=self.now, **vals))

    def adopt(self, prediction_id: int) -> BoxView:
        return BoxView.of(q.adopt_prediction(self.s, prediction_id, annotator=self.who, frame_id=self.frame_id,
                                             now=self.now))

    def accept_all(self, versions: dict[int, int]) -> list[BoxView]:
        return [BoxView.of(b) for b in q.accept_all(self.s, self.frame_id, annotator=self.who,
                                                    expected_versions=versions, now=self.now)]

    def set_review(self, bid: int, state: str | None, v: int) -> BoxView:
        table: dict[str | None, Callable[[int, int], BoxView]] = {
            "pending": self.revert, "accepted": self.accept, "rejected": self.reject}
        return table[state](bid, v)

    def mark(self, state: str, note: str | None, v: int | None) -> int:
        state = "unverified" if state == "in_progress" else state
        return q.mark_frame(self.s, self.frame_id, state, annotator=self.who, note=note, expected_version=v,
                            now=self.now).version

    def set_scene(self, frame_ids: Sequence[int], scene: str | None, versions: dict[int, int] | None) -> dict[int, int]:
        q.set_scene(self.s, frame_ids, scene, annotator=self.who, expected_versions=versions, now=self.now)
        return {f.id: f.version for f in self.s.scalars(select(Frame).where(Frame.id.in_(list(frame_ids))))}
