"""Score calibration: map the network's objectness to the probability that a box is right.

Why. The focal loss (alpha 0.25, gamma 2) trains a good *ranking* of anchors but not calibrated
probabilities: alpha down-weights positives and (1 - p)^gamma stops pushing a positive once it
is moderately confident, so true detections typically score 0.1-0.4 on our benchmark and almost
none clear the paper's fixed inference threshold of 0.5 (docs/training.md, RESULTS.md). Platt
scaling fixes the operating point without touching the ranking:

    calibrated = sigmoid(a * logit(p) + b)

is monotone in p, so NMS order and AP over all detections are unchanged, and after it a score of
0.5 means "as likely a true positive as not" at the calibration IoU (0.5 by default). (a, b)
minimise the log loss of "this detection is a true positive" over the detections of a held-out
split (val; never test), matched greedily as the AP is (detector.metrics.match_frame), with
predictions that match only an ignore box left out. They are stored in the checkpoint under
`score_calibration` and applied by detector.decode.decode_outputs before the threshold.
"""
from __future__ import annotations

import math
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select

from db.engine import open_db, session_scope
from db.models import SPLITS, Frame
from detector.checkpoint import save_checkpoint
from detector.dataset import frame_records, load_input
from detector.evaluate import reference_boxes
from detector.metrics import match_frame
from detector.platt import apply_calibration, fit_platt
from detector.predict import load_model, run_network
from detector.radar_match import check_drives, drive_radars
from store.progress import Progress

__all__ = ["calibrate_checkpoint", "FLOOR_SCORE"]

FLOOR_SCORE = 0.01   # raw scores kept for fitting: far below any operating point


def calibrate_checkpoint(db: str, model: str, *, split: str = "val", truth: bool = False, iou: float = 0.5,
                         batch_size: int = 8, threads: int | None = None, device: str | None = None,
                         progress: bool = True) -> dict[str, Any]:
    """Fit (a, b) on `split` of `db` and store them in the checkpoint file `model` (atomically)."""
    if split not in SPLITS:
        raise ValueError(f"split {split!r} is not one of {', '.join(SPLITS)}")
    if split == "test":
        raise ValueError("calibrating scores on the test split would leak it into the model; use val")
    if not 0.0 < iou < 1.0:
        raise ValueError(f"--iou must be in (0, 1), got {iou}")
    ckpt, net, cfg, anchors, dev = load_model(model, threads, device)
    engine = open_db(db)
    try:
        records = frame_records(engine, cfg.data_format, split=split, db_url=db)
        if not records:
            raise ValueError(f"the {split} split of {db} is empty; run `radarlabel split --db {db}` first")
        with session_scope(engine) as s:
            check_drives(cfg, drive_radars(s, {r.drive_id for r in records}).values(), ckpt["path"])
            frames = list(s.scalars(select(Frame).where(Frame.id.in_([r.frame_id for r in records]))
                                    .order_by(Frame.id)))
            used, gts, ign = reference_boxes(s, frames, truth, what=f"of the {split} split")
        keep = {f.id for f in used}
        records = [r for r in records if r.frame_id in keep]
        scores, tps = [], []
        bar = Progress("calibrate", "frame", len(records), enabled=progress)
        for start in range(0, len(records), batch_size):
            chunk = records[start:start + batch_size]
            x = np.stack([load_input(r, cfg) for r in chunk])
            dets = run_network(net, cfg, anchors, x, dev, FLOOR_SCORE, calibration=None)
            for r, d in zip(chunk, dets, strict=True):
                if len(d) == 0:
                    continue
                m = match_frame(gts[r.frame_id], d.with_scores(), iou, ign.get(r.frame_id))
                counted = m.tp | m.fp
                scores.append(d.scores[counted])
                tps.append(m.tp[counted])
            bar.update(len(chunk))
        bar.close()
    finally:
        engine.dispose()
    sc = np.concatenate(scores) if scores else np.zeros(0)
    tp = np.concatenate(tps) if tps else np.zeros(0, dtype=bool)
    a, b = fit_platt(sc, tp)
    cal = {"a": a, "b": b, "split": split, "truth": "simulator" if truth else "verified labels", "iou": iou,
           "detections": int(len(sc)), "true_positives": int(tp.sum()), "frames": len(records),
           "raw_score_at_0.5": float(1.0 / (1.0 + math.exp(b / a))),
           "fitted": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    ckpt["score_calibration"] = cal
    save_checkpoint(model, ckpt)
    above = apply_calibration(sc, cal) >= cfg.score_threshold
    return {"checkpoint": str(Path(model)), **cal,
            "kept_at_threshold": {"threshold": cfg.score_threshold, "detections": int(above.sum()),
                                  "true_positives": int((above & tp).sum()),
                                  "raw_detections": int((sc >= cfg.score_threshold).sum())}}
