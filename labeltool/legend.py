"""The legend on the label tool's canvas: what each colour means, and the radar colour bar in dB.

One small box fixed to the bottom-left corner of the page (an HTML element the panel carries,
positioned over the canvas; clicks go through it): the box states, the predictions layer, the
ellipse scale, the LiDAR's grey height ramp and the radar image's colour bar with dB ticks for
the drive's scale (labeltool.drive_scale). Colours come from labeltool.view, so the legend is
drawn from the same tables as the scene. No viser import: `Legend` takes any handle with a
`content` attribute (viser's gui.add_html handle).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from geometry.uncertainty_shapes import MIN_ELLIPSE_SEMI_AXIS_M
from labeltool.view import IMAGE_COLORMAP, LIDAR_GREY, PREDICTION_COLORS, SELECTED_COLOR, STATE_COLORS, lidar_lut, lut

LEGEND_ID = "rl-legend"
COLOUR_BAR_ID = "rl-colour-bar"
_BOX_STATES = (("pending", "pending"), ("accepted", "accepted"), ("rejected", "rejected"),
               ("edited", "edited"), ("added", "human-added"))


def _rgb(c: tuple[int, int, int] | np.ndarray) -> str:
    return f"rgb({int(c[0])},{int(c[1])},{int(c[2])})"


def _swatch(c: tuple[int, int, int], dashed: bool = False) -> str:
    style = "dashed" if dashed else "solid"
    return (f'<span style="display:inline-block;width:16px;height:0;border-top:3px {style} {_rgb(c)};'
            f'vertical-align:middle;margin:0 3px 0 8px"></span>')


def _gradient(table: np.ndarray, stops: int = 11) -> str:
    idx = np.linspace(0, len(table) - 1, stops).round().astype(int)
    return "linear-gradient(to right," + ",".join(_rgb(table[i]) for i in idx) + ")"


def db_ticks(top_db: float, range_db: float) -> list[float]:
    """Round dB values for the colour bar's ticks between its floor and its top (4 to 8 of them)."""
    lo = top_db - range_db
    step = next(s for s in (1.0, 2.0, 5.0, 10.0, 20.0) if range_db / s <= 7)
    first = math.ceil(lo / step - 1e-9) * step
    return [float(v) for v in np.arange(first, top_db + 1e-9, step)]


def colour_bar_html(top_db: float, range_db: float) -> str:
    """The radar colour bar: the image's colour map from top - range (floor) to top, with ticks."""
    lo = top_db - range_db
    ticks = "".join(
        f'<span style="position:absolute;left:{100.0 * (v - lo) / range_db:.1f}%;top:12px;'
        f'transform:translateX(-50%)">{v:g}</span>'
        f'<span style="position:absolute;left:{100.0 * (v - lo) / range_db:.1f}%;top:8px;width:1px;height:4px;'
        f'background:#ddd"></span>'
        for v in db_ticks(top_db, range_db))
    return (f'<div>Radar dB (0 = frame max), floor {lo:.1f}, top {top_db:.1f}</div>'
            f'<div id="{COLOUR_BAR_ID}" style="position:relative;height:26px;margin:2px 10px 0 4px">'
            f'<div style="height:8px;background:{_gradient(lut(IMAGE_COLORMAP))}"></div>{ticks}</div>')


def legend_html(top_db: float | None, range_db: float) -> str:
    """The whole legend; top_db None (no image yet) leaves the colour bar out."""
    states = "".join(_swatch(STATE_COLORS[k]) + name for k, name in _BOX_STATES) + _swatch(SELECTED_COLOR) + "selected"
    preds = (_swatch(PREDICTION_COLORS["TP"], True) + "TP" + _swatch(PREDICTION_COLORS["FP"], True) + "FP"
             + _swatch(PREDICTION_COLORS["FN"], True) + "missed label (ring)")
    m = 2.0 * MIN_ELLIPSE_SEMI_AXIS_M
    lidar_bar = (f'<span style="display:inline-block;width:60px;height:8px;margin:0 4px 0 8px;'
                 f'background:{_gradient(lidar_lut(), 3)}"></span>')
    rows = [f"<div><b>Boxes by state</b>{states}</div>",
            f"<div><b>Predictions (dashed)</b>{preds}</div>",
            f"<div>Ellipses: 1-sigma solid, 2-sigma dashed, drawn at least {m:g} / {2 * m:g} m across</div>",
            f"<div><b>LiDAR by height</b>{lidar_bar}low (grey {LIDAR_GREY[0][0]}) to high "
            f"(grey {LIDAR_GREY[1][0]})</div>"]
    if top_db is not None:
        rows.append(colour_bar_html(top_db, range_db))
    return (f'<div id="{LEGEND_ID}" style="position:fixed;left:10px;bottom:10px;z-index:5;pointer-events:none;'
            f'background:rgba(16,16,20,0.85);color:#eee;font:11px/1.45 sans-serif;padding:5px 8px;'
            f'border-radius:4px;max-width:520px">' + "".join(rows) + "</div>")


class Legend:
    """The legend's GUI handle, re-sent only when the colour scale changes."""

    def __init__(self, handle: Any, range_db: float) -> None:
        self.handle = handle
        self._key: tuple[float, float] | None = None
        handle.content = legend_html(None, range_db)

    def update(self, top_db: float, range_db: float) -> None:
        key = (round(float(top_db), 2), round(float(range_db), 2))
        if key != self._key:
            self._key = key
            self.handle.content = legend_html(top_db, range_db)
