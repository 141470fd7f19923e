"""Detection metrics on oriented BEV boxes: matching, AP, precision/recall and the breakdowns.

One implementation for the detector's `eval`, the auto-label quality report and anything else
that scores boxes (method: docs/metrics.md). numpy only; IoU comes from geometry.boxes.

Inputs, everywhere: `gts` is a list with one (N, 5) array of truth boxes per frame
(cx, cy, length, width, yaw); `preds` a list of (M, 6) arrays, the same columns plus a score;
`ignore` None or a list of (K, 5) arrays of ignored boxes per frame. None or an empty array
means "no boxes in this frame". Any finite yaw and positive size is accepted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import numpy.typing as npt

from geometry.boxes import boxes_range_azimuth, rotated_iou, validate_boxes

__all__ = [
    "FrameMatch", "match_frame", "average_precision", "average_precisions",
    "precision_recall_curve", "precision_recall_iou", "RANGE_BANDS", "range_band_masks",
    "in_effective_region", "restrict_to_region", "range_band_subsets", "effective_region_subset",
    "evaluate_ap", "evaluate_pr", "threshold_key", "EFFECTIVE_MAX_RANGE", "EFFECTIVE_MAX_ABS_AZIMUTH",
]

# Range bands by box-centre range (metres), [lo, hi).
RANGE_BANDS: tuple[tuple[str, float, float], ...] = (
    ("0-10", 0.0, 10.0), ("10-20", 10.0, 20.0), ("20-30", 20.0, 30.0), ("30-40", 30.0, 40.0),
    (">40", 40.0, math.inf))
# The paper's effective region: within 30 m and within +-60 deg of boresight (its 30..150 deg).
EFFECTIVE_MAX_RANGE = 30.0
EFFECTIVE_MAX_ABS_AZIMUTH = math.radians(60.0)

FrameArrays = Sequence[npt.ArrayLike]
"""One box array per frame (module docstring): what `gts`, `preds` and `ignore` are."""
Subset = tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]
"""(gts, preds, ignore) of a region, one array per frame."""


# ----------------------------------------------------------------------------- inputs

def _preds(p: npt.ArrayLike | None, what: str = "predictions") -> np.ndarray:
    if p is None:
        return np.zeros((0, 6))
    arr = np.asarray(p, dtype=np.float64)
    if arr.size == 0 and arr.ndim <= 1:
        return np.zeros((0, 6))
    if arr.ndim != 2 or arr.shape[1] != 6:
        raise ValueError(f"{what} must have shape (M, 6) (cx, cy, length, width, yaw, score), got {arr.shape}")
    validate_boxes(arr[:, :5], what)
    if not np.isfinite(arr[:, 5]).all():
        raise ValueError(f"{what} contain non-finite scores")
    return arr


def _boxes(b: npt.ArrayLike | None, what: str) -> np.ndarray:
    return np.zeros((0, 5)) if b is None else validate_boxes(b, what)


def _check_threshold(t: float) -> float:
    t = float(t)
    if not 0.0 < t <= 1.0:
        raise ValueError(f"IoU threshold must be in (0, 1], got {t}")
    return t


def _frames(gts: FrameArrays, preds: FrameArrays, ignore: FrameArrays | None):
    if len(gts) != len(preds):
        raise ValueError(f"need one prediction array per frame: {len(gts)} truth frames, "
                         f"{len(preds)} prediction frames")
    if ignore is not None and len(ignore) != len(gts):
        raise ValueError(f"need one ignore array per frame: {len(gts)} truth frames, {len(ignore)} ignore frames")
    out = []
    for f in range(len(gts)):
        out.append((_boxes(gts[f], f"truth boxes of frame {f}"),
                    _preds(preds[f], f"predictions of frame {f}"),
                    _boxes(None if ignore is None else ignore[f], f"ignore boxes of frame {f}")))
    return out


# ----------------------------------------------------------------------------- matching

@dataclass
class FrameMatch:
    """Result of matching one frame; per-prediction arrays follow the input order.

    tp / fp: the prediction is a true / false positive; a prediction that is neither was
    ignored (`ignored`), i.e. it matched only an ignore box. matched_gt: index of its truth box
    (-1 if none). iou: IoU with that truth box (0 where not a TP). fn_mask: truth boxes left
    unmatched (misses).
    """

    tp: np.ndarray
    fp: np.ndarray
    matched_gt: np.ndarray
    iou: np.ndarray
    fn_mask: np.ndarray
    ignored: np.ndarray
    scores: np.ndarray


def _greedy(iou_pg: np.ndarray, ign_best: np.ndarray, scores: np.ndarray, thr: float) -> FrameMatch:
    m, n = iou_pg.shape
    order = np.argsort(-scores, kind="stable")
    unmatched = np.ones(n, dtype=bool)
    tp = np.zeros(m, dtype=bool)
    matched = np.full(m, -1, dtype=np.int64)
    miou = np.zeros(m)
    left = n
    for j in order:
        if left:
            row = np.where(unmatched, iou_pg[j], -1.0)
            g = int(np.argmax(row))
            if row[g] >= thr:
                tp[j], matched[j], miou[j] = True, g, row[g]
                unmatched[g] = False
                left -= 1
    ignored = ~tp & (ign_best >= thr)
    return FrameMatch(tp=tp, fp=~tp & ~ignored, matched_gt=matched, iou=miou,
                      fn_mask=unmatched, ignored=ignored, scores=scores.copy())


def _frame_ious(gt: np.ndarray, pred: np.ndarray, ign: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    iou_pg = rotated_iou(pred[:, :5], gt)
    ign_best = rotated_iou(pred[:, :5], ign).max(axis=1, initial=0.0) if len(ign) else np.zeros(len(pred))
    return iou_pg, ign_best


def match_frame(gt: npt.ArrayLike, pred: npt.ArrayLike, iou_threshold: float,
                ignore: npt.ArrayLike | None = None) -> FrameMatch:
    """Greedy matching of one frame's predictions to its truth boxes.

    Predictions go in descending score (ties: input order). Each takes the highest-IoU truth box
    not yet matched; it is a TP when that IoU >= iou_threshold (and the truth box is consumed).
    Otherwise, if its IoU with some ignore box is >= iou_threshold it is ignored (ignore boxes
    are never consumed: they may absorb several predictions); else it is an FP. Duplicates of
    an already matched truth box are therefore FPs.
    """
    thr = _check_threshold(iou_threshold)
    g = _boxes(gt, "truth boxes")
    p = _preds(pred)
    ig = _boxes(ignore, "ignore boxes")
    iou_pg, ign_best = _frame_ious(g, p, ig)
    return _greedy(iou_pg, ign_best, p[:, 5], thr)


def _match_all(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
               thresholds: Sequence[float]) -> dict[float, list[FrameMatch]]:
    """Match every frame at every threshold, computing each frame's IoUs once."""
    out: dict[float, list[FrameMatch]] = {t: [] for t in thresholds}
    for g, p, ig in frames:
        iou_pg, ign_best = _frame_ious(g, p, ig)
        for t in thresholds:
            out[t].append(_greedy(iou_pg, ign_best, p[:, 5], t))
    return out


# ----------------------------------------------------------------------------- AP

def _pr_points(matches: list[FrameMatch], n_gt: int):
    """Precision/recall after each distinct score (descending), ignored predictions dropped.

    Predictions with equal scores form one step, so AP does not depend on their arbitrary order.
    """
    scores = np.concatenate([m.scores[~m.ignored] for m in matches]) if matches else np.zeros(0)
    tp = np.concatenate([m.tp[~m.ignored] for m in matches]) if matches else np.zeros(0, bool)
    order = np.argsort(-scores, kind="stable")
    scores, tp = scores[order], tp[order]
    if len(scores) == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    ctp = np.cumsum(tp)
    cfp = np.cumsum(~tp)
    ends = np.r_[np.nonzero(scores[1:] != scores[:-1])[0], len(scores) - 1]
    ctp, cfp = ctp[ends], cfp[ends]
    precision = ctp / (ctp + cfp)
    recall = ctp / n_gt if n_gt else np.full(len(ctp), np.nan)
    return precision, recall, scores[ends]


def _ap(matches: list[FrameMatch]) -> float:
    n_gt = int(sum(len(m.fn_mask) for m in matches))
    if n_gt == 0:
        return math.nan
    precision, recall, _ = _pr_points(matches, n_gt)
    if len(precision) == 0:
        return 0.0
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    return float(np.sum(np.diff(np.r_[0.0, recall]) * envelope))


def average_precision(gts: FrameArrays, preds: FrameArrays, iou_threshold: float,
                      ignore: FrameArrays | None = None) -> float:
    """AP at one oriented-IoU threshold: area under the all-point interpolated PR envelope.

    Frames are matched with `match_frame`; then all non-ignored predictions of all frames are
    sorted by score (globally), precision and recall are taken after each distinct score
    (equal scores form one step), precision is replaced by its running maximum from the right
    (the monotone envelope, VOC2010+/COCO style without COCO's 101-point sampling), and AP is
    the sum of envelope precision times recall increment. Recall counts every truth box of
    every frame (ignore boxes are not truth).

    Edge cases: no truth box in any frame -> nan (AP is undefined; callers report it as
    missing, e.g. JSON null); truth but no predictions -> 0.0.
    """
    thr = _check_threshold(iou_threshold)
    return _ap(_match_all(_frames(gts, preds, ignore), [thr])[thr])


def average_precisions(gts: FrameArrays, preds: FrameArrays, iou_thresholds: Sequence[float] = (0.3, 0.5, 0.7),
                       ignore: FrameArrays | None = None) -> dict[float, float]:
    """`average_precision` at several thresholds, computing each frame's IoUs once."""
    thrs = [_check_threshold(t) for t in iou_thresholds]
    matches = _match_all(_frames(gts, preds, ignore), thrs)
    return {t: _ap(matches[t]) for t in thrs}


def precision_recall_curve(gts: FrameArrays, preds: FrameArrays, iou_threshold: float,
                           ignore: FrameArrays | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(precision, recall, scores) after each distinct score, descending; the points AP integrates."""
    thr = _check_threshold(iou_threshold)
    matches = _match_all(_frames(gts, preds, ignore), [thr])[thr]
    return _pr_points(matches, int(sum(len(m.fn_mask) for m in matches)))


def _pr_summary(matches: list[FrameMatch]) -> dict:
    tp = int(sum(int(m.tp.sum()) for m in matches))
    fp = int(sum(int(m.fp.sum()) for m in matches))
    fn = int(sum(int(m.fn_mask.sum()) for m in matches))
    ious = np.concatenate([m.iou[m.tp] for m in matches]) if matches else np.zeros(0)
    return {"precision": tp / (tp + fp) if tp + fp else math.nan,
            "recall": tp / (tp + fn) if tp + fn else math.nan,
            "mean_iou": float(ious.mean()) if len(ious) else math.nan,
            "tp": tp, "fp": fp, "fn": fn}


def _above(preds: FrameArrays, score_threshold: float | None):
    if score_threshold is None:
        return preds
    out = []
    for f, p in enumerate(preds):
        arr = _preds(p, f"predictions of frame {f}")
        out.append(arr[arr[:, 5] >= score_threshold])
    return out


def precision_recall_iou(gts: FrameArrays, preds: FrameArrays, iou_threshold: float, ignore: FrameArrays | None = None,
                         score_threshold: float | None = None) -> dict:
    """Precision, recall and mean IoU at one operating point: all given predictions (or those
    scoring >= score_threshold), matched as in `match_frame`.

    Returns dict(precision, recall, mean_iou, tp, fp, fn); ignored predictions count nowhere;
    mean_iou is over the TPs' IoUs. Undefined ratios are nan: precision with no counted
    prediction, recall with no truth box, mean_iou with no TP.
    """
    thr = _check_threshold(iou_threshold)
    matches = _match_all(_frames(gts, _above(preds, score_threshold), ignore), [thr])[thr]
    return _pr_summary(matches)


# ----------------------------------------------------------------------------- breakdowns

def range_band_masks(boxes: npt.ArrayLike) -> dict[str, np.ndarray]:
    """{band name: (N,) bool}: the band of each box's centre range, lo <= range < hi."""
    rng, _ = boxes_range_azimuth(boxes)
    return {name: (rng >= lo) & (rng < hi) for name, lo, hi in RANGE_BANDS}


def in_effective_region(boxes: npt.ArrayLike, max_range: float = EFFECTIVE_MAX_RANGE,
                        max_abs_azimuth: float = EFFECTIVE_MAX_ABS_AZIMUTH) -> np.ndarray:
    """(N,) bool: centre range <= max_range and |azimuth| <= max_abs_azimuth (paper's region)."""
    rng, az = boxes_range_azimuth(boxes)
    return (rng <= max_range) & (np.abs(az) <= max_abs_azimuth)


def restrict_to_region(gts: FrameArrays, preds: FrameArrays, ignore: FrameArrays | None,
                       select: Callable[[np.ndarray], np.ndarray]) -> Subset:
    """Frames restricted to a region given by `select(boxes) -> (N,) bool` on box centres.

    Truth: the truth boxes inside. Predictions: those whose centre is inside. Ignore: the
    frame's ignore boxes plus its truth boxes outside the region, so a prediction inside that
    matches a truth box outside counts neither way. (A truth box inside matched only by a
    prediction centred outside is a miss of the region.) Returns (gts, preds, ignore) lists.
    """
    out_g, out_p, out_i = [], [], []
    for g, p, ig in _frames(gts, preds, ignore):
        gm = np.asarray(select(g), dtype=bool) if len(g) else np.zeros(0, bool)
        pm = np.asarray(select(p[:, :5]), dtype=bool) if len(p) else np.zeros(0, bool)
        out_g.append(g[gm])
        out_p.append(p[pm])
        out_i.append(np.concatenate([ig, g[~gm]], axis=0))
    return out_g, out_p, out_i


def range_band_subsets(gts: FrameArrays, preds: FrameArrays, ignore: FrameArrays | None = None) -> dict[str, Subset]:
    """{band name: (gts, preds, ignore)} by `restrict_to_region` for every RANGE_BANDS entry."""
    out = {}
    for name, lo, hi in RANGE_BANDS:
        def sel(b: np.ndarray, lo: float = lo, hi: float = hi):
            r, _ = boxes_range_azimuth(b)
            return (r >= lo) & (r < hi)
        out[name] = restrict_to_region(gts, preds, ignore, sel)
    return out


def effective_region_subset(gts: FrameArrays, preds: FrameArrays, ignore: FrameArrays | None = None,
                            max_range: float = EFFECTIVE_MAX_RANGE,
                            max_abs_azimuth: float = EFFECTIVE_MAX_ABS_AZIMUTH) -> Subset:
    """(gts, preds, ignore) restricted to the paper's effective region by `restrict_to_region`."""
    return restrict_to_region(gts, preds, ignore,
                              lambda b: in_effective_region(b, max_range, max_abs_azimuth))


def threshold_key(t: float) -> str:
    """JSON key of an IoU threshold: 0.3 -> "0.3"."""
    return f"{float(t):g}"


def evaluate_ap(gts: FrameArrays, preds: FrameArrays, iou_thresholds: Sequence[float] = (0.3, 0.5, 0.7),
                ignore: FrameArrays | None = None) -> dict:
    """{"ap": {"0.3": ..}, "per_range": {band: {..}}, "effective_region": {..}}; nan = no truth.

    Per-scene breakdowns are the caller's: pass the frames of one scene type.
    """
    def ap(g: FrameArrays, p: FrameArrays, i: FrameArrays | None):
        return {threshold_key(t): v for t, v in average_precisions(g, p, iou_thresholds, i).items()}
    return {"ap": ap(gts, preds, ignore),
            "per_range": {k: ap(*v) for k, v in range_band_subsets(gts, preds, ignore).items()},
            "effective_region": ap(*effective_region_subset(gts, preds, ignore))}


def evaluate_pr(gts: FrameArrays, preds: FrameArrays, iou_thresholds: Sequence[float] = (0.3, 0.5, 0.7),
                ignore: FrameArrays | None = None, score_threshold: float | None = None) -> dict:
    """{"overall": {"0.3": precision_recall_iou dict, ..}, "per_range": {band: {..}},
    "effective_region": {..}} for the auto-label quality report."""
    thrs = [_check_threshold(t) for t in iou_thresholds]
    preds = _above(preds, score_threshold)

    def pr(g: FrameArrays, p: FrameArrays, i: FrameArrays | None):
        matches = _match_all(_frames(g, p, i), thrs)
        return {threshold_key(t): _pr_summary(matches[t]) for t in thrs}
    return {"overall": pr(gts, preds, ignore),
            "per_range": {k: pr(*v) for k, v in range_band_subsets(gts, preds, ignore).items()},
            "effective_region": pr(*effective_region_subset(gts, preds, ignore))}
