"""Rotated IoU and soft-NMS speed (geometry.boxes) against shapely baselines in the same run."""
from __future__ import annotations

import json
import math

import numpy as np
import shapely

from benchmarks.common import median_time, row
from geometry.boxes import box_polygons, nms_rotated, rotated_iou, soft_nms_rotated


def _scene_boxes(rng, n, spread_x=(0.0, 40.0), spread_y=(-40.0, 40.0)):
    return np.c_[rng.uniform(*spread_x, n), rng.uniform(*spread_y, n), rng.uniform(3.8, 5.2, n),
                 rng.uniform(1.6, 2.1, n), rng.uniform(-math.pi, math.pi, n)]


def _shapely_iou_loop(pa, pb) -> np.ndarray:
    out = np.zeros((len(pa), len(pb)))
    for i, p in enumerate(pa):
        for j, q in enumerate(pb):
            inter = p.intersection(q).area
            out[i, j] = inter / (p.area + q.area - inter)
    return out


def _shapely_iou_vectorised(pa, pb) -> np.ndarray:
    A, B = np.asarray(pa)[:, None], np.asarray(pb)[None, :]
    inter = shapely.area(shapely.intersection(A, B))
    return inter / (shapely.area(A) + shapely.area(B) - inter)


def _soft_nms_shapely(polys, scores, thr=0.9, sigma=0.5, min_score=1e-3):
    """The same Gaussian soft-NMS with IoUs from shapely, computed as needed (baseline)."""
    s = np.array(scores, dtype=float)
    remaining = list(np.nonzero(s >= min_score)[0])
    kept = []
    while remaining:
        i = max(remaining, key=lambda k: s[k])
        remaining.remove(i)
        kept.append(i)
        for k in list(remaining):
            inter = polys[i].intersection(polys[k]).area
            ov = inter / (polys[i].area + polys[k].area - inter)
            if ov > thr:
                s[k] *= math.exp(-ov * ov / sigma)
                if s[k] < min_score:
                    remaining.remove(k)
    return kept


def run(quick: bool = False) -> dict:
    rng = np.random.default_rng(0)
    reps = 3 if quick else 7
    rows = []

    # Dense: 200 x 200 boxes within 6 x 6 m: nearly every pair passes the prefilter and is clipped.
    a = _scene_boxes(rng, 200, (0.0, 6.0), (-3.0, 3.0))
    b = _scene_boxes(rng, 200, (0.0, 6.0), (-3.0, 3.0))
    pa, pb = box_polygons(a), box_polygons(b)
    ours = median_time(lambda: rotated_iou(a, b), repeats=reps)
    loop = median_time(lambda: _shapely_iou_loop(pa, pb), repeats=1 if quick else 3, warmup=0)
    vec = median_time(lambda: _shapely_iou_vectorised(pa, pb), repeats=reps)
    err = float(np.abs(rotated_iou(a, b) - _shapely_iou_vectorised(pa, pb)).max())
    overl = float((rotated_iou(a, b) > 0).mean())
    rows.append(row("rotated_iou 200x200, dense (boxes within 6 x 6 m)", ours * 1e3, "ms",
                    loop * 1e3, "shapely pairwise loop"))
    rows.append(row("rotated_iou 200x200, dense", ours * 1e3, "ms", vec * 1e3,
                    "shapely 2 vectorised intersection"))

    # Sparse: a street scene, boxes spread over the 40 x 80 m BEV grid (prefilter skips most pairs).
    a = _scene_boxes(rng, 200)
    b = _scene_boxes(rng, 200)
    pa, pb = box_polygons(a), box_polygons(b)
    ours_s = median_time(lambda: rotated_iou(a, b), repeats=reps)
    loop_s = median_time(lambda: _shapely_iou_loop(pa, pb), repeats=1 if quick else 3, warmup=0)
    rows.append(row("rotated_iou 200x200, spread over the BEV grid", ours_s * 1e3, "ms",
                    loop_s * 1e3, "shapely pairwise loop"))

    # Soft-NMS fusion as in auto-labelling: 16 detection sets x 20 objects.
    objs = _scene_boxes(rng, 20)
    sets = np.repeat(objs, 16, axis=0) + rng.normal(0, 1, (320, 5)) * [0.15, 0.15, 0.1, 0.05, 0.03]
    scores = rng.uniform(0.3, 1.0, 320)
    polys = box_polygons(sets)
    sn = median_time(lambda: soft_nms_rotated(sets, scores, iou_threshold=0.9), repeats=reps)
    sn_base = median_time(lambda: _soft_nms_shapely(polys, scores), repeats=1 if quick else 3)
    rows.append(row("soft_nms_rotated, 16 sets x 20 boxes (Gaussian, thr 0.9)", sn * 1e3, "ms",
                    sn_base * 1e3, "same soft-NMS on shapely IoUs"))
    nm = median_time(lambda: nms_rotated(sets, scores, 0.0001), repeats=reps)
    rows.append(row("nms_rotated, 320 boxes (thr 0.0001)", nm * 1e3, "ms"))

    notes = (f"Dense case: {overl:.0%} of pairs overlap; max |IoU - shapely| = {err:.1e}. "
             "Baselines use the same boxes as shapely polygons built once outside the timing. "
             "One thread (OMP_NUM_THREADS=1 recommended).")
    return {"title": "Oriented-box geometry (geometry.boxes)",
            "command": ".venv/bin/python -m benchmarks.run --only bench_geometry", "rows": rows,
            "notes": notes}


if __name__ == "__main__":
    print(json.dumps(run(quick=True), indent=1))
