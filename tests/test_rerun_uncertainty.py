"""Issue 14, item 10 in rerun: every prediction has a position ellipse, a heading wedge and a size
band that stay readable at the default zoom (geometry/uncertainty_shapes.py's display minimums),
even when its sigmas are as small as the detector's usual 0.1 m and 1 deg."""
from __future__ import annotations

import math

import numpy as np

from detector.rerun_view import CLASS_SIZE_BAND, ENTITY, FrameView, pixels_to_metres, read_entity_rows, write_recording
from geometry.uncertainty_shapes import MIN_BAND_HALF_WIDTH_M, MIN_ELLIPSE_SEMI_AXIS_M, MIN_WEDGE_HALF_ANGLE_RAD
from radar.grid import BEVGrid

PREDS = np.array([[15.0, 3.0, 4.5, 1.8, 0.2, 0.9], [25.0, -8.0, 4.6, 1.9, -0.4, 0.8], [30.0, 10.0, 4.0, 1.7, 1.0, 0.7]])
UNC = np.array([[0.1 ** 2, 0.0, 0.1 ** 2, 0.12, 0.04, math.radians(1.0)],      # the detector's usual sigmas
                [0.3 ** 2, 0.01, 0.2 ** 2, 0.6, 0.3, math.radians(8.0)],       # above every minimum
                [0.1 ** 2, 0.0, 0.1 ** 2, 0.0, 0.0, 0.0]])                      # no size or yaw doubt


def test_each_prediction_has_a_readable_ellipse_wedge_and_size_band(tmp_path):
    grid = BEVGrid()
    out = write_recording([FrameView(0, 0.0, grid=grid, preds=PREDS, pred_unc=UNC)], tmp_path / "r.rrd")
    ell = read_entity_rows(out, ENTITY["ellipse_1sigma"])[0]["LineStrips2D:strips"]
    wedges = read_entity_rows(out, ENTITY["yaw_wedge"])[0]["LineStrips2D:strips"]
    band = read_entity_rows(out, ENTITY["size_band"])[0]
    assert len(ell) == len(wedges) == len(PREDS) and len(band["LineStrips2D:strips"]) == 4 * len(PREDS)
    assert set(band["LineStrips2D:class_ids"]) == {CLASS_SIZE_BAND}
    radii_m = np.array(band["LineStrips2D:radii"]) * grid.resolution    # scene units: image pixels
    for i, (p, u) in enumerate(zip(PREDS, UNC, strict=True)):
        r = np.linalg.norm(pixels_to_metres(grid, np.array(ell[i])) - p[:2], axis=1)
        assert r.min() >= max(math.sqrt(min(u[0], u[2])), MIN_ELLIPSE_SEMI_AXIS_M) * 0.99
        w = pixels_to_metres(grid, np.array(wedges[i])) - p[:2]
        far = np.linalg.norm(w, axis=1) > 1e-6
        ang = (np.arctan2(w[far, 1], w[far, 0]) - p[4] + math.pi / 2) % math.pi - math.pi / 2
        assert ang.max() >= max(u[5], MIN_WEDGE_HALF_ANGLE_RAD) - 1e-4      # opens at least +-4 deg
        assert np.linalg.norm(w, axis=1).max() >= 0.5 * p[2] + 1.5             # its arc clears the box ends
        half = radii_m[4 * i: 4 * i + 4]
        want = [max(u[4] / 2, MIN_BAND_HALF_WIDTH_M), max(u[3] / 2, MIN_BAND_HALF_WIDTH_M)] * 2
        np.testing.assert_allclose(half, want, rtol=1e-5)                       # sides, ends, sides, ends
    text = read_entity_rows(out, ENTITY["info"])[0]["TextDocument:text"][0]
    assert "shapes drawn at least: ellipse 0.8 m across per sigma" in text
