"""Fusion of the LiDAR detection sets (2 detectors x 8 TTA variants) into one box per object.

Method (docs/autolabel.md):
1. All sets are pooled. Soft-NMS on rotated IoU with the paper's threshold 0.9
   (geometry.boxes.soft_nms_rotated, Gaussian decay exp(-IoU^2 / sigma), sigma 0.5) orders the
   pool: a box whose IoU with an already picked box exceeds 0.9 has its score decayed, so
   near-identical copies (TTA variants that agree) stop outranking distinct boxes. Identical
   rows (the 8 copies of an invariant detector's set) enter soft-NMS once: a copy would only
   be picked again at a decayed score and merged into its original; each copy still counts
   as a member and its set as support. We use the Gaussian variant: above 0.9 the linear
   one, 1 - IoU <= 0.1, would all but delete the copies, which is hard NMS by another name.
2. At 0.9 soft-NMS keeps moderately different copies of one object (IoU 0.5-0.9) at full score,
   so a merge step follows: in soft-NMS pick order, a kept box becomes a fused object's seed
   unless its IoU with an earlier seed exceeds `merge_iou`. Every pooled box (kept or not) with
   IoU > `merge_iou` with a seed joins the seed it overlaps most; the fused box is the
   score-weighted mean of its members: centre, length and width arithmetically, yaw on the
   pi-periodic circle (mean of 2*yaw as a unit vector), after each member is expressed with
   its length axis nearest the seed's (a near-square box may come back with length and width
   swapped).
3. Provenance: the sets that support an object (at least one member), per detector the number
   of its variants, and the fused score

       fused_score = mean over supporting sets of (best member score in that set)
                     * (supporting sets / all sets)

   in [0, 1]: a box all 16 sets agree on with score 1 scores 1; one found by a single
   variant of one detector scores at most 1/16.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from geometry.boxes import normalize_boxes, rotated_iou, soft_nms_rotated, validate_boxes

__all__ = ["FusionConfig", "FusedDetections", "fuse_detections"]


@dataclass(frozen=True)
class FusionConfig:
    soft_nms_iou: float = 0.9          # the paper's threshold
    soft_nms_sigma: float = 0.5        # Gaussian decay width (Bodla et al.'s default)
    soft_nms_method: str = "gaussian"  # or "linear"
    soft_nms_score_threshold: float = 1e-3
    merge_iou: float = 0.3             # IoU above which boxes are copies of one object
    min_fused_score: float = 0.0       # fused objects scoring lower are dropped

    def __post_init__(self) -> None:
        if self.soft_nms_method not in ("gaussian", "linear"):
            raise ValueError(f"soft_nms_method must be 'gaussian' or 'linear', got {self.soft_nms_method!r}")
        for name in ("soft_nms_iou", "merge_iou"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {v!r}")
        if not self.soft_nms_sigma > 0:
            raise ValueError(f"soft_nms_sigma must be positive, got {self.soft_nms_sigma!r}")
        if not 0.0 <= self.min_fused_score <= 1.0:
            raise ValueError(f"min_fused_score must be in [0, 1], got {self.min_fused_score!r}")


@dataclass
class FusedDetections:
    """K fused objects, row-aligned arrays.

    boxes (K, 5) normalised; score (K,) fused score; soft_nms_score (K,) the seed's decayed
    soft-NMS score; n_sets (K,) supporting sets; n_members (K,) pooled boxes merged;
    support (K, D) int, per detector the number of its variants that found the object;
    members: per object the indices of its boxes in the pooled input (set order, then row).
    `detectors` names the columns of `support`; `sets_per_detector` how many sets each gave.
    detector_score (K, D): per detector, the fused score its own sets alone would give, i.e.
    the mean over its supporting sets of their best member score x (supporting sets / its sets);
    0 where it did not find the object.
    """

    boxes: np.ndarray
    score: np.ndarray
    soft_nms_score: np.ndarray
    n_sets: np.ndarray
    n_members: np.ndarray
    support: np.ndarray
    detectors: tuple[str, ...]
    sets_per_detector: tuple[int, ...]
    members: list[np.ndarray] = field(default_factory=list)
    detector_score: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.detector_score is None:
            self.detector_score = np.zeros((len(self.boxes), len(self.detectors)))

    @property
    def _detector_score(self) -> np.ndarray:
        assert self.detector_score is not None   # filled by __post_init__
        return self.detector_score

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def n_total_sets(self) -> int:
        return int(sum(self.sets_per_detector))

    def as_array(self) -> np.ndarray:
        """(K, 6) boxes with the fused score: the shape detector.metrics takes."""
        return np.c_[self.boxes, self.score].reshape(-1, 6)

    def provenance(self, i: int) -> dict:
        """Object i's provenance as plain JSON-able values (for the DB)."""
        return {"detectors": [d for d, c in zip(self.detectors, self.support[i], strict=True) if c > 0],
                "variants": {d: int(c) for d, c in zip(self.detectors, self.support[i], strict=True)},
                "n_sets": int(self.n_sets[i]), "n_total_sets": self.n_total_sets,
                "n_members": int(self.n_members[i]), "fused_score": float(self.score[i]),
                "soft_nms_score": float(self.soft_nms_score[i]),
                "detector_scores": {d: float(v) for d, v in zip(self.detectors, self._detector_score[i], strict=True)}}

    def select(self, mask: np.ndarray) -> FusedDetections:
        m = np.asarray(mask, dtype=bool)
        return FusedDetections(self.boxes[m], self.score[m], self.soft_nms_score[m], self.n_sets[m],
                               self.n_members[m], self.support[m], self.detectors,
                               self.sets_per_detector, [x for x, k in zip(self.members, m, strict=True) if k],
                               self._detector_score[m])


def _empty(detectors: tuple[str, ...], per: tuple[int, ...]) -> FusedDetections:
    return FusedDetections(np.zeros((0, 5)), np.zeros(0), np.zeros(0), np.zeros(0, np.int64),
                           np.zeros(0, np.int64), np.zeros((0, len(detectors)), np.int64),
                           detectors, per, [])


def _as_set(arr: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(arr, dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, 6))
    if a.ndim != 2 or a.shape[1] < 6:
        raise ValueError(f"{what} must have shape (M, >=6) (cx, cy, length, width, yaw, score), got {a.shape}")
    validate_boxes(a[:, :5], what)
    s = a[:, 5]
    if not (np.isfinite(s).all() and (s >= 0).all() and (s <= 1).all()):
        raise ValueError(f"{what} need scores in [0, 1]")
    return a[:, :6]


def _weighted_mean_box(members: np.ndarray, weights: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Score-weighted mean of boxes (n, 5) aligned to `seed`'s length axis (pi-periodic yaw)."""
    b = members.copy()
    # Express each member with the axis nearest the seed's length axis as its "length".
    d = np.mod(b[:, 4] - seed[4] + 0.5 * math.pi, math.pi) - 0.5 * math.pi
    swap = np.abs(d) > 0.25 * math.pi
    b[swap, 2], b[swap, 3] = members[swap, 3], members[swap, 2]
    b[swap, 4] += 0.5 * math.pi
    w = weights / weights.sum() if weights.sum() > 0 else np.full(len(b), 1.0 / len(b))
    out = (b[:, :4] * w[:, None]).sum(axis=0)
    c, s = (w * np.cos(2 * b[:, 4])).sum(), (w * np.sin(2 * b[:, 4])).sum()
    yaw = 0.5 * math.atan2(s, c) if math.hypot(c, s) > 1e-12 else seed[4]
    return np.array([*out, yaw])


def fuse_detections(sets: Mapping[str, Sequence[np.ndarray]], config: FusionConfig | None = None
                    ) -> FusedDetections:
    """Fuse per-detector lists of detection sets, e.g. {"geometric": 8 sets, "bev": 8 sets}.

    Each set is an (M, >=6) array cx, cy, length, width, yaw, score (score in [0, 1]), in one
    common frame; columns after the sixth are ignored. See the module docstring for the method.
    """
    cfg = config or FusionConfig()
    detectors = tuple(sets.keys())
    per = tuple(len(sets[d]) for d in detectors)
    n_sets_total = sum(per)
    if n_sets_total == 0:
        return _empty(detectors, per)
    rows, set_of = [], []
    set_detector = np.repeat(np.arange(len(detectors)), per)    # detector of each set
    for s_idx, (d, vi) in enumerate((det, vi) for det in detectors for vi in range(len(sets[det]))):
        a = _as_set(sets[d][vi], f"detection set {vi} of {d}")
        rows.append(a)
        set_of.append(np.full(len(a), s_idx))
    pool = np.concatenate(rows)
    if len(pool) == 0:
        return _empty(detectors, per)
    set_idx = np.concatenate(set_of)
    boxes, scores = pool[:, :5], pool[:, 5]
    # Identical rows are one box for soft-NMS and the seeds (module docstring, step 1).
    _, first, inv = np.unique(pool, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)                               # unique rows in input order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    inv = rank[inv.reshape(-1)]
    ub, us = boxes[first[order]], scores[first[order]]
    iou = rotated_iou(ub, ub)
    kept, decayed = soft_nms_rotated(ub, us, iou_threshold=cfg.soft_nms_iou,
                                     sigma=cfg.soft_nms_sigma, method=cfg.soft_nms_method,
                                     score_threshold=cfg.soft_nms_score_threshold, iou=iou)
    seeds: list[int] = []
    seed_scores: list[float] = []
    for i, sc in zip(kept, decayed, strict=True):
        if seeds and (iou[i, seeds] > cfg.merge_iou).any():
            continue
        seeds.append(int(i))
        seed_scores.append(float(sc))
    if not seeds:
        return _empty(detectors, per)
    seeds_arr = np.array(seeds)
    ov = iou[:, seeds_arr]                                  # (U, K)
    ov[seeds_arr, np.arange(len(seeds))] = 2.0               # a seed belongs to itself
    owner = np.where(ov.max(axis=1) > cfg.merge_iou, ov.argmax(axis=1), -1)[inv]   # per pooled box
    K, D = len(seeds), len(detectors)
    fused = np.zeros((K, 5))
    fscore = np.zeros(K)
    n_sets = np.zeros(K, np.int64)
    n_mem = np.zeros(K, np.int64)
    support = np.zeros((K, D), np.int64)
    det_score = np.zeros((K, D))
    members = []
    for k in range(K):
        idx = np.flatnonzero(owner == k)
        members.append(idx)
        fused[k] = _weighted_mean_box(boxes[idx], scores[idx], ub[seeds[k]])
        best: dict[int, float] = {}
        for j in idx:
            best[int(set_idx[j])] = max(best.get(int(set_idx[j]), 0.0), scores[j])
        n_sets[k] = len(best)
        n_mem[k] = len(idx)
        fscore[k] = float(np.mean(list(best.values()))) * len(best) / n_sets_total
        np.add.at(support[k], set_detector[list(best)], 1)
        for s_idx, v in best.items():
            det_score[k, set_detector[s_idx]] += v / per[set_detector[s_idx]]
    by_score = np.argsort(-fscore, kind="stable")            # highest fused score first
    out = FusedDetections(normalize_boxes(fused)[by_score], fscore[by_score], np.array(seed_scores)[by_score],
                          n_sets[by_score], n_mem[by_score], support[by_score], detectors, per,
                          [members[i] for i in by_score], det_score[by_score])
    if cfg.min_fused_score > 0:
        out = out.select(out.score >= cfg.min_fused_score)
    return out
