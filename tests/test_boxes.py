"""Oriented-box geometry: IoU against shapely, normalisation, NMS/soft-NMS, points, transforms."""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from geometry.boxes import (
    box_areas,
    box_corners,
    box_polygons,
    boxes_range_azimuth,
    enlarge_boxes,
    mirror_boxes_y,
    mirror_points_y,
    nms_rotated,
    normalize_boxes,
    points_in_boxes,
    rotate_boxes_90,
    rotate_points_90,
    rotated_iou,
    rotated_iou_pairs,
    soft_nms_rotated,
    transform_boxes,
    validate_boxes,
)
from geometry.frames import Pose2D

# ----------------------------------------------------------------------------- references

def shapely_poly(b):
    """Independent rectangle construction (shapely affinity), not box_corners."""
    from shapely import affinity
    cx, cy, ln, w, yaw = map(float, b)
    r = shapely.box(-ln / 2, -w / 2, ln / 2, w / 2)
    r = affinity.rotate(r, yaw, origin=(0, 0), use_radians=True)
    return affinity.translate(r, cx, cy)


def shapely_iou(a, b):
    pa, pb = shapely_poly(a), shapely_poly(b)
    inter = pa.intersection(pb).area
    return inter / (pa.area + pb.area - inter)


def shapely_iou_matrix(A, B):
    return np.array([[shapely_iou(a, b) for b in B] for a in A]).reshape(len(A), len(B))


def random_boxes(rng, n, spread=3.0, size_lo=0.05, size_hi=6.0, yaw_span=10.0):
    return np.c_[rng.uniform(-spread, spread, (n, 2)),
                 np.exp(rng.uniform(np.log(size_lo), np.log(size_hi), (n, 2))),
                 rng.uniform(-yaw_span, yaw_span, n)]


# ----------------------------------------------------------------------------- IoU

def test_rotated_iou_matches_shapely_on_random_boxes():
    rng = np.random.default_rng(1)
    a, b = random_boxes(rng, 120), random_boxes(rng, 90)
    got = rotated_iou(a, b)
    want = shapely_iou_matrix(a, b)
    assert got.shape == (120, 90) and got.dtype == np.float64
    assert (want > 0).mean() > 0.1  # the sample really exercises overlaps
    np.testing.assert_allclose(got, want, atol=1e-9)
    np.testing.assert_allclose(rotated_iou(b, a), got.T, atol=1e-12)


def test_rotated_iou_matches_shapely_near_equal_boxes():
    """Perturbations of one box: nearly coincident edges and corners, the numerically hard regime."""
    rng = np.random.default_rng(2)
    base = np.array([5.0, -3.0, 4.5, 1.8, 0.7])
    a = base + rng.normal(0, 1, (150, 5)) * np.array([1e-3, 1e-3, 1e-3, 1e-3, 1e-3])
    a[::3, 4] += math.pi  # same rectangles, flipped
    got = rotated_iou(a, base[None])
    want = shapely_iou_matrix(a, base[None])
    np.testing.assert_allclose(got, want, atol=1e-9)


box_st = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(0.01, 8), st.floats(0.01, 8),
                   st.floats(-7, 7))


@settings(max_examples=300, deadline=None)
@given(box_st, box_st)
def test_rotated_iou_property_matches_shapely(a, b):
    got = rotated_iou(np.array([a]), np.array([b]))[0, 0]
    assert got == pytest.approx(shapely_iou(a, b), abs=1e-9)
    assert 0.0 <= got <= 1.0
    assert rotated_iou_pairs(np.array([a]), np.array([b]))[0] == pytest.approx(got, abs=1e-15)


@settings(max_examples=200, deadline=None)
@given(box_st, st.integers(-2, 2), st.integers(-2, 2), st.sampled_from([0.0, math.pi / 2, math.pi, -math.pi / 2]),
       st.sampled_from([0.5, 1.0, 2.0]))
def test_rotated_iou_degenerate_configurations(a, i, j, dyaw, scale):
    """Boxes offset by multiples of half their sizes along a's axes, rotated by multiples of
    90 deg: collinear edges, corners on edges, coincident vertices."""
    cx, cy, ln, w, yaw = a
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = 0.5 * i * ln, 0.5 * j * w
    b = (cx + c * u - s * v, cy + s * u + c * v, ln * scale, w, yaw + dyaw)
    got = rotated_iou(np.array([a]), np.array([b]))[0, 0]
    assert got == pytest.approx(shapely_iou(a, b), abs=1e-9)


@pytest.mark.parametrize("yaw", [0.0, 0.3, -1.2, math.pi / 2, -math.pi / 2, math.pi, 2.5])
def test_identical_boxes_iou_one(yaw):
    b = np.array([[12.0, -7.0, 4.6, 1.9, yaw]])
    assert rotated_iou(b, b)[0, 0] == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 0.4, math.pi / 2, -2.0])
def test_shared_edges(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    a = np.array([[1.0, 2.0, 4.0, 2.0, yaw]])
    side = np.array([[1.0 - 2.0 * s, 2.0 + 2.0 * c, 4.0, 2.0, yaw]])     # touches along a long edge
    end = np.array([[1.0 + 4.0 * c, 2.0 + 4.0 * s, 4.0, 2.0, yaw]])      # touches along a short edge
    half = np.array([[1.0 + 2.0 * c, 2.0 + 2.0 * s, 4.0, 2.0, yaw]])     # overlaps by half its length
    assert rotated_iou(a, side)[0, 0] == pytest.approx(0.0, abs=1e-12)
    assert rotated_iou(a, end)[0, 0] == pytest.approx(0.0, abs=1e-12)
    assert rotated_iou(a, half)[0, 0] == pytest.approx(1.0 / 3.0, abs=1e-12)
    # Sharing part of an edge from inside: a 2x1 box flush with a's side, inside a.
    inner = np.array([[1.0 - 0.5 * s, 2.0 + 0.5 * c, 2.0, 1.0, yaw]])
    assert rotated_iou(a, inner)[0, 0] == pytest.approx(2.0 / 8.0, abs=1e-12)


def test_containment_and_inscribed_diamond():
    big = np.array([[0.0, 0.0, 10.0, 6.0, 0.3]])
    small = np.array([[0.5, -0.2, 2.0, 1.0, 1.1]])
    assert rotated_iou(big, small)[0, 0] == pytest.approx(2.0 / 60.0, abs=1e-12)
    # A diamond whose four corners lie exactly on the square's edges.
    square = np.array([[0.0, 0.0, 2.0, 2.0, 0.0]])
    diamond = np.array([[0.0, 0.0, math.sqrt(2), math.sqrt(2), math.pi / 4]])
    assert rotated_iou(square, diamond)[0, 0] == pytest.approx(0.5, abs=1e-12)
    # Same square rotated 45 deg: a regular octagon, compare with shapely.
    rot = np.array([[0.0, 0.0, 2.0, 2.0, math.pi / 4]])
    assert rotated_iou(square, rot)[0, 0] == pytest.approx(shapely_iou(square[0], rot[0]), abs=1e-12)


def test_tiny_and_far_boxes():
    tiny = np.array([[3.0, 4.0, 1e-3, 1e-3, 0.2]])
    shifted = tiny.copy()
    shifted[0, 0] += 0.5e-3 * math.cos(0.2)
    shifted[0, 1] += 0.5e-3 * math.sin(0.2)
    assert rotated_iou(tiny, shifted)[0, 0] == pytest.approx(1.0 / 3.0, abs=1e-9)
    assert rotated_iou(tiny, tiny)[0, 0] == pytest.approx(1.0, abs=1e-9)
    far = np.array([[1e5, -1e5, 4.0, 2.0, 0.1]])
    assert rotated_iou(tiny, far)[0, 0] == 0.0
    # Overlapping boxes far from the origin keep full precision.
    far2 = far.copy()
    far2[0, 0] += 2.0 * math.cos(0.1)
    far2[0, 1] += 2.0 * math.sin(0.1)
    assert rotated_iou(far, far2)[0, 0] == pytest.approx(1.0 / 3.0, abs=1e-9)


def test_yaw_wrap_pi_and_width_greater_than_length():
    a = np.array([[2.0, 1.0, 4.6, 1.9, math.pi / 2 - 1e-12]])
    b = np.array([[2.0, 1.0, 4.6, 1.9, -math.pi / 2]])
    assert rotated_iou(a, b)[0, 0] == pytest.approx(1.0, abs=1e-9)
    c = np.array([[2.0, 1.0, 4.6, 1.9, 0.4 + math.pi]])
    d = np.array([[2.0, 1.0, 4.6, 1.9, 0.4]])
    assert rotated_iou(c, d)[0, 0] == pytest.approx(1.0, abs=1e-12)
    e = np.array([[2.0, 1.0, 1.9, 4.6, 0.4 + math.pi / 2]])   # width > length, same rectangle
    assert rotated_iou(e, d)[0, 0] == pytest.approx(1.0, abs=1e-12)
    # Slightly different yaw across the wrap: equals the small-rotation IoU.
    f = np.array([[0.0, 0.0, 4.0, 1.0, math.pi / 2 - 0.01]])
    g = np.array([[0.0, 0.0, 4.0, 1.0, -math.pi / 2 + 0.01]])
    assert rotated_iou(f, g)[0, 0] == pytest.approx(shapely_iou(f[0], g[0]), abs=1e-12)
    assert rotated_iou(f, g)[0, 0] < 0.99


def test_iou_empty_and_pairs():
    rng = np.random.default_rng(3)
    a = random_boxes(rng, 40)
    assert rotated_iou(a, np.zeros((0, 5))).shape == (40, 0)
    assert rotated_iou([], a).shape == (0, 40)
    b = random_boxes(rng, 40)
    np.testing.assert_allclose(rotated_iou_pairs(a, b), np.diag(rotated_iou(a, b)), atol=1e-15)
    with pytest.raises(ValueError, match="as many"):
        rotated_iou_pairs(a, b[:3])


# ----------------------------------------------------------------------------- validation, normalisation

def test_validate_boxes_errors():
    ok = np.array([[0, 0, 2, 1, 0.0]])
    assert validate_boxes(ok).dtype == np.float64
    assert validate_boxes([]).shape == (0, 5)
    with pytest.raises(ValueError, match=r"shape \(N, 5\)"):
        validate_boxes(np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"shape"):
        validate_boxes(np.zeros(5) + 1)
    with pytest.raises(ValueError, match="non-finite"):
        validate_boxes([[0, np.nan, 2, 1, 0]])
    with pytest.raises(ValueError, match="non-finite"):
        rotated_iou([[0, 0, 2, 1, np.inf]], ok)
    with pytest.raises(ValueError, match="positive"):
        validate_boxes([[0, 0, 0.0, 1, 0]])
    with pytest.raises(ValueError, match="positive"):
        rotated_iou(ok, [[0, 0, 2, -1, 0]])
    with pytest.raises(ValueError, match=r"shape \(N, 5\)"):
        rotated_iou(np.zeros((2, 6)) + 1, ok)          # scores must be sliced off explicitly
    assert validate_boxes(np.ones((2, 6)), allow_extra=True).shape == (2, 6)


def test_normalize_boxes():
    rng = np.random.default_rng(4)
    b = random_boxes(rng, 500, yaw_span=50.0)
    n = normalize_boxes(b)
    assert (n[:, 2] >= n[:, 3]).all()
    assert (n[:, 4] >= -math.pi / 2).all() and (n[:, 4] < math.pi / 2).all()
    np.testing.assert_allclose(normalize_boxes(n), n, atol=1e-15)        # idempotent
    np.testing.assert_allclose(rotated_iou_pairs(b, n), 1.0, atol=1e-9)   # same rectangles
    np.testing.assert_allclose(box_areas(n), box_areas(b))
    edge = normalize_boxes([[0, 0, 4, 2, math.pi / 2], [0, 0, 4, 2, -math.pi / 2], [0, 0, 2, 4, 0.0],
                            [0, 0, 4, 2, -1e-17], [0, 0, 4, 2, 3 * math.pi / 2]])
    np.testing.assert_allclose(edge[:, 4], [-math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0, -math.pi / 2], atol=1e-15)
    np.testing.assert_allclose(edge[2, 2:4], [4, 2])
    extra = normalize_boxes([[0, 0, 1, 3, 0, 0.75]])
    assert extra.shape == (1, 6) and extra[0, 5] == 0.75 and extra[0, 2] == 3


def test_box_corners_ccw_and_polygons():
    rng = np.random.default_rng(5)
    b = random_boxes(rng, 50)
    c = box_corners(b)
    assert c.shape == (50, 4, 2)
    x, y = c[..., 0], c[..., 1]
    signed = 0.5 * (x * np.roll(y, -1, 1) - np.roll(x, -1, 1) * y).sum(1)
    np.testing.assert_allclose(signed, b[:, 2] * b[:, 3], rtol=1e-12)    # positive: CCW
    for poly, bb in zip(box_polygons(b), b, strict=True):
        ref = shapely_poly(bb)
        assert poly.symmetric_difference(ref).area < 1e-9
    np.testing.assert_allclose(c.mean(1), b[:, :2], atol=1e-12)


# ----------------------------------------------------------------------------- NMS

def brute_nms(boxes, scores, thr):
    order = sorted(range(len(boxes)), key=lambda i: -scores[i])
    keep = []
    for i in order:
        if all(shapely_iou(boxes[i], boxes[k]) <= thr for k in keep):
            keep.append(i)
    return keep


def test_nms_hand_case():
    boxes = np.array([[0, 0, 4, 2, 0], [0.2, 0, 4, 2, 0.05], [4, 0, 4, 2, 0],   # 2 touches 0 only
                      [10, 10, 4, 2, 1.0], [10.0, 10.5, 4, 2, 1.0]])
    scores = np.array([0.9, 0.95, 0.5, 0.3, 0.8])
    keep = nms_rotated(boxes, scores, 0.0001)
    # 1 beats 0; 2 touches 0 but overlaps 1 (shifted 0.2 m) -> suppressed; 4 beats 3.
    assert keep.tolist() == [1, 4]
    keep_hi = nms_rotated(boxes, scores, 0.99)
    assert keep_hi.tolist() == [1, 0, 4, 2, 3]
    touching = np.array([[0, 0, 4, 2, 0], [4, 0, 4, 2, 0]])
    assert sorted(nms_rotated(touching, [0.5, 0.6], 0.0001).tolist()) == [0, 1]
    assert nms_rotated(np.zeros((0, 5)), [], 0.5).tolist() == []
    with pytest.raises(ValueError, match="one score per box"):
        nms_rotated(boxes, scores[:2], 0.5)


def test_nms_matches_brute_force():
    rng = np.random.default_rng(6)
    for _trial in range(5):
        boxes = random_boxes(rng, 40, spread=6.0, size_lo=0.5, size_hi=4.0)
        scores = rng.uniform(0, 1, 40)
        for thr in (0.0001, 0.3, 0.7):
            assert nms_rotated(boxes, scores, thr).tolist() == brute_nms(boxes, scores, thr)


# ----------------------------------------------------------------------------- soft-NMS

def brute_soft_nms(boxes, scores, thr, sigma, method, min_score):
    s = list(map(float, scores))
    remaining = [i for i in range(len(boxes)) if s[i] >= min_score]
    kept, ks = [], []
    while remaining:
        i = max(remaining, key=lambda k: (s[k], -k))
        remaining.remove(i)
        kept.append(i)
        ks.append(s[i])
        for k in list(remaining):
            ov = shapely_iou(boxes[i], boxes[k])
            if ov > thr:
                s[k] *= (1 - ov) if method == "linear" else math.exp(-ov * ov / sigma)
                if s[k] < min_score:
                    remaining.remove(k)
    return kept, ks


def test_soft_nms_hand_case():
    a = np.array([0.0, 0.0, 4.0, 2.0, 0.0])
    half = np.array([2.0, 0.0, 4.0, 2.0, 0.0])        # IoU 1/3 with a
    dup = np.array([0.1, 0.0, 4.0, 2.0, 0.0])         # IoU 3.9/4.1 with a
    far = np.array([20.0, 0.0, 4.0, 2.0, 0.0])
    boxes = np.stack([a, half, dup, far])
    scores = np.array([0.9, 0.8, 0.85, 0.1])
    iou_dup = 3.9 / 4.1
    kept, new = soft_nms_rotated(boxes, scores, iou_threshold=0.9, method="linear")
    assert kept.tolist() == [0, 1, 3, 2]
    np.testing.assert_allclose(new, [0.9, 0.8, 0.1, 0.85 * (1 - iou_dup)])
    kept, new = soft_nms_rotated(boxes, scores, iou_threshold=0.9, sigma=0.5)
    assert kept.tolist() == [0, 1, 2, 3]                  # 0.85 * 0.164 = 0.139 still beats 0.1
    np.testing.assert_allclose(new, [0.9, 0.8, 0.85 * math.exp(-iou_dup ** 2 / 0.5), 0.1])
    # Threshold 0: every overlapping box decays (Bodla's Gaussian); half overlaps dup too.
    kept, new = soft_nms_rotated(boxes, scores, iou_threshold=0.0, sigma=0.5)
    assert new[0] == 0.9 and kept[0] == 0
    assert set(kept.tolist()) == {0, 1, 2, 3}
    assert new[kept.tolist().index(1)] < 0.8 * math.exp(-(1 / 3) ** 2 / 0.5) + 1e-12
    # score_threshold drops boxes decayed below it (and never keeps inputs below it).
    kept, _ = soft_nms_rotated(boxes, scores, iou_threshold=0.9, method="linear", score_threshold=0.15)
    assert kept.tolist() == [0, 1]
    with pytest.raises(ValueError, match="method"):
        soft_nms_rotated(boxes, scores, method="hard")


def test_soft_nms_matches_brute_force():
    rng = np.random.default_rng(7)
    # 16 noisy copies of 5 objects, like the auto-label fusion.
    objs = random_boxes(rng, 5, spread=15.0, size_lo=1.5, size_hi=5.0)
    boxes = np.repeat(objs, 16, axis=0) + rng.normal(0, 1, (80, 5)) * [0.15, 0.15, 0.1, 0.1, 0.05]
    scores = rng.uniform(0.2, 1.0, 80)
    for method, thr in (("gaussian", 0.9), ("linear", 0.9), ("gaussian", 0.0), ("linear", 0.5)):
        kept, new = soft_nms_rotated(boxes, scores, iou_threshold=thr, sigma=0.5, method=method)
        bk, bs = brute_soft_nms(boxes, scores, thr, 0.5, method, 1e-3)
        assert kept.tolist() == bk
        np.testing.assert_allclose(new, bs, rtol=1e-9)
        assert (np.diff(new) <= 1e-12).all()   # picked in descending decayed score


# ----------------------------------------------------------------------------- points

def test_points_in_boxes_matches_shapely():
    rng = np.random.default_rng(8)
    boxes = random_boxes(rng, 12, spread=4.0, size_lo=0.5, size_hi=5.0)
    pts = rng.uniform(-7, 7, (800, 2))
    got = points_in_boxes(pts, boxes)
    polys = [shapely_poly(b) for b in boxes]
    want = np.array([[p.contains(shapely.Point(q)) for p in polys] for q in pts])
    assert got.any() and got.shape == (800, 12)
    np.testing.assert_array_equal(got, want)
    big = points_in_boxes(pts, boxes, scale=1.2)
    polys12 = [shapely_poly(b) for b in enlarge_boxes(boxes, 1.2, 1.2)]
    want12 = np.array([[p.contains(shapely.Point(q)) for p in polys12] for q in pts])
    np.testing.assert_array_equal(big, want12)
    assert (big >= got).all() and big.sum() > got.sum()
    # Corners count as inside; extra point columns are ignored.
    corner = box_corners(boxes[:1])[0]
    centre = boxes[0, :2]
    near_in = centre + (corner - centre) * (1 - 1e-9)
    near_out = centre + (corner - centre) * (1 + 1e-9)
    assert points_in_boxes(np.c_[near_in, np.ones(4)], boxes[:1]).all()
    assert not points_in_boxes(near_out, boxes[:1]).any()


def test_enlarge_boxes():
    b = np.array([[1, 2, 4, 2, 0.3, 0.9]])
    e = enlarge_boxes(b, 1.2, 1.5)
    np.testing.assert_allclose(e, [[1, 2, 4.8, 3.0, 0.3, 0.9]])
    with pytest.raises(ValueError):
        enlarge_boxes(b, 0.0, 1.0)


# ----------------------------------------------------------------------------- transforms

def same_rectangles(a, b):
    np.testing.assert_allclose(rotated_iou_pairs(a[:, :5], b[:, :5]), 1.0, atol=1e-9)


def test_transform_round_trip_and_corners():
    rng = np.random.default_rng(9)
    b = normalize_boxes(random_boxes(rng, 60))
    pose = Pose2D(3.75, 0.85, 0.785)
    t = transform_boxes(b, pose)
    assert (t[:, 2] >= t[:, 3]).all() and (np.abs(t[:, 4]) <= math.pi / 2).all()
    np.testing.assert_allclose(transform_boxes(t, pose.inverse()), b, atol=1e-9)
    # The transformed rectangle is the transformed corner set.
    corners = box_corners(b).reshape(-1, 2)
    moved = pose.apply_xy(corners).reshape(-1, 4, 2)
    for poly, bb in zip(box_polygons(t), moved, strict=True):
        assert poly.symmetric_difference(shapely.Polygon(bb)).area < 1e-9
    np.testing.assert_allclose(transform_boxes(b, pose.matrix()), t, atol=1e-12)
    with pytest.raises(ValueError, match="Pose2D"):
        transform_boxes(b, np.eye(3))
    extra = transform_boxes(np.c_[b, np.arange(60.0)], pose)
    np.testing.assert_array_equal(extra[:, 5], np.arange(60.0))


def test_mirror_and_rotate_90():
    rng = np.random.default_rng(10)
    b = normalize_boxes(random_boxes(rng, 40))
    m = mirror_boxes_y(b)
    np.testing.assert_allclose(m[:, 1], -b[:, 1])
    np.testing.assert_allclose(mirror_boxes_y(m), b, atol=1e-12)
    mc = box_corners(b) * [1.0, -1.0]
    for poly, cc in zip(box_polygons(m), mc, strict=True):
        assert poly.symmetric_difference(shapely.Polygon(cc[::-1])).area < 1e-9
    for k in (-3, -1, 1, 2, 5):
        r = rotate_boxes_90(b, k)
        same_rectangles(r, transform_boxes(b, Pose2D(0.0, 0.0, k * math.pi / 2)))
        np.testing.assert_allclose(rotate_boxes_90(r, -k), b, atol=1e-12)
    np.testing.assert_allclose(rotate_boxes_90(b, 4), b, atol=1e-12)
    # Points and boxes transform consistently (the TTA contract).
    pts = rng.uniform(-5, 5, (300, 2))
    inside = points_in_boxes(pts, b)
    for k in range(4):
        np.testing.assert_array_equal(points_in_boxes(rotate_points_90(pts, k), rotate_boxes_90(b, k)), inside)
    np.testing.assert_array_equal(points_in_boxes(mirror_points_y(pts), m), inside)
    assert rotate_points_90(np.array([[1.0, 0.0, 7.0]]), 1).tolist() == [[0.0, 1.0, 7.0]]


def test_boxes_range_azimuth():
    r, az = boxes_range_azimuth([[3, 4, 2, 1, 0], [0, -2, 2, 1, 1], [10, 0, 4, 2, 0]])
    np.testing.assert_allclose(r, [5, 2, 10])
    np.testing.assert_allclose(az, [math.atan2(4, 3), -math.pi / 2, 0])


def test_geometry_modules_do_not_import_torch():
    code = ("import sys, detector, geometry.boxes, detector.metrics; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
