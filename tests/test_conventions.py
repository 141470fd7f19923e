"""The shared grid and frame conventions (DESIGN.md) behave as documented."""
import math

import numpy as np
import pytest

from geometry.angles import wrap_angle
from geometry.frames import Pose2D, apply, invert, pose_matrix
from radar.grid import BEVGrid, PolarGrid, polar_lookup


def test_default_grid_shape_and_pixel_centres():
    g = BEVGrid()
    assert g.shape == (160, 320)
    assert g.x_m[0] == pytest.approx(40 - 0.125)
    assert g.y_m[0] == pytest.approx(40 - 0.125)
    assert g.x_m[-1] == pytest.approx(0.125)
    assert g.y_m[-1] == pytest.approx(-40 + 0.125)
    assert BEVGrid(0.125).shape == (320, 640)


def test_xy_rc_round_trip_and_orientation():
    g = BEVGrid()
    r, c = g.xy_to_rc(np.array([39.875, 0.125]), np.array([39.875, -39.875]))
    np.testing.assert_allclose(r, [0, 159])
    np.testing.assert_allclose(c, [0, 319])
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 40, 100), rng.uniform(-40, 40, 100)
    x2, y2 = g.rc_to_xy(*g.xy_to_rc(x, y))
    np.testing.assert_allclose(x2, x)
    np.testing.assert_allclose(y2, y)


def test_bad_resolution_is_refused():
    with pytest.raises(ValueError, match="resolution"):
        BEVGrid(0.3)
    with pytest.raises(ValueError, match="positive"):
        BEVGrid(float("nan"))


def test_polar_grid_covers_bev_corners_and_lookup_points_at_the_right_cell():
    bev = BEVGrid()
    pol = PolarGrid.covering(bev)
    assert pol.range_m[-1] >= bev.max_range
    row, col = polar_lookup(bev, pol)
    assert row.shape == bev.shape and col.shape == bev.shape
    # pixel straight ahead at x ~ 20 m: azimuth 0 -> middle column, row = 20 / 0.15
    r, c = bev.xy_to_rc(20.125, 0.125)
    rr, cc = int(round(float(r))), int(round(float(c)))
    assert row[rr, cc] == pytest.approx(math.hypot(20.125, 0.125) / 0.15, rel=1e-5)
    step = pol.azimuth_rad[1] - pol.azimuth_rad[0]
    assert pol.azimuth_rad[int(round(float(col[rr, cc])))] == pytest.approx(math.atan2(0.125, 20.125), abs=step)
    # left edge pixel: azimuth positive (left)
    assert col[80, 0] > pol.n_azimuth / 2


def test_pose_round_trip_and_composition():
    t = pose_matrix(1.0, -2.0, 0.5, 0.01, -0.02, 0.7)
    pts = np.random.default_rng(1).normal(size=(20, 4))
    np.testing.assert_allclose(apply(invert(t), apply(t, pts)), pts, atol=1e-12)
    a, b = Pose2D(1, 2, 0.3), Pose2D(-0.5, 0.2, -1.2)
    xy = np.random.default_rng(2).normal(size=(5, 2))
    np.testing.assert_allclose(a.compose(b).apply_xy(xy), a.apply_xy(b.apply_xy(xy)), atol=1e-12)
    np.testing.assert_allclose(a.inverse().apply_xy(a.apply_xy(xy)), xy, atol=1e-12)
    assert Pose2D.from_matrix(a.matrix()) == pytest.approx(a)


def test_wrap_angle_range():
    a = np.linspace(-20, 20, 1001)
    w = wrap_angle(a)
    assert np.all(w >= -math.pi) and np.all(w < math.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-9)
    assert isinstance(wrap_angle(4.0), float)
