"""Detector network speed on two CPU threads: inference ms/frame and training iterations/s.

Baseline: the same preset at output stride 2 instead of 4, i.e. the design alternative that
docs/detector.md argues against (no maxpool after the stem, so every stage, the neck and the
head run on 4x the pixels). Ratios above 1 are what stride 4 saves. For the polar format the baseline is the
Cartesian format of the same preset, so the ratio is the cost of the larger range x azimuth
input plus the polar-to-BEV layer. Weights are random (speed does not depend on them).
"""
from __future__ import annotations

import statistics

import numpy as np
import torch

from benchmarks.common import median_time, row
from detector.anchors import AnchorSet, build_targets
from detector.config import preset
from detector.decode import decode_outputs
from detector.loss import detection_loss
from detector.net import HeadOutput, build_network


def _boxes(rng, n: int) -> np.ndarray:
    return np.c_[rng.uniform(3, 37, n), rng.uniform(-35, 35, n), rng.uniform(4.0, 5.0, n),
                 rng.uniform(1.7, 2.0, n), rng.uniform(-1.5, 1.5, n)]


def _paired(fn_a, fn_b, repeats: int, warmup: int = 1) -> tuple[float, float]:
    """Median seconds of fn_a and fn_b, timed alternately so that a change in machine load
    during the run hits both alike (this machine is shared)."""
    ta, tb = [], []
    for _ in range(warmup):
        fn_a(), fn_b()
    for _ in range(repeats):
        ta.append(median_time(fn_a, repeats=1, warmup=0))
        tb.append(median_time(fn_b, repeats=1, warmup=0))
    return statistics.median(ta), statistics.median(tb)


def _inference_step(cfg):
    net = build_network(cfg).eval()
    x = torch.randn(1, *cfg.input_shape)

    def step():
        with torch.inference_mode():
            net(x)
    return step


def _train_step(cfg):
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    net = build_network(cfg).train()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    x = torch.randn(cfg.batch_size, *cfg.input_shape)
    anchors = AnchorSet.from_config(cfg)
    gts = [_boxes(rng, 8) for _ in range(cfg.batch_size)]

    def step():  # targets are built per batch in training, so they are part of an iteration
        t = build_targets(gts, anchors, cfg.head_grid())
        loss = detection_loss(net(x), t, cfg)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return step


def run(quick: bool = False) -> dict:
    torch.set_num_threads(2)
    rows = []
    inf_reps = 3 if quick else 10
    for name in ("cpu-small", "paper"):
        cfg = preset(name)
        ours, base = _paired(_inference_step(cfg), _inference_step(cfg.replace(output_stride=2)), inf_reps, 2)
        rows.append(row(f"{name} ({cfg.data_format}, {cfg.input_shape[1]}x{cfg.input_shape[2]}) inference, batch 1",
                        1e3 * ours, "ms/frame", 1e3 * base, "same preset at output stride 2"))
    cfg = preset("cpu-small", data_format="data-fft")
    polar, cart = _paired(_inference_step(cfg), _inference_step(preset("cpu-small")), inf_reps, 2)
    rows.append(row(f"cpu-small data-fft (polar {cfg.input_shape[1]}x{cfg.input_shape[2]} + polar-to-BEV) inference",
                    1e3 * polar, "ms/frame", 1e3 * cart, "cpu-small img-music"))

    for name, reps in (("cpu-small", 2 if quick else 8), ("paper", 1 if quick else 3)):
        cfg = preset(name)
        ours, base = _paired(_train_step(cfg), _train_step(cfg.replace(output_stride=2)), reps)
        rows.append(row(f"{name} training, batch {cfg.batch_size} (targets + forward + loss + backward + Adam)",
                        1 / ours, "it/s", 1 / base, "same preset at output stride 2", higher_is_better=True))
    polar, cart = _paired(_train_step(preset("cpu-small", data_format="data-fft")), _train_step(preset("cpu-small")),
                          2 if quick else 5)
    rows.append(row("cpu-small data-fft training, batch 4", 1 / polar, "it/s", 1 / cart, "cpu-small img-music",
                    higher_is_better=True))

    # Decoding: 40 cells above the score threshold, 10 separate objects with 4 duplicates each.
    cfg = preset("cpu-small")
    a, (h, w) = cfg.num_anchors, cfg.head_grid().shape
    obj = torch.full((1, a, h, w), -8.0)
    rng = np.random.default_rng(1)
    for _ in range(10):
        r, c = int(rng.integers(2, h - 3)), int(rng.integers(2, w - 3))
        obj[0, 1, r:r + 2, c:c + 2] = torch.tensor([[3.0, 2.0], [1.5, 1.0]])
    out = HeadOutput(obj, torch.zeros(1, a, 6, h, w), torch.full((1, a, 6, h, w), -2.0))
    out.reg[:, :, 4] = 1.0
    dec = median_time(lambda: decode_outputs(out, cfg), repeats=inf_reps, warmup=1)
    rows.append(row("decode_outputs: 40 boxes over threshold -> NMS -> 10 with uncertainty", 1e3 * dec, "ms/frame"))
    return {"title": "Detector network speed (2 CPU threads)",
            "command": ".venv/bin/python -m benchmarks.run --only bench_detector_speed",
            "rows": rows,
            "notes": ("torch.set_num_threads(2), float32, random weights; each figure and its baseline are timed "
                      "alternately. Inference is the network alone "
                      "(inference_mode, batch 1); training includes build_targets for 8 boxes per frame. "
                      "Baseline = the same preset at output stride 2 (the alternative to stride 4), or, for "
                      "data-fft, the Cartesian img-music input of the same preset.")}
