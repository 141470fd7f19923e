"""Model runs in the database: find a run, the frames it covers, its predictions as arrays, and
which frames an auto-labelling run has committed (`labelled_frames`, `mark_labelled`).

Queries, not metrics: detector.evaluate scores them, the rerun view and the label tool's
predictions layer draw them.
"""
from __future__ import annotations

import math
from collections import defaultdict
from typing import Sequence

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from db.models import AutolabelFrame, Box, Frame, ModelRun, utcnow

__all__ = ["newest_run", "get_run", "covered_frames", "run_predictions", "labelled_frames", "mark_labelled",
           "PREDICTION_COLUMNS"]

PREDICTION_COLUMNS = ("cx", "cy", "length", "width", "yaw", "score", "var_x", "cov_xy", "var_y", "sigma_length",
              "sigma_width", "sigma_yaw", "sigma_x_o", "sigma_y_o", "sigma_w_o", "sigma_h_o", "sigma_cos",
              "sigma_sin")


def newest_run(session: Session, kind: str | None = "radar_detector") -> ModelRun | None:
    """The newest model run (of `kind`; None: any), or None when there is none."""
    q = select(ModelRun).order_by(ModelRun.created_at.desc(), ModelRun.id.desc()).limit(1)
    if kind:
        q = q.where(ModelRun.kind == kind)
    return session.scalars(q).first()


def get_run(session: Session, run: str | int | None) -> ModelRun:
    """A model run by id or name, or the newest radar-detector run for None; ValueError if none."""
    if run is None:
        found = newest_run(session)
        if found is None:
            raise ValueError("the database holds no model run (run `radarlabel predict` first)")
        return found
    found = None
    if isinstance(run, int) or str(run).isdigit():
        found = session.get(ModelRun, int(run))
    if found is None:
        found = session.scalars(select(ModelRun).where(ModelRun.name == str(run))).first()
    if found is None:
        raise ValueError(f"no model run named or numbered {run!r}")
    return found


def covered_frames(session: Session, run: ModelRun, split: str | None) -> list:
    cov = (run.metrics or {}).get("coverage") or {}
    q = select(Frame.id, Frame.drive_id, Frame.radar_t, Frame.scene, Frame.verification, Frame.split)
    if cov.get("frame_ids") is not None:
        q = q.where(Frame.id.in_([int(i) for i in cov["frame_ids"]]))
    if cov.get("split") is not None:
        if split is not None and split != cov["split"]:
            raise ValueError(f"model run {run.name} covers the {cov['split']} split, not {split}")
        q = q.where(Frame.split == cov["split"])
    if cov.get("max_frame_id") is not None:
        q = q.where(Frame.id <= int(cov["max_frame_id"]))
    if split is not None:
        q = q.where(Frame.split == split)
    if not cov:  # a run written by something else: the frames it has predictions on
            q = q.where(Frame.id.in_(select(Box.frame_id).where(Box.model_run_id == run.id).distinct()))
    return list(session.execute(q.order_by(Frame.id)))


def run_predictions(session: Session, run_id: int, frame_ids: Sequence[int]) -> dict[int, np.ndarray]:
    out: dict[int, list] = defaultdict(list)
    ids = list(frame_ids)
    cols = [getattr(Box, c) for c in PREDICTION_COLUMNS]
    for i in range(0, len(ids), 500):
        chunk = ids[i:i + 500]
        for row in session.execute(select(Box.frame_id, *cols).where(
                Box.model_run_id == run_id, Box.source == "prediction", Box.frame_id.in_(chunk),
                Box.deleted_at.is_(None)).order_by(Box.frame_id, Box.id)):
            out[row[0]].append([math.nan if v is None else float(v) for v in row[1:]])
    return {k: np.asarray(v, dtype=np.float64).reshape(-1, len(PREDICTION_COLUMNS)) for k, v in out.items()}


def labelled_frames(session: Session, run_id: int) -> dict[int, str]:
    """frame id -> inputs checksum of every frame the auto-labelling run `run_id` committed."""
    rows = session.execute(select(AutolabelFrame.frame_id, AutolabelFrame.inputs_sha256)
                           .where(AutolabelFrame.model_run_id == run_id)).all()
    return {int(f): str(sha) for f, sha in rows}


def mark_labelled(session: Session, frame_id: int, run_id: int, inputs_sha256: str, boxes: int) -> None:
    """Record (or refresh) that `run_id` labelled the frame from these inputs; call it in the
    transaction that writes the frame's boxes, so the mark and the boxes commit together."""
    row = session.get(AutolabelFrame, (frame_id, run_id))
    if row is None:
        session.add(AutolabelFrame(frame_id=frame_id, model_run_id=run_id, inputs_sha256=inputs_sha256,
                                   boxes=int(boxes), labelled_at=utcnow()))
    else:
        row.inputs_sha256, row.boxes, row.labelled_at = inputs_sha256, int(boxes), utcnow()
