"""The learned LiDAR BEV detector: its committed checkpoint, the exact TTA pixel permutations,
the TTA sets mapped back, and a training smoke run."""
from __future__ import annotations

import math

import buildup_fixtures
import numpy as np
import pytest

from autolabel.lidar_bev import REPO_ROOT, BEVRaster, LidarBEVDetector, augment_bev, augment_boxes, load_checkpoint
from autolabel.lidar_bev_train import Sample, train_lidar_bev
from autolabel.lidar_geometric import GeometricDetector
from autolabel.lidar_training import build_samples, load_samples, save_samples
from autolabel.tta import TTA_VARIANTS, augment_points, unaugment_boxes
from detector.metrics import match_frame
from geometry.boxes import normalize_boxes, rotated_iou
from geometry.frames import pose_matrix
from sim.lidar import LidarConfig, cast_sweep
from sim.lidar_truth import LidarTimeTruth
from sim.truth import open_truth
from sim.world import BARRIER, CAR, GUARDRAIL, VEHICLE, ObjectTable, StaticWorld
from store.drive import open_drive

moving_drive = buildup_fixtures.moving_drive   # session fixture: a 3 s simulated drive
CKPT = REPO_ROOT / "checkpoints" / "lidar-bev.pt"


@pytest.fixture(scope="module")
def detector() -> LidarBEVDetector:
    return LidarBEVDetector.from_checkpoint(CKPT)


def _street_points(seed: int = 0) -> np.ndarray:
    """A sweep of the simulator's LiDAR over parked cars (LiDAR frame, x, y, z, intensity)."""
    rng = np.random.default_rng(seed)
    tab = ObjectTable()
    for i in range(6):
        tab.add(6.0 + 7.5 * i, 5.0 + rng.uniform(-0.3, 0.3), 4.5, 1.85, rng.normal(0, 0.05), 0.0, 1.5, VEHICLE, 0.5,
                CAR)
    for i in range(3):
        tab.add(-12.0 + 8.0 * i, -6.5, 4.4, 1.8, math.pi / 2 + rng.normal(0, 0.05), 0.0, 1.5, VEHICLE, 0.5, CAR)
    tab.add_segmented(-40, -12, 50, -12, 0.3, 0.0, 0.75, BARRIER, 0.4, GUARDRAIL)
    sw = cast_sweep(StaticWorld(tab), 0.0, pose_matrix(1.3, 0.0, 1.95), math.pi, LidarConfig(), rng)
    return sw.points.astype(np.float64)


def test_committed_checkpoint_is_small_named_and_loads(detector):
    assert CKPT.is_file() and "lidar" in str(CKPT.relative_to(REPO_ROOT))
    assert CKPT.stat().st_size < 10 * 1024 * 1024
    blob = load_checkpoint(CKPT)
    assert blob["config"]["data_format"] == "lidar-bev" and blob["config"]["in_channels"] == 3
    assert "radarlabel train-lidar" in blob["meta"]["command"]
    seeds = {d["seed"] for d in blob["meta"]["data"]["drives"]}
    assert seeds and not seeds & {4201, 4202, 4301, 4302}      # not the threshold / evaluation drives
    assert detector.cfg.input_shape == (3, detector.raster.size, detector.raster.size)


def test_checkpoint_errors_name_the_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="train-lidar"):
        LidarBEVDetector.from_checkpoint(tmp_path / "lidar-missing.pt")
    bad = tmp_path / "lidar-bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable"):
        LidarBEVDetector.from_checkpoint(bad)


def test_tta_pixel_permutations_equal_rasterising_the_transformed_points():
    r = BEVRaster()
    rng = np.random.default_rng(3)
    pts = np.c_[rng.uniform(-55, 55, (20000, 2)), rng.uniform(-2.6, 2.7, 20000), rng.uniform(0, 1, 20000)]
    base = r.rasterize(pts)
    assert base.any()
    for v in TTA_VARIANTS:
        direct = r.rasterize(augment_points(pts, v))
        assert np.array_equal(augment_bev(base, v), direct), v


def test_augment_boxes_is_undone_by_unaugment_boxes():
    rng = np.random.default_rng(1)
    boxes = np.c_[rng.uniform(-40, 40, (20, 2)), rng.uniform(3.5, 5, 20), rng.uniform(1.6, 2, 20),
                  rng.uniform(-math.pi / 2, math.pi / 2, 20), rng.uniform(0, 1, 20)]

    for v in TTA_VARIANTS:
        back = unaugment_boxes(augment_boxes(boxes, v), v)
        assert np.allclose(back[:, :4], normalize_boxes(boxes)[:, :4]) and np.allclose(back[:, 5], boxes[:, 5])
        assert np.allclose(np.diag(rotated_iou(back[:, :5], boxes[:, :5])), 1.0)
    k1 = augment_boxes(np.array([[10.0, 2.0, 4.5, 1.8, 0.0]]), (1, False))
    assert np.allclose(k1[0, :2], [-2.0, 10.0]) and abs(abs(k1[0, 4]) - math.pi / 2) < 1e-9


def test_tta_sets_map_back_to_the_original_frame(detector):
    pts = _street_points()
    batched = detector.detect_tta(pts, batched=True)
    plain = detector.detect_tta(pts, batched=False)
    assert len(batched) == len(plain) == 8
    for a, b in zip(batched, plain, strict=True):   # pixel permutation == transforming the points (up to points
        assert abs(len(a) - len(b)) <= 1  # lying exactly on a pixel edge, e.g. the azimuth-0 column at y = 0)
        if len(a) and len(b):
            iou = rotated_iou(a[:, :5], b[:, :5])
            j = iou.argmax(axis=1)
            close = (iou.max(axis=1) > 0.9) & (np.abs(a[:, 5] - b[j, 5]) < 0.05)
            assert close.sum() >= len(a) - 1
    truth = np.array([[6.0 + 7.5 * i - 1.3, 5.0, 4.5, 1.85, 0.0] for i in range(6)]
                     + [[-12.0 + 8.0 * i - 1.3, -6.5, 4.4, 1.8, math.pi / 2] for i in range(3)])
    for k, s in enumerate(batched):                  # every variant finds the cars where they are
        assert len(s), f"variant {TTA_VARIANTS[k]} found nothing"
        best = rotated_iou(truth, s[:, :5]).max(axis=1)
        assert (best > 0.5).mean() >= 0.7, (TTA_VARIANTS[k], best.round(2))


def test_training_smoke_writes_a_loadable_checkpoint(tmp_path):
    raster = BEVRaster(half_extent=20.0, resolution=0.3125)
    pts = _street_points(1)
    boxes = np.array([[6.0 + 7.5 * i - 1.3, 5.0, 4.5, 1.85, 0.0] for i in range(2)])
    s = Sample(raster.rasterize(pts), boxes, np.zeros((0, 5)))
    out = tmp_path / "lidar-smoke.pt"
    res = train_lidar_bev([s, s], out, iterations=3, raster=raster, base_channels=8, save_every=2)
    assert res.checkpoint == out and len(res.history) >= 1 and math.isfinite(res.final_loss)
    det = LidarBEVDetector.from_checkpoint(out)
    assert det.raster == raster and det.cfg.base_channels == 8
    assert load_checkpoint(out)["meta"]["iterations_done"] == 3
    assert all(x.shape[1] == 6 for x in det.detect_tta(pts))


def test_lidar_time_truth_and_training_samples(tmp_path, moving_drive):
    """Training labels: each vehicle's box at its own firing time holds its returns, and the
    geometric detector (no learning) finds them there; the sample cache round-trips."""
    sweeps = open_drive(moving_drive).lidar_sweeps()
    lt = LidarTimeTruth(open_truth(moving_drive))
    sw = sweeps[10]
    st = lt.sweep(sw)
    assert len(st.ids) >= 3 and (st.n_points > 0).any()
    assert ((st.t >= sw.t_start) & (st.t <= sw.t_start + 0.1 + 1e-6)).all()
    seen = (st.n_points >= 30) & ~st.split & (np.hypot(st.boxes[:, 0], st.boxes[:, 1]) < 40)
    assert seen.sum() >= 2
    m = match_frame(st.boxes[seen], GeometricDetector()(sw.points), 0.5)
    assert m.tp.sum() >= 0.6 * seen.sum()
    samples, info = build_samples([moving_drive], every=15, progress=False)
    assert len(samples) == info["n_samples"] == len(range(0, len(sweeps), 15))
    assert info["n_positive"] > 0 and info["drives"][0]["seed"] is not None
    assert all(s.image.dtype == np.uint8 and s.image.shape == (3, 320, 320) for s in samples)
    path = save_samples(tmp_path / "cache.npz", samples, info)
    back, info2 = load_samples(path)
    assert info2 == info and len(back) == len(samples)
    for a, b in zip(samples, back, strict=True):
        assert np.array_equal(a.image, b.image) and np.allclose(a.boxes, b.boxes) and np.allclose(a.ignore, b.ignore)
