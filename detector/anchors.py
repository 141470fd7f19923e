"""Oriented anchors, the box <-> offset encoding, and training targets (paper Sec. 4.1-4.2).

Anchors: every head cell carries the same few oriented anchors (three by default). Their size
is the mean ground-truth size (the sizes cluster at one peak) and their yaws are k-means centres
of the ground-truth yaws under the periodic distance d(a, b) = |wrap(a - b)| with period pi:
a BEV box has no front, so yaw and yaw + pi are the same box and +-pi/2 are neighbours.

Encoding (rotated R-CNN): offsets are taken in the anchor's own frame and normalised by its size,
    u, v  = R(-yaw_a) (x - x_a, y - y_a)          (along / across the anchor's length axis)
    x_o = u / l_a,  y_o = v / w_a,  w_o = log(l / l_a),  h_o = log(w / w_a),
    cos_o, sin_o = cos d, sin d   with d = wrap_pi(yaw - yaw_a) in [-pi/2, pi/2).
Decoding inverts this, with yaw = yaw_a + atan2(sin_o, cos_o). Offsets and targets are numpy
float64; the network's tensors are converted at the edges (build_targets returns torch tensors).

Assignment: each ground-truth box goes to exactly one anchor: in the head cell containing its
centre, the anchor that, placed at the box's centre, has the highest rotated IoU with it (i.e.
the best size-and-orientation match; ties go to the smaller periodic angle distance). If that
anchor is already taken by another box of the same frame, the next best of the cell is used;
boxes whose centre lies outside the grid are not assigned. All other anchors are negatives.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import numpy.typing as npt
import torch

from detector.config import (
    DEFAULT_ANCHOR_LENGTH,
    DEFAULT_ANCHOR_WIDTH,
    PAPER_ANCHOR_ANGLES_DEG,
    DetectorConfig,
    paper_angle_to_yaw,
)
from geometry.angles import wrap_half_pi
from geometry.boxes import normalize_boxes, rotated_iou, rotated_iou_pairs, validate_boxes
from radar.grid import BEVGrid

__all__ = ["AnchorSet", "default_anchors", "compute_anchors", "periodic_kmeans",
           "anchor_grid", "encode", "decode", "assign", "overlapping_anchors", "Targets", "build_targets"]



@dataclass(frozen=True)
class AnchorSet:
    """The anchors of every head cell: one size, several yaws (radians, in [-pi/2, pi/2))."""

    length: float
    width: float
    yaws: tuple[float, ...]

    def __post_init__(self) -> None:
        if not (self.length > 0 and self.width > 0 and math.isfinite(self.length) and math.isfinite(self.width)):
            raise ValueError(f"anchor size must be positive, got {self.length} x {self.width}")
        if len(self.yaws) < 1 or not all(math.isfinite(y) for y in self.yaws):
            raise ValueError(f"anchor yaws must be finite and non-empty, got {self.yaws}")

    @property
    def num(self) -> int:
        return len(self.yaws)

    def boxes_at(self, x: float, y: float) -> np.ndarray:
        """(A, 5) anchor boxes centred at (x, y)."""
        a = np.empty((self.num, 5))
        a[:, 0], a[:, 1], a[:, 2], a[:, 3] = x, y, self.length, self.width
        a[:, 4] = self.yaws
        return a

    def to_dict(self) -> dict:
        return {"length": float(self.length), "width": float(self.width), "yaws": [float(y) for y in self.yaws]}

    @classmethod
    def from_dict(cls, d: dict) -> "AnchorSet":
        return cls(float(d["length"]), float(d["width"]), tuple(float(y) for y in d["yaws"]))

    @classmethod
    def from_config(cls, cfg: DetectorConfig) -> "AnchorSet":
        return cls(cfg.anchor_length, cfg.anchor_width, tuple(cfg.anchor_yaws))


def default_anchors() -> AnchorSet:
    """Fallback without data: a 4.6 x 1.9 m car at the paper's 30 / 115 / 136 deg orientations.

    The paper's angles are read like its azimuth (0..180 deg, boresight at 90 deg), so they
    map to yaw = radians(theta - 90): -60, +25 and +46 deg (config.paper_angle_to_yaw).
    """
    return AnchorSet(DEFAULT_ANCHOR_LENGTH, DEFAULT_ANCHOR_WIDTH,
                     tuple(paper_angle_to_yaw(a) for a in PAPER_ANCHOR_ANGLES_DEG))


# ----------------------------------------------------------------------------- k-means

def _circular_mean_half(yaws: np.ndarray) -> float:
    """Mean of period-pi angles: the mean direction of the doubled angles, halved."""
    return float(wrap_half_pi(0.5 * math.atan2(np.sin(2 * yaws).sum(), np.cos(2 * yaws).sum())))


def periodic_kmeans(yaws: npt.ArrayLike, k: int = 3, n_init: int = 8, iters: int = 100, seed: int = 0) -> np.ndarray:
    """k-means of yaws with period pi (distance |wrap_half_pi(a - b)|); sorted (k,) centres.

    k-means++ seeding, Lloyd iterations with circular means, best of `n_init` restarts by the
    sum of squared periodic distances. With fewer distinct yaws than k, the missing centres
    are spread evenly over the period from the first one, so k centres always come back.
    """
    y = np.asarray(wrap_half_pi(np.asarray(yaws, dtype=np.float64).reshape(-1)))
    if y.size == 0 or not np.isfinite(y).all():
        raise ValueError("periodic_kmeans needs a non-empty array of finite yaws")
    uniq = np.unique(np.round(y, 9))
    if len(uniq) <= k:
        extra = [wrap_half_pi(uniq[0] + j * math.pi / k) for j in range(1, k + 1)]
        centres = list(uniq) + [e for e in extra if np.min(np.abs(wrap_half_pi(np.asarray(uniq) - e))) > 1e-6]
        return np.sort(np.asarray(centres[:k]))
    rng = np.random.default_rng(seed)
    best, best_cost = None, math.inf
    for _ in range(n_init):
        seeds = [y[rng.integers(len(y))]]
        while len(seeds) < k:  # k-means++: next centre with probability ~ squared distance
            d2 = np.min(np.asarray(wrap_half_pi(y[:, None] - np.asarray(seeds)[None])) ** 2, axis=1)
            seeds.append(y[rng.choice(len(y), p=d2 / d2.sum())] if d2.sum() > 0 else y[rng.integers(len(y))])
        c = np.asarray(seeds)
        for _ in range(iters):
            d = np.abs(wrap_half_pi(y[:, None] - c[None]))
            lab = d.argmin(axis=1)
            new = c.copy()
            for j in range(k):
                members = y[lab == j]
                if len(members):
                    new[j] = _circular_mean_half(members)
                else:  # empty cluster: restart it at the worst-served yaw
                    new[j] = y[d.min(axis=1).argmax()]
            if np.allclose(wrap_half_pi(new - c), 0.0, atol=1e-10):
                c = new
                break
            c = new
        cost = float((np.min(np.abs(wrap_half_pi(y[:, None] - c[None])), axis=1) ** 2).sum())
        if cost < best_cost - 1e-12:
            best, best_cost = c, cost
    assert best is not None, "periodic_kmeans needs n_init >= 1"
    return np.sort(best)


def compute_anchors(boxes: npt.ArrayLike, k: int = 3, seed: int = 0) -> AnchorSet:
    """Anchors from ground-truth boxes (N, 5): mean normalised size, k-means yaw centres."""
    b = normalize_boxes(validate_boxes(boxes, "ground-truth boxes"))
    if len(b) == 0:
        raise ValueError("no ground-truth boxes to compute anchors from (use default_anchors())")
    if not np.isfinite(b).all():
        raise ValueError("ground-truth boxes contain non-finite values")
    return AnchorSet(float(b[:, 2].mean()), float(b[:, 3].mean()),
                     tuple(float(v) for v in periodic_kmeans(b[:, 4], k=k, seed=seed)))


# ----------------------------------------------------------------------------- encoding

def anchor_grid(anchors: AnchorSet, grid: BEVGrid) -> np.ndarray:
    """(A, H, W, 5) anchor boxes at every head-grid cell centre."""
    out = np.empty((anchors.num, grid.rows, grid.cols, 5))
    out[..., 0] = grid.x_m[None, :, None]
    out[..., 1] = grid.y_m[None, None, :]
    out[..., 2] = anchors.length
    out[..., 3] = anchors.width
    out[..., 4] = np.asarray(anchors.yaws)[:, None, None]
    return out


def encode(boxes: npt.ArrayLike, anchors: npt.ArrayLike) -> np.ndarray:
    """(N, 6) offsets (x_o, y_o, w_o, h_o, cos_o, sin_o) of boxes against aligned anchors (N, 5)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    a = np.asarray(anchors, dtype=np.float64).reshape(-1, 5)
    ca, sa = np.cos(a[:, 4]), np.sin(a[:, 4])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    d = wrap_half_pi(b[:, 4] - a[:, 4])
    return np.stack([(ca * dx + sa * dy) / a[:, 2], (-sa * dx + ca * dy) / a[:, 3],
                     np.log(b[:, 2] / a[:, 2]), np.log(b[:, 3] / a[:, 3]), np.cos(d), np.sin(d)], axis=1)


def decode(offsets: npt.ArrayLike, anchors: npt.ArrayLike) -> np.ndarray:
    """(N, 5) boxes from offsets (N, 6) and aligned anchors (N, 5); yaw wrapped to [-pi/2, pi/2).

    Sizes are as decoded (length may come out below width); geometry.boxes.normalize_boxes
    gives the stored form.
    """
    o = np.asarray(offsets, dtype=np.float64).reshape(-1, 6)
    a = np.asarray(anchors, dtype=np.float64).reshape(-1, 5)
    ca, sa = np.cos(a[:, 4]), np.sin(a[:, 4])
    u, v = o[:, 0] * a[:, 2], o[:, 1] * a[:, 3]
    return np.stack([a[:, 0] + ca * u - sa * v, a[:, 1] + sa * u + ca * v,
                     a[:, 2] * np.exp(o[:, 2]), a[:, 3] * np.exp(o[:, 3]),
                     wrap_half_pi(a[:, 4] + np.arctan2(o[:, 5], o[:, 4]))], axis=1)


# ----------------------------------------------------------------------------- assignment

def assign(gt_boxes: npt.ArrayLike, anchors: AnchorSet,
           grid: BEVGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Assign each box to one anchor: returns (box_index, anchor_index, row, col) arrays.

    Boxes whose centre is outside `grid`, or whose cell has no free anchor left, are absent.
    """
    b = validate_boxes(gt_boxes, "ground-truth boxes")
    empty = np.zeros(0, dtype=np.int64)
    if len(b) == 0:
        return empty, empty, empty, empty
    if not np.isfinite(b).all():
        raise ValueError("ground-truth boxes contain non-finite values")
    b = normalize_boxes(b)
    inside = grid.contains(b[:, 0], b[:, 1])
    r, c = grid.xy_to_rc(b[:, 0], b[:, 1])
    r = np.clip(np.floor(r + 0.5).astype(np.int64), 0, grid.rows - 1)
    c = np.clip(np.floor(c + 0.5).astype(np.int64), 0, grid.cols - 1)
    yaws = np.asarray(anchors.yaws)
    idx = np.nonzero(inside)[0]
    # every box against its A anchor shapes placed at its own centre, in one vectorised call
    shapes = np.repeat(b[idx], anchors.num, axis=0)
    shapes[:, 2], shapes[:, 3] = anchors.length, anchors.width
    shapes[:, 4] = np.tile(yaws, len(idx))
    ious = rotated_iou_pairs(np.repeat(b[idx], anchors.num, axis=0), shapes).reshape(len(idx), anchors.num)
    taken: set[tuple[int, int, int]] = set()
    out = []
    for i, iou in zip(idx, ious, strict=True):
        ang = np.abs(wrap_half_pi(b[i, 4] - yaws))
        # IoU decides; the periodic angle distance breaks ties.
        for a_idx in np.lexsort((ang, -np.round(iou, 12))):
            key = (int(a_idx), int(r[i]), int(c[i]))
            if key not in taken:
                taken.add(key)
                out.append((i, *key))
                break
    if not out:
        return empty, empty, empty, empty
    arr = np.asarray(out, dtype=np.int64)
    return arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3]


@dataclass
class Targets:
    """Training targets in the network's layout (B = batch, A = anchors, H x W = head grid).

    cls: (B, A, H, W) float 1/0 objectness; weight: (B, A, H, W) float, 0 where ignored;
    reg: (B, A, 6, H, W) float offsets, meaningful where pos; pos: (B, A, H, W) bool.
    """

    cls: torch.Tensor
    weight: torch.Tensor
    reg: torch.Tensor
    pos: torch.Tensor

    @property
    def num_pos(self) -> int:
        return int(self.pos.sum())

    def to(self, device: torch.device | str) -> "Targets":
        return Targets(self.cls.to(device), self.weight.to(device), self.reg.to(device), self.pos.to(device))


def overlapping_anchors(box: npt.ArrayLike, anchors: AnchorSet, grid: BEVGrid) -> tuple[np.ndarray, ...]:
    """(anchor, row, col, iou) of every anchor, at its own cell centre, that overlaps `box` (5,)."""
    box = np.asarray(box, dtype=np.float64).reshape(5)
    reach = 0.5 * (math.hypot(box[2], box[3]) + math.hypot(anchors.length, anchors.width))
    r0, c0 = grid.xy_to_rc(box[0], box[1])
    k = int(math.ceil(reach / grid.resolution))
    rows = np.arange(max(0, int(round(float(r0))) - k), min(grid.rows, int(round(float(r0))) + k + 1))
    cols = np.arange(max(0, int(round(float(c0))) - k), min(grid.cols, int(round(float(c0))) + k + 1))
    if len(rows) == 0 or len(cols) == 0:
        z = np.zeros(0, dtype=np.int64)
        return z, z, z, np.zeros(0)
    aa, rr, cc = (g.ravel() for g in np.meshgrid(np.arange(anchors.num), rows, cols, indexing="ij"))
    cand = np.stack([grid.x_m[rr], grid.y_m[cc], np.full(len(aa), anchors.length),
                     np.full(len(aa), anchors.width), np.asarray(anchors.yaws)[aa]], axis=1)
    iou = rotated_iou(box[None], cand)[0]
    hit = iou > 0
    return aa[hit], rr[hit], cc[hit], iou[hit]


def build_targets(gt_boxes_list: Sequence, anchors: AnchorSet, grid: BEVGrid,
                  ignore_list: Sequence | None = None, ignore_iou: float = 1.0) -> Targets:
    """Targets for a batch: one (N_i, 5) box array per frame, in the radar frame.

    `ignore_list` optionally gives per frame boxes that are neither positive nor negative (e.g.
    vehicles the radar cannot see): every anchor of the cell holding their centre gets weight 0.
    `ignore_iou` < 1: an unassigned anchor whose rotated IoU (at its own cell centre) with a
    ground-truth box exceeds it is left out of the objectness loss instead of being a negative
    (YOLO's / ComplexYOLO's ignore threshold). Near-duplicates of the best anchor then need not
    be pushed to zero; NMS at IoU 0.0001 removes them at inference. 1.0 (default) disables it.
    """
    bsz, na, h, w = len(gt_boxes_list), anchors.num, grid.rows, grid.cols
    cls = np.zeros((bsz, na, h, w), dtype=np.float32)
    weight = np.ones((bsz, na, h, w), dtype=np.float32)
    reg = np.zeros((bsz, na, 6, h, w), dtype=np.float32)
    for f, boxes in enumerate(gt_boxes_list):
        if ignore_list is not None and ignore_list[f] is not None:
            ig = validate_boxes(ignore_list[f], "ignored boxes")
            ok = grid.contains(ig[:, 0], ig[:, 1])
            if ok.any():
                ir, ic = grid.xy_to_rc(ig[ok, 0], ig[ok, 1])
                weight[f, :, np.floor(ir + 0.5).astype(int), np.floor(ic + 0.5).astype(int)] = 0.0
        b = validate_boxes(boxes, "ground-truth boxes")
        if len(b) and not np.isfinite(b).all():
            raise ValueError("ground-truth boxes contain non-finite values")
        b = normalize_boxes(b)  # targets are encoded against the stored form (length >= width)
        if ignore_iou < 1.0:
            for box in b:
                oa, orr, occ, oiou = overlapping_anchors(box, anchors, grid)
                sel = oiou > ignore_iou
                weight[f, oa[sel], orr[sel], occ[sel]] = 0.0
        bi, ai, ri, ci = assign(b, anchors, grid)
        if len(bi) == 0:
            continue
        anc = np.stack([grid.x_m[ri], grid.y_m[ci], np.full(len(bi), anchors.length),
                        np.full(len(bi), anchors.width), np.asarray(anchors.yaws)[ai]], axis=1)
        cls[f, ai, ri, ci] = 1.0
        weight[f, ai, ri, ci] = 1.0
        reg[f, ai, :, ri, ci] = encode(b[bi], anc).astype(np.float32)
    return Targets(torch.from_numpy(cls), torch.from_numpy(weight), torch.from_numpy(reg),
                   torch.from_numpy(cls > 0.5))
