"""The label tool's top-down scene for one client: BEV radar image, LiDAR sweep, boxes, range rings.

Everything is drawn in the radar frame (x boresight, y left, z up) and flattened near z = 0:
viser has no orthographic camera, so the top-down view is a narrow perspective camera high above
the field of view, and anything drawn at a height would shift against the image by parallax
(a 1.5 m roof about 0.7 m at the image edge). The sweep's height is shown by colour instead.

The scene is built once per client and then updated in place: a frame switch assigns the image,
the point cloud and the box outlines to the existing nodes (one message each) instead of
removing and re-adding nodes. `redraw_naive` is the rebuild-everything baseline the benchmark
compares against.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import matplotlib
import numpy as np
import viser.transforms as tf

from geometry.boxes import box_corners
from geometry.uncertainty_shapes import MIN_ELLIPSE_SEMI_AXIS_M, covariance_ellipse
from labeltool.views import RADAR_VIEW

# Colours (RGB 0..255). Boxes and predictions take Okabe-Ito's colour-blind-safe set (plus one
# violet); the LiDAR is a grey ramp (LIDAR_GREY), so no box colour is a colour a point can have.
# tests/test_legibility.py holds the distances: >= 20 CIELAB units from every LiDAR colour, and
# pairwise apart under simulated protanopia, deuteranopia and tritanopia.
STATE_COLORS = {
    "pending": (240, 228, 66),    # yellow: needs a verdict
    "accepted": (0, 158, 115),    # bluish green
    "rejected": (213, 94, 0),     # vermillion (kept, not a label)
    "edited": (0, 114, 178),      # blue: corrected by a person
    "added": (204, 121, 167),     # reddish purple: drawn by a person
}
SELECTED_COLOR = (255, 255, 255)
RING_COLOR = (90, 90, 110)
REGION_COLOR = (255, 90, 60)
# The predictions layer: dashed outlines (labels are solid) coloured by how each prediction fares
# against the frame's labels; a missed label (FN) gets a dashed ring grown around it.
PREDICTION_COLORS = {
    "TP": (86, 180, 233),    # sky blue: matches a label at IoU >= 0.5
    "FP": (238, 51, 119),    # magenta-red: no label there
    "FN": (153, 102, 255),   # violet: a label no prediction matched (far from pending yellow)
}
LIDAR_GREY = ((80, 80, 80), (190, 190, 190))   # LiDAR height colours: low -> high, a grey ramp
PREDICTION_DASH_M = (0.6, 0.4)    # dash and gap along outlines and ellipses
FN_MARGIN_M = 0.6                 # the FN ring lies this far outside the missed label
Z_IMAGE, Z_POINTS, Z_RINGS, Z_PREDICTIONS, Z_BOXES, Z_SELECTED = 0.0, 0.05, 0.08, 0.10, 0.12, 0.16
RING_RANGES_M = (10.0, 20.0, 30.0, 40.0, 50.0)
AZIMUTH_LINES_DEG = (-90, -60, -30, 0, 30, 60, 90)
EFFECTIVE_RANGE_M = 30.0
EFFECTIVE_AZIMUTH_DEG = 60.0
POINT_Z_RANGE = (-0.7, 2.5)   # radar frame: ground (about -0.5) to roof height, for the colour scale
CAMERA_FOV_RAD = math.radians(40.0)
# viser's floating control panel at configure_theme(control_width="large"): 24 em of 16 px
# (viser client ControlPanel/controlWidth.ts), 15 px from the canvas's right edge, and a gap
PANEL_PX = 24 * 16 + 15 + 15


def _lut(name: str) -> np.ndarray:
    """A 256 x 3 uint8 colour table from matplotlib."""
    cmap = matplotlib.colormaps[name]
    return (np.asarray(cmap(np.linspace(0.0, 1.0, 256)))[:, :3] * 255.0 + 0.5).astype(np.uint8)


_LUTS: dict[str, np.ndarray] = {}


def lut(name: str) -> np.ndarray:
    if name not in _LUTS:
        _LUTS[name] = _lut(name)
    return _LUTS[name]


def vertex_colors(rgb: np.ndarray) -> np.ndarray:
    """uint8 per-vertex line colours that show as the sRGB colours `rgb`: viser's line material
    takes per-vertex colours as linear values (a uniform colour it converts from sRGB itself),
    which showed bluish green (0, 158, 115) as mint (98, 208, 192) and amber as yellow-green."""
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return np.rint(lin * 255.0).astype(np.uint8)


def lidar_lut() -> np.ndarray:
    """The 256 x 3 uint8 LiDAR height table: LIDAR_GREY's ramp (lightness only)."""
    if "lidar" not in _LUTS:
        lo, hi = (np.asarray(c, np.float64) for c in LIDAR_GREY)
        t = np.linspace(0.0, 1.0, 256)[:, None]
        _LUTS["lidar"] = np.rint(lo + t * (hi - lo)).astype(np.uint8)
    return _LUTS["lidar"]


TOP_PERCENTILE = 99.9
IMAGE_COLORMAP = "inferno"


def display_top_db(image_db: np.ndarray) -> float:
    """The level shown at the top of the colour scale: a high percentile rather than the maximum,
    which is often one near-range leakage pixel at the radar (0 dB by construction) that would
    leave every vehicle tens of dB down, in the dark."""
    return float(np.percentile(np.asarray(image_db, dtype=np.float32), TOP_PERCENTILE))


def drive_top_db(images: Sequence[np.ndarray]) -> float:
    """One colour-scale top for a whole drive: the median of its images' display_top_db. Each
    image's own percentile moves by several dB from frame to frame (the frame maximum is 0 dB),
    which made the floor black on one frame and purple on the next at the same setting."""
    if not len(images):
        raise ValueError("a drive's colour scale needs at least one image")
    return float(np.median([display_top_db(im) for im in images]))


def bev_rgb(image_db: np.ndarray, dynamic_range_db: float = 30.0, colormap: str = IMAGE_COLORMAP,
            top_db: float | None = None) -> np.ndarray:
    """The dB image as RGB: top_db (default: display_top_db) is the top of the colour scale and
    top_db - dynamic_range_db its bottom (the contrast control)."""
    img = np.asarray(image_db, dtype=np.float32)
    top = display_top_db(img) if top_db is None else float(top_db)
    rng = max(float(dynamic_range_db), 1.0)
    v = np.clip((img - (top - rng)) * (255.0 / rng), 0.0, 255.0).astype(np.uint8)
    return lut(colormap)[v]


def point_colors(z: np.ndarray, z_range: tuple[float, float] = POINT_Z_RANGE) -> np.ndarray:
    """LiDAR colours by height: darker grey low, lighter grey high (lidar_lut)."""
    lo, hi = z_range
    v = np.clip((np.asarray(z, dtype=np.float32) - lo) * (255.0 / (hi - lo)), 0.0, 255.0).astype(np.uint8)
    return lidar_lut()[v]


@dataclass(frozen=True)
class ImagePlacement:
    position: tuple[float, float, float]
    wxyz: tuple[float, float, float, float]
    width_m: float    # along the image's columns (world y)
    height_m: float   # along its rows (world x)


def _image_wxyz() -> tuple[float, float, float, float]:
    """viser draws an image with columns along its local +x and rows along local +y (row 0 at -y).
    The BEV grid has row 0 at the far edge (+x) and column 0 at the left (+y), so local x maps to
    world -y, local y to world -x and local z to world -z (a proper rotation)."""
    r = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    w, x, y, z = (float(v) for v in tf.SO3.from_matrix(r).wxyz)
    return (w, x, y, z)


def image_placement(x_m: np.ndarray, y_m: np.ndarray) -> ImagePlacement:
    """Where a BEV image with row centres x_m and column centres y_m lies on the ground."""
    x_m, y_m = np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64)
    rx = abs(x_m[1] - x_m[0]) if len(x_m) > 1 else 0.25
    ry = abs(y_m[1] - y_m[0]) if len(y_m) > 1 else 0.25
    x_hi, x_lo = max(x_m[0], x_m[-1]) + rx / 2, min(x_m[0], x_m[-1]) - rx / 2
    y_hi, y_lo = max(y_m[0], y_m[-1]) + ry / 2, min(y_m[0], y_m[-1]) - ry / 2
    return ImagePlacement(((x_hi + x_lo) / 2, (y_hi + y_lo) / 2, Z_IMAGE), _image_wxyz(), y_hi - y_lo, x_hi - x_lo)


def box_segments(params: np.ndarray, colors: Sequence[tuple[int, int, int]], z: float = Z_BOXES
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(N*5, 2, 3) segments: each box's four edges and its length axis (a BEV box has no front,
    so the axis is drawn across the whole box), with per-segment colours."""
    p = np.asarray(params, dtype=np.float64).reshape(-1, 5)
    if len(p) == 0:
        return np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8)
    c = box_corners(p)                                    # (N, 4, 2) CCW from (-l/2, -w/2)
    mid_a = 0.5 * (c[:, 0] + c[:, 3])                      # middle of one short edge
    mid_b = 0.5 * (c[:, 1] + c[:, 2])
    starts = np.stack([c[:, 0], c[:, 1], c[:, 2], c[:, 3], mid_a], axis=1)
    ends = np.stack([c[:, 1], c[:, 2], c[:, 3], c[:, 0], mid_b], axis=1)
    seg = np.zeros((len(p), 5, 2, 3), np.float32)
    seg[:, :, 0, :2], seg[:, :, 1, :2] = starts, ends
    seg[..., 2] = z
    col = np.repeat(np.asarray(colors, dtype=np.uint8).reshape(-1, 1, 1, 3), 5, axis=1)
    col = np.repeat(col, 2, axis=2)
    return seg.reshape(-1, 2, 3), col.reshape(-1, 2, 3)


def dashed_segments(polyline: np.ndarray, dash: float = PREDICTION_DASH_M[0], gap: float = PREDICTION_DASH_M[1],
                    z: float = Z_PREDICTIONS) -> np.ndarray:
    """(K, 2, 3) segments of a dashed (P, 2) polyline: dashes of `dash` metres every dash + gap
    metres of arc length, starting with a dash. Each dash follows the polyline round its corners
    (it is cut at the vertices). gap 0 gives the solid polyline."""
    pts = np.asarray(polyline, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 2:
        return np.zeros((0, 2, 3), np.float32)
    seg_len = np.hypot(*np.diff(pts, axis=0).T)
    s_vert = np.r_[0.0, np.cumsum(seg_len)]
    total = float(s_vert[-1])
    if total <= 0:
        return np.zeros((0, 2, 3), np.float32)
    if gap <= 0:
        cuts = s_vert
    else:
        period = dash + gap
        k = np.arange(0.0, total / period + 1.0)
        cuts = np.unique(np.r_[s_vert, np.minimum(k * period, total), np.minimum(k * period + dash, total)])
    mid = 0.5 * (cuts[:-1] + cuts[1:])
    on = np.ones(len(mid), bool) if gap <= 0 else np.mod(mid, dash + gap) < dash
    xy = np.c_[np.interp(cuts, s_vert, pts[:, 0]), np.interp(cuts, s_vert, pts[:, 1])]
    a, b = xy[:-1][on], xy[1:][on]
    seg = np.zeros((len(a), 2, 3), np.float32)
    seg[:, 0, :2], seg[:, 1, :2], seg[..., 2] = a, b, z
    return seg


def closed_outline(params: Sequence[float], grow: float = 0.0) -> np.ndarray:
    """(5, 2) closed outline of one box (cx, cy, length, width, yaw), grown by `grow` on every side."""
    p = np.asarray(params, dtype=np.float64).reshape(1, 5).copy()
    p[0, 2:4] += 2.0 * grow
    c = box_corners(p)[0]
    return np.vstack([c, c[:1]])


@dataclass(frozen=True)
class PredictionDrawing:
    """The predictions layer as line segments (metres, radar frame) with per-segment colours."""

    outlines: tuple[np.ndarray, np.ndarray]    # dashed box outlines (and the selected one solid)
    ellipses: tuple[np.ndarray, np.ndarray]    # 1-sigma solid, 2-sigma dashed position ellipses
    selected: tuple[np.ndarray, np.ndarray]    # the selected prediction: solid outline + its ellipses


def _stack(parts: list[tuple[np.ndarray, tuple[int, int, int]]]) -> tuple[np.ndarray, np.ndarray]:
    parts = [(seg, c) for seg, c in parts if len(seg)]
    if not parts:
        return np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8)
    seg = np.concatenate([p for p, _ in parts]).astype(np.float32)
    col = np.concatenate([np.broadcast_to(np.asarray(c, np.uint8), p.shape).copy() for p, c in parts])
    return seg, col


def prediction_drawing(layer: Any, selected_id: int | None = None, n_ellipse: int = 64) -> PredictionDrawing:
    """Segments of a labeltool.views.PredictionLayer: each prediction's dashed outline and its
    1-sigma (solid) and 2-sigma (dashed) position ellipses from the stored covariance
    (geometry.uncertainty_shapes.covariance_ellipse, never smaller than MIN_ELLIPSE_SEMI_AXIS_M
    per sigma), coloured TP / FP; a dashed ring around each FN label. A prediction whose
    covariance is missing or invalid is drawn without ellipses."""
    outlines, ellipses, selected = [], [], []
    for it in layer.items:
        p = it.pred
        col = PREDICTION_COLORS[it.status]
        box = closed_outline(p.params)
        rings = []
        cov = p.covariance
        if cov is not None:
            try:
                rings = [(covariance_ellipse((p.cx, p.cy), cov, k, n_ellipse, MIN_ELLIPSE_SEMI_AXIS_M), gap)
                         for k, gap in ((1.0, 0.0), (2.0, PREDICTION_DASH_M[1] * 0.5))]
            except ValueError:
                rings = []
        if p.id == selected_id:
            selected.append((dashed_segments(box, gap=0.0, z=Z_SELECTED), col))
            selected += [(dashed_segments(r, dash=0.3, gap=g, z=Z_SELECTED), col) for r, g in rings]
        else:
            outlines.append((dashed_segments(box), col))
            ellipses += [(dashed_segments(r, dash=0.3, gap=g), col) for r, g in rings]
    for b in layer.fn_labels:
        outlines.append((dashed_segments(closed_outline(b.params, FN_MARGIN_M)), PREDICTION_COLORS["FN"]))
    return PredictionDrawing(_stack(outlines), _stack(ellipses), _stack(selected))


def _arc(r: float, a0: float, a1: float, n: int) -> np.ndarray:
    a = np.linspace(a0, a1, n + 1)
    pts = np.c_[r * np.cos(a), r * np.sin(a), np.full(len(a), Z_RINGS)]
    return np.stack([pts[:-1], pts[1:]], axis=1)


def ring_segments(max_range: float = 56.6) -> np.ndarray:
    """Range rings every 10 m and azimuth lines every 30 deg over the radar's field of view."""
    segs = [_arc(r, -math.pi / 2, math.pi / 2, 90) for r in RING_RANGES_M]
    for deg in AZIMUTH_LINES_DEG:
        a = math.radians(deg)
        segs.append(np.array([[[0, 0, Z_RINGS], [max_range * math.cos(a), max_range * math.sin(a), Z_RINGS]]]))
    return np.concatenate(segs).astype(np.float32)


def region_segments(r: float = EFFECTIVE_RANGE_M, az_deg: float = EFFECTIVE_AZIMUTH_DEG) -> np.ndarray:
    """The paper's effective region: within 30 m and +-60 deg of boresight."""
    a = math.radians(az_deg)

    def edge(t: float) -> np.ndarray:
        return np.array([[[0, 0, Z_RINGS], [r * math.cos(t), r * math.sin(t), Z_RINGS]]])

    return np.concatenate([_arc(r, -a, a, 60), edge(a), edge(-a)]).astype(np.float32)


def _outline_local(length: float, width: float) -> np.ndarray:
    """The selected box in its own frame (centre at the origin, length along x)."""
    seg, _ = box_segments(np.array([[0.0, 0.0, length, width, 0.0]]), [SELECTED_COLOR], z=0.0)
    return seg


def yaw_wxyz(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def wxyz_yaw(wxyz: Sequence[float]) -> float:
    """The rotation about z of a quaternion (w, x, y, z) (the transform controls only turn about z)."""
    w, x, y, z = (float(v) for v in wxyz)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


GROUND_CLEARANCE_M = 0.25


def above_ground(z: np.ndarray, clearance: float = GROUND_CLEARANCE_M) -> np.ndarray:
    """Mask of returns higher than `clearance` above the ground, the ground height taken as the
    5th percentile of the sweep's z (most returns of a spinning LiDAR are ground)."""
    z = np.asarray(z)
    if len(z) == 0:
        return np.zeros(0, bool)
    ground = float(np.partition(z, len(z) // 20)[len(z) // 20])
    return z > ground + clearance


@dataclass
class Layers:
    lidar: bool = True
    ground: bool = False      # ground returns cover the radar image; hidden by default
    rings: bool = True
    region: bool = True
    points_3d: bool = False
    predictions: bool = False  # the predictions layer (off until asked for)


class SceneView:
    """The scene nodes of one client, updated in place."""

    def __init__(self, scene: Any, on_drag_end: Callable[[float, float, float], None] | None = None,
                 point_size: float = 0.06) -> None:
        self.scene = scene
        self.layers = Layers()
        self.point_size = point_size
        self.on_drag_end = on_drag_end
        # viser scene handles, made by build()
        self._image: Any = None
        self._points: Any = None
        self._boxes: Any = None
        self._controls: Any = None
        self._outline: Any = None
        self._rings: Any = None
        self._region: Any = None
        self._pred_nodes: dict[str, Any] = {}
        self._pred_state: tuple[Any, int | None] | None = None
        self._placement: ImagePlacement | None = None
        self.top_db: float | None = None   # the drive's colour-scale top (None: each image's own)
        self.on_scale: Callable[[float, float], None] | None = None   # (top dB, range dB) -> legend
        self._sel_key: tuple | None = None
        self._xyz: np.ndarray | None = None

    # ------------------------------------------------------------------ static parts
    def build(self) -> None:
        s = self.scene
        blank = np.zeros((2, 2, 3), np.uint8)
        pl = image_placement(np.array([39.875, 0.125]), np.array([39.875, -39.875]))
        self._placement = pl
        self._image = s.add_image("/bev", blank, pl.width_m, pl.height_m, position=pl.position, wxyz=pl.wxyz,
                                  format="jpeg", jpeg_quality=90, cast_shadow=False, receive_shadow=False)
        self._points = s.add_point_cloud("/lidar", np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8),
                                         point_size=self.point_size, precision="float32", point_shape="square",
                                         point_shading="flat", visible=False)
        rings = ring_segments()
        self._rings = s.add_line_segments("/rings", rings, RING_COLOR, thickness=1.0, thickness_units="screen")
        self._region = s.add_line_segments("/region", region_segments(), REGION_COLOR, thickness=2.0,
                                           thickness_units="screen")
        # Per-segment colours from the start: the browser compiles a line material for either one
        # colour or colours per vertex when the node first shows, and a later switch from one to
        # the other draws every segment white.
        per_vertex = np.zeros((1, 2, 3), np.uint8)
        self._boxes = s.add_line_segments("/boxes", np.zeros((1, 2, 3), np.float32), per_vertex, thickness=2.5,
                                          thickness_units="screen", visible=False)
        self._controls = s.add_transform_controls("/selected", scale=3.0, active_axes=(True, True, False),
                                                  disable_sliders=False, depth_test=False, visible=False,
                                                  translation_limits=((-200, 200), (-200, 200), (0, 0)))
        self._outline = s.add_line_segments("/selected/outline", _outline_local(4.5, 1.8), SELECTED_COLOR,
                                            thickness=4.0, thickness_units="screen", position=(0, 0, Z_SELECTED))
        blank_seg = np.zeros((1, 2, 3), np.float32)
        self._pred_nodes = {
            "outlines": s.add_line_segments("/predictions/outlines", blank_seg, per_vertex, thickness=2.0,
                                            thickness_units="screen", visible=False),
            "ellipses": s.add_line_segments("/predictions/ellipses", blank_seg, per_vertex, thickness=1.5,
                                            thickness_units="screen", visible=False),
            "selected": s.add_line_segments("/predictions/selected", blank_seg, per_vertex, thickness=3.0,
                                            thickness_units="screen", visible=False),
        }
        self._pred_state = None

        @self._controls.on_update
        def _(event: Any) -> None:
            if event.phase != "end" or event.client is None or self.on_drag_end is None:
                return
            t = event.target
            self.on_drag_end(float(t.position[0]), float(t.position[1]), wxyz_yaw(t.wxyz))

    # ------------------------------------------------------------------ updates
    def set_image(self, image_db: np.ndarray | None, x_m: np.ndarray | None = None, y_m: np.ndarray | None = None,
                  dynamic_range_db: float = 30.0) -> None:
        if image_db is None:
            self._image.visible = False
            return
        assert x_m is not None and y_m is not None, "an image comes with its row and column centres"
        pl = image_placement(x_m, y_m)
        if pl != self._placement:
            self._image.position, self._image.wxyz = pl.position, pl.wxyz
            self._image.render_width, self._image.render_height = pl.width_m, pl.height_m
            self._placement = pl
        top = display_top_db(image_db) if self.top_db is None else self.top_db
        self._image.image = bev_rgb(image_db, dynamic_range_db, top_db=top)
        self._image.visible = True
        if self.on_scale is not None:
            self.on_scale(top, max(float(dynamic_range_db), 1.0))

    def set_points(self, xyz: np.ndarray | None) -> None:
        self._xyz = xyz
        if xyz is None or len(xyz) == 0 or not self.layers.lidar:
            self._points.visible = False
            return
        pts = np.array(xyz, dtype=np.float32, copy=True)
        if not self.layers.ground:
            pts = pts[above_ground(pts[:, 2])]
            if len(pts) == 0:
                self._points.visible = False
                return
        colors = point_colors(pts[:, 2])
        if not self.layers.points_3d:
            pts[:, 2] = Z_POINTS
        self._points.points = pts
        self._points.colors = colors
        self._points.visible = True

    def set_boxes(self, boxes: Sequence[Any], selected: Any | None) -> None:
        """Outlines of every box but the selected one, which gets the transform controls and a
        white outline that moves with them in the browser while dragging."""
        others = [b for b in boxes if selected is None or b.id != selected.id]
        if others:
            seg, col = box_segments(np.array([b.params for b in others]),
                                    [STATE_COLORS.get(b.review, (255, 255, 255)) for b in others])
            self._boxes.points = seg
            self._boxes.colors = vertex_colors(col)
            self._boxes.visible = True
        else:
            self._boxes.visible = False
        self.set_selected(selected)

    def set_selected(self, b: Any | None) -> None:
        if b is None:
            self._controls.visible = False
            self._sel_key = None
            return
        key = (b.id, b.version, b.params)
        if key != self._sel_key:
            self._controls.position = (float(b.cx), float(b.cy), 0.0)
            self._controls.wxyz = yaw_wxyz(float(b.yaw))
            seg = _outline_local(float(b.length), float(b.width))
            self._outline.points = seg
            self._outline.colors = vertex_colors(np.broadcast_to(np.array(SELECTED_COLOR, np.uint8), seg.shape))
            self._sel_key = key
        self._controls.visible = True

    def set_predictions(self, layer: Any | None, selected_id: int | None = None) -> None:
        """Draw a PredictionLayer (None: nothing) when the predictions layer is on."""
        self._pred_state = (layer, selected_id)
        drawing = prediction_drawing(layer, selected_id) if layer is not None and self.layers.predictions else None
        for key, node in self._pred_nodes.items():
            seg, col = getattr(drawing, key) if drawing is not None else (np.zeros((0, 2, 3)), None)
            if len(seg) == 0:
                node.visible = False
                continue
            node.points = seg
            node.colors = vertex_colors(np.asarray(col))
            node.visible = True

    def set_layers(self, **kw: bool) -> None:
        for k, v in kw.items():
            setattr(self.layers, k, bool(v))
        self._rings.visible = self.layers.rings
        self._region.visible = self.layers.region
        if "lidar" in kw or "points_3d" in kw or "ground" in kw:
            self.set_points(self._xyz)
        if "predictions" in kw and self._pred_state is not None:
            self.set_predictions(*self._pred_state)

    # ------------------------------------------------------------------ baseline
    def redraw_naive(self, image_db: np.ndarray | None, x_m: np.ndarray | None, y_m: np.ndarray | None,
                     xyz: np.ndarray | None, boxes: Sequence[Any], selected: Any | None,
                     dynamic_range_db: float = 30.0) -> None:
        """Rebuild every node from scratch (the benchmark's baseline)."""
        pred_state = self._pred_state
        self.scene.reset()
        self.build()
        self.set_image(image_db, x_m, y_m, dynamic_range_db)
        self.set_points(xyz)
        self.set_boxes(boxes, selected)
        self.set_layers()
        if pred_state is not None:
            self.set_predictions(*pred_state)


def top_down_camera(camera: Any, canvas_px: tuple[int, int] | None = None, panel_px: int = PANEL_PX,
                    fov: float = CAMERA_FOV_RAD, margin_m: float = 1.0) -> None:
    """Place a client's camera high above the radar's field of view, looking straight down, with
    forward (+x) up on the screen and left (+y) to the left, so the view reads like the BEV map.
    The BEV grid's area (plus margin_m) fills the part of the canvas left of the side panel, which
    floats over the canvas's right panel_px pixels: the target moves right by half the panel so the
    panel covers no part of the image. canvas_px is the browser's canvas (width, height) once it
    has reported it (camera.on_update); until then a 1600 x 1000 canvas is assumed."""
    w, h = canvas_px if canvas_px and min(canvas_px) > 0 else (1600, 1000)
    free = w - panel_px if w - panel_px >= 0.4 * w else w   # a narrow window: no room beside the panel
    x0, x1 = -margin_m, RADAR_VIEW.x_max + margin_m
    y0, y1 = -RADAR_VIEW.y_half - margin_m, RADAR_VIEW.y_half + margin_m
    m_per_px = max((x1 - x0) / h, (y1 - y0) / free)
    height = m_per_px * h / 2 / math.tan(fov / 2)
    look_at = ((x0 + x1) / 2, (y0 + y1) / 2 - (w - free) / 2 * m_per_px)   # screen right is -y
    camera.fov = fov
    camera.near = 1.0
    camera.far = 10.0 * height
    camera.up_direction = (1.0, 0.0, 0.0)
    camera.position = (look_at[0], look_at[1], height)   # moves look_at along (viser's rule) ...
    camera.look_at = (look_at[0], look_at[1], 0.0)       # ... so the target is set afterwards
