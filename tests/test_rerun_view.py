"""Rerun recordings from synthetic FrameViews: uncertainty shapes, what the .rrd holds (read back
with rerun's own reader) and `rerun rrd verify`. The bundled web viewer drawing a recording in
headless Chromium is tested end to end in tests/test_view_cli.py (`radarlabel view --serve`)."""
from __future__ import annotations

import math
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from detector.metrics import match_frame
from detector.rerun_synthetic import synthetic_frames
from detector.rerun_view import (
    CLASS_FN,
    CLASS_FP,
    CLASS_IGNORED,
    CLASS_PRED,
    CLASS_TP,
    CLASS_TRUTH,
    CLASSES,
    ENTITY,
    ViewOptions,
    db_to_uint8,
    metres_to_pixels,
    pixels_to_metres,
    read_entity_rows,
    write_recording,
)
from geometry.uncertainty_shapes import (
    MIN_ELLIPSE_SEMI_AXIS_M,
    MIN_SIZE_M,
    covariance_ellipse,
    covariance_matrix,
    ellipse_axes,
    prediction_shapes,
    size_outlines,
    validate_uncertainty,
    yaw_wedge,
)
from radar.grid import BEVGrid

N_FRAMES = 6


def _rotated_cov(a: float, b: float, theta: float) -> np.ndarray:
    """Covariance with 1-sigma semi-axes a (along theta) and b, built independently of the code."""
    c, s = math.cos(theta), math.sin(theta)
    r = np.array([[c, -s], [s, c]])
    return r @ np.diag([a * a, b * b]) @ r.T


def _mahalanobis(pts: np.ndarray, centre: np.ndarray, cov: np.ndarray) -> np.ndarray:
    d = pts - centre
    return np.sqrt(np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d))


# ----------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("a,b,theta", [(2.0, 0.5, 0.3), (0.4, 0.4 * 0.999, -1.2), (3.0, 1.0, 1.5),
                                       (1.0, 0.2, -math.pi / 2 + 0.01), (0.05, 0.01, 2.8)])
@pytest.mark.parametrize("k", [1.0, 2.0])
def test_covariance_ellipse_matches_its_covariance(a, b, theta, k):
    centre = np.array([12.5, -3.0])
    cov = _rotated_cov(a, b, theta)
    poly = covariance_ellipse(centre, cov, k, n=64)
    assert poly.shape == (65, 2)
    assert np.array_equal(poly[0], poly[-1])                       # closed
    np.testing.assert_allclose(_mahalanobis(poly, centre, cov), k, rtol=1e-9)
    # Points evenly spaced in the ellipse parameter: their mean is the centre, their scatter
    # matrix is k^2 / 2 * cov (true for any n >= 3).
    pts = poly[:-1]
    np.testing.assert_allclose(pts.mean(axis=0), centre, atol=1e-12)
    np.testing.assert_allclose(np.cov(pts.T, bias=True), 0.5 * k * k * cov, rtol=1e-9, atol=1e-15)
    # The farthest point lies along the major axis at distance k * a.
    far = pts[np.argmax(np.linalg.norm(pts - centre, axis=1))] - centre
    assert np.linalg.norm(far) == pytest.approx(k * a, rel=2e-3)
    ang = math.atan2(far[1], far[0])
    diff = (ang - theta + math.pi / 2) % math.pi - math.pi / 2
    if a / b > 1.01:
        assert abs(diff) < 0.06                                    # within one 2*pi/64 step


@pytest.mark.parametrize("a,b,theta", [(2.0, 0.5, 0.3), (3.0, 1.0, 1.5), (1.0, 0.2, -1.4),
                                       (0.7, 0.3, 2.0), (1.0, 0.5, -math.pi / 2)])
def test_ellipse_axes_recover_rotation(a, b, theta):
    major, minor, angle = ellipse_axes(_rotated_cov(a, b, theta))
    assert major == pytest.approx(a, rel=1e-9)
    assert minor == pytest.approx(b, rel=1e-9)
    want = (theta + math.pi / 2) % math.pi - math.pi / 2
    assert -math.pi / 2 <= angle < math.pi / 2
    assert math.isclose(angle, want, abs_tol=1e-9) or math.isclose(abs(angle - want), math.pi, abs_tol=1e-9)


def test_ellipse_axes_isotropic_and_singular():
    assert ellipse_axes(np.eye(2) * 4.0) == (2.0, 2.0, 0.0)
    major, minor, angle = ellipse_axes(_rotated_cov(1.0, 0.0, 0.5))  # flat: a line segment
    assert (major, minor) == (pytest.approx(1.0), pytest.approx(0.0, abs=1e-7))
    assert angle == pytest.approx(0.5)
    flat = covariance_ellipse([0, 0], _rotated_cov(1.0, 0.0, 0.5), 2.0)
    assert np.isfinite(flat).all() and np.linalg.norm(flat, axis=1).max() == pytest.approx(2.0, rel=1e-3)


@pytest.mark.parametrize("cov,msg", [
    ([[1.0, 2.0], [2.0, 1.0]], "positive semi-definite"),
    ([[-1.0, 0.0], [0.0, 1.0]], "positive semi-definite"),
    ([[1.0, 0.3], [0.1, 1.0]], "symmetric"),
    ([[1.0, np.nan], [np.nan, 1.0]], "non-finite"),
    ([[1.0, 0.0, 0.0]], "shape"),
])
def test_covariance_validation(cov, msg):
    with pytest.raises(ValueError, match=msg):
        covariance_ellipse([0.0, 0.0], cov, 1.0)
    with pytest.raises(ValueError, match=msg):
        ellipse_axes(cov)


def test_shape_argument_validation():
    with pytest.raises(ValueError, match="k_sigma"):
        covariance_ellipse([0, 0], np.eye(2), 0.0)
    with pytest.raises(ValueError, match="centre"):
        covariance_ellipse([0, np.inf], np.eye(2), 1.0)
    with pytest.raises(ValueError, match="sigma_yaw"):
        yaw_wedge([0, 0, 4, 2, 0], float("nan"))
    with pytest.raises(ValueError, match="sigma_length"):
        size_outlines([0, 0, 4, 2, 0], -0.1, 0.1)
    with pytest.raises(ValueError, match="positive length"):
        size_outlines([0, 0, 0, 2, 0], 0.1, 0.1)
    with pytest.raises(ValueError, match="rows"):
        validate_uncertainty(np.zeros((2, 6)), 3)
    with pytest.raises(ValueError, match="negative sigma"):
        validate_uncertainty([[1, 0, 1, -0.1, 0.1, 0.1]], 1)
    with pytest.raises(ValueError, match="row 1 .*positive semi-definite"):
        validate_uncertainty([[1, 0, 1, 0.1, 0.1, 0.1], [1, 3, 1, 0.1, 0.1, 0.1]], 2)


def test_yaw_wedge_spans_plus_minus_sigma_on_both_ends():
    box = np.array([10.0, 5.0, 4.0, 2.0, 0.7])
    sig = 0.2
    w = yaw_wedge(box, sig, radius=3.0, n=9)
    assert w.shape == (2 * 9 + 3, 2)
    for i in (0, 10, 20):
        np.testing.assert_allclose(w[i], box[:2])                  # back through the centre
    arcs = np.vstack([w[1:10], w[11:20]]) - box[:2]
    np.testing.assert_allclose(np.linalg.norm(arcs, axis=1), 3.0)
    ang = np.arctan2(arcs[:, 1], arcs[:, 0])
    rel = (ang - box[4] + math.pi / 2) % math.pi - math.pi / 2     # angle to the length axis
    np.testing.assert_allclose(rel.min(), -sig, atol=1e-12)
    np.testing.assert_allclose(rel.max(), sig, atol=1e-12)
    fwd = np.cos(ang - box[4]) > 0
    assert fwd[:9].all() and not fwd[9:].any()                     # one fan on each end
    # Default radius reaches past the box's ends; a huge sigma is clipped to a half turn.
    assert np.linalg.norm(yaw_wedge(box, sig)[1] - box[:2]) == pytest.approx(3.0)
    wide = yaw_wedge(box, 10.0, radius=1.0, n=5) - box[:2]
    assert math.atan2(wide[1, 1], wide[1, 0]) == pytest.approx(box[4] - math.pi / 2)


def _edge_lengths(poly: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(poly, axis=0), axis=1)


def test_size_outlines_shrink_and_grow_by_one_sigma():
    box = np.array([20.0, -4.0, 4.5, 1.8, -0.4])
    inner, outer = size_outlines(box, 0.3, 0.2)
    assert inner.shape == outer.shape == (5, 2)
    assert np.array_equal(inner[0], inner[-1]) and np.array_equal(outer[0], outer[-1])
    np.testing.assert_allclose(sorted(_edge_lengths(inner)), [1.6, 1.6, 4.2, 4.2])
    np.testing.assert_allclose(sorted(_edge_lengths(outer)), [2.0, 2.0, 4.8, 4.8])
    np.testing.assert_allclose(inner[:4].mean(axis=0), box[:2])
    np.testing.assert_allclose(outer[:4].mean(axis=0), box[:2])
    d = outer[1] - outer[0]                                        # first edge runs along the length
    assert math.atan2(d[1], d[0]) == pytest.approx(box[4])
    tiny, _ = size_outlines(box, 10.0, 10.0)
    np.testing.assert_allclose(_edge_lengths(tiny), MIN_SIZE_M)


def test_prediction_shapes_per_box():
    boxes = np.array([[10.0, 0.0, 4.0, 2.0, 0.1, 0.9], [25.0, 8.0, 4.6, 1.9, -1.0, 0.6]])
    unc = np.array([[0.2, 0.05, 0.1, 0.3, 0.1, 0.05], [0.5, -0.2, 0.4, 0.2, 0.1, 0.2]])
    s = prediction_shapes(boxes, unc)
    assert len(s.ellipse_1sigma) == len(s.yaw_wedge) == len(s.size_outer) == 2
    for i in range(2):
        cov = covariance_matrix(*unc[i, :3])
        np.testing.assert_allclose(_mahalanobis(s.ellipse_2sigma[i], boxes[i, :2], cov), 2.0, rtol=1e-9)
        np.testing.assert_allclose(_mahalanobis(s.ellipse_1sigma[i], boxes[i, :2], cov), 1.0, rtol=1e-9)


# ----------------------------------------------------------------------------- conversions


def test_pixel_mapping_matches_the_grid():
    g = BEVGrid()
    # Top-left corner of the image is (x_max, +y_half); pixel (r, c)'s centre is (c + .5, r + .5).
    np.testing.assert_allclose(metres_to_pixels(g, [g.x_max, g.y_half]), [0.0, 0.0], atol=1e-5)
    r, c = 17, 203
    np.testing.assert_allclose(metres_to_pixels(g, [g.x_m[r], g.y_m[c]]), [c + 0.5, r + 0.5], atol=1e-4)
    # Forward is up (v decreases with x), left is left (u decreases with y).
    uv = metres_to_pixels(g, [[10.0, 0.0], [20.0, 0.0], [10.0, 5.0]])
    assert uv[1, 1] < uv[0, 1] and uv[2, 0] < uv[0, 0]
    pts = np.random.default_rng(1).uniform([0, -40], [40, 40], (50, 2))
    np.testing.assert_allclose(pixels_to_metres(g, metres_to_pixels(g, pts)), pts, atol=1e-4)


def test_db_to_uint8():
    img = np.array([[-200.0, -60.0, -30.0, 0.0, 3.0]])
    np.testing.assert_array_equal(db_to_uint8(img, -60.0), [[0, 0, 128, 255, 255]])
    assert db_to_uint8(img, -60.0).dtype == np.uint8
    with pytest.raises(ValueError, match="floor_db"):
        db_to_uint8(img, 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        db_to_uint8(np.array([[np.nan]]))


# ----------------------------------------------------------------------------- the recording


@pytest.fixture(scope="session")
def recording(tmp_path_factory):
    frames = synthetic_frames(N_FRAMES, seed=3)
    path = write_recording(frames, tmp_path_factory.mktemp("rrd") / "synthetic.rrd", iou_threshold=0.5)
    return path, frames


def _rows(path, entity):
    return [r for r in read_entity_rows(path, entity) if "frame" in r]


def test_recording_entities_and_timelines(recording):
    path, frames = recording
    for entity in ENTITY.values():
        rows = read_entity_rows(path, entity)
        assert rows, f"nothing logged at {entity}"
    radar = _rows(path, ENTITY["radar"])
    assert [r["frame"] for r in radar] == list(range(N_FRAMES))
    want_ns = [round(f.sensor_time * 1e9) for f in frames]
    assert [r["sensor_time"] for r in radar] == pytest.approx(want_ns, abs=1000)
    for key in ("pred", "gt", "ellipse_1sigma", "ellipse_2sigma", "yaw_wedge", "size_inner",
                "size_outer", "lidar", "gt_3d", "pred_3d", "tp", "fp", "fn", "sigma_position", "info"):
        assert [r["frame"] for r in _rows(path, ENTITY[key])] == list(range(N_FRAMES)), key
    # The annotation context defines every class id the strips use.
    ctx = read_entity_rows(path, "/")[0]["AnnotationContext:context"][0]
    ids = {c["class_id"] if "class_id" in c else c["info"]["id"] for c in ctx}
    assert {CLASS_TP, CLASS_FP, CLASS_FN, CLASS_TRUTH, CLASS_PRED} <= ids


def test_recording_strips_and_classes_per_frame(recording):
    path, frames = recording
    preds = _rows(path, ENTITY["pred"])
    gts = _rows(path, ENTITY["gt"])
    ell1 = _rows(path, ENTITY["ellipse_1sigma"])
    ell2 = _rows(path, ENTITY["ellipse_2sigma"])
    wedge = _rows(path, ENTITY["yaw_wedge"])
    tp = _rows(path, ENTITY["tp"])
    fp = _rows(path, ENTITY["fp"])
    fn = _rows(path, ENTITY["fn"])
    seen = set()
    for i, f in enumerate(frames):
        m = match_frame(f.gt_boxes, f.preds, 0.5)
        assert len(preds[i]["LineStrips2D:strips"]) == len(f.preds)
        assert len(gts[i]["LineStrips2D:strips"]) == len(f.gt_boxes)
        assert len(ell1[i]["LineStrips2D:strips"]) == len(ell2[i]["LineStrips2D:strips"]) == len(f.preds)
        assert len(wedge[i]["LineStrips2D:strips"]) == len(f.preds)
        assert all(len(s) == 5 for s in preds[i]["LineStrips2D:strips"])
        cls = np.array(preds[i]["LineStrips2D:class_ids"])
        np.testing.assert_array_equal(cls == CLASS_TP, m.tp)
        np.testing.assert_array_equal(cls == CLASS_FP, m.fp)
        np.testing.assert_array_equal(np.array(gts[i]["LineStrips2D:class_ids"]) == CLASS_FN, m.fn_mask)
        assert preds[i]["LineStrips2D:labels"] == [f"{s:.2f}" for s in f.preds[:, 5]]
        assert tp[i]["Scalars:scalars"] == [m.tp.sum()]
        assert fp[i]["Scalars:scalars"] == [m.fp.sum()]
        assert fn[i]["Scalars:scalars"] == [m.fn_mask.sum()]
        seen |= set(cls.tolist()) | set(gts[i]["LineStrips2D:class_ids"])
    assert {CLASS_TP, CLASS_FP, CLASS_FN, CLASS_TRUTH} <= seen       # the data exercises every colour


def _displayed(cov: np.ndarray) -> np.ndarray:
    """The covariance a displayed ellipse has: each semi-axis at least MIN_ELLIPSE_SEMI_AXIS_M."""
    lam, vec = np.linalg.eigh(cov)
    return vec @ np.diag(np.maximum(np.sqrt(np.maximum(lam, 0.0)), MIN_ELLIPSE_SEMI_AXIS_M) ** 2) @ vec.T


def test_logged_ellipses_match_covariance(recording):
    """The logged ellipses are the covariance's, with axes below the display minimum raised to it."""
    path, frames = recording
    grid = frames[0].grid
    for k, key in ((1.0, "ellipse_1sigma"), (2.0, "ellipse_2sigma")):
        rows = _rows(path, ENTITY[key])
        for i, f in enumerate(frames):
            for j, strip in enumerate(rows[i]["LineStrips2D:strips"]):
                xy = pixels_to_metres(grid, np.array(strip))[:-1]   # logged in pixels, float32
                cov = _displayed(covariance_matrix(*f.pred_unc[j, :3]))
                np.testing.assert_allclose(xy.mean(axis=0), f.preds[j, :2], atol=2e-3)
                np.testing.assert_allclose(np.cov(xy.T, bias=True), 0.5 * k * k * cov,
                                           rtol=2e-3, atol=2e-5)
                major, minor, angle = ellipse_axes(2.0 / (k * k) * np.cov(xy.T, bias=True))
                m0, n0, a0 = ellipse_axes(cov)
                assert (major, minor) == (pytest.approx(m0, rel=2e-3), pytest.approx(n0, rel=2e-3))
                dang = (angle - a0 + math.pi / 2) % math.pi - math.pi / 2
                assert abs(dang) < 1e-2 or m0 / n0 < 1.05


def test_logged_boxes_2d_and_3d_match_the_boxes(recording):
    path, frames = recording
    grid = frames[0].grid
    strips = _rows(path, ENTITY["pred"])
    boxes3d = _rows(path, ENTITY["pred_3d"])
    for i, f in enumerate(frames):
        for j, strip in enumerate(strips[i]["LineStrips2D:strips"]):
            xy = pixels_to_metres(grid, np.array(strip))
            np.testing.assert_allclose(sorted(_edge_lengths(xy)),
                                       sorted([f.preds[j, 2]] * 2 + [f.preds[j, 3]] * 2), atol=2e-3)
            np.testing.assert_allclose(xy[:4].mean(axis=0), f.preds[j, :2], atol=2e-3)
        q = np.array(boxes3d[i]["Boxes3D:quaternions"])
        yaw = 2 * np.arctan2(q[:, 2], q[:, 3])
        np.testing.assert_allclose(np.cos(yaw - f.preds[:, 4]), 1.0, atol=1e-5)
        np.testing.assert_allclose(np.array(boxes3d[i]["Boxes3D:half_sizes"])[:, :2], 0.5 * f.preds[:, 2:4], rtol=1e-5)


def test_recording_is_small_and_uint8(recording):
    path, frames = recording
    row = _rows(path, ENTITY["radar"])[0]
    fmt = row["Image:format"][0]
    h, w = frames[0].grid.shape
    assert (fmt["width"], fmt["height"]) == (w, h)
    assert len(row["Image:buffer"][0]) == h * w                     # one byte per pixel
    pts = _rows(path, ENTITY["lidar"])[0]["Points3D:positions"]
    assert len(pts) == len(frames[0].lidar_xyz)
    # Payload per frame: the uint8 image, float32 xyz + RGBA colour per point; the rest (boxes,
    # shapes, scalars, text, indices) is a few tens of kB.
    payload = h * w + (12 + 4) * len(pts)
    assert path.stat().st_size < N_FRAMES * (1.1 * payload + 40_000)


def test_rrd_verify_passes(recording):
    path, _ = recording
    rerun = Path(__import__("sys").executable).with_name("rerun")
    res = subprocess.run([str(rerun), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr[-2000:]


def test_frames_without_truth_or_predictions(tmp_path):
    base = synthetic_frames(3, seed=5)
    frames = [replace(base[0], gt_boxes=None),                               # no truth at all
              replace(base[1], preds=None, pred_unc=None, lidar_xyz=None, radar_image_db=None),
              replace(base[2], index=7, pred_unc=None)]
    path = write_recording(frames, tmp_path / "mixed.rrd", options=ViewOptions(jpeg_quality=80))
    preds = _rows(path, ENTITY["pred"])
    assert [r["frame"] for r in preds] == [0, 1, 7]
    assert set(preds[0]["LineStrips2D:class_ids"]) == {CLASS_PRED}          # unscored
    assert preds[1]["LineStrips2D:strips"] == []                           # cleared, not stale
    assert _rows(path, ENTITY["ellipse_1sigma"])[2]["LineStrips2D:strips"] == []
    assert [r["frame"] for r in _rows(path, ENTITY["tp"])] == [1, 7]         # no counts without truth
    fn = _rows(path, ENTITY["fn"])
    assert fn[0]["Scalars:scalars"] == [len(base[1].gt_boxes)]
    assert [r["frame"] for r in _rows(path, ENTITY["sigma_position"])] == [0]
    radar = read_entity_rows(path, ENTITY["radar"])
    assert any("EncodedImage:blob" in r for r in radar)                    # JPEG option


def test_bad_input_names_the_problem(tmp_path):
    f = synthetic_frames(1)[0]
    with pytest.raises(ValueError, match="no frames"):
        write_recording([], tmp_path / "a.rrd")
    bad = f.pred_unc.copy()
    bad[0, 1] = 10.0                                                       # cov_xy^2 > var_x var_y
    with pytest.raises(ValueError, match="frame 0 prediction uncertainty .*positive semi-definite"):
        write_recording([replace(f, pred_unc=bad)], tmp_path / "b.rrd")
    with pytest.raises(ValueError, match="does not match the BEV grid"):
        write_recording([replace(f, radar_image_db=np.zeros((10, 10)))], tmp_path / "c.rrd")
    with pytest.raises(ValueError, match="IoU threshold"):
        write_recording([f], tmp_path / "d.rrd", iou_threshold=0.0)
    with pytest.raises(ValueError, match="sensor_time"):
        write_recording([replace(f, sensor_time=float("nan"))], tmp_path / "e.rrd")
    assert not list(tmp_path.iterdir())                                    # no partial files left


def test_sensor_time_is_a_duration_timeline(recording):
    """Sensor clocks count from an arbitrary zero: the timeline is a duration, not a date."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    path, _ = recording
    types = set()
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        if "sensor_time" in rb.schema.names:
            types.add(rb.schema.field("sensor_time").type)
    assert types == {pa.duration("ns")}, types


def test_ignore_boxes_and_predictions_without_uncertainty(tmp_path):
    f = synthetic_frames(1, seed=2)[0]
    preds = f.preds.copy()
    unc = f.pred_unc.copy()
    unc[0] = np.nan                                   # the first prediction has no stored sigmas
    # The false alarm sits on an ignore box; a second ignore box lies behind the radar.
    ign = np.vstack([f.preds[-1:, :5], [[-12.0, 3.0, 4.5, 1.9, 0.2]]])
    path = write_recording([replace(f, pred_unc=unc, ignore_boxes=ign, description="drive x, id 7")],
                           tmp_path / "ign.rrd")
    cls = _rows(path, ENTITY["pred"])[0]["LineStrips2D:class_ids"]
    m = match_frame(f.gt_boxes, preds, 0.5, ign)
    assert cls[-1] == CLASS_IGNORED and m.ignored[-1] and not m.fp[-1]
    ig = _rows(path, ENTITY["ignore"])[0]
    assert len(ig["LineStrips2D:strips"]) == 1 and ig["LineStrips2D:class_ids"] == [CLASS_IGNORED]  # not drawn
    np.testing.assert_allclose(pixels_to_metres(f.grid, np.array(ig["LineStrips2D:strips"][0]))[:4].mean(axis=0),
                               ign[0, :2], atol=1e-3)
    assert len(_rows(path, ENTITY["ellipse_1sigma"])[0]["LineStrips2D:strips"]) == len(preds) - 1
    assert len(_rows(path, ENTITY["yaw_wedge"])[0]["LineStrips2D:strips"]) == len(preds) - 1
    want = np.sqrt(0.5 * (unc[1:, 0] + unc[1:, 2])).mean()
    assert _rows(path, ENTITY["sigma_position"])[0]["Scalars:scalars"][0] == pytest.approx(want)
    text = _rows(path, ENTITY["info"])[0]["TextDocument:text"][0]
    assert "drive x, id 7" in text and "ignored 1 at IoU 0.5" in text
    # The table lists every prediction by descending score with its class name and sigmas.
    table = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| #")]
    assert len(table) == len(preds)
    assert [float(line.split("|")[3]) for line in table] == sorted(np.round(preds[:, 5], 2), reverse=True)
    assert ({line.split("|")[2].strip() for line in table}
            <= {CLASSES[c][0] for c in (CLASS_TP, CLASS_FP, CLASS_IGNORED)})
    assert any("- | - | - | -" in line for line in table)
    bad = unc.copy()
    bad[1, 3] = np.nan                                # partly missing: an error, not a silent skip
    with pytest.raises(ValueError, match="frame 0 prediction uncertainty .*non-finite"):
        write_recording([replace(f, pred_unc=bad)], tmp_path / "bad.rrd")
