"""The fast paths of LiDAR auto-labelling (issue 15) give what the straightforward code gives:
the folded channels_last prediction network, the input norm applied before the TTA
permutations, batched rotated NMS, the sweep checks and the point transform."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from test_autolabel_run_bev import CKPT, _street_points

from autolabel.lidar_bev import LidarBEVDetector, augment_bev
from autolabel.lidar_box_fit import _closeness
from autolabel.point_checks import non_finite_rows, xyz_extent
from autolabel.run import sweep_problem
from autolabel.tta import TTA_VARIANTS, unaugment_boxes
from detector.decode import decode_outputs
from detector.net_inference import MaxPool3s2, inference_network
from geometry.boxes import nms_rotated, nms_rotated_groups, normalize_boxes, rotated_iou, soft_nms_rotated
from geometry.frames import apply, invert, pose_matrix


@pytest.fixture(scope="module")
def detector() -> LidarBEVDetector:
    return LidarBEVDetector.from_checkpoint(CKPT)


def _reference_tta(det: LidarBEVDetector, points: np.ndarray) -> list[np.ndarray]:
    """Each variant's permuted uint8 raster through the network as loaded, decoded, mapped back."""
    base = det.raster.rasterize(points)
    x = torch.from_numpy(np.stack([augment_bev(base, v) for v in TTA_VARIANTS])).float() / 255.0
    with torch.inference_mode():
        out = det.net(x)
    dets = decode_outputs(out, det.cfg, det.anchors, score_threshold=det.score_threshold, nms_iou=det.nms_iou)
    return [unaugment_boxes(normalize_boxes(np.c_[det.raster.from_grid_frame(d.boxes), d.scores]), v)
            if len(d) else np.zeros((0, 6)) for d, v in zip(dets, TTA_VARIANTS, strict=True)]


def test_prediction_network_equals_the_network(detector):
    x = torch.from_numpy(detector.raster.rasterize(_street_points(2))[None]).float() / 255.0
    x = torch.cat([x, x.flip(-1)])
    norm, body = inference_network(detector.net)
    with torch.inference_mode():
        ref, out = detector.net(x), body(norm(x))
    assert torch.allclose(out.obj, ref.obj, atol=1e-4) and torch.allclose(out.reg, ref.reg, atol=1e-4)
    assert out.log_sigma.numel() == 0 and not detector.cfg.use_variance   # never computed without variance
    assert any(isinstance(m, MaxPool3s2) for m in body.modules())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in body.modules())
    assert all(not p.requires_grad for p in body.parameters())
    assert detector.net.training is False and any(isinstance(m, torch.nn.BatchNorm2d) for m in detector.net.modules())


def test_batched_tta_equals_the_reference_path(detector):
    pts = _street_points(0)
    fast, ref = detector.detect_tta(pts), _reference_tta(detector, pts)
    assert sum(len(s) for s in ref) >= 8
    for a, b in zip(fast, ref, strict=True):
        assert a.shape == b.shape
        assert np.allclose(a, b, atol=1e-4)


@pytest.mark.parametrize("shape", [(2, 3, 16, 20), (1, 2, 7, 9), (1, 1, 2, 2)])
def test_separable_max_pool_is_exact(shape):
    x = torch.randn(*shape)
    assert torch.equal(MaxPool3s2()(x), F.max_pool2d(x, 3, 2, 1))
    cl = x.contiguous(memory_format=torch.channels_last)
    assert torch.equal(MaxPool3s2()(cl), F.max_pool2d(x, 3, 2, 1))


def _greedy_nms(boxes: np.ndarray, scores: np.ndarray, thr: float) -> np.ndarray:
    order = np.argsort(-scores, kind="stable")
    iou = rotated_iou(boxes[order], boxes[order])
    alive, keep = np.ones(len(boxes), bool), []
    for i in range(len(boxes)):
        if alive[i]:
            keep.append(i)
            alive &= ~(iou[i] > thr)
            alive[i] = False
    return order[np.array(keep, dtype=np.int64)]


def test_nms_groups_equal_greedy_nms_on_the_full_iou_matrix():
    rng = np.random.default_rng(5)
    groups = []
    for n in (0, 1, 7, 30, 60):
        c = rng.uniform(-20, 20, (n // 3 + 1, 2))
        b = np.c_[np.repeat(c, 3, axis=0)[:n] + rng.normal(0, 0.4, (n, 2)), rng.uniform(3.5, 5, n),
                  rng.uniform(1.6, 2, n), rng.uniform(-math.pi, math.pi, n)]
        s = rng.uniform(0, 1, n)
        s[::4] = 0.5                                       # ties keep input order
        groups.append((b.reshape(-1, 5), s))
    for thr in (0.0, 1e-4, 0.1, 0.5):
        got = nms_rotated_groups(groups, thr)
        for (b, s), k in zip(groups, got, strict=True):
            assert np.array_equal(k, _greedy_nms(b, s, thr))
            assert np.array_equal(nms_rotated(b, s, thr), k)


def test_soft_nms_with_the_callers_iou_matrix():
    rng = np.random.default_rng(6)
    b = np.c_[rng.uniform(-5, 5, (40, 2)), rng.uniform(3.5, 5, 40), rng.uniform(1.6, 2, 40), rng.uniform(-3, 3, 40)]
    s = rng.uniform(0, 1, 40)
    plain = soft_nms_rotated(b, s, 0.3)
    given = soft_nms_rotated(b, s, 0.3, iou=rotated_iou(b, b))
    assert np.array_equal(plain[0], given[0]) and np.array_equal(plain[1], given[1])
    with pytest.raises(ValueError, match="iou must be"):
        soft_nms_rotated(b, s, 0.3, iou=np.zeros((3, 3)))


def test_sweep_checks_and_transform_equal_the_plain_forms():
    rng = np.random.default_rng(7)
    pts = np.c_[rng.normal(0, 20, (5000, 3)), rng.uniform(0, 1, 5000)]
    assert non_finite_rows(pts) is None and non_finite_rows(pts, 4) is None
    assert xyz_extent(pts) == float(np.ptp(pts[:, :3], axis=0).max())
    T = pose_matrix(1.2, -0.7, 1.9, 0.01, -0.02, 2.5)
    plain = pts.copy()
    plain[:, :3] = pts[:, :3] @ invert(T)[:3, :3].T + invert(T)[:3, 3]
    assert np.array_equal(apply(invert(T), pts), plain)
    assert apply(T, pts.astype(np.float32)).dtype == np.float32
    bad = pts.copy()
    bad[::50, 1] = np.nan
    bad[::70, 2] = np.inf
    bad[::30, 3] = np.nan
    keep = np.isfinite(bad[:, :3]).all(axis=1)
    assert np.array_equal(non_finite_rows(bad), keep)
    before = bad.copy()
    clean, problem = sweep_problem(bad)
    assert problem is None and clean is not None
    want = bad[keep]
    want[:, 3:] = np.nan_to_num(want[:, 3:], nan=0.0)
    assert np.array_equal(clean, want)
    assert np.array_equal(bad, before, equal_nan=True)           # the caller's array is left alone
    nan_intensity = pts.copy()
    nan_intensity[::9, 3] = np.nan
    clean, _ = sweep_problem(nan_intensity)
    assert clean is not None and np.isfinite(clean).all() and np.isnan(nan_intensity[::9, 3]).all()


def test_closeness_in_place_equals_the_plain_criterion():
    rng = np.random.default_rng(8)
    xy = rng.normal(size=(300, 2)) * [2.0, 0.8]
    thetas = np.arange(45) * (math.pi / 2 / 45)
    c, s = np.cos(thetas)[None, :], np.sin(thetas)[None, :]
    dist = []
    for C in (xy[:, :1] * c + xy[:, 1:] * s, -xy[:, :1] * s + xy[:, 1:] * c):
        to_max, to_min = C.max(axis=0) - C, C - C.min(axis=0)
        dist.append(np.where((to_min ** 2).sum(axis=0) <= (to_max ** 2).sum(axis=0), to_min, to_max))
    assert np.array_equal(_closeness(xy, thetas, 0.05), (1.0 / np.maximum(np.minimum(*dist), 0.05)).sum(axis=0))
