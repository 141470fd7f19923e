"""Issue 14, items 9 and 10 in the label tool: a stable radar colour scale per drive with a dB
colour bar, box colours apart from the LiDAR's and apart from each other for colour-blind
viewers, a legend over the canvas, and position ellipses that never shrink to a dot.

Colour distances are CIELAB (CIE 1976) under D65; colour-blindness is simulated with Machado,
Oliveira and Fernandes (2009) at severity 1, applied in linear sRGB.
"""
from __future__ import annotations

import itertools
import socket
import time

import numpy as np
import viser
from playwright.sync_api import sync_playwright

from db.engine import open_db
from geometry.uncertainty_shapes import MIN_ELLIPSE_SEMI_AXIS_M
from labeltool.app import LabelApp
from labeltool.legend import COLOUR_BAR_ID, LEGEND_ID, db_ticks, legend_html
from labeltool.synthetic import write_fixture
from labeltool.view import (
    PREDICTION_COLORS,
    SELECTED_COLOR,
    STATE_COLORS,
    SceneView,
    drive_top_db,
    lidar_lut,
    point_colors,
    prediction_drawing,
)
from labeltool.views import PredictionItem, PredictionLayer, PredictionView

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run"]

_CVD = {
    "protanopia": [[0.152286, 1.052583, -0.204868], [0.114503, 0.786281, 0.099216], [-0.003882, -0.048116, 1.051998]],
    "deuteranopia": [[0.367322, 0.860646, -0.227968], [0.280085, 0.672501, 0.047413], [-0.011820, 0.042940, 0.968881]],
    "tritanopia": [[1.255528, -0.076749, -0.178779], [-0.078411, 0.930809, 0.147602], [0.004733, 0.691367, 0.303900]],
}


def _linear(rgb) -> np.ndarray:
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _lab(rgb, vision: str | None = None) -> np.ndarray:
    """CIELAB of sRGB colours (..., 3), as seen with normal vision or a simulated deficiency."""
    lin = _linear(rgb)
    if vision is not None:
        lin = np.clip(lin @ np.asarray(_CVD[vision]).T, 0.0, 1.0)
    m = np.array([[0.4124564, 0.3575761, 0.1804375], [0.2126729, 0.7151522, 0.0721750],
                  [0.0193339, 0.1191920, 0.9503041]])
    xyz = lin @ m.T / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], -1)


def _delta(a, b, vision: str | None = None) -> float:
    return float(np.linalg.norm(_lab(a, vision) - _lab(b, vision)))


VISIONS = (None, *_CVD)
BOXES = {**STATE_COLORS, "selected": SELECTED_COLOR}


def test_box_colours_stay_apart_from_the_lidar_and_from_each_other():
    # Every box and prediction colour is >= 20 CIELAB units from every colour a LiDAR point can take.
    lidar = _lab(lidar_lut())
    assert (point_colors(np.linspace(-3, 4, 50))[:, None, :] == lidar_lut()[None]).all(-1).any(1).all()
    for name, c in {**BOXES, **PREDICTION_COLORS}.items():
        d = np.linalg.norm(lidar - _lab(c), axis=1).min()
        assert d >= 20.0, (name, c, d)
    # Box states pairwise apart for normal vision and the three dichromacies, predictions too.
    for group, least in ((BOXES, 15.0), (PREDICTION_COLORS, 25.0)):
        for (a, ca), (b, cb), v in itertools.product(group.items(), group.items(), VISIONS):
            if a < b:
                assert _delta(ca, cb, v) >= least, (a, b, v, _delta(ca, cb, v))
    # The missed-label ring is nothing like a pending (or any other) box.
    for (name, c), v in itertools.product(BOXES.items(), VISIONS):
        assert _delta(PREDICTION_COLORS["FN"], c, v) >= 25.0, (name, v)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_one_db_value_has_one_colour_on_every_frame_of_a_drive():
    """Two frames of one drive: the second has more bright targets, which moved each image's own
    99.9th percentile (the old colour top) by tens of dB. The same dB value must get the same
    colour on both, at every dynamic-range setting, and the range moves only the floor."""
    rng = np.random.default_rng(0)
    a = rng.uniform(-70.0, -40.0, (160, 320)).astype(np.float32)
    a.flat[rng.choice(a.size, 20, replace=False)] = -2.0
    b = a.copy()
    b.flat[rng.choice(b.size, 600, replace=False)] = -4.0
    same = a == b
    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        view = SceneView(server.scene)
        view.build()
        view.top_db = drive_top_db([a, b])
        scales = []
        view.on_scale = lambda top, r: scales.append((top, r))
        x_m, y_m = np.arange(160) * 0.25 + 0.125, np.arange(320) * 0.25 - 39.875
        for rng_db in (20.0, 30.0):
            view.set_image(a, x_m, y_m, rng_db)
            rgb_a = np.array(view._image.image)
            view.set_image(b, x_m, y_m, rng_db)
            rgb_b = np.array(view._image.image)
            assert (rgb_a[same] == rgb_b[same]).all()
        assert scales[0][0] == scales[-1][0] and [s[1] for s in scales] == [20.0, 20.0, 30.0, 30.0]
    finally:
        server.stop()
    # The colour bar's ticks are round dB values from the floor (top - range) to the top.
    ticks = db_ticks(-12.3, 30.0)
    assert ticks[0] >= -42.3 and ticks[-1] <= -12.3 and 4 <= len(ticks) <= 8
    assert all(f">{t:g}</span>" in legend_html(-12.3, 30.0) for t in ticks)


def _prediction(pid: int, sigma: float) -> PredictionView:
    return PredictionView(id=pid, model_run_id=1, cx=10.0, cy=2.0, length=4.5, width=1.8, yaw=0.3, score=0.9,
                          var_x=sigma ** 2, cov_xy=0.0, var_y=sigma ** 2, sigma_length=0.1, sigma_width=0.05,
                          sigma_yaw=0.02)


def test_a_small_ellipse_is_drawn_at_least_the_minimum_size():
    layer = PredictionLayer(1, (PredictionItem(_prediction(1, 0.1), "FP", None, 0.0, None),), ())
    seg, _ = prediction_drawing(layer).ellipses
    r = np.linalg.norm(seg[:, :, :2].reshape(-1, 2) - [10.0, 2.0], axis=1)
    assert r.min() >= MIN_ELLIPSE_SEMI_AXIS_M * 0.99          # the 1-sigma ring: 0.1 m drawn as 0.4 m
    assert r.max() >= 2 * MIN_ELLIPSE_SEMI_AXIS_M * 0.99      # the 2-sigma ring outside it


def test_legend_and_colour_bar_show_over_the_canvas(tmp_path):
    """The served page shows the legend in the canvas's bottom-left corner, with the colour bar's
    dB ticks for the drive's scale; moving the dynamic range moves the floor."""
    fx = write_fixture(tmp_path / "r.db", tmp_path / "data", n_drives=1, n_frames=3, n_points=500)
    engine = open_db(fx.db_url)
    port = _free_port()
    app = LabelApp(engine, port=port, annotator="ana")
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = browser.new_page(viewport={"width": 1200, "height": 800})
            page.goto(f"http://127.0.0.1:{port}/")
            page.locator(f"#{COLOUR_BAR_ID}").wait_for(timeout=60_000)
            box = page.locator(f"#{LEGEND_ID}").bounding_box()
            assert box is not None and box["x"] < 40 and box["y"] + box["height"] > 740
            text = page.locator(f"#{LEGEND_ID}").inner_text()
            for word in ("pending", "accepted", "rejected", "human-added", "selected", "TP", "FP",
                         "missed label", "0.8", "LiDAR", "Radar dB"):
                assert word in text, word
            ui = next(iter(app.clients.values()))
            top = ui.view.top_db
            assert top is not None and f"top {top:.1f}" in text and f"floor {top - 30:.1f}" in text
            ui._set_contrast(50.0)
            deadline = time.monotonic() + 20
            while f"floor {top - 50:.1f}" not in page.locator(f"#{LEGEND_ID}").inner_text():
                assert time.monotonic() < deadline, "the colour bar did not follow the dynamic range"
                time.sleep(0.2)
            browser.close()
    finally:
        app.stop()
        engine.dispose()
