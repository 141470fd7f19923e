"""Evaluation of a model run: `radarlabel eval` (AP, breakdowns, uncertainty calibration).

Frames: those the run covers (predict's `metrics.coverage`: its split, or every frame, up to the
largest frame id at prediction time), optionally restricted to `split`.

Truth:
- `truth=True`: the simulator's truth table (db.eval_truth). Truth boxes are the radar-visible
  vehicles whose centre is in the BEV grid; every other vehicle of the table (not radar-visible,
  or centred outside the grid) is an ignore box: a prediction matching only an ignore box counts
  neither way. No labels are needed.
- `truth=False`: the final labels of the covered frames that are verified (accepted, edited and
  added boxes); other frames are left out.

AP (detector.metrics.average_precisions, docs/metrics.md): predictions in descending score,
each takes the highest-IoU unmatched truth box of its frame and is a TP when that oriented IoU
is >= the threshold; precision replaced by its running maximum from the right (the all-point
interpolated envelope) and summed over recall increments. Breakdowns: per scene type (the
frame's tag, else in truth mode the simulator's scene at the frame's time, else "untagged"),
per range band of box centres (0-10, 10-20, 20-30, 30-40, >40 m) and the paper's effective
region (<= 30 m, |azimuth| <= 60 deg) via detector.metrics.range_band_subsets /
effective_region_subset (truth outside a region becomes an ignore box of that region).

Calibration. Predictions matched to a truth box at IoU >= `calibration_iou` (0.3) with a
covariance: the share of truth centres inside the predicted 1-sigma and 2-sigma position
ellipses (squared Mahalanobis distance <= 1, <= 4; detector.uncertainty.mahalanobis2) against
(a) the share the loss-implied density expects, averaged over the same predictions
(detector.uncertainty.implied_position_share, the primary reference: it is the distribution the
network was trained under), and (b) a 2D Gaussian's 39.35 % / 86.47 %
(detector.uncertainty.GAUSSIAN_2D_SHARE). The same for length, width and yaw errors within 1 and 2
sigma against detector.uncertainty.implied_share_1d of the raw sigma (w_o for length, h_o for width,
sin for yaw; an approximation where normalisation swapped length and width) and the Gaussian
68.27 % / 95.45 %.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from db.engine import open_db, session_scope
from db.eval_truth import iter_truth, truth_and_ignore
from db.models import SPLITS, Drive, TruthBox
from db.queries import training_set
from db.runs import PREDICTION_COLUMNS, covered_frames, get_run, run_predictions
from detector.config import DetectorConfig
from detector.metrics import (
    FrameArrays,
    average_precisions,
    effective_region_subset,
    match_frame,
    range_band_subsets,
    threshold_key,
)
from detector.radar_match import check_drives, drive_radars
from detector.uncertainty import GAUSSIAN_2D_SHARE, implied_position_share, implied_share_1d, mahalanobis2
from geometry.angles import wrap_half_pi
from sim.truth import open_truth

__all__ = ["evaluate", "calibration_report", "IOU_THRESHOLDS", "frame_scene_lookup", "reference_boxes"]

IOU_THRESHOLDS = (0.3, 0.5, 0.7)


def frame_scene_lookup(session: Session) -> Callable[[int, float], str | None]:
    """scene_of(drive_id, radar_t) from the simulator's truth of the drive's recording, or None."""
    cache: dict[int, Any] = {}
    src = dict(session.execute(select(Drive.id, Drive.source_path)).all())

    def scene_of(drive_id: int, radar_t: float) -> str | None:
        if drive_id not in cache:
            cache[drive_id] = None
            path = src.get(drive_id)
            if path:
                try:
                    cache[drive_id] = open_truth(path)
                except (FileNotFoundError, ValueError, OSError):
                    cache[drive_id] = None
        t = cache[drive_id]
        return t.scene_at(radar_t) if t is not None else None
    return scene_of


def _empty(n: int, k: int = 5) -> list[np.ndarray]:
    return [np.zeros((0, k)) for _ in range(n)]


def _ap_dict(gts: FrameArrays, preds: FrameArrays, ignore: FrameArrays | None,
             thresholds: Sequence[float]) -> dict[str, float]:
    return {threshold_key(t): v for t, v in average_precisions(gts, preds, thresholds, ignore).items()}


def calibration_report(gts: list[np.ndarray], preds: list[np.ndarray], beta: float,
                       iou: float = 0.3) -> dict[str, Any]:
    """Coverage of the predicted uncertainty (module docstring). preds rows use PREDICTION_COLUMNS."""
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("centre", "pc", "unc", "raw", "box_t", "box_p")}
    for g, p in zip(gts, preds, strict=True):
        if len(p) == 0 or len(g) == 0:
            continue
        m = match_frame(g, p[:, :6], iou)
        sel = m.tp & np.isfinite(p[:, 6])
        if not sel.any():
            continue
        parts["centre"].append(g[m.matched_gt[sel], :2])
        parts["box_t"].append(g[m.matched_gt[sel]])
        parts["box_p"].append(p[sel, :5])
        parts["pc"].append(p[sel, :2])
        parts["unc"].append(p[sel, 6:12])
        parts["raw"].append(p[sel, 12:18])
    out: dict[str, Any] = {"matched_iou": iou, "reference": "loss-implied density (implied_position_share)",
                           "gaussian_2d_expected": {"1": GAUSSIAN_2D_SHARE[1], "2": GAUSSIAN_2D_SHARE[2]}}
    if not parts["centre"]:
        out.update({"n": 0, "position": None, "length": None, "width": None, "yaw": None})
        return out
    centre, pc, unc, raw, box_t, box_p = (np.concatenate(parts[k]) for k in ("centre", "pc", "unc", "raw",
                                                                              "box_t", "box_p"))
    d2 = mahalanobis2(centre, pc, unc[:, 0], unc[:, 1], unc[:, 2])
    pos = {"n": int(len(d2)), "median_mahalanobis": float(np.sqrt(np.median(d2)))}
    for k in (1, 2):
        pos[f"inside_{k}sigma"] = float(np.mean(d2 <= k * k))
        pos[f"expected_{k}sigma"] = float(np.mean(implied_position_share(raw[:, 0], raw[:, 1], beta, float(k))))
        pos[f"gaussian_{k}sigma"] = GAUSSIAN_2D_SHARE[k]
    errs = {"length": (np.abs(box_t[:, 2] - box_p[:, 2]), unc[:, 3], raw[:, 2]),
            "width": (np.abs(box_t[:, 3] - box_p[:, 3]), unc[:, 4], raw[:, 3]),
            "yaw": (np.abs(wrap_half_pi(box_t[:, 4] - box_p[:, 4])), unc[:, 5], raw[:, 5])}
    out.update({"n": int(len(d2)), "position": pos})
    gauss_1d = {1: math.erf(1 / math.sqrt(2)), 2: math.erf(2 / math.sqrt(2))}
    for name, (e, s, r) in errs.items():
        d = {"median_error": float(np.median(e)), "median_sigma": float(np.median(s))}
        for k in (1, 2):
            d[f"inside_{k}sigma"] = float(np.mean(e <= k * s))
            d[f"expected_{k}sigma"] = float(np.mean(implied_share_1d(r, beta, float(k))))
            d[f"gaussian_{k}sigma"] = gauss_1d[k]
        out[name] = d
    return out


def reference_boxes(s: Session, frames: Sequence, truth: bool, what: str = "selected"
                    ) -> tuple[list, dict[int, np.ndarray], dict[int, np.ndarray]]:
    """(frames that have a reference, truth boxes per frame id, ignore boxes per frame id).

    truth=True: the simulator's truth table (radar-visible, centred in the grid; the rest are
    ignore boxes). truth=False: the final labels of verified frames (no ignore boxes); frames
    that are not verified are left out. The one place both eval and score calibration get it.
    """
    ids = [f.id for f in frames]
    gts: dict[int, np.ndarray] = {}
    ign: dict[int, np.ndarray] = {}
    if truth:
        if s.scalar(select(TruthBox.id).limit(1)) is None:
            raise ValueError("the database holds no simulator truth (truth_boxes is empty); "
                             "use the verified labels (no --truth)")
        for fid, rows in iter_truth(s, ids):
            gts[fid], ign[fid] = truth_and_ignore(rows)
        return list(frames), gts, ign
    wanted = set(ids)
    for f, boxes in training_set(s, labels="verified", split=None):
        if f.id in wanted:
            gts[f.id] = np.array([b.params for b in boxes]).reshape(-1, 5)
    used = [f for f in frames if f.id in gts]
    if not used:
        raise ValueError(f"none of the {len(frames)} frames {what} is verified; "
                         "verify frames first or use the simulator truth with --truth")
    return used, gts, ign


def _check_run_radar(s: Session, mrun: Any, frames: Sequence) -> float:
    """The run's smooth-L1 beta, after refusing a run whose detector was trained for another radar
    or grid than the drives of the frames it covers (detector/radar_match.py)."""
    try:
        cfg = DetectorConfig.from_dict(mrun.config or {})
    except (TypeError, ValueError):  # a run without a detector config (e.g. written by a script)
        return DetectorConfig().sl1_beta
    if mrun.config and mrun.kind == "radar_detector":
        check_drives(cfg, drive_radars(s, {f.drive_id for f in frames}).values(),
                     f"model run {mrun.name} ({mrun.checkpoint_path})")
    return cfg.sl1_beta


def evaluate(db: str, run: str | int | None = None, split: str | None = None, truth: bool = False, *,
             iou_thresholds: Sequence[float] = IOU_THRESHOLDS, calibration_iou: float = 0.3) -> dict[str, Any]:
    """The eval report of one model run (module docstring); values are in [0, 1] or None."""
    if split is not None and split not in SPLITS:
        raise ValueError(f"split {split!r} is not one of {', '.join(SPLITS)}")
    engine = open_db(db)
    try:
        with session_scope(engine) as s:
            mrun = get_run(s, run)
            frames = covered_frames(s, mrun, split)
            if not frames:
                raise ValueError(f"model run {mrun.name} covers no frame" + (f" of the {split} split" if split else ""))
            beta = _check_run_radar(s, mrun, frames)
            used, gts, ign = reference_boxes(s, frames, truth, what=f"model run {mrun.name} covers")
            preds = run_predictions(s, mrun.id, [f.id for f in used])
            scene_of = frame_scene_lookup(s) if truth else None
            scenes = []
            for f in used:
                sc = f.scene or (scene_of(f.drive_id, f.radar_t) if scene_of else None)
                scenes.append(sc or "untagged")
            run_info = {"id": mrun.id, "name": mrun.name, "data_format": mrun.data_format,
                        "checkpoint": mrun.checkpoint_path,
                        "score_threshold": ((mrun.metrics or {}).get("coverage") or {}).get("score_threshold")}
    finally:
        engine.dispose()

    g = [gts.get(f.id, np.zeros((0, 5))) for f in used]
    p_full = [preds.get(f.id, np.zeros((0, len(PREDICTION_COLUMNS)))) for f in used]
    p = [a[:, :6] for a in p_full]
    ig = [ign.get(f.id, np.zeros((0, 5))) for f in used] if truth else None
    thr = list(iou_thresholds)
    report: dict[str, Any] = {
        "run": run_info, "truth": "simulator" if truth else "verified labels", "split": split,
        "frames": len(used), "truth_boxes": int(sum(len(a) for a in g)),
        "ignore_boxes": int(sum(len(a) for a in ig)) if ig is not None else 0,
        "predictions": int(sum(len(a) for a in p)),
        "ap": _ap_dict(g, p, ig, thr)}
    per_scene: dict[str, Any] = {}
    for sc in sorted(set(scenes)):
        idx = [i for i, x in enumerate(scenes) if x == sc]
        per_scene[sc] = {**_ap_dict([g[i] for i in idx], [p[i] for i in idx],
                                    [ig[i] for i in idx] if ig is not None else None, thr),
                         "frames": len(idx), "truth_boxes": int(sum(len(g[i]) for i in idx))}
    report["per_scene"] = per_scene
    report["per_range"] = {}
    for band, (gb, pb, ib) in range_band_subsets(g, p, ig).items():
        report["per_range"][band] = {**_ap_dict(gb, pb, ib, thr), "truth_boxes": int(sum(len(a) for a in gb))}
    ge, pe, ie = effective_region_subset(g, p, ig)
    report["effective_region"] = {**_ap_dict(ge, pe, ie, thr), "truth_boxes": int(sum(len(a) for a in ge))}
    report["calibration"] = calibration_report(g, p_full, beta, calibration_iou)
    return report
