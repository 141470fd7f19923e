"""Training of the learned LiDAR BEV detector (autolabel/lidar_bev.py) on labelled sweeps.

Samples are (uint8 BEV image (3, N, N), positive boxes (M, 5), ignored boxes (K, 5)), boxes in
the LiDAR frame. Where the labels come from is the caller's business: `radarlabel train-lidar`
makes them from simulated drives and their truth (sim/lidar_truth.py); this module never reads
truth itself.

Each step draws `batch_size` samples and, per sample, one of the 8 TTA variants (the same
group the auto-labeller averages over at test time), applied exactly to the image
(`augment_bev`) and to its boxes (`augment_boxes`). Targets and loss are the radar detector's
(detector.anchors.build_targets, detector.loss.detection_loss: focal objectness + smooth-L1
offsets, here without the variance term). Ignored boxes (too few returns, cut by the sweep's
seam) take their centre cell's anchors out of the loss; anchors overlapping a positive box by
IoU > 0.4 are ignored too (ComplexYOLO's ignore threshold). Adam with a linear warm-up and a
cosine decay to 5 % of the learning rate. The checkpoint is written every `save_every` steps
and at the end (atomically), so a killed run leaves the last complete one.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from autolabel.lidar_bev import BEVRaster, augment_bev, augment_boxes, lidar_bev_detector_config, save_checkpoint
from autolabel.tta import TTA_VARIANTS
from detector.anchors import AnchorSet, build_targets
from detector.loss import detection_loss
from detector.net import build_network

__all__ = ["Sample", "TrainResult", "train_lidar_bev", "anchors_from_samples"]

log = logging.getLogger(__name__)


@dataclass
class Sample:
    image: np.ndarray      # (3, N, N) uint8
    boxes: np.ndarray      # (M, 5) positives, LiDAR frame
    ignore: np.ndarray     # (K, 5) neither positive nor negative


@dataclass
class TrainResult:
    checkpoint: Path
    iterations: int
    seconds: float
    final_loss: float
    history: list[dict]


def anchors_from_samples(samples: Sequence[Sample], yaws: Sequence[float] = (-0.5 * math.pi, 0.0)) -> AnchorSet:
    """Anchor size = mean positive box size; yaws fixed to a set closed under the TTA group."""
    b = np.concatenate([s.boxes for s in samples if len(s.boxes)] or [np.zeros((0, 5))])
    if len(b) == 0:
        raise ValueError("no positive boxes in the training samples")
    return AnchorSet(float(b[:, 2].mean()), float(b[:, 3].mean()), tuple(float(y) for y in yaws))


def _lr_at(step: int, total: int, base: float, warmup: int = 100) -> float:
    if step < warmup:
        return base * (step + 1) / warmup
    f = (step - warmup) / max(1, total - warmup)
    return base * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(1.0, f))))


def train_lidar_bev(samples: Sequence[Sample], out: str | Path, iterations: int = 4000,
                    raster: BEVRaster | None = None, batch_size: int = 4, lr: float = 1e-3,
                    base_channels: int = 12, seed: int = 0, save_every: int = 250,
                    ignore_iou: float = 0.4, meta: dict | None = None,
                    progress: Callable[[dict], None] | None = None) -> TrainResult:
    """Train from scratch and write the checkpoint to `out`; returns a summary."""

    if not samples:
        raise ValueError("no training samples")
    if iterations < 1:
        raise ValueError(f"--iterations must be positive, got {iterations}")
    raster = raster or BEVRaster()
    n = raster.size
    for s in samples:
        if s.image.shape != (3, n, n) or s.image.dtype != np.uint8:
            raise ValueError(f"sample image must be uint8 (3, {n}, {n}), got {s.image.dtype} {s.image.shape}")
    anchors = anchors_from_samples(samples)
    cfg = lidar_bev_detector_config(raster, base_channels=base_channels, lr=lr, batch_size=batch_size,
                                    iterations=iterations, cosine_period=iterations, seed=seed).with_anchors(anchors)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = build_network(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    head = cfg.head_grid()
    meta = dict(meta or {})
    meta.update({"n_samples": len(samples), "n_boxes": int(sum(len(s.boxes) for s in samples)),
                 "batch_size": batch_size, "lr": lr, "seed": seed, "ignore_iou": ignore_iou})
    history: list[dict] = []
    t0 = time.perf_counter()
    running = None
    net.train()
    for step in range(iterations):
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, iterations, lr)
        idx = rng.integers(len(samples), size=batch_size)
        imgs, gts, igs = [], [], []
        for i in idx:
            s = samples[int(i)]
            v = TTA_VARIANTS[int(rng.integers(len(TTA_VARIANTS)))]
            imgs.append(augment_bev(s.image, v))
            gts.append(raster.to_grid_frame(augment_boxes(s.boxes, v)) if len(s.boxes) else np.zeros((0, 5)))
            igs.append(raster.to_grid_frame(augment_boxes(s.ignore, v)) if len(s.ignore) else np.zeros((0, 5)))
        x = torch.from_numpy(np.stack(imgs)).float().mul_(1.0 / 255.0)
        targets = build_targets(gts, anchors, head, ignore_list=igs, ignore_iou=ignore_iou)
        outp = net(x)
        parts = detection_loss(outp, targets, cfg)
        opt.zero_grad(set_to_none=True)
        parts["total"].backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        loss = float(parts["total"].detach())
        running = loss if running is None else 0.98 * running + 0.02 * loss
        if step % 25 == 0 or step == iterations - 1:
            rec = {"step": step, "loss": loss, "smoothed": running, "obj": float(parts["obj"].detach()),
                   "reg": float(parts["reg"].detach()), "num_pos": int(parts["num_pos"]),
                   "lr": opt.param_groups[0]["lr"], "elapsed_s": time.perf_counter() - t0}
            history.append(rec)
            if progress:
                progress(rec)
        if (step + 1) % save_every == 0 or step == iterations - 1:
            meta.update({"iterations_done": step + 1, "smoothed_loss": running,
                         "train_seconds": time.perf_counter() - t0})
            net.eval()
            save_checkpoint(out, net, cfg, raster, anchors, meta)
            net.train()
    return TrainResult(Path(out), iterations, time.perf_counter() - t0, float(running or 0.0), history)
