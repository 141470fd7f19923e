"""Detection metrics: matching, AP on derivable cases and against a brute-force reference, breakdowns."""
from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely import affinity

from detector.metrics import (
    RANGE_BANDS,
    average_precision,
    average_precisions,
    effective_region_subset,
    evaluate_ap,
    evaluate_pr,
    in_effective_region,
    match_frame,
    precision_recall_curve,
    precision_recall_iou,
    range_band_masks,
    range_band_subsets,
    threshold_key,
)


def box(cx, cy, length=4.0, w=2.0, yaw=0.0):
    return [cx, cy, length, w, yaw]


def pred(cx, cy, score, length=4.0, w=2.0, yaw=0.0):
    return [cx, cy, length, w, yaw, score]


# ----------------------------------------------------------------------------- brute-force reference

def _poly(b):
    cx, cy, length, w, yaw = map(float, b[:5])
    r = affinity.rotate(shapely.box(-length / 2, -w / 2, length / 2, w / 2), yaw, origin=(0, 0), use_radians=True)
    return affinity.translate(r, cx, cy)


def _iou(a, b):
    pa, pb = _poly(a), _poly(b)
    i = pa.intersection(pb).area
    return i / (pa.area + pb.area - i)


def brute_ap(gts, preds, thr, ignore=None):
    """Independent reference: shapely IoU, plain loops, VOC2010-style envelope integration."""
    records = []   # (score, is_tp) for non-ignored predictions
    n_gt = sum(len(g) for g in gts)
    for f, (g, p) in enumerate(zip(gts, preds, strict=True)):
        ig = [] if ignore is None else ignore[f]
        used = [False] * len(g)
        for j in sorted(range(len(p)), key=lambda j: -p[j][5]):
            best, best_k = -1.0, -1
            for k in range(len(g)):
                if not used[k]:
                    o = _iou(p[j], g[k])
                    if o > best:
                        best, best_k = o, k
            if best_k >= 0 and best >= thr:
                used[best_k] = True
                records.append((p[j][5], True))
            elif any(_iou(p[j], q) >= thr for q in ig):
                continue
            else:
                records.append((p[j][5], False))
    if n_gt == 0:
        return math.nan
    records.sort(key=lambda r: -r[0])
    tp = fp = 0
    rec, prec = [0.0], [0.0]
    for _, t in records:
        tp += t
        fp += not t
        rec.append(tp / n_gt)
        prec.append(tp / (tp + fp))
    rec.append(1.0)
    prec.append(0.0)
    for i in range(len(prec) - 2, -1, -1):
        prec[i] = max(prec[i], prec[i + 1])
    return sum((rec[i] - rec[i - 1]) * prec[i] for i in range(1, len(rec)) if rec[i] != rec[i - 1])


def random_dataset(rng, n_frames=25, with_ignore=True):
    gts, preds, ign = [], [], []
    for _ in range(n_frames):
        n = rng.integers(0, 6)
        g = np.c_[rng.uniform(0, 45, n), rng.uniform(-30, 30, n), rng.uniform(3.5, 5.5, n),
                  rng.uniform(1.6, 2.2, n), rng.uniform(-4, 4, n)]
        # Noisy detections of some truth boxes, duplicates, and clutter.
        det = g[rng.random(n) < 0.8]
        det = det + rng.normal(0, 1, det.shape) * [0.5, 0.5, 0.4, 0.2, 0.15]
        dup = g[rng.random(n) < 0.3]
        dup = dup + rng.normal(0, 1, dup.shape) * [0.3, 0.3, 0.2, 0.1, 0.1]
        k = rng.integers(0, 3)
        clutter = np.c_[rng.uniform(0, 45, k), rng.uniform(-30, 30, k), rng.uniform(3, 5, k),
                        rng.uniform(1.5, 2.2, k), rng.uniform(-2, 2, k)]
        p = np.concatenate([det, dup, clutter])
        p[:, 2:4] = np.abs(p[:, 2:4]) + 0.1
        preds.append(np.c_[p, rng.uniform(0, 1, len(p))])
        gts.append(g)
        m = rng.integers(0, 2) if with_ignore else 0
        ign.append(np.c_[rng.uniform(0, 45, m), rng.uniform(-30, 30, m), np.full(m, 4.5),
                         np.full(m, 1.9), rng.uniform(-2, 2, m)])
        if with_ignore and m and len(clutter):   # make some clutter sit on an ignore box
            ign[-1][0, :2] = clutter[0, :2] + rng.normal(0, 0.2, 2)
    return gts, preds, ign


# ----------------------------------------------------------------------------- AP on derivable cases

def test_perfect_predictions_give_one():
    rng = np.random.default_rng(0)
    gts, _, _ = random_dataset(rng)
    preds = [np.c_[g, rng.uniform(0.5, 1, len(g))] for g in gts]
    for t in (0.3, 0.5, 0.7, 1.0 - 1e-9):
        assert average_precision(gts, preds, t) == pytest.approx(1.0)


def test_fp_ranked_first_and_last():
    gts = [np.array([box(0, 0), box(10, 0)])]
    fp_first = [np.array([pred(30, 0, 0.9), pred(0, 0, 0.8), pred(10, 0, 0.7)])]
    # PR points (p, r): (0, 0), (1/2, 1/2), (2/3, 1); envelope 2/3 everywhere.
    assert average_precision(gts, fp_first, 0.5) == pytest.approx(2.0 / 3.0)
    fp_last = [np.array([pred(30, 0, 0.1), pred(0, 0, 0.8), pred(10, 0, 0.7)])]
    assert average_precision(gts, fp_last, 0.5) == pytest.approx(1.0)
    fp_middle = [np.array([pred(0, 0, 0.9), pred(30, 0, 0.8), pred(10, 0, 0.7)])]
    # (1, 1/2), (1/2, 1/2), (2/3, 1): 0.5 * 1 + 0.5 * 2/3.
    assert average_precision(gts, fp_middle, 0.5) == pytest.approx(0.5 + 1.0 / 3.0)
    half = [np.array([pred(0, 0, 0.9)])]
    assert average_precision(gts, half, 0.5) == pytest.approx(0.5)


def test_iou_threshold_decides_tp():
    gts = [np.array([box(0, 0)])]
    shifted = [np.array([pred(1.0, 0, 0.9)])]          # IoU = 3 / 5 = 0.6
    assert average_precision(gts, shifted, 0.5) == pytest.approx(1.0)
    assert average_precision(gts, shifted, 0.7) == 0.0
    aps = average_precisions(gts, shifted, (0.3, 0.5, 0.7))
    assert aps == {0.3: pytest.approx(1.0), 0.5: pytest.approx(1.0), 0.7: 0.0}


def test_edge_cases_no_truth_no_predictions():
    assert math.isnan(average_precision([np.zeros((0, 5))], [np.array([pred(0, 0, 0.5)])], 0.5))
    assert math.isnan(average_precision([], [], 0.5))
    assert average_precision([np.array([box(0, 0)])], [np.zeros((0, 6))], 0.5) == 0.0
    assert average_precision([np.array([box(0, 0)])], [None], 0.5) == 0.0


def test_duplicates_are_false_positives_and_ignore_handling():
    gts = [np.array([box(0, 0)])]
    dup = [np.array([pred(0, 0, 0.9), pred(0.1, 0, 0.95)])]
    m = match_frame(gts[0], dup[0], 0.5)
    # Higher score (index 1) takes the truth box, the exact copy becomes the duplicate FP.
    assert m.tp.tolist() == [False, True] and m.fp.tolist() == [True, False]
    assert m.matched_gt.tolist() == [-1, 0]
    assert m.iou[1] == pytest.approx(3.9 / 4.1) and m.iou[0] == 0.0
    assert average_precision(gts, dup, 0.5) == pytest.approx(1.0)   # FP after full recall
    # A prediction that matches only an ignore box counts neither way ...
    ign = [np.array([box(20, 0)])]
    preds = [np.array([pred(20, 0, 0.99), pred(0, 0, 0.5)])]
    m = match_frame(gts[0], preds[0], 0.5, ign[0])
    assert m.ignored.tolist() == [True, False] and not m.fp.any() and m.tp.tolist() == [False, True]
    assert average_precision(gts, preds, 0.5, ign) == pytest.approx(1.0)
    assert average_precision(gts, preds, 0.5) == pytest.approx(0.5)    # without ignore: an FP first
    # ... but not when its IoU with the ignore box is under the threshold, and ignore boxes are
    # not consumed: two predictions on one ignore box are both ignored.
    weak = [np.array([pred(22.5, 0, 0.99), pred(0, 0, 0.5)])]
    assert match_frame(gts[0], weak[0], 0.5, ign[0]).fp.tolist() == [True, False]
    two = np.array([pred(20, 0, 0.99), pred(20.1, 0, 0.98), pred(0, 0, 0.5)])
    assert match_frame(gts[0], two, 0.5, ign[0]).ignored.tolist() == [True, True, False]
    # A prediction matching a truth box is a TP even when it also overlaps an ignore box.
    both = match_frame(gts[0], np.array([pred(0, 0, 0.9)]), 0.5, np.array([box(0, 0.2)]))
    assert both.tp.tolist() == [True] and not both.ignored.any()


def test_greedy_takes_highest_iou_unmatched_truth():
    gts = np.array([box(0, 0), box(3.0, 0)])             # overlapping truth boxes
    preds = np.array([pred(2.5, 0, 0.9), pred(0.6, 0, 0.8)])
    m = match_frame(gts, preds, 0.3)
    assert m.matched_gt.tolist() == [1, 0] and m.tp.all() and not m.fn_mask.any()
    m = match_frame(gts, preds[:1], 0.3)
    assert m.fn_mask.tolist() == [True, False]
    # Lower-scored prediction cannot steal the truth box of the higher-scored one.
    preds2 = np.array([pred(0.8, 0, 0.9), pred(0.0, 0, 0.8)])
    m = match_frame(np.array([box(0, 0)]), preds2, 0.5)
    assert m.tp.tolist() == [True, False]


def test_ties_do_not_depend_on_order():
    gts = [np.array([box(0, 0), box(10, 0)])]
    a = [np.array([pred(0, 0, 0.5), pred(30, 0, 0.5), pred(10, 0, 0.4)])]
    b = [np.array([pred(30, 0, 0.5), pred(0, 0, 0.5), pred(10, 0, 0.4)])]
    assert average_precision(gts, a, 0.5) == average_precision(gts, b, 0.5)
    # One step at score 0.5: (p, r) = (1/2, 1/2), then (2/3, 1) -> envelope 2/3 everywhere.
    assert average_precision(gts, a, 0.5) == pytest.approx(2.0 / 3.0)
    p, r, s = precision_recall_curve(gts, a, 0.5)
    np.testing.assert_allclose(p, [0.5, 2 / 3])
    np.testing.assert_allclose(r, [0.5, 1.0])
    np.testing.assert_allclose(s, [0.5, 0.4])


def test_any_yaw_and_width_greater_than_length():
    gts = [np.array([box(5, 5, 4.0, 2.0, 0.3)])]
    same = [np.array([pred(5, 5, 0.9, 2.0, 4.0, 0.3 + math.pi / 2 + 2 * math.pi)])]
    assert average_precision(gts, same, 0.99) == pytest.approx(1.0)


def test_ap_matches_brute_force_on_random_data():
    rng = np.random.default_rng(11)
    for _trial in range(3):
        gts, preds, ign = random_dataset(rng, n_frames=20)
        for t in (0.3, 0.5, 0.7):
            ref = brute_ap(gts, [p.tolist() for p in preds], t, ign)
            assert average_precision(gts, preds, t, ign) == pytest.approx(ref, abs=1e-12)
            assert average_precision(gts, preds, t) == pytest.approx(brute_ap(gts, preds, t), abs=1e-12)
        assert 0.0 < average_precision(gts, preds, 0.3, ign) < 1.0


def test_input_errors():
    g = [np.array([box(0, 0)])]
    with pytest.raises(ValueError, match="one prediction array per frame"):
        average_precision(g, [], 0.5)
    with pytest.raises(ValueError, match=r"\(M, 6\)"):
        average_precision(g, [np.array([box(0, 0)])], 0.5)
    with pytest.raises(ValueError, match="non-finite scores"):
        average_precision(g, [np.array([pred(0, 0, np.nan)])], 0.5)
    with pytest.raises(ValueError, match="threshold"):
        average_precision(g, [np.array([pred(0, 0, 0.5)])], 0.0)
    with pytest.raises(ValueError, match="positive"):
        average_precision([np.array([box(0, 0, -4.0)])], [None], 0.5)
    with pytest.raises(ValueError, match="one ignore array per frame"):
        average_precision(g, [None], 0.5, ignore=[])


# ----------------------------------------------------------------------------- operating point

def test_precision_recall_iou():
    gts = [np.array([box(0, 0), box(10, 0), box(20, 0)]), np.array([box(0, 5)])]
    preds = [np.array([pred(1.0, 0, 0.9), pred(10, 0, 0.8), pred(40, 0, 0.7)]),
             np.array([pred(0, 5, 0.2), pred(30, 30, 0.6)])]
    ign = [np.zeros((0, 5)), np.array([box(30, 30)])]
    r = precision_recall_iou(gts, preds, 0.5, ign)
    assert (r["tp"], r["fp"], r["fn"]) == (3, 1, 1)
    assert r["precision"] == pytest.approx(0.75) and r["recall"] == pytest.approx(0.75)
    assert r["mean_iou"] == pytest.approx((0.6 + 1.0 + 1.0) / 3)
    r = precision_recall_iou(gts, preds, 0.5, ign, score_threshold=0.5)
    assert (r["tp"], r["fp"], r["fn"]) == (2, 1, 2)
    r = precision_recall_iou(gts, preds, 0.7, ign)
    assert (r["tp"], r["fp"], r["fn"]) == (2, 2, 2)
    empty = precision_recall_iou([np.zeros((0, 5))], [None], 0.5)
    assert math.isnan(empty["precision"]) and math.isnan(empty["recall"]) and math.isnan(empty["mean_iou"])


# ----------------------------------------------------------------------------- breakdowns

def test_range_bands_and_effective_region():
    assert [b[0] for b in RANGE_BANDS] == ["0-10", "10-20", "20-30", "30-40", ">40"]
    boxes = np.array([box(5, 0), box(10, 0), box(0, 19.99), box(30, 0), box(40, 0.1), box(-3, -4)])
    m = range_band_masks(boxes)
    assert m["0-10"].tolist() == [True, False, False, False, False, True]
    assert m["10-20"].tolist() == [False, True, True, False, False, False]
    assert m["30-40"].tolist() == [False, False, False, True, False, False]
    assert m[">40"].tolist() == [False, False, False, False, True, False]
    assert np.sum([v for v in m.values()], axis=0).tolist() == [1] * 6   # each box in one band
    eff = in_effective_region(np.array([box(29, 0), box(31, 0), box(10, 10 * math.tan(math.radians(59))),
                                        box(10, 10 * math.tan(math.radians(61))), box(10, -10)]))
    assert eff.tolist() == [True, False, True, False, True]


def test_breakdown_rule_truth_outside_band_is_ignored():
    # Truth just inside 0-10 m, prediction centred just beyond 10 m: in band 10-20 the
    # prediction matches a truth box outside the band, so it counts neither way.
    gts = [np.array([box(9.9, 0), box(15, 0)])]
    preds = [np.array([pred(10.1, 0, 0.9), pred(15, 0, 0.8)])]
    bands = range_band_subsets(gts, preds)
    g, p, i = bands["10-20"]
    assert len(g[0]) == 1 and len(p[0]) == 2 and len(i[0]) == 1
    assert average_precision(g, p, 0.5, i) == pytest.approx(1.0)
    # In band 0-10 the truth box at 9.9 m has no prediction centred in the band: a miss.
    assert average_precision(*bands["0-10"][:2], 0.5, bands["0-10"][2]) == 0.0
    assert math.isnan(average_precision(*bands["20-30"][:2], 0.5, bands["20-30"][2]))
    # Overall both are TPs.
    assert average_precision(gts, preds, 0.5) == pytest.approx(1.0)
    # Effective region: the truth at 40 m is outside; a prediction on it would be ignored there.
    g2 = [np.array([box(10, 0), box(40, 0)])]
    p2 = [np.array([pred(40, 0, 0.95), pred(10, 0, 0.5)])]
    eg, ep, ei = effective_region_subset(g2, p2)
    assert len(eg[0]) == 1 and len(ep[0]) == 1
    assert average_precision(eg, ep, 0.5, ei) == pytest.approx(1.0)


def test_evaluate_ap_and_pr_shapes():
    rng = np.random.default_rng(12)
    gts, preds, ign = random_dataset(rng, n_frames=15)
    out = evaluate_ap(gts, preds, (0.3, 0.5, 0.7), ign)
    assert set(out) == {"ap", "per_range", "effective_region"}
    assert set(out["ap"]) == {"0.3", "0.5", "0.7"} and set(out["per_range"]) == {b[0] for b in RANGE_BANDS}
    assert out["ap"]["0.5"] == pytest.approx(average_precision(gts, preds, 0.5, ign))
    assert out["ap"]["0.3"] >= out["ap"]["0.5"] >= out["ap"]["0.7"]
    g, p, i = range_band_subsets(gts, preds, ign)["10-20"]
    assert out["per_range"]["10-20"]["0.5"] == pytest.approx(average_precision(g, p, 0.5, i), nan_ok=True)
    pr = evaluate_pr(gts, preds, (0.5,), ign)
    assert pr["overall"]["0.5"] == precision_recall_iou(gts, preds, 0.5, ign)
    assert threshold_key(0.3) == "0.3" and threshold_key(0.70) == "0.7"
