"""The "fit to LiDAR" action: re-fit one box to the sweep points around it with the auto-labeller's
geometric fitter (autolabel.lidar_geometric.fit_cluster_box), so a person's one keystroke gives
the same L-shape fit the auto labels came from.

The sweep is in the radar frame. Ground points are removed with the fitter's own RANSAC ground
model (remove_ground, the ground expected `mount_height` below the radar); the points above the
ground inside the box, enlarged by `margin_m` on every side, are the cluster. The fitter extends
a partly seen vehicle away from the sensor, so the points are shifted to the LiDAR's position
(the drive's calibration) before fitting and the box is shifted back.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from autolabel.lidar_geometric import GeometricDetectorConfig, fit_cluster_box, remove_ground
from geometry.boxes import points_in_boxes


class FitError(RuntimeError):
    """The fitter found no vehicle box in the points around the selected box."""


@dataclass(frozen=True)
class FitConfig:
    mount_height: float = 0.5   # the radar's height above the ground (docs/conventions.md mount)
    margin_m: float = 0.75      # the box is grown by this on every side to gather its points
    min_points: int = 10


@dataclass
class GroundModel:
    """Per-sweep result of the fitter's ground removal (cached per frame by the caller)."""

    height: np.ndarray        # (P,) height above the ground plane
    is_ground: np.ndarray     # (P,) bool


def _geometric_config(cfg: FitConfig) -> GeometricDetectorConfig:
    """The auto-labeller's fitter settings with the ground below the radar's mount."""
    return GeometricDetectorConfig(sensor_height=cfg.mount_height, min_range=0.5)


def ground_model(points: np.ndarray, config: FitConfig | None = None) -> GroundModel:
    """The sweep's ground (the fitter's RANSAC ground removal), once per frame."""
    cfg = config or FitConfig()
    pts = np.asarray(points, dtype=np.float64)
    is_ground, h, _plane = remove_ground(pts, _geometric_config(cfg))
    return GroundModel(np.asarray(h), np.asarray(is_ground, dtype=bool))


def points_in_box(points: np.ndarray, ground: GroundModel | None, box: npt.ArrayLike) -> int:
    """LiDAR returns inside the box footprint, above the ground when a ground model is given."""
    pts = np.asarray(points)
    if len(pts) == 0:
        return 0
    inside = points_in_boxes(pts[:, :2], np.asarray(box, dtype=np.float64)[None, :5])[:, 0]
    if ground is not None:
        inside &= ~ground.is_ground
    return int(inside.sum())


def fit_box(points: np.ndarray, box: npt.ArrayLike, ground: GroundModel | None = None,
            lidar_xy: tuple[float, float] = (0.0, 0.0), config: FitConfig | None = None) -> np.ndarray:
    """A new (cx, cy, length, width, yaw) for `box` from the sweep points around it; FitError
    with the fitter's reason when there is no vehicle-like cluster."""
    cfg = config or FitConfig()
    pts = np.asarray(points, dtype=np.float64)
    b = np.asarray(box, dtype=np.float64)[:5].copy()
    if ground is None:
        ground = ground_model(pts, cfg)
    grown = b.copy()
    grown[2] += 2 * cfg.margin_m
    grown[3] += 2 * cfg.margin_m
    gcfg = _geometric_config(cfg)
    band = (~ground.is_ground) & (ground.height <= gcfg.band_max)
    sel = band & points_in_boxes(pts[:, :2], grown[None])[:, 0]
    n = int(sel.sum())
    if n < cfg.min_points:
        raise FitError(f"only {n} LiDAR points above the ground around the box (need {cfg.min_points})")
    xy = pts[sel, :2] - np.asarray(lidar_xy, dtype=np.float64)
    fit = fit_cluster_box(xy, float(ground.height[sel].max()), replace(gcfg, min_points=cfg.min_points))
    if fit.box is None:
        why = fit.reason.replace("_", " ")
        raise FitError(f"the geometric fitter rejected the {n} points around the box ({why})")
    out = np.asarray(fit.box, dtype=np.float64).copy()
    out[:2] += np.asarray(lidar_xy, dtype=np.float64)
    if not np.isfinite(out).all():  # pragma: no cover - the fitter returns finite boxes
        raise FitError("the fitter returned a non-finite box")
    return out


def pi_periodic_mean(yaws: np.ndarray, weights: np.ndarray | None = None) -> float:
    """Mean direction of undirected axes (yaw and yaw + pi are the same), in [-pi/2, pi/2)."""
    y = np.asarray(yaws, dtype=np.float64)
    w = np.ones_like(y) if weights is None else np.asarray(weights, dtype=np.float64)
    c, s = float((w * np.cos(2 * y)).sum()), float((w * np.sin(2 * y)).sum())
    if math.hypot(c, s) < 1e-9:
        return float(y[0]) if len(y) else 0.0
    a = 0.5 * math.atan2(s, c)
    return a - math.pi if a >= math.pi / 2 else a
