"""The label tool's drawing maths and panel text, without a browser: where the BEV image lands,
box outlines, the hotkey table, both file layouts, and the wire-protocol client against a live
server."""
from __future__ import annotations

import math

import numpy as np
import pytest
import viser.transforms as tf
from labeltool_fixtures import app_and_client

from db.engine import open_db
from labeltool import panels
from labeltool.controller import Controller
from labeltool.synthetic import write_fixture
from labeltool.view import above_ground, bev_rgb, box_segments, image_placement, wxyz_yaw, yaw_wxyz
from radar.grid import BEVGrid
from store.frame_files import FrameDataError, clear_cache, load_image, load_sweep


def test_image_pixels_land_on_their_grid_positions():
    grid = BEVGrid(0.25)
    pl = image_placement(grid.x_m, grid.y_m)
    rot = tf.SO3(np.array(pl.wxyz)).as_matrix()
    rows, cols = grid.shape
    for r, c in [(0, 0), (0, cols - 1), (rows - 1, 0), (37, 211)]:
        # viser draws an image with columns along its local +x and row 0 at local -y
        local = np.array([(c + 0.5) * pl.width_m / cols - pl.width_m / 2,
                          (r + 0.5) * pl.height_m / rows - pl.height_m / 2, 0.0])
        world = np.array(pl.position) + rot @ local
        assert world[:2] == pytest.approx((grid.x_m[r], grid.y_m[c]), abs=1e-9)
    assert np.linalg.det(rot) == pytest.approx(1.0)


def test_box_segments_have_edges_and_a_length_axis():
    box = np.array([[10.0, -3.0, 4.5, 1.8, 0.6]])
    seg, col = box_segments(box, [(1, 2, 3)])
    assert seg.shape == (5, 2, 3) and col.shape == (5, 2, 3) and (col == (1, 2, 3)).all()
    edges = np.linalg.norm(seg[:4, 1, :2] - seg[:4, 0, :2], axis=1)
    assert sorted(edges) == pytest.approx([1.8, 1.8, 4.5, 4.5], abs=1e-5)
    axis = seg[4, 1, :2] - seg[4, 0, :2]
    assert np.linalg.norm(axis) == pytest.approx(4.5, abs=1e-5)
    assert math.atan2(axis[1], axis[0]) == pytest.approx(0.6, abs=1e-6)
    assert seg[4].mean(axis=0)[:2] == pytest.approx((10.0, -3.0), abs=1e-5)


def test_yaw_quaternion_round_trip():
    for yaw in (-1.5, -0.3, 0.0, 0.7, 1.56):
        assert wxyz_yaw(yaw_wxyz(yaw)) == pytest.approx(yaw)


def test_contrast_and_ground_filter():
    img = np.full((4, 4), -60.0, np.float32)
    img[0, 0] = 0.0                   # a leakage pixel at 0 dB
    img[1:3, 1:3] = -25.0             # a vehicle 25 dB down
    rgb_wide = bev_rgb(img, 40.0)
    assert rgb_wide.shape == (4, 4, 3) and rgb_wide.dtype == np.uint8
    # the colour scale tops out near the 99.9th percentile, not at the lone 0 dB pixel
    assert rgb_wide[1, 1].sum() > bev_rgb(img, 40.0, top_db=0.0)[1, 1].sum()
    z = np.r_[np.full(90, -0.5), np.linspace(0.0, 1.5, 10)]
    assert above_ground(z).sum() == 10


def test_every_action_has_a_hotkey_clear_of_the_camera_keys():
    used = [(h.key, h.modifier) for h in panels.HOTKEYS]
    assert len(used) == len(set(used))
    camera = set("WASDQE") | {"arrowup", "arrowdown", "arrowleft", "arrowright"}
    assert not {k for k, m in used if m is None} & camera
    table = panels.hotkey_table()
    for h in panels.HOTKEYS:
        assert f"| {h.shown} | {h.label} |" in table
    assert {h.label for h in panels.HOTKEYS} >= {"Accept all", "Mark verified", "Undo", "Redo", "Fit box to LiDAR"}


def test_both_file_layouts_load(tmp_path):
    for layout in ("build", "store"):
        fx = write_fixture(tmp_path / layout / "r.db", tmp_path / layout / "data", n_frames=1, n_points=500,
                           layout=layout)
        c = Controller(open_db(fx.db_url))
        s = c.session("ana")
        s.open_first()
        img = load_image(s.frame.files, "img-fft")
        assert img.image.shape == (160, 320) and img.x_m[0] == pytest.approx(39.875)
        assert load_sweep(s.frame.files).shape == (500, 3)
        c.engine.dispose()
    # a build-layout image whose shape does not fit the drive's grid is refused
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((100, 320), np.float32))
    files = s.frame.files
    broken = files.__class__(files.frame_id, files.data_dir, {**files.paths, "img-fft": bad},
                             {**files.sha256, "img-fft": None}, 0.25)
    clear_cache()
    with pytest.raises(FrameDataError, match="does not match"):
        load_image(broken, "img-fft")


def test_headless_client_drives_the_app(tmp_path):
    with app_and_client(tmp_path) as (app, client):
        t0 = client.trigger("Accept all")
        client.wait_for_text("accepted 3 box(es)", after=t0, timeout=10)
        t1 = client.click("Mark verified")
        client.wait_for_text("t = 100.50 s", after=t1, timeout=10)     # the next frame is shown
        ui = next(iter(app.clients.values()))
        assert ui.session.frame.index == 1 and ui.session.saved_actions == 2
