"""LiDAR auto-labelling parts: geometric detector, TTA, fusion, radar response, threshold, config."""
from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import shapely

from autolabel.config import DEFAULT_CONFIG_PATH, load_autolabel_config
from autolabel.fusion import FusionConfig, fuse_detections
from autolabel.lidar_geometric import (
    GeometricDetector,
    GeometricDetectorConfig,
    detect_vehicles,
    fit_cluster_box,
    lshape_yaw,
    remove_ground,
)
from autolabel.radar_response import (
    box_pixel_values,
    f1_curve,
    normalise_db,
    pick_threshold,
    radar_response_auc,
    sorted_response_auc,
)
from autolabel.tta import TTA_VARIANTS, augment_points, run_tta, unaugment_boxes
from geometry.boxes import box_polygons, points_in_boxes, rotated_iou, soft_nms_rotated
from geometry.frames import invert, pose_matrix
from radar.grid import BEVGrid
from sim.lidar import LidarConfig, cast_sweep, count_points_per_object
from sim.world import (
    BARRIER,
    CAR,
    CONCRETE,
    GUARDRAIL,
    METAL_POLE,
    POLE,
    VAN,
    VEHICLE,
    WALL,
    ObjectTable,
    StaticWorld,
    cuboids_to_frame,
)

H = 1.95                               # nominal LiDAR height: ground at z = -H in its frame
T_LIDAR = pose_matrix(1.30, 0.0, H)
GEO_LOG = "autolabel.lidar_geometric"


def yaw_err(a: float, b: float) -> float:
    """Distance of two box yaws on the pi-periodic circle."""
    return abs((a - b + math.pi / 2) % math.pi - math.pi / 2)


# ----------------------------------------------------------------------------- synthetic points

def visible_side_points(box, rng, per_m: float = 40.0, noise: float = 0.02, z_top: float = 1.5):
    """Points on the vertical faces of a box (cx, cy, l, w, yaw) that face the sensor at the
    origin, at heights 0.3..z_top above the ground, with xy noise. LiDAR frame (z = h - H)."""
    cx, cy, L, W, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = np.array([c, s]), np.array([-s, c])
    ctr = np.array([cx, cy])
    out = []
    for normal, half_n, along, half_a in ((u, L / 2, v, W / 2), (-u, L / 2, v, W / 2),
                                          (v, W / 2, u, L / 2), (-v, W / 2, u, L / 2)):
        mid = ctr + normal * half_n
        if np.dot(normal, -mid) <= 0:      # faces away from the sensor
            continue
        n = int(per_m * 2 * half_a)
        t = rng.uniform(-half_a, half_a, n)
        xy = mid + t[:, None] * along + rng.normal(0, noise, (n, 2))
        z = rng.uniform(0.3, z_top, n) - H
        out.append(np.c_[xy, z])
    return np.concatenate(out)


def ground_points(rng, n: int = 20000, extent: float = 40.0):
    xy = rng.uniform(-extent, extent, (n, 2))
    return np.c_[xy, rng.normal(-H, 0.02, n)]


@pytest.mark.parametrize("box", [
    (12.0, 5.0, 4.6, 1.9, 1.2),
    (-8.0, 14.0, 4.3, 1.8, -0.4),
    (20.0, -9.0, 4.9, 2.0, 1.45),
    (-15.0, -6.0, 4.4, 1.8, -0.05),
])
def test_lshape_recovers_two_visible_sides(box):
    rng = np.random.default_rng(1)
    pts = visible_side_points(box, rng)
    c, s = math.cos(box[4]), math.sin(box[4])
    local = (pts[:, :2] - box[:2]) @ np.array([[c, -s], [s, c]])
    assert np.ptp(local[:, 0]) > 4.0 and np.ptp(local[:, 1]) > 1.6       # two sides seen
    fit = fit_cluster_box(pts[:, :2], 1.5, GeometricDetectorConfig())
    assert fit.reason == "ok" and fit.filled == (False, False)
    b = fit.box
    assert yaw_err(b[4], box[4]) < math.radians(2.0)
    assert np.hypot(b[0] - box[0], b[1] - box[1]) < 0.15
    assert abs(b[2] - box[2]) < 0.15 and abs(b[3] - box[3]) < 0.15
    assert rotated_iou(b[None], np.array([box]))[0, 0] > 0.85
    assert 0.8 < fit.score <= 1.0


def test_lshape_yaw_is_in_quarter_turn_and_symmetric():
    rng = np.random.default_rng(2)
    pts = visible_side_points((10.0, 6.0, 4.5, 1.8, 0.7), rng)[:, :2]
    th = lshape_yaw(pts)
    assert 0.0 <= th < math.pi / 2
    assert yaw_err(th, 0.7) < math.radians(2) or yaw_err(th + math.pi / 2, 0.7) < math.radians(2)
    # rotated by 90 deg and mirrored: the same axes (mod pi/2)
    assert yaw_err(lshape_yaw(pts @ np.array([[0, 1], [-1, 0]])), th) < 1e-9
    mirrored = lshape_yaw(pts * [1, -1])
    assert abs(((mirrored + th) % (math.pi / 2) + math.pi / 4) % (math.pi / 2) - math.pi / 4) < 1e-9


def test_one_visible_rear_face_gets_prior_length_extended_away():
    cfg = GeometricDetectorConfig()
    rng = np.random.default_rng(3)
    truth = (18.0, 0.0, 4.6, 1.8, 0.0)    # straight ahead: only the rear face (x = 15.7) is seen
    pts = visible_side_points(truth, rng)
    assert np.ptp(pts[:, 0]) < 0.2
    fit = fit_cluster_box(pts[:, :2], 1.5, cfg)
    b = fit.box
    assert fit.filled == (True, False)
    assert b[2] == pytest.approx(cfg.prior_length)
    assert abs(b[3] - 1.8) < 0.1 and yaw_err(b[4], 0.0) < math.radians(2)
    rear = pts[:, 0].mean()
    assert b[0] == pytest.approx(rear + cfg.prior_length / 2, abs=0.1)   # away from the sensor
    assert rotated_iou(b[None], np.array([truth]))[0, 0] > 0.8


def test_one_visible_long_side_gets_prior_width_extended_away():
    cfg = GeometricDetectorConfig()
    rng = np.random.default_rng(4)
    truth = (2.0, 9.0, 4.6, 1.9, 0.0)     # broadside on the left: only the side y = 8.05 is seen
    pts = visible_side_points(truth, rng)
    assert np.ptp(pts[:, 1]) < 0.2
    fit = fit_cluster_box(pts[:, :2], 1.5, cfg)
    b = fit.box
    assert fit.filled == (False, True)
    assert b[3] == pytest.approx(cfg.prior_width)
    assert abs(b[2] - 4.6) < 0.15
    side = pts[:, 1].mean()
    # away from the sensor; the visible edge is the nearest point, a few noise sigmas in front
    assert b[1] == pytest.approx(side + cfg.prior_width / 2, abs=0.1)
    assert abs(b[0] - 2.0) < 0.1


def test_ground_plane_is_fitted_and_points_on_it_are_ground():
    rng = np.random.default_rng(5)
    g = ground_points(rng)
    car = visible_side_points((10.0, 3.0, 4.5, 1.8, 0.2), rng)
    pts = np.r_[g, car]
    is_ground, h, plane = remove_ground(pts)
    assert plane.fitted and abs(plane.c + H) < 0.02
    assert is_ground[:len(g)].mean() > 0.99
    assert not is_ground[len(g):].any()
    assert np.allclose(h[len(g):], car[:, 2] + H, atol=0.03)


# ----------------------------------------------------------------------------- simulated world

def _world():
    """Ego-frame scene: two parked cars 1 m nose to tail, two cars 1 m side by side, one car
    at 90 deg, a guardrail, a pole and a tall building wall."""
    tab = ObjectTable()
    cars = [(12.0, 6.0, 4.5, 1.8, 0.0), (12.0 + 4.5 + 1.0, 6.0, 4.5, 1.8, 0.0),   # 1 m gap in x
            (20.0, -2.0, 4.6, 1.9, 0.0), (20.0, -2.0 - 1.9 - 1.0, 4.6, 1.9, 0.0),  # 1 m gap in y
            (-12.0, 8.0, 4.4, 1.8, math.pi / 2 + 0.1)]
    for c in cars:
        tab.add(*c, 0.0, 1.5, VEHICLE, 0.5, CAR)
    tab.add_segmented(-30.0, -9.0, 45.0, -9.0, 0.3, 0.0, 0.75, BARRIER, 0.4, GUARDRAIL)
    tab.add(6.0, -6.0, 0.25, 0.25, 0.0, 0.0, 6.0, POLE, 0.4, METAL_POLE)
    tab.add_segmented(-30.0, 18.0, 45.0, 18.0, 0.4, 0.0, 8.0, WALL, 0.4, CONCRETE)
    world = StaticWorld(tab)
    snap = world.snapshot(0.0)
    in_lidar = cuboids_to_frame(snap.cuboids, invert(T_LIDAR))
    return world, snap, in_lidar


@pytest.fixture(scope="session")
def scene():
    world, snap, cub = _world()
    sweep = cast_sweep(world, 0.0, T_LIDAR, math.pi, LidarConfig(), np.random.default_rng(0))
    det = GeometricDetector()
    boxes = det(sweep.points)
    return {"sweep": sweep, "snap": snap, "cub": cub, "boxes": boxes, "diag": det.last_diagnostics}


def test_sim_scene_every_car_found_once_and_adjacent_cars_separated(scene):
    snap, cub, boxes = scene["snap"], scene["cub"], scene["boxes"]
    cars = cub[snap.kinds == VEHICLE, :5]
    counts = count_points_per_object(scene["sweep"])
    assert all(counts.get(int(i), 0) > 50 for i in snap.ids[snap.kinds == VEHICLE])
    iou = rotated_iou(cars, boxes[:, :5])
    assert (iou.max(axis=1) > 0.6).all(), iou.max(axis=1)
    # one box per car: the two cars 1 m apart (either way) are not merged into one box
    assert len(set(iou.argmax(axis=1).tolist())) == len(cars)
    assert ((iou > 0.1).sum(axis=0) <= 1).all()
    assert ((boxes[:, 5] >= 0) & (boxes[:, 5] <= 1)).all()
    assert (boxes[:, 2] >= boxes[:, 3]).all() and (np.abs(boxes[:, 4]) <= math.pi / 2).all()


def test_sim_scene_guardrail_pole_and_wall_rejected(scene):
    snap, cub, boxes, diag = scene["snap"], scene["cub"], scene["boxes"], scene["diag"]
    others = cub[snap.kinds != VEHICLE, :5]
    assert len(boxes) == int((snap.kinds == VEHICLE).sum())
    assert rotated_iou(others, boxes[:, :5]).max() == 0.0
    assert diag["too_low"] >= 1        # the guardrail (0.75 m)
    assert diag["too_small"] >= 1      # the pole
    assert diag["too_long"] >= 1       # the wall (the top beam reaches only ~2.6 m up it)


def test_guardrail_and_pole_rejected_from_synthetic_points():
    rng = np.random.default_rng(6)
    rail = np.c_[rng.uniform(-10, 30, 3000), rng.normal(-5.0, 0.02, 3000), rng.uniform(0.3, 0.75, 3000) - H]
    pole = np.c_[rng.normal(8.0, 0.05, 400), rng.normal(3.0, 0.05, 400), rng.uniform(0.3, 4.0, 400) - H]
    tall_rail = rail.copy()
    tall_rail[:, 2] = rng.uniform(0.3, 1.6, 3000) - H    # a fence as tall as a car: too long instead
    for pts, reason in ((rail, "too_low"), (pole, "too_small"), (tall_rail, "too_long")):
        det = GeometricDetector()
        assert len(det(np.r_[ground_points(rng), pts])) == 0
        assert det.last_diagnostics[reason] == 1


@pytest.mark.parametrize("gap", [1.0, 2.5])
def test_wall_cut_into_pieces_by_parked_vans_is_rejected(gap):
    """A 2.5 m wall behind a row of parked vans: their shadows cut it into vehicle-sized faces,
    which must be recognised as one wall, while the vans (parked nose to tail with visible
    gaps) stay separate vehicles."""
    tab = ObjectTable()
    vans = [(x, 8.0, 5.2, 2.0, 0.0) for x in np.arange(-10.0, 30.0, 5.2 + gap)]
    for c in vans:
        tab.add(*c, 0.0, 2.6, VEHICLE, 0.5, VAN)
    tab.add_segmented(-40.0, 18.0, 50.0, 18.0, 0.3, 0.0, 2.5, WALL, 0.4, CONCRETE)
    world = StaticWorld(tab)
    cub = cuboids_to_frame(world.snapshot(0.0).cuboids, invert(T_LIDAR))
    sweep = cast_sweep(world, 0.0, T_LIDAR, math.pi, LidarConfig(), np.random.default_rng(1))
    det = GeometricDetector()
    boxes = det(sweep.points)
    iou = rotated_iou(cub[:, :5], boxes[:, :5])
    assert (iou[:len(vans)].max(axis=1) > 0.7).all()
    assert iou[len(vans):].max() == 0.0                    # no box on the wall
    assert det.last_diagnostics["wall_piece"] >= 2
    assert len(boxes) == len(vans)


def test_detector_is_reproducible(scene):
    again = detect_vehicles(scene["sweep"].points)
    assert np.array_equal(again, scene["boxes"])


def test_with_height_columns(scene):
    det = GeometricDetector(with_height=True)
    b = det(scene["sweep"].points)
    assert b.shape[1] == 8
    assert np.allclose(b[:, 6], -H, atol=0.05)                 # box bottom on the ground
    assert np.allclose(b[:, 7] - b[:, 6], 1.5, atol=0.1)        # the cars' 1.5 m roofs


# ----------------------------------------------------------------------------- TTA

def _expected_inverse(xy, k, mirrored):
    """Inverse of 'mirror then rotate by k quarter turns', written out independently."""
    a = -k * math.pi / 2
    x = math.cos(a) * xy[0] - math.sin(a) * xy[1]
    y = math.sin(a) * xy[0] + math.cos(a) * xy[1]
    return np.array([x, -y if mirrored else y])


def test_tta_maps_a_non_invariant_detectors_outputs_back():
    fixed = np.array([10.0, 2.0, 4.0, 1.5, 0.3, 0.9, -1.0, 0.5])   # a box at a fixed spot in its input frame

    def fake(points):
        return fixed[None].copy()

    pts = np.random.default_rng(0).normal(size=(50, 4))
    sets = run_tta(fake, pts)
    assert len(sets) == 8 == len(TTA_VARIANTS)
    for (k, m), s in zip(TTA_VARIANTS, sets, strict=True):
        assert s.shape == (1, 8)
        assert np.allclose(s[0, :2], _expected_inverse(fixed[:2], k, m), atol=1e-12)
        # the length axis is mapped the same way as a point
        d = _expected_inverse(fixed[:2] + [math.cos(0.3), math.sin(0.3)], k, m) - s[0, :2]
        assert yaw_err(s[0, 4], math.atan2(d[1], d[0])) < 1e-12
        assert np.allclose(s[0, 2:4], [4.0, 1.5]) and np.allclose(s[0, 5:], fixed[5:])
    assert len({(round(s[0, 0], 6), round(s[0, 1], 6)) for s in sets}) == 8


def test_tta_point_and_box_round_trip_for_an_equivariant_detector():
    rng = np.random.default_rng(7)
    pts = np.c_[rng.normal([8.0, 3.0], [2.0, 0.7], (300, 2)), rng.normal(size=(300, 2))]

    def centroid_box(p):   # equivariant: a box at the points' centroid along their main axis
        c = p[:, :2].mean(axis=0)
        w, v = np.linalg.eigh(np.cov((p[:, :2] - c).T))
        yaw = math.atan2(v[1, 1], v[0, 1])
        return np.array([[c[0], c[1], 4.0, 2.0, yaw, 1.0]])

    ref = centroid_box(pts)
    for variant, s in zip(TTA_VARIANTS, run_tta(centroid_box, pts), strict=True):
        assert np.allclose(s[0, :2], ref[0, :2], atol=1e-9)
        assert yaw_err(s[0, 4], ref[0, 4]) < 1e-9
        as_boxes = np.c_[augment_points(pts, variant)[:, :2], np.ones((300, 2)), np.zeros(300)]
        assert np.allclose(unaugment_boxes(as_boxes, variant)[:, :2], pts[:, :2], atol=1e-12)
        assert np.allclose(augment_points(pts, variant)[:, 2:], pts[:, 2:])   # z, intensity kept


def test_tta_geometric_detector_sets_agree_after_undoing(scene):
    det = GeometricDetector()
    pts = scene["sweep"].points
    sets = run_tta(det, pts)
    ref = sets[0]
    assert len(ref) >= 5
    for s in sets[1:]:
        assert len(s) == len(ref)
        iou = rotated_iou(ref[:, :5], s[:, :5])
        assert (iou.max(axis=1) > 0.999).all()             # exact up to float rounding
        assert np.allclose(np.sort(s[:, 5]), np.sort(ref[:, 5]), atol=1e-9)
    once = run_tta(det, pts, invariant=True)
    assert len(once) == 8 and all(o is once[0] for o in once)
    assert np.allclose(once[0], det(pts))


# ----------------------------------------------------------------------------- fusion

OBJECTS = np.array([[10.0, 3.0, 4.5, 1.8, 0.2], [25.0, -6.0, 4.8, 1.9, -1.0],
                    [15.0, 12.0, 4.4, 1.8, math.pi / 2 - 0.01]])   # the last straddles the yaw wrap


def _noisy_sets(rng, n_sets=8, objects=OBJECTS):
    sets = []
    for _ in range(n_sets):
        b = objects + rng.normal(0, 1, objects.shape) * [0.1, 0.1, 0.05, 0.03, 0.02]
        b[:, 4] = (b[:, 4] + math.pi / 2) % math.pi - math.pi / 2
        s = rng.uniform(0.5, 1.0, len(objects))
        sets.append(np.c_[b, s])
    return sets


def test_fusion_of_16_noisy_copies_gives_one_box_per_object_near_the_mean():
    rng = np.random.default_rng(8)
    sets = {"geometric": _noisy_sets(rng), "bev": _noisy_sets(rng)}
    fused = fuse_detections(sets)
    assert len(fused) == len(OBJECTS)
    pool = np.concatenate(sets["geometric"] + sets["bev"])
    for k in range(len(OBJECTS)):
        i = int(np.argmax(rotated_iou(OBJECTS[k:k + 1], fused.boxes)[0]))
        copies = pool[k::len(OBJECTS)]                      # this object's 16 copies
        w = copies[:, 5] / copies[:, 5].sum()
        assert np.allclose(fused.boxes[i, :2], (copies[:, :2] * w[:, None]).sum(0), atol=1e-9)
        assert np.allclose(fused.boxes[i, 2:4], (copies[:, 2:4] * w[:, None]).sum(0), atol=1e-9)
        ymean = 0.5 * math.atan2((w * np.sin(2 * copies[:, 4])).sum(), (w * np.cos(2 * copies[:, 4])).sum())
        assert yaw_err(fused.boxes[i, 4], ymean) < 1e-9
        assert yaw_err(fused.boxes[i, 4], OBJECTS[k, 4]) < 0.03          # not averaged across the wrap to ~0
        assert fused.n_sets[i] == 16 and fused.n_members[i] == 16
        assert fused.support[i].tolist() == [8, 8]
        assert fused.score[i] == pytest.approx(copies[:, 5].mean())
        prov = fused.provenance(i)
        assert prov["detectors"] == ["geometric", "bev"] and prov["variants"] == {"geometric": 8, "bev": 8}
    assert (np.diff(fused.score) <= 0).all()


def test_fusion_provenance_of_a_box_from_one_detector_and_few_variants():
    rng = np.random.default_rng(9)
    sets = {"geometric": _noisy_sets(rng), "bev": _noisy_sets(rng)}
    extra = np.array([[35.0, 20.0, 4.5, 1.8, 0.5, 0.9]])
    for v in range(3):
        sets["bev"][v] = np.r_[sets["bev"][v], extra + [0.05 * v, 0, 0, 0, 0, 0]]
    fused = fuse_detections(sets)
    assert len(fused) == 4
    i = int(np.argmax(rotated_iou(extra[:, :5], fused.boxes)[0]))
    assert fused.support[i].tolist() == [0, 3]
    assert fused.provenance(i)["detectors"] == ["bev"]
    assert fused.score[i] == pytest.approx(0.9 * 3 / 16)
    assert fused.score[i] == fused.score.min()
    assert len(fuse_detections(sets, FusionConfig(min_fused_score=0.2))) == 3


def test_fusion_invariant_detector_counts_as_8_sets(scene):
    det = GeometricDetector()
    sets = {"geometric": run_tta(det, scene["sweep"].points, invariant=True), "bev": [np.zeros((0, 6))] * 8}
    fused = fuse_detections(sets)
    assert len(fused) == len(scene["boxes"])
    assert (fused.support[:, 0] == 8).all() and (fused.support[:, 1] == 0).all()
    assert np.allclose(np.sort(fused.score), np.sort(scene["boxes"][:, 5]) * 0.5)


def test_soft_nms_threshold_only_decays_near_duplicates():
    a = np.array([10.0, 0.0, 4.0, 2.0, 0.0])
    dup = a + [0.1, 0, 0, 0, 0]            # IoU 0.95
    near = a + [0.33, 0, 0, 0, 0]          # IoU about 0.85
    iou_dup = rotated_iou(a[None], dup[None])[0, 0]
    iou_near = rotated_iou(a[None], near[None])[0, 0]
    assert iou_dup > 0.9 > iou_near > 0.8
    cfg = FusionConfig(merge_iou=0.97)     # keep the pair apart so the soft-NMS scores show
    f = fuse_detections({"d": [np.array([[*a, 0.9]]), np.array([[*dup, 0.8]])]}, cfg)
    assert len(f) == 2
    assert sorted(f.soft_nms_score) == pytest.approx(sorted([0.9, 0.8 * math.exp(-iou_dup ** 2 / 0.5)]))
    f = fuse_detections({"d": [np.array([[*a, 0.9]]), np.array([[*near, 0.8]])]}, cfg)
    assert sorted(f.soft_nms_score) == pytest.approx([0.8, 0.9])       # below 0.9: untouched
    # the linear variant decays the duplicate by (1 - IoU)
    f = fuse_detections({"d": [np.array([[*a, 0.9]]), np.array([[*dup, 0.8]])]},
                        FusionConfig(merge_iou=0.97, soft_nms_method="linear"))
    assert sorted(f.soft_nms_score) == pytest.approx(sorted([0.9, 0.8 * (1 - iou_dup)]))
    kept, s = soft_nms_rotated(np.array([a, dup, near]), np.array([0.9, 0.8, 0.7]), 0.9)
    assert s[list(kept).index(2)] == pytest.approx(0.7)


def test_fusion_rejects_bad_sets_and_handles_empty():
    assert len(fuse_detections({"a": [np.zeros((0, 6))] * 8, "b": [np.zeros((0,))] * 8})) == 0
    assert len(fuse_detections({})) == 0
    with pytest.raises(ValueError, match="scores in"):
        fuse_detections({"a": [np.array([[0, 0, 4, 2, 0, 1.5]])]})
    with pytest.raises(ValueError, match="shape"):
        fuse_detections({"a": [np.zeros((2, 5))]})


# ----------------------------------------------------------------------------- radar response

GRID = BEVGrid()


def test_auc_equals_one_minus_area_under_cdf():
    rng = np.random.default_rng(10)
    for n in (1, 7, 300):
        v = rng.beta(0.7, 2.0, n)
        auc = sorted_response_auc(v)
        t = np.linspace(0.0, 1.0, 200001)
        cdf = np.searchsorted(np.sort(v), t, side="right") / n
        assert auc == pytest.approx(1.0 - np.trapezoid(cdf, t), abs=2e-5)
        # the descending sorted curve integrated as a fine step function, x in [0, 1]
        x = np.linspace(0.0, 1.0, 200001)
        curve = np.sort(v)[::-1][np.minimum((x * n).astype(int), n - 1)]
        assert auc == pytest.approx(np.trapezoid(curve, x), abs=2e-5)
    assert sorted_response_auc([]) == 0.0


def _image(level_db: float, boxes, background_db: float = -60.0, enlarge: float = 1.2):
    """A BEV dB image at `background_db` with `level_db` on the pixels of the enlarged boxes."""
    img = np.full(GRID.shape, background_db, dtype=np.float32)
    rr, cc = np.meshgrid(np.arange(GRID.rows), np.arange(GRID.cols), indexing="ij")
    x, y = GRID.rc_to_xy(rr.ravel(), cc.ravel())
    inside = points_in_boxes(np.c_[x, y], np.asarray(boxes), scale=enlarge).any(axis=1)
    img.reshape(-1)[inside] = level_db
    return img


def test_auc_is_monotone_in_return_strength():
    box = np.array([[20.0, 5.0, 4.5, 1.8, 0.4]])
    strengths = [radar_response_auc(_image(lv, box), GRID, box, floor_db=-40.0)[0] for lv in (-50, -30, -15, -5, 0)]
    assert strengths[0] == 0.0 and strengths[-1] == pytest.approx(1.0)
    assert all(a < b for a, b in zip(strengths, strengths[1:], strict=False))
    assert strengths[2] == pytest.approx(25 / 40)
    # a return on the boundary ring (between the box and its 20 % enlargement) counts
    ring = _image(0.0, box) - _image(0.0, box, enlarge=1.0) - 60.0   # 0 dB only on the ring
    s12 = radar_response_auc(ring, GRID, box)[0]
    s10 = radar_response_auc(ring, GRID, box, enlarge=1.0)[0]
    assert s12 > 0.2 and s10 < 0.05


def test_box_pixels_match_polygon_and_quarter_turn():
    box = np.array([20.06, 5.03, 4.5, 1.8, 0.0])
    turned = np.array([20.06, 5.03, 4.5, 1.8, math.pi / 2])
    same = np.array([20.06, 5.03, 1.8, 4.5, 0.0])                  # the turned box, other labelling
    ids = np.arange(GRID.rows * GRID.cols, dtype=np.float64).reshape(GRID.shape)
    rr, cc = np.meshgrid(np.arange(GRID.rows), np.arange(GRID.cols), indexing="ij")
    x, y = GRID.rc_to_xy(rr.ravel(), cc.ravel())
    for b in (box, turned, np.array([12.37, -8.11, 4.5, 1.8, 0.7])):
        got = np.sort(box_pixel_values(ids, GRID, b, 1.2))
        poly = box_polygons(np.array([[*b[:2], 1.2 * b[2], 1.2 * b[3], b[4]]]))[0]
        want = np.sort(ids.reshape(-1)[shapely.contains_xy(poly, x, y)])
        assert np.array_equal(got, want)
        assert len(got) == pytest.approx(1.44 * b[2] * b[3] / GRID.resolution ** 2, rel=0.1)
    assert np.array_equal(np.sort(box_pixel_values(ids, GRID, turned)), np.sort(box_pixel_values(ids, GRID, same)))
    # the quarter turn transposes the footprint: rows (x) span the length at yaw 0, columns (y) at pi/2
    p_box = box_pixel_values(ids, GRID, box).astype(int)
    p_turn = box_pixel_values(ids, GRID, turned).astype(int)
    rows_box, cols_box = np.ptp(p_box // GRID.cols), np.ptp(p_box % GRID.cols)
    rows_turn, cols_turn = np.ptp(p_turn // GRID.cols), np.ptp(p_turn % GRID.cols)
    assert abs(rows_box - cols_turn) <= 1 and abs(cols_box - rows_turn) <= 1   # same up to pixel phase
    assert rows_box > 2 * cols_box and cols_turn > 2 * rows_turn


def test_auc_boxes_at_and_beyond_the_grid_edge():
    img = np.full(GRID.shape, -10.0, dtype=np.float32)            # uniform 0.75 after normalisation
    boxes = np.array([[0.3, 0.0, 4.5, 1.8, 0.0],      # straddles x = 0 (the radar's baseline)
                      [20.0, 39.5, 4.5, 1.8, 0.0],    # straddles the left edge
                      [39.9, -39.9, 4.5, 1.8, 0.8],   # the far right corner
                      [-10.0, 0.0, 4.5, 1.8, 0.0],    # behind the radar: outside
                      [20.0, 60.0, 4.5, 1.8, 0.0]])   # beyond the left edge
    s = radar_response_auc(img, GRID, boxes, floor_db=-40.0)
    assert s[:3] == pytest.approx([0.75] * 3)
    assert s[3] == 0.0 and s[4] == 0.0
    assert len(radar_response_auc(img, GRID, np.zeros((0, 6)))) == 0
    with pytest.raises(ValueError, match="shape"):
        radar_response_auc(img[:10], GRID, boxes)


def test_normalise_db_fixed_floor():
    v = normalise_db(np.array([-80.0, -40.0, -20.0, 0.0, 3.0, np.nan]), floor_db=-40.0)
    assert v.tolist() == [0.0, 0.0, 0.5, 1.0, 1.0, 0.0]


# ----------------------------------------------------------------------------- threshold

def _brute_f1(s, y, t):
    keep = s >= t
    tp = int((keep & y).sum())
    fp = int((keep & ~y).sum())
    fn = int(y.sum()) - tp
    return 0.0 if tp == 0 else 2 * tp / (2 * tp + fp + fn)


def test_pick_threshold_maximises_f1():
    rng = np.random.default_rng(11)
    y = rng.random(400) < 0.6
    s = np.clip(np.where(y, rng.normal(0.55, 0.12, 400), rng.normal(0.3, 0.12, 400)), 0, 1)
    thr = pick_threshold(s, y)
    best = max(_brute_f1(s, y, t) for t in np.r_[np.unique(s), np.linspace(0, 1, 2001)])
    assert _brute_f1(s, y, thr) == pytest.approx(best, abs=1e-12)
    assert 0.3 < thr < 0.55
    curve = f1_curve(s, y)
    assert curve["f1"].max() == pytest.approx(best)
    # a threshold between strengths: the next lower strength is dropped, the chosen one kept
    u = np.unique(s)
    j = int(np.searchsorted(u, thr))
    assert u[j - 1] < thr < u[j]


def test_pick_threshold_edge_cases():
    assert pick_threshold([0.2, 0.5, 0.9], [True, True, True]) == 0.0          # keep all
    assert pick_threshold([0.1, 0.2, 0.8, 0.9], [False, False, True, True]) == pytest.approx(0.5)
    # ties in F1 go to the lower threshold
    assert pick_threshold([0.1, 0.5, 0.9], [True, False, True]) == 0.0
    with pytest.raises(ValueError, match="true"):
        pick_threshold([0.1, 0.2], [False, False])
    with pytest.raises(ValueError, match="one is_true"):
        pick_threshold([0.1, 0.2], [True])


# ----------------------------------------------------------------------------- config

def test_config_defaults_and_keys():
    cfg = load_autolabel_config()
    assert cfg.fusion.soft_nms_iou == 0.9 and cfg.fusion.soft_nms_method == "gaussian"
    assert cfg.fusion.soft_nms_sigma == 0.5 and 0 < cfg.fusion.merge_iou < 1
    assert cfg.radar_filter.enlarge == 1.2 and cfg.radar_filter.floor_db < 0
    assert 0 <= cfg.radar_filter.auc_threshold <= 1
    assert cfg.geometric == GeometricDetectorConfig()          # the YAML states the defaults
    assert "pick_threshold" in DEFAULT_CONFIG_PATH.read_text()


def test_config_errors(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("fusion:\n  soft_nms_iou: 0.8\nradar_filter:\n  auc_threshold: 0.42\n")
    cfg = load_autolabel_config(p)
    assert cfg.fusion.soft_nms_iou == 0.8 and cfg.radar_filter.auc_threshold == 0.42
    assert cfg.geometric == GeometricDetectorConfig()
    p.write_text("fusion:\n  soft_nms_iuo: 0.8\n")
    with pytest.raises(ValueError, match="soft_nms_iuo"):
        load_autolabel_config(p)
    p.write_text("radar:\n  x: 1\n")
    with pytest.raises(ValueError, match="unknown sections"):
        load_autolabel_config(p)
    p.write_text("fusion:\n  soft_nms_method: box\n")
    with pytest.raises(ValueError, match="gaussian"):
        load_autolabel_config(p)
    with pytest.raises(FileNotFoundError):
        load_autolabel_config(tmp_path / "missing.yaml")


# ----------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("points, words", [
    (np.zeros((0, 4)), "empty"),
    (np.zeros(0), "empty"),
    (np.tile([5.0, 1.0, -1.0, 0.3], (500, 1)), "one spot"),
    (np.full((1000, 4), np.nan), "no finite"),
    (np.ones((100, 2)), "shape"),
    ([["a", "b", "c"]], "numeric"),
])
def test_bad_sweeps_give_no_boxes_and_a_warning(points, words, caplog):
    with caplog.at_level(logging.WARNING, logger=GEO_LOG):
        out = detect_vehicles(points)
        sets = run_tta(GeometricDetector(), points)
    assert out.shape == (0, 6)
    assert len(sets) == 8 and all(s.shape[0] == 0 for s in sets)
    assert any(words in r.getMessage() for r in caplog.records)
    assert len(fuse_detections({"geometric": sets, "bev": sets})) == 0


def test_partly_nan_sweep_drops_the_bad_points(scene, caplog):
    pts = scene["sweep"].points.astype(np.float64).copy()
    pts[::50, 1] = np.nan
    with caplog.at_level(logging.WARNING, logger=GEO_LOG):
        out = detect_vehicles(pts)
    assert any("non-finite" in r.getMessage() for r in caplog.records)
    assert len(out) == len(scene["boxes"])
    assert rotated_iou(out[:, :5], scene["boxes"][:, :5]).max(axis=1).min() > 0.8
