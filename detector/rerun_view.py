"""Rerun recordings of predictions against ground truth, with their uncertainty (docs/rerun.md).

Array level: a caller (the `radarlabel view` command, tests, the demo) turns each frame into a
`FrameView` and `write_recording` logs them into one .rrd with a default layout. What is logged:

- timelines: `frame` (one step per frame) and `sensor_time` (the frame's sensor time in
  seconds, logged as a duration: sensor clocks count from an arbitrary zero, not wall time);
- `bev/...`: the radar image in pixel coordinates (uint8, `floor_db` .. 0 dB -> 0 .. 255), the
  ground-truth and predicted boxes as closed line strips coloured TP / FP / FN at the IoU
  threshold, the ignore boxes in grey, the 1- and 2-sigma position ellipses, the +-1-sigma yaw
  wedge, the +-1-sigma size outlines and the translucent band between them (geometry/
  uncertainty_shapes.py, with its visible minimums, which `info` states);
- `world/...`: the LiDAR points coloured by height and the boxes as rotated Boxes3D;
- `series/...`: per-frame TP / FP / FN counts and the mean predicted sigmas;
- `info`: a short text of the frame (index, time, scene, where the truth comes from, the counts)
  and a table of its predictions with their score, class and sigmas.

Matching is detector.metrics.match_frame; box corners come from geometry.boxes. Class colours
live in one annotation context at the root, so every entity uses the same class ids.
"""
from __future__ import annotations

import itertools
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from detector.metrics import FrameMatch, match_frame
from geometry.boxes import validate_boxes
from geometry.uncertainty_shapes import MINIMUMS_TEXT, closed_box_outlines, prediction_shapes, validate_uncertainty
from radar.grid import BEVGrid
from store.atomic import atomic_replace

__all__ = [
    "FrameView", "ViewOptions", "FrameSummary", "write_recording", "log_frame", "log_static",
    "default_blueprint", "read_entity_rows", "db_to_uint8", "metres_to_pixels", "pixels_to_metres", "height_colours",
    "CLASS_TP", "CLASS_FP", "CLASS_FN", "CLASS_TRUTH", "CLASS_PRED", "CLASS_IGNORED",
    "CLASS_ELLIPSE_1SIGMA", "CLASS_ELLIPSE_2SIGMA", "CLASS_YAW_WEDGE", "CLASS_SIZE_INNER",
    "CLASS_SIZE_OUTER", "CLASS_SIZE_BAND", "CLASSES", "ENTITY", "SETTINGS_ENTITY",
]

# ----------------------------------------------------------------------------- classes, paths

CLASS_TP, CLASS_FP, CLASS_FN, CLASS_TRUTH, CLASS_PRED, CLASS_IGNORED = 1, 2, 3, 4, 5, 6
CLASS_ELLIPSE_1SIGMA, CLASS_ELLIPSE_2SIGMA, CLASS_YAW_WEDGE = 7, 8, 9
CLASS_SIZE_INNER, CLASS_SIZE_OUTER, CLASS_SIZE_BAND = 10, 11, 12

# class id -> (label, RGBA). TP / FP / FN: the traffic-light convention; truth that was matched
# is blue; a prediction with no truth to score against is magenta.
CLASSES: dict[int, tuple[str, tuple[int, int, int, int]]] = {
    CLASS_TP: ("TP", (40, 210, 90, 255)),
    CLASS_FP: ("FP", (240, 50, 50, 255)),
    CLASS_FN: ("FN", (255, 165, 0, 255)),
    CLASS_TRUTH: ("truth (matched)", (70, 150, 255, 255)),
    CLASS_PRED: ("prediction (unscored)", (230, 60, 230, 255)),
    CLASS_IGNORED: ("ignored", (150, 150, 150, 255)),
    CLASS_ELLIPSE_1SIGMA: ("position 1-sigma", (255, 235, 60, 255)),
    CLASS_ELLIPSE_2SIGMA: ("position 2-sigma", (255, 235, 60, 140)),
    CLASS_YAW_WEDGE: ("yaw +-1-sigma", (0, 220, 230, 200)),
    CLASS_SIZE_INNER: ("size -1-sigma", (255, 255, 255, 150)),
    CLASS_SIZE_OUTER: ("size +1-sigma", (255, 255, 255, 150)),
    CLASS_SIZE_BAND: ("size +-1-sigma band", (255, 255, 255, 60)),
}
WEDGE_REACH_M = 2.0   # the yaw wedge's arc lies this far past each end of its box, clear of the outline

ENTITY = {
    "radar": "bev/radar",
    "gt": "bev/gt",
    "ignore": "bev/ignore",
    "pred": "bev/pred/boxes",
    "ellipse_1sigma": "bev/pred/ellipse_1sigma",
    "ellipse_2sigma": "bev/pred/ellipse_2sigma",
    "yaw_wedge": "bev/pred/yaw_wedge",
    "size_inner": "bev/pred/size_inner",
    "size_outer": "bev/pred/size_outer",
    "size_band": "bev/pred/size_band",
    "grid": "bev/grid",
    "world": "world",
    "lidar": "world/lidar",
    "gt_3d": "world/gt",
    "pred_3d": "world/pred",
    "tp": "series/counts/tp",
    "fp": "series/counts/fp",
    "fn": "series/counts/fn",
    "sigma_position": "series/sigma/position_m",
    "sigma_length": "series/sigma/length_m",
    "sigma_width": "series/sigma/width_m",
    "sigma_yaw": "series/sigma/yaw_rad",
    "info": "info",
}
SETTINGS_ENTITY = "recording/settings"   # static, only when given: the caller's settings as JSON

# ----------------------------------------------------------------------------- inputs


@dataclass
class FrameView:
    """One frame to show, as plain arrays in the radar frame (metres, radians, seconds).

    radar_image_db: (H, W) dB image on `grid` (0 dB = frame maximum), or None.
    lidar_xyz: (P, 3) or (P, 4) points in the radar frame (a 4th column, e.g. intensity, is
    ignored), or None. gt_boxes: (N, 5) reference boxes, or None when the frame has no truth
    at all (predictions are then drawn unscored); an empty array means "truth: no vehicles".
    gt_is_truth: the reference is simulator truth (True) or labels (False); shown in `info`.
    preds: (M, 6) boxes plus score. pred_unc: (M, 6) var_x, cov_xy, var_y, sigma_length,
    sigma_width, sigma_yaw, or None; a row of six NaN marks one prediction without uncertainty
    (nothing is drawn around it). ignore_boxes: (K, 5) boxes that a prediction may match without
    counting either way (as in `eval --truth`), or None. description: one more line for `info`
    (where the frame comes from, say), or None.
    """

    index: int
    sensor_time: float
    radar_image_db: np.ndarray | None = None
    grid: BEVGrid = field(default_factory=BEVGrid)
    lidar_xyz: np.ndarray | None = None
    gt_boxes: np.ndarray | None = None
    gt_is_truth: bool = False
    preds: np.ndarray | None = None
    pred_unc: np.ndarray | None = None
    scene: str | None = None
    ignore_boxes: np.ndarray | None = None
    description: str | None = None


@dataclass(frozen=True)
class ViewOptions:
    """How frames are drawn. floor_db: the dB value shown black (0 dB is white). jpeg_quality:
    None logs the uint8 image losslessly; a number JPEG-compresses it. max_lidar_points: a
    deterministic stride subsample keeps files small. box_height_m / ground_z_m: the 3D boxes'
    height and bottom (ground_z_m None: the 2nd percentile of the LiDAR z, else -0.5 m, the
    ground seen from a bumper-height radar)."""

    floor_db: float = -60.0
    jpeg_quality: int | None = None
    max_lidar_points: int | None = 60_000
    box_height_m: float = 1.6
    ground_z_m: float | None = None
    ellipse_points: int = 64
    wedge_points: int = 16


DEFAULT_GROUND_Z_M = -0.5


@dataclass(frozen=True)
class FrameSummary:
    """What `log_frame` counted. tp/fp/fn are None when the frame had no truth."""

    index: int
    n_preds: int
    tp: int | None
    fp: int | None
    fn: int | None
    ignored: int | None
    mean_sigma_position_m: float | None


# ----------------------------------------------------------------------------- conversions


def db_to_uint8(image_db: npt.ArrayLike, floor_db: float = -60.0) -> np.ndarray:
    """uint8 display image: floor_db (and below) -> 0, 0 dB (and above) -> 255, linear in dB."""
    if not (math.isfinite(floor_db) and floor_db < 0):
        raise ValueError(f"floor_db must be a finite negative number of dB, got {floor_db!r}")
    img = np.asarray(image_db, dtype=np.float32)
    if img.ndim != 2:
        raise ValueError(f"radar image must be 2-D (H, W), got shape {img.shape}")
    if not np.isfinite(img).all():
        raise ValueError("radar image contains non-finite values")
    scaled = (img - np.float32(floor_db)) * np.float32(255.0 / -floor_db)
    return np.clip(np.rint(scaled), 0, 255).astype(np.uint8)


def metres_to_pixels(grid: BEVGrid, xy: npt.ArrayLike) -> np.ndarray:
    """(..., 2) float32 rerun image coordinates (u, v) of radar-frame points (..., 2).

    u is the column and v the row from BEVGrid.xy_to_rc, plus 0.5: rerun puts pixel (r, c)'s
    centre at (c + 0.5, r + 0.5), its top-left corner at (c, r).
    """
    p = np.asarray(xy, dtype=np.float64)
    r, c = grid.xy_to_rc(p[..., 0], p[..., 1])
    return np.stack([c + 0.5, r + 0.5], axis=-1).astype(np.float32)


def pixels_to_metres(grid: BEVGrid, uv: npt.ArrayLike) -> np.ndarray:
    """Inverse of `metres_to_pixels`: (..., 2) float64 radar-frame (x, y)."""
    p = np.asarray(uv, dtype=np.float64)
    x, y = grid.rc_to_xy(p[..., 1] - 0.5, p[..., 0] - 0.5)
    return np.stack([x, y], axis=-1)


# Colour stops (low -> high) for LiDAR height: dark blue, cyan, green, yellow, red.
_HEIGHT_STOPS = np.array([[40, 40, 160], [0, 190, 220], [60, 200, 80], [250, 220, 40], [230, 40, 40]],
                         dtype=np.float64)


def height_colours(z: npt.ArrayLike, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(P, 3) uint8 colours of heights z: lo -> blue ... hi -> red (defaults: 2nd / 98th percentile)."""
    z = np.asarray(z, dtype=np.float64)
    if len(z) == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    lo = float(np.percentile(z, 2)) if lo is None else lo
    hi = float(np.percentile(z, 98)) if hi is None else hi
    t = np.clip((z - lo) / max(hi - lo, 1e-6), 0.0, 1.0) * (len(_HEIGHT_STOPS) - 1)
    pos = np.arange(len(_HEIGHT_STOPS))
    rgb = np.stack([np.interp(t, pos, _HEIGHT_STOPS[:, ch]) for ch in range(3)], axis=1)
    return np.rint(rgb).astype(np.uint8)


def _yaw_quaternions(yaw: np.ndarray) -> np.ndarray:
    """(M, 4) xyzw quaternions of rotations about +z by yaw."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    q = np.zeros((len(half), 4))
    q[:, 2], q[:, 3] = np.sin(half), np.cos(half)
    return q.astype(np.float32)


# ----------------------------------------------------------------------------- layout


def default_blueprint() -> rrb.Blueprint:
    """The default layout: the BEV view and the 3D view on top; the two time series and the frame
    text below; the timeline set to `frame`; side panels collapsed."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial2DView(name="BEV: radar image, boxes, uncertainty", origin="bev"),
                rrb.Spatial3DView(name="3D: LiDAR and boxes", origin="world",
                                  eye_controls=rrb.EyeControls3D(position=[-12.0, 0.0, 22.0],
                                                                 look_target=[18.0, 0.0, 0.0],
                                                                 eye_up=[0.0, 0.0, 1.0])),
                column_shares=[3, 2],
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(name="TP / FP / FN per frame", origin="series/counts"),
                rrb.TimeSeriesView(name="mean predicted sigma", origin="series/sigma"),
                rrb.TextDocumentView(name="frame", origin="info"),
                column_shares=[2, 2, 1],
            ),
            row_shares=[3, 1],
        ),
        rrb.TimePanel(timeline="frame", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


# ----------------------------------------------------------------------------- logging


def log_static(rec: rr.RecordingStream, grid: BEVGrid) -> None:
    """Static parts of a recording: the annotation context, axes, series styles, the grid."""
    rec.log("/", rr.AnnotationContext([rr.AnnotationInfo(id=k, label=name, color=rgba)
                                       for k, (name, rgba) in CLASSES.items()]), static=True)
    rec.log(ENTITY["world"], rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(ENTITY["grid"], rr.AnyValues(resolution_m=grid.resolution, x_max_m=grid.x_max,
                                         y_half_m=grid.y_half), static=True)
    for key, cls in (("tp", CLASS_TP), ("fp", CLASS_FP), ("fn", CLASS_FN)):
        rec.log(ENTITY[key], rr.SeriesLines(colors=[CLASSES[cls][1][:3]], names=[key.upper()]), static=True)
    for key, name, rgb in (("sigma_position", "position (m)", (230, 190, 0)),
                           ("sigma_length", "length (m)", (140, 90, 220)),
                           ("sigma_width", "width (m)", (160, 160, 160)),
                           ("sigma_yaw", "yaw (rad)", (0, 220, 230))):
        rec.log(ENTITY[key], rr.SeriesLines(colors=[rgb], names=[name]), static=True)


def _check_frame(frame: FrameView
                 ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray | None, np.ndarray, np.ndarray | None]:
    """Validated arrays of a frame: (truth or None, preds (M, 6), unc (M, 6) or None, has_unc (M,)
    bool, ignore boxes or None). Rows of unc that are all NaN (no uncertainty) are kept as NaN and
    marked False in has_unc; every other row is validated."""
    if not math.isfinite(float(frame.sensor_time)):
        raise ValueError(f"frame {frame.index}: sensor_time is not finite ({frame.sensor_time!r})")
    gt = None if frame.gt_boxes is None else validate_boxes(frame.gt_boxes, f"frame {frame.index} truth boxes")
    if frame.preds is None:
        preds = np.zeros((0, 6))
    else:
        preds = np.asarray(frame.preds, dtype=np.float64)
        if preds.size == 0:
            preds = np.zeros((0, 6))
        if preds.ndim != 2 or preds.shape[1] != 6:
            raise ValueError(f"frame {frame.index}: predictions must have shape (M, 6) "
                             f"(cx, cy, length, width, yaw, score), got {preds.shape}")
        validate_boxes(preds[:, :5], f"frame {frame.index} predictions")
        if not np.isfinite(preds[:, 5]).all():
            raise ValueError(f"frame {frame.index}: prediction scores are not finite")
    unc: np.ndarray | None = None
    has_unc: np.ndarray = np.zeros(len(preds), dtype=bool)
    if frame.pred_unc is not None:
        raw = np.asarray(frame.pred_unc, dtype=np.float64)
        if raw.size == 0 and len(preds) == 0:
            raw = np.zeros((0, 6))
        what = f"frame {frame.index} prediction uncertainty"
        if raw.ndim == 2 and raw.shape[1] == 6 and len(raw) == len(preds):
            has_unc = np.asarray(~np.isnan(raw).all(axis=1))
            unc = raw.copy()
            unc[has_unc] = validate_uncertainty(raw[has_unc], int(has_unc.sum()), what)
        else:
            validate_uncertainty(raw, len(preds), what)   # raises, naming the shape problem
    ign = None if frame.ignore_boxes is None else validate_boxes(frame.ignore_boxes,
                                                                 f"frame {frame.index} ignore boxes")
    if frame.radar_image_db is not None and np.shape(frame.radar_image_db) != frame.grid.shape:
        raise ValueError(f"frame {frame.index}: radar image shape {np.shape(frame.radar_image_db)} "
                         f"does not match the BEV grid {frame.grid.shape}")
    return gt, preds, unc, has_unc, ign


def _strips(outlines: Iterable[np.ndarray], grid: BEVGrid, class_ids: npt.ArrayLike,
            labels: Sequence[str] | None = None, show_labels: bool = False, radius: float = 1.5) -> rr.LineStrips2D:
    """LineStrips2D of closed polylines in metres, drawn in pixel coordinates."""
    strips = [metres_to_pixels(grid, o) for o in outlines]
    return rr.LineStrips2D(strips, class_ids=np.asarray(class_ids, dtype=np.uint16),
                           labels=labels, show_labels=show_labels,
                           radii=rr.Radius.ui_points(radius), draw_order=20.0)


def _boxes_3d(boxes: np.ndarray, ground_z: float, height: float, class_ids: npt.ArrayLike,
              labels: Sequence[str] | None = None, show_labels: bool = False) -> rr.Boxes3D:
    n = len(boxes)
    centres = np.column_stack([boxes[:, 0], boxes[:, 1], np.full(n, ground_z + 0.5 * height)])
    half = np.column_stack([0.5 * boxes[:, 2], 0.5 * boxes[:, 3], np.full(n, 0.5 * height)])
    return rr.Boxes3D(centers=centres.astype(np.float32), half_sizes=half.astype(np.float32),
                      quaternions=_yaw_quaternions(boxes[:, 4]),
                      class_ids=np.asarray(class_ids, dtype=np.uint16), labels=labels,
                      show_labels=show_labels)


MAX_TABLE_ROWS = 40
"""Predictions listed in a frame's `info` table (highest scores first); the rest are counted."""


def _prediction_table(preds: np.ndarray, pred_cls: np.ndarray, unc: np.ndarray | None,
                      has_unc: np.ndarray) -> list[str]:
    """Markdown rows: one per prediction, by descending score, with its class and sigmas."""
    if len(preds) == 0:
        return []
    rows = ["", "| # | class | score | x, y (m) | sigma pos (m) | sigma len (m) | sigma wid (m) | sigma yaw (deg) |",
            "|---|---|---|---|---|---|---|---|"]
    order = np.argsort(-preds[:, 5], kind="stable")
    for i in order[:MAX_TABLE_ROWS]:
        p = preds[i]
        if unc is not None and has_unc[i]:
            u = unc[i]
            sig = (f"{math.sqrt(0.5 * (u[0] + u[2])):.2f} | {u[3]:.2f} | {u[4]:.2f} | "
                   f"{math.degrees(u[5]):.1f}")
        else:
            sig = "- | - | - | -"
        rows.append(f"| {i} | {CLASSES[int(pred_cls[i])][0]} | {p[5]:.2f} | {p[0]:.1f}, {p[1]:.1f} | {sig} |")
    if len(order) > MAX_TABLE_ROWS:
        rows.append(f"\n{len(order) - MAX_TABLE_ROWS} more predictions not listed")
    return rows


def _log_radar_image(rec: rr.RecordingStream, frame: FrameView, opt: ViewOptions) -> None:
    if frame.radar_image_db is None:
        rec.log(ENTITY["radar"], rr.Clear(recursive=False))
    else:
        img = rr.Image(db_to_uint8(frame.radar_image_db, opt.floor_db), color_model="L", draw_order=0.0)
        rec.log(ENTITY["radar"], img.compress(jpeg_quality=opt.jpeg_quality) if opt.jpeg_quality else img)


@dataclass(frozen=True)
class _Classified:
    """A frame's boxes with their class ids after matching (m None: the frame has no truth)."""

    m: FrameMatch | None
    pred_cls: np.ndarray
    scores: list[str]
    gt_boxes: np.ndarray
    gt_cls: np.ndarray


def _classify(frame: FrameView, gt: np.ndarray | None, preds: np.ndarray, ign: np.ndarray | None,
              iou_threshold: float) -> _Classified:
    """TP / FP / ignored predictions and FN / matched truth (detector.metrics.match_frame)."""
    m = match_frame(gt, preds, iou_threshold, ign) if gt is not None else None
    if m is None:
        pred_cls = np.full(len(preds), CLASS_PRED)
    else:
        pred_cls = np.where(m.tp, CLASS_TP, np.where(m.ignored, CLASS_IGNORED, CLASS_FP))
    gt_boxes = gt if gt is not None else np.zeros((0, 5))
    gt_cls = np.where(m.fn_mask, CLASS_FN, CLASS_TRUTH) if m is not None else np.zeros(0, int)
    return _Classified(m, pred_cls, [f"{s:.2f}" for s in preds[:, 5]], gt_boxes, gt_cls)


def _log_bev_boxes(rec: rr.RecordingStream, frame: FrameView, preds: np.ndarray, ign: np.ndarray | None,
                   c: _Classified) -> None:
    grid = frame.grid
    rec.log(ENTITY["pred"], _strips(closed_box_outlines(preds), grid, c.pred_cls, c.scores, True, 1.5))
    kind = "truth" if frame.gt_is_truth else "label"
    gt_labels = [f"FN ({kind})" if k == CLASS_FN else kind for k in c.gt_cls]
    rec.log(ENTITY["gt"], _strips(closed_box_outlines(c.gt_boxes), grid, c.gt_cls, gt_labels, False, 1.5))
    # Ignore boxes that reach into the image (all of them take part in the matching; the
    # others, behind the radar or far outside, would only zoom the view out).
    ign_boxes = ign if (ign is not None and c.m is not None) else np.zeros((0, 5))
    if len(ign_boxes):
        corners = closed_box_outlines(ign_boxes)
        ign_boxes = ign_boxes[grid.contains(corners[..., 0], corners[..., 1]).any(axis=1)]
    rec.log(ENTITY["ignore"], _strips(closed_box_outlines(ign_boxes), grid,
                                      np.full(len(ign_boxes), CLASS_IGNORED), radius=0.8))


def _log_uncertainty(rec: rr.RecordingStream, grid: BEVGrid, preds: np.ndarray, unc: np.ndarray | None,
                     sel: np.ndarray, opt: ViewOptions) -> None:
    """The uncertainty shapes of the predictions `sel` that have one (every entity empty when none),
    with the display minimums (MINIMUMS_TEXT). The size band is one stroke per box edge whose
    radius is in image pixels (scene units), so its width is the band's width in metres."""
    shapes = prediction_shapes(preds[sel], unc[sel], opt.ellipse_points, opt.wedge_points, visible=True,
                               wedge_reach=WEDGE_REACH_M) if len(sel) and unc is not None else None
    for key, cls, width in (("ellipse_1sigma", CLASS_ELLIPSE_1SIGMA, 1.2),
                            ("ellipse_2sigma", CLASS_ELLIPSE_2SIGMA, 0.8),
                            ("yaw_wedge", CLASS_YAW_WEDGE, 1.2), ("size_inner", CLASS_SIZE_INNER, 0.6),
                            ("size_outer", CLASS_SIZE_OUTER, 0.6)):
        lines = getattr(shapes, key) if shapes is not None else []
        rec.log(ENTITY[key], _strips(lines, grid, np.full(len(lines), cls), radius=width))
    bands = shapes.size_band if shapes is not None else []
    edges = [metres_to_pixels(grid, e) for edge4, _ in bands for e in edge4]
    radii = [h / grid.resolution for _, half in bands for h in half]
    rec.log(ENTITY["size_band"], rr.LineStrips2D(edges, radii=np.asarray(radii, dtype=np.float32),
                                                 class_ids=np.full(len(edges), CLASS_SIZE_BAND, dtype=np.uint16),
                                                 show_labels=False, draw_order=10.0))


def _lidar_points(frame: FrameView, opt: ViewOptions) -> np.ndarray:
    """(P, 3) finite float32 LiDAR points, stride-subsampled to opt.max_lidar_points."""
    if frame.lidar_xyz is None:
        return np.zeros((0, 3), dtype=np.float32)
    pts = np.asarray(frame.lidar_xyz, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"frame {frame.index}: LiDAR points must have shape (P, 3) or (P, 4), got {pts.shape}")
    pts = pts[:, :3][np.isfinite(pts[:, :3]).all(axis=1)]
    if opt.max_lidar_points is not None and len(pts) > opt.max_lidar_points:
        pts = pts[:: int(math.ceil(len(pts) / opt.max_lidar_points))]
    return pts


def _log_3d(rec: rr.RecordingStream, frame: FrameView, preds: np.ndarray, c: _Classified,
            opt: ViewOptions) -> None:
    pts = _lidar_points(frame, opt)
    ground_z = opt.ground_z_m
    if ground_z is None:
        ground_z = float(np.percentile(pts[:, 2], 2)) if len(pts) else DEFAULT_GROUND_Z_M
    rec.log(ENTITY["lidar"], rr.Points3D(pts, colors=height_colours(pts[:, 2]), radii=rr.Radius.ui_points(1.0)))
    rec.log(ENTITY["gt_3d"], _boxes_3d(c.gt_boxes, ground_z, opt.box_height_m, c.gt_cls))
    rec.log(ENTITY["pred_3d"], _boxes_3d(preds, ground_z, opt.box_height_m, c.pred_cls, c.scores, True))


def _log_series(rec: rr.RecordingStream, m: FrameMatch | None, unc: np.ndarray | None,
                sel: np.ndarray) -> float | None:
    """Per-frame counts and mean sigmas; returns the mean position sigma (None without one)."""
    if m is not None:
        rec.log(ENTITY["tp"], rr.Scalars(int(m.tp.sum())))
        rec.log(ENTITY["fp"], rr.Scalars(int(m.fp.sum())))
        rec.log(ENTITY["fn"], rr.Scalars(int(m.fn_mask.sum())))
    if not len(sel) or unc is None:
        return None
    u = unc[sel]
    pos = np.sqrt(0.5 * (u[:, 0] + u[:, 2]))   # RMS of the per-axis position sigmas
    mean_sigma = float(pos.mean())
    rec.log(ENTITY["sigma_position"], rr.Scalars(mean_sigma))
    rec.log(ENTITY["sigma_length"], rr.Scalars(float(u[:, 3].mean())))
    rec.log(ENTITY["sigma_width"], rr.Scalars(float(u[:, 4].mean())))
    rec.log(ENTITY["sigma_yaw"], rr.Scalars(float(u[:, 5].mean())))
    return mean_sigma


def _frame_text(frame: FrameView, preds: np.ndarray, unc: np.ndarray | None, has_unc: np.ndarray,
                ign: np.ndarray | None, c: _Classified, iou_threshold: float) -> str:
    """The `info` document: what the frame is, its counts and its prediction table."""
    m = c.m
    parts = [f"frame {frame.index}", f"sensor time {float(frame.sensor_time):.3f} s"]
    if frame.description:
        parts.append(frame.description)
    if frame.scene:
        parts.append(f"scene: {frame.scene}")
    if m is None:
        parts.append(f"{len(preds)} predictions, no truth")
    else:
        ignored = f", ignored {int(m.ignored.sum())}" if ign is not None and len(ign) else ""
        parts.append(f"reference: {'simulator truth' if frame.gt_is_truth else 'labels'}; "
                     f"TP {int(m.tp.sum())}, FP {int(m.fp.sum())}, FN {int(m.fn_mask.sum())}{ignored} "
                     f"at IoU {iou_threshold:g}")
    if has_unc.any():
        parts.append(f"shapes drawn at least: {MINIMUMS_TEXT}")
    return "  \n".join(parts) + "\n" + "\n".join(_prediction_table(preds, c.pred_cls, unc, has_unc))


def log_frame(rec: rr.RecordingStream, frame: FrameView, iou_threshold: float = 0.5,
              options: ViewOptions | None = None) -> FrameSummary:
    """Log one frame into recording stream `rec`; returns its counts.

    Every entity is logged on every frame (empty when there is nothing), so nothing from an
    earlier frame lingers on the timeline.
    """
    opt = options or ViewOptions()
    gt, preds, unc, has_unc, ign = _check_frame(frame)
    rec.set_time("frame", sequence=int(frame.index))
    rec.set_time("sensor_time", duration=float(frame.sensor_time))
    _log_radar_image(rec, frame, opt)
    c = _classify(frame, gt, preds, ign, iou_threshold)
    _log_bev_boxes(rec, frame, preds, ign, c)
    sel = np.nonzero(has_unc)[0]
    _log_uncertainty(rec, frame.grid, preds, unc, sel, opt)
    _log_3d(rec, frame, preds, c, opt)
    mean_sigma = _log_series(rec, c.m, unc, sel)
    text = _frame_text(frame, preds, unc, has_unc, ign, c, iou_threshold)
    rec.log(ENTITY["info"], rr.TextDocument(text, media_type="text/markdown"))
    m = c.m
    return FrameSummary(
        index=int(frame.index), n_preds=len(preds),
        tp=None if m is None else int(m.tp.sum()), fp=None if m is None else int(m.fp.sum()),
        fn=None if m is None else int(m.fn_mask.sum()), ignored=None if m is None else int(m.ignored.sum()),
        mean_sigma_position_m=mean_sigma)


def write_recording(frames: Iterable[FrameView], out_path: str | os.PathLike, iou_threshold: float = 0.5,
                    application_id: str = "radarlabel", options: ViewOptions | None = None,
                    recording_id: str | None = None,
                    on_frame: Callable[[FrameSummary], object] | None = None,
                    settings: dict[str, Any] | None = None) -> Path:
    """Write the frames into one .rrd at out_path (atomically) with the default blueprint.

    Frames may come from a generator (one at a time); `on_frame` gets each frame's FrameSummary
    (counts, for a caller's totals or a progress bar). `settings` is logged as JSON at
    SETTINGS_ENTITY after the last frame, so `on_frame` may still fill it. Returns the resolved path. Raises
    ValueError for no frames or bad arrays (the message names the frame and the problem).
    """
    if not 0.0 < float(iou_threshold) <= 1.0:
        raise ValueError(f"IoU threshold must be in (0, 1], got {iou_threshold}")
    out = Path(out_path).resolve()
    if out.suffix != ".rrd":
        raise ValueError(f"recording path must end in .rrd, got {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    it = iter(frames)
    first = next(it, None)
    if first is None:
        raise ValueError("no frames to write")
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    rec = rr.RecordingStream(application_id, recording_id=recording_id, send_properties=True)
    try:
        rec.save(str(tmp), default_blueprint=default_blueprint())
        log_static(rec, first.grid)
        for frame in itertools.chain([first], it):
            summary = log_frame(rec, frame, iou_threshold, options)
            if on_frame is not None:
                on_frame(summary)
        if settings is not None:
            rec.log(SETTINGS_ENTITY, rr.AnyValues(settings_json=json.dumps(settings)), static=True)
        rec.flush()
        rec.disconnect()
        with atomic_replace(tmp, out):
            pass
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    return out


# ----------------------------------------------------------------------------- reading back


def read_entity_rows(rrd_path: str | os.PathLike, entity: str, timeline: str = "frame") -> list[dict]:
    """Rows logged to `entity` in an .rrd, sorted by `timeline`: one dict per row, mapping each
    column name ("frame", "sensor_time" in integer ns, "LineStrips2D:strips", ...) to its Python
    value (timestamp and duration timelines come back as int64 nanoseconds).

    Static rows come first with no timeline keys. Read with rerun's own reader
    (rerun.chunk.RrdReader), for tests and for checking a recording without a viewer.
    """
    want = entity if entity.startswith("/") else "/" + entity
    static: list[dict[str, Any]] = []
    timed: list[dict[str, Any]] = []
    for chunk in RrdReader(Path(rrd_path)).stream():
        if chunk.entity_path != want:
            continue
        rb = chunk.to_record_batch()
        cols = {}
        for name in rb.schema.names:
            if name.startswith("rerun.controls"):
                continue
            col = rb.column(name)
            if pa.types.is_timestamp(col.type) or pa.types.is_duration(col.type):
                col = col.cast(pa.int64())
            cols[name] = col.to_pylist()
        rows = [{k: v[i] for k, v in cols.items()} for i in range(rb.num_rows)]
        (static if chunk.is_static else timed).extend(rows)
    timed.sort(key=lambda r: r.get(timeline, 0))
    return static + timed
