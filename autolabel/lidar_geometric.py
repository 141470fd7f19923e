"""The geometric LiDAR vehicle detector (issue 4a): ground removal, clustering, L-shape boxes.

No learning, so it is complementary to the learned BEV detector and invariant (up to float
rounding) to the 8 test-time augmentations, which rotate / mirror about the sensor's vertical
axis. The method, its parameters and the score are documented in docs/autolabel.md.

Input: points (P, >=3) x, y, z (extra columns ignored) in a ground-aligned frame whose origin
is the sensor: the LiDAR frame with z up, ground near z = -sensor_height. Output: boxes
(M, 6) cx, cy, length, width, yaw, score in that frame, normalised (length >= width, yaw in
[-pi/2, pi/2)), optionally with z_min, z_max (M, 8).

Steps:
1. Ground: a seeded numpy RANSAC plane (reproducible, unlike open3d's parallel
   segment_plane) on a subsample of the points near the expected ground, refined by least
   squares on its inliers; a tilted plane or one far from the mount's height is replaced by
   the prior plane z = -sensor_height. A point is ground when it lies less than
   `ground_threshold` above the plane.
2. Height band: non-ground points up to `band_max` above the ground (overhanging structures,
   trees and bridges are dropped) and within [min_range, max_range] of the sensor.
3. Clustering: the band's points are binned into `cell_size` BEV cells, and the occupied
   cells' centres are clustered with open3d DBSCAN (eps = `cluster_eps`); each point takes its
   cell's label. Cells instead of points keep DBSCAN's cost bounded (a vehicle covers far
   fewer cells than it has points) and the grid is symmetric under the augmentations.
4. Box per cluster (`fit_cluster_box`): the L-shape fit of Zhang et al. (2017), closeness
   criterion, searched over yaw in [0, pi/2) (coarse grid, then a finer one around the best),
   gives the rectangle's axes; the points' extents along them give the visible rectangle.
   Non-vehicles are rejected by size and height (`REASONS`). Vehicle-size priors fill what is
   not seen: a dimension shorter than its plausible minimum is set to the prior and extended
   away from the sensor, keeping the visible (near) edge. When that is ambiguous (which
   visible side is the length, which way a side seen broadside continues), the sweep decides:
   a side whose end is cut off by a nearer return (`OcclusionMap`) is the one that may go on,
   and a completion that would cover ground the LiDAR saw (`FreeSpaceMap`) is ruled out.
   A thin face whose cut-off ends continue, through occluders' shadows, into a straight
   structure longer than a vehicle is a wall piece and is rejected (`_line_span`).
5. Fragments: a vehicle that fell apart into several clusters (a roof hit by rings metres
   apart, a side cut by a pole's shadow) is re-assembled: clusters and DBSCAN noise inside an
   accepted box join it and the union is refitted (`GeometricDetector._absorb`); rotated NMS at
   IoU `self_nms_iou` removes what duplicates remain.
6. Score in [0, 1]: geometric mean of a point-count term, a fit term (fraction of points on the
   box boundary) and a size-plausibility term (`_score`).

Bad input (empty, not (P, >=3), no finite point, all points at one spot) gives no boxes and a
logged warning, never an exception; non-finite rows are dropped (warned) and the rest is used.

The steps live in their own modules: the parameters in autolabel.lidar_geometric_config, ground
and clustering in autolabel.lidar_ground, the sweep's occlusion and free-space maps in
autolabel.lidar_sweep_maps, the box fit and score in autolabel.lidar_box_fit. This module runs
them over a sweep and names the public API.
"""
from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from autolabel.lidar_box_fit import ClusterFit, fit_cluster_box, lshape_yaw
from autolabel.lidar_geometric_config import REASONS, GeometricDetectorConfig
from autolabel.lidar_ground import GroundPlane, cluster_points, remove_ground
from autolabel.lidar_sweep_maps import FreeSpaceMap, OcclusionMap, SweepContext
from autolabel.point_checks import non_finite_rows, xyz_extent
from geometry.boxes import nms_rotated, points_in_boxes

__all__ = ["GeometricDetectorConfig", "GroundPlane", "ClusterFit", "GeometricDetector",
           "detect_vehicles", "remove_ground", "cluster_points", "lshape_yaw", "fit_cluster_box",
           "OcclusionMap", "FreeSpaceMap", "SweepContext"]

log = logging.getLogger(__name__)


def _clean(points: ArrayLike) -> np.ndarray | None:
    """Finite (P, >=3) float64 points, or None (with a warning) when there is nothing usable."""
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        log.warning("LiDAR sweep is not a numeric array (%s): no boxes", exc)
        return None
    if arr.size == 0:
        log.warning("LiDAR sweep is empty: no boxes")
        return None
    if arr.ndim != 2 or arr.shape[1] < 3:
        log.warning("LiDAR sweep must have shape (P, >=3), got %s: no boxes", arr.shape)
        return None
    finite = non_finite_rows(arr)
    if finite is not None:
        bad = int((~finite).sum())
        if bad == len(arr):
            log.warning("LiDAR sweep has no finite point (%d non-finite): no boxes", bad)
            return None
        log.warning("LiDAR sweep has %d non-finite points of %d; they are dropped", bad, len(arr))
        arr = arr[finite]
    if xyz_extent(arr) < 1e-3:
        log.warning("LiDAR sweep is degenerate (all %d points at one spot): no boxes", len(arr))
        return None
    return arr


class GeometricDetector:
    """Callable detector: `GeometricDetector(config)(points) -> (M, 6)`; see the module doc.

    `last_diagnostics` holds, after each call, the number of clusters and of rejections by
    reason, and the ground plane used (for logs and the quality report).
    """

    invariant = True  # commutes with the test-time augmentations (autolabel.tta)

    def __init__(self, config: GeometricDetectorConfig | None = None, with_height: bool = False):
        self.config = config or GeometricDetectorConfig()
        self.with_height = with_height
        self.last_diagnostics: dict = {}

    def __call__(self, points: ArrayLike) -> np.ndarray:
        return self.detect(points)

    def detect(self, points: ArrayLike) -> np.ndarray:
        cfg = self.config
        ncol = 8 if self.with_height else 6
        diag: dict[str, Any] = {"clusters": 0, "boxes": 0, **{r: 0 for r in REASONS}, "plane": None}
        self.last_diagnostics = diag
        pts = _clean(points)
        if pts is None:
            return np.zeros((0, ncol))
        is_ground, h, plane = remove_ground(pts, cfg)
        diag["plane"] = plane
        rng = np.hypot(pts[:, 0], pts[:, 1])
        keep = (~is_ground) & (h <= cfg.band_max) & (rng >= cfg.min_range) & (rng <= cfg.max_range)
        band = pts[keep]
        hb = h[keep]
        if len(band) == 0:
            return np.zeros((0, ncol))
        labels = cluster_points(band[:, :2], cfg)
        context = SweepContext(OcclusionMap(band[:, :2]),
                               FreeSpaceMap(pts[is_ground & (rng <= cfg.max_range), :2], cfg.max_range),
                               band[:, :2])
        order = np.argsort(labels, kind="stable")
        uniq, starts, counts = np.unique(labels[order], return_index=True, return_counts=True)
        members, fits = [], []
        for lab, st, cnt in zip(uniq, starts, counts, strict=True):
            if lab < 0:
                continue
            idx = order[st:st + cnt]
            members.append(idx)
            fits.append(fit_cluster_box(band[idx, :2], float(hb[idx].max()), cfg, context))
        diag["clusters"] = len(fits)
        self._absorb(band, hb, members, fits, context, np.flatnonzero(labels < 0))
        rows = []
        for fit in fits:
            if fit.box is None:
                diag[fit.reason] += 1
                continue
            row = [*fit.box, fit.score]
            if self.with_height:
                z0 = float(plane.z_at(fit.box[0], fit.box[1]))
                row += [z0, z0 + fit.height]
            rows.append(row)
        out = np.asarray(rows, dtype=np.float64).reshape(-1, ncol)
        if len(out) > 1:
            out = out[np.sort(nms_rotated(out[:, :5], out[:, 5], cfg.self_nms_iou))]
        diag["boxes"] = len(out)
        log.debug("geometric detector: %s", diag)
        return out

    def _absorb(self, band: np.ndarray, hb: np.ndarray, members: list, fits: list,
                context: SweepContext, noise: np.ndarray) -> None:
        """Merge fragments into the vehicle box that contains them, then refit (in place).

        A vehicle can fall apart into several clusters: a roof seen past an occluder is hit by
        rings metres apart, an occluder's shadow cuts a side. Largest accepted cluster first,
        any other cluster (except walls and tall structures) with at least `absorb_fraction` of
        its points inside the box enlarged by `absorb_scale` joins it, as do DBSCAN's noise
        points (`noise`: their indices) inside it or up to `absorb_reach` beyond its ends (the
        sparse rings on a long side seen at a grazing angle), and the union is refitted;
        repeated while the box keeps growing (at most `absorb_rounds` times).
        """
        cfg = self.config
        absorbable = {"ok", "few_points", "too_small", "too_low"}
        centroids = np.array([band[m, :2].mean(axis=0) for m in members]).reshape(-1, 2)
        free = np.ones(len(noise), dtype=bool)
        order = sorted((i for i, f in enumerate(fits) if f.box is not None), key=lambda i: -fits[i].n_points)
        for i in order:
            if fits[i].box is None:  # absorbed by an earlier box
                continue
            for _ in range(cfg.absorb_rounds):
                box = fits[i].box
                radius = 0.5 * math.hypot(box[2], box[3]) + 2.0
                near = np.flatnonzero(np.hypot(*(centroids - box[:2]).T) < radius)
                take = [j for j in near if j != i and fits[j].reason in absorbable
                        and points_in_boxes(band[members[j], :2], box[None], cfg.absorb_scale).mean()
                        >= cfg.absorb_fraction]
                loose = np.flatnonzero(free)
                grown = box.copy()   # noise may also extend the length (a side at a grazing angle)
                grown[2] += 2.0 * cfg.absorb_reach
                grown[3] *= cfg.absorb_scale
                loose = loose[points_in_boxes(band[noise[loose], :2], grown[None])[:, 0]]
                if not take and not len(loose):
                    break
                union = np.concatenate([members[i], noise[loose]] + [members[j] for j in take])
                refit = fit_cluster_box(band[union, :2], float(hb[union].max()), cfg, context)
                if refit.box is None:
                    break
                fits[i], members[i] = refit, union
                free[loose] = False
                for j in take:
                    fits[j] = ClusterFit(None, 0.0, "absorbed", fits[j].n_points)


def detect_vehicles(points: ArrayLike, config: GeometricDetectorConfig | None = None,
                    with_height: bool = False) -> np.ndarray:
    """Vehicle boxes (M, 6) cx, cy, length, width, yaw, score [+ z_min, z_max] of one sweep."""
    return GeometricDetector(config, with_height=with_height).detect(points)
