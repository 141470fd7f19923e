"""The geometric LiDAR detector's parameters (autolabel.lidar_geometric; docs/autolabel.md)."""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["GeometricDetectorConfig", "REASONS"]

# Why a cluster gives no box of its own (keys of the diagnostics counters).
REASONS = ("absorbed", "few_points", "too_small", "too_long", "too_wide", "long_thin", "wall_piece",
           "too_low", "too_tall")


@dataclass(frozen=True)
class GeometricDetectorConfig:
    """Parameters of the geometric detector (metres unless named otherwise)."""

    sensor_height: float = 1.95          # ground expected at z = -sensor_height
    min_range: float = 1.5               # ignore returns closer than this (own vehicle)
    max_range: float = 70.0              # beyond the radar grid's reach (about 57 m): ignored
    # ground plane
    ground_threshold: float = 0.2        # a point lower than this above the plane is ground
    ransac_band: float = 0.5             # plane candidates: within this of the prior plane
    ransac_distance: float = 0.1         # RANSAC inlier distance
    ransac_iterations: int = 60
    ransac_max_points: int = 6000        # subsample of candidates given to RANSAC
    ransac_seed: int = 0
    plane_min_normal_z: float = 0.995    # tilt limit (about 5.7 deg) of an accepted plane
    plane_max_offset: float = 0.5        # |plane height - prior| limit at the sensor
    # height band and clustering
    band_max: float = 4.6                # points higher than this above the ground are dropped
    cell_size: float = 0.15              # BEV cell of the clustering
    cluster_eps: float = 0.6             # DBSCAN radius between cell centres
    dbscan_min_points: int = 3           # DBSCAN core cells need this many cells within eps
    # cluster acceptance (observed, before priors)
    min_points: int = 10
    min_extent: float = 0.9              # longest visible side below this: pole, sign, person
    max_length: float = 13.0             # longest visible side above this: wall, guardrail
    max_width: float = 3.0               # shorter visible side above this: building, hedge
    thin_width: float = 0.5              # a visible side this thin ...
    thin_max_length: float = 7.0         # ... and longer than this ...
    tall_vehicle_height: float = 2.4     # ... is a wall or fence unless at least this tall
    line_corridor: float = 0.35          # a thin face with a cut-off end is followed along its
    line_widen: float = 0.02             # line (corridor this wide, widening this per metre)
    line_max_gap: float = 50.0           # across shadows up to this long; a line longer than
                                         # max_length is a wall, not a vehicle side
    min_height: float = 1.2              # guardrails, kerbs, low walls are lower
    max_height: float = 4.3              # taller: building, tree, lamp post
    # fragments inside a vehicle box join it; duplicates left after that are suppressed
    absorb_scale: float = 1.15           # box enlargement for the containment test
    absorb_fraction: float = 0.5         # share of a fragment's points inside the box
    absorb_reach: float = 2.5            # noise points this far beyond a box's ends join it
    absorb_rounds: int = 8               # refits per box at most
    self_nms_iou: float = 0.3            # NMS among this detector's own boxes
    # vehicle-size priors
    length_split: float = 2.5            # a visible side at least this long is the length axis
    min_length: float = 3.4              # a shorter visible length is filled to prior_length
    min_width: float = 1.5               # a narrower visible width is filled to prior_width
    prior_length: float = 4.5
    prior_width: float = 1.85
    # L-shape search
    lshape_coarse_steps: int = 45        # yaw grid over [0, pi/2): 2 deg
    lshape_refine_steps: int = 8         # finer grid over +-1 coarse step: 0.25 deg
    lshape_d0: float = 0.05              # closeness floor (Zhang et al.'s d0), m
    max_fit_points: int = 500            # larger clusters are subsampled (evenly) for the fit
    # score
    score_points_scale: float = 40.0     # s_count = 1 - exp(-n / scale)
    fit_tolerance: float = 0.2           # a point within this of the box boundary fits
    typical_length: tuple[float, float] = (3.4, 6.0)
    typical_width: tuple[float, float] = (1.5, 2.2)
    typical_height: tuple[float, float] = (1.2, 2.2)
    size_softness: tuple[float, float, float] = (2.0, 0.3, 0.8)  # length, width, height

    def __post_init__(self) -> None:
        positive = ("cell_size", "cluster_eps", "ground_threshold", "ransac_distance",
                    "band_max", "max_range", "prior_length", "prior_width", "lshape_d0",
                    "score_points_scale", "fit_tolerance")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"geometric detector {name} must be a positive number, got {v!r}")
        for name in ("lshape_coarse_steps", "ransac_iterations", "ransac_max_points", "min_points",
                     "dbscan_min_points", "max_fit_points"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"geometric detector {name} must be at least 1, got {getattr(self, name)!r}")
        if self.band_max <= self.max_height:
            raise ValueError(f"band_max ({self.band_max}) must exceed max_height ({self.max_height}) "
                             "so that a structure cut by the band top reads as too tall")
        if self.min_range >= self.max_range:
            raise ValueError(f"min_range ({self.min_range}) must be below max_range ({self.max_range})")
