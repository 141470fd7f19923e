"""Simulator truth: written by sim/ ingest, read ONLY by evaluation and oracle code.

Truth lives in its own table (truth_boxes) and never appears among labels: nothing in
db.queries reads it. Code that is not an evaluation or an oracle must not import this module.
"""
from __future__ import annotations

from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from db.errors import RecordNotFoundError
from db.models import Frame, TruthBox
from db.validation import canonical_box, finite

_FIELDS = ("object_id", "cx", "cy", "length", "width", "yaw", "radar_visible", "in_grid")
_OPTIONAL = ("category", "z", "height", "lidar_points")


def replace_truth_boxes(session: Session, frame_id: int, boxes: Iterable[Mapping[str, Any]]) -> int:
    """Store the truth of one frame (replacing what was there); idempotent on re-ingest."""
    if session.get(Frame, frame_id) is None:
        raise RecordNotFoundError(f"no frame with id {frame_id}")
    rows = []
    for b in boxes:
        missing = [k for k in _FIELDS if k not in b]
        if missing:
            raise ValueError(f"truth box lacks {', '.join(missing)}")
        unknown = set(b) - set(_FIELDS) - set(_OPTIONAL)
        if unknown:
            raise ValueError(f"unknown truth box field(s) {', '.join(sorted(unknown))}")
        cx, cy, length, width, yaw = canonical_box(*(finite(k, b[k]) for k in ("cx", "cy", "length", "width", "yaw")))
        rows.append(TruthBox(frame_id=frame_id, object_id=int(b["object_id"]), cx=cx, cy=cy, length=length,
                             width=width, yaw=yaw, radar_visible=bool(b["radar_visible"]),
                             in_grid=bool(b["in_grid"]), category=b.get("category"),
                             z=None if b.get("z") is None else finite("z", b["z"]),
                             height=None if b.get("height") is None else finite("height", b["height"]),
                             lidar_points=int(b.get("lidar_points") or 0)))
    session.execute(delete(TruthBox).where(TruthBox.frame_id == frame_id)
                    .execution_options(synchronize_session="fetch"))
    session.add_all(rows)
    session.flush()
    return len(rows)


def truth_for_frame(session: Session, frame_id: int, *, radar_visible_only: bool = False,
                    in_grid_only: bool = False) -> list[TruthBox]:
    """The truth boxes of one frame (optionally only those the radar can see / inside the BEV grid)."""
    q = select(TruthBox).where(TruthBox.frame_id == frame_id)
    if radar_visible_only:
        q = q.where(TruthBox.radar_visible.is_(True))
    if in_grid_only:
        q = q.where(TruthBox.in_grid.is_(True))
    return list(session.scalars(q.order_by(TruthBox.object_id)))


def iter_truth(session: Session, frame_ids: Sequence[int], *,
               batch_size: int = 500) -> Iterator[tuple[int, list[TruthBox]]]:
    """(frame_id, truth boxes) for many frames, fetched in batches (bounded memory)."""
    ids = list(frame_ids)
    for i in range(0, len(ids), batch_size):
        chunk = ids[i:i + batch_size]
        by: dict[int, list[TruthBox]] = {f: [] for f in chunk}
        for t in session.scalars(select(TruthBox).where(TruthBox.frame_id.in_(chunk))
                                 .order_by(TruthBox.frame_id, TruthBox.object_id)):
            by[t.frame_id].append(t)
        yield from by.items()


def is_scored(t: TruthBox) -> bool:
    """The evaluation rule: a truth vehicle is a box to find when the radar sees it and its centre
    is in the BEV grid; every other vehicle is an ignore box (detections of it count neither way)."""
    return bool(t.radar_visible and t.in_grid)


def truth_and_ignore(rows: Sequence[TruthBox]) -> tuple[np.ndarray, np.ndarray]:
    """(truth (N, 5), ignore (K, 5)) boxes (cx, cy, length, width, yaw) of one frame's truth rows."""
    b = np.array([[t.cx, t.cy, t.length, t.width, t.yaw] for t in rows], dtype=np.float64).reshape(-1, 5)
    keep = np.array([is_scored(t) for t in rows], dtype=bool)
    return b[keep], b[~keep]
