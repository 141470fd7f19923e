"""The predictions layer without a session: which run's predictions a frame shows, and how they
fare against the frame's labels (TP / FP / FN by detector.metrics.match_frame)."""
from __future__ import annotations

from typing import Sequence

import numpy as np
from sqlalchemy.orm import Session

from detector.metrics import match_frame
from labeltool.views import BoxView, PredictionItem, PredictionLayer, PredictionView
from review import queries as lq


def frame_predictions(s: Session, frame_id: int, run_id: int | None) -> tuple[int | None, list[PredictionView]]:
    """(the run shown, its predictions of the frame). run_id None: the newest radar-detector run
    that has predictions, which is then the run shown."""
    if run_id is None:
        runs = lq.prediction_runs(s)
        run_id = runs[0].id if runs else None
    if run_id is None:
        return None, []
    return run_id, [PredictionView.of(b) for b in lq.frame_predictions(s, frame_id, run_id)]


def match_layer(run_id: int | None, boxes: Sequence[BoxView], predictions: Sequence[PredictionView],
                iou_threshold: float) -> PredictionLayer:
    """TP / FP of each prediction and the FN labels against the frame's current labels (its
    non-rejected auto and human boxes, as shown)."""
    labels = [b for b in boxes if b.is_label]
    adopted = {b.derived_from_box_id: b.id for b in labels if b.derived_from_box_id is not None}
    gt = np.array([b.params for b in labels], dtype=np.float64).reshape(-1, 5)
    pr = np.array([(*p.params, p.score if p.score is not None else 0.0) for p in predictions],
                  dtype=np.float64).reshape(-1, 6)
    m = match_frame(gt, pr, iou_threshold)
    items = []
    for i, p in enumerate(predictions):
        tp = bool(m.tp[i])
        items.append(PredictionItem(p, "TP" if tp else "FP", labels[int(m.matched_gt[i])].id if tp else None,
                                    float(m.iou[i]), adopted.get(p.id)))
    fn = tuple(b for b, miss in zip(labels, m.fn_mask, strict=True) if miss)
    return PredictionLayer(run_id, tuple(items), fn, iou_threshold)
