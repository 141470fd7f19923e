"""The BEV grid and the polar grid: the one definition of every image axis in the project.

Cartesian BEV (radar frame): x in [0, X_MAX] forward, y in [-Y_HALF, +Y_HALF].
Row 0 is the far edge (x = X_MAX), column 0 the left edge (y = +Y_HALF), so the image reads
like a map with forward up. Pixel centre (r, c): x = X_MAX - (r + 0.5) * res,
y = Y_HALF - (c + 0.5) * res.

Polar: rows are range bins from 0 m (r = range_resolution * row; the radar profile's bin, the
paper radar's 0.15 m by default), columns are azimuth
centres from -pi/2 to +pi/2: phi_j = -pi/2 + (j + 0.5) * pi / n_azimuth.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from radar.params import RANGE_RESOLUTION

X_MAX = 40.0
Y_HALF = 40.0
DEFAULT_RESOLUTION = 0.25
PAPER_RESOLUTION = 0.125
DEFAULT_N_AZIMUTH = 512
MAX_BEV_CELLS = 1600 * 3200   # the 0.025 m grid of the default 40 x 80 m area


@dataclass(frozen=True)
class BEVGrid:
    """Cartesian BEV grid in the radar frame. Immutable and hashable so lookups can be cached."""

    resolution: float = DEFAULT_RESOLUTION
    x_max: float = X_MAX
    y_half: float = Y_HALF

    def __post_init__(self) -> None:
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"BEV resolution must be a positive number of metres, got {self.resolution!r}")
        rows, cols = self.x_max / self.resolution, 2 * self.y_half / self.resolution
        if rows * cols > MAX_BEV_CELLS:   # 1e-4 m would ask for terabytes per image
            raise ValueError(f"BEV resolution {self.resolution} m gives a {rows:.4g} x {cols:.4g} grid, more than "
                             f"{MAX_BEV_CELLS:,} pixels (the finest at the default extent is 0.025 m)")
        for n, extent, cells in (("rows", self.x_max, rows), ("columns", 2 * self.y_half, cols)):
            if abs(cells - round(cells)) > 1e-6:
                raise ValueError(f"BEV resolution {self.resolution} m does not divide the grid's {n} extent {extent} m")

    @property
    def rows(self) -> int:
        return int(round(self.x_max / self.resolution))

    @property
    def cols(self) -> int:
        return int(round(2 * self.y_half / self.resolution))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @cached_property
    def x_m(self) -> np.ndarray:
        """x of each row's pixel centre (float64, decreasing)."""
        return self.x_max - (np.arange(self.rows) + 0.5) * self.resolution

    @cached_property
    def y_m(self) -> np.ndarray:
        """y of each column's pixel centre (float64, decreasing)."""
        return self.y_half - (np.arange(self.cols) + 0.5) * self.resolution

    def xy_to_rc(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (row, col) of metric points; integer part + 0.5 is the pixel centre."""
        r = (self.x_max - np.asarray(x, dtype=np.float64)) / self.resolution - 0.5
        c = (self.y_half - np.asarray(y, dtype=np.float64)) / self.resolution - 0.5
        return r, c

    def rc_to_xy(self, r: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Metric (x, y) of fractional pixel coordinates (pixel centres at integers)."""
        x = self.x_max - (np.asarray(r, dtype=np.float64) + 0.5) * self.resolution
        y = self.y_half - (np.asarray(c, dtype=np.float64) + 0.5) * self.resolution
        return x, y

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True where (x, y) lies inside the grid's area."""
        x = np.asarray(x)
        y = np.asarray(y)
        return (x >= 0.0) & (x < self.x_max) & (y > -self.y_half) & (y <= self.y_half)

    @property
    def max_range(self) -> float:
        """Farthest point of the grid from the radar (the far corners)."""
        return math.hypot(self.x_max, self.y_half)


@dataclass(frozen=True)
class PolarGrid:
    """Polar range x azimuth grid: rows are range bins from 0 m, columns azimuth centres."""

    n_range: int
    n_azimuth: int = DEFAULT_N_AZIMUTH
    range_resolution: float = RANGE_RESOLUTION

    @classmethod
    def covering(cls, bev: BEVGrid, n_azimuth: int = DEFAULT_N_AZIMUTH,
                 range_resolution: float = RANGE_RESOLUTION, max_bins: int | None = None) -> "PolarGrid":
        """The smallest polar grid whose range reaches every pixel of `bev`, plus one bin of margin.

        `range_resolution` is the radar profile's bin size; `max_bins` its samples per chirp: a
        radar whose maximum range falls short of the grid's corners fills what it reaches, and
        the BEV pixels beyond get the floor."""
        if not (math.isfinite(range_resolution) and range_resolution > 0):
            raise ValueError(f"range resolution must be a positive number of metres, got {range_resolution}")
        n_range = int(math.ceil(bev.max_range / range_resolution)) + 2
        if max_bins is not None:
            n_range = min(n_range, int(max_bins))
        return cls(n_range=n_range, n_azimuth=n_azimuth, range_resolution=float(range_resolution))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.n_range, self.n_azimuth)

    @cached_property
    def range_m(self) -> np.ndarray:
        return np.arange(self.n_range) * self.range_resolution

    @cached_property
    def azimuth_rad(self) -> np.ndarray:
        return -math.pi / 2 + (np.arange(self.n_azimuth) + 0.5) * (math.pi / self.n_azimuth)

    def ra_to_rc(self, rng: np.ndarray, az: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (row, col) of polar points, row/col integers at bin/column centres."""
        row = np.asarray(rng, dtype=np.float64) / self.range_resolution
        col = (np.asarray(az, dtype=np.float64) + math.pi / 2) / (math.pi / self.n_azimuth) - 0.5
        return row, col


def polar_lookup(bev: BEVGrid, polar: PolarGrid) -> tuple[np.ndarray, np.ndarray]:
    """For each BEV pixel centre, the fractional (row, col) in `polar` to sample.

    The single source of the polar -> Cartesian mapping: cv2.remap in radar/ and the
    differentiable grid_sample layer in detector/ both use it. Returns two float32 arrays of
    shape bev.shape.
    """
    xx, yy = np.meshgrid(bev.x_m, bev.y_m, indexing="ij")
    rng = np.hypot(xx, yy)
    az = np.arctan2(yy, xx)
    row, col = polar.ra_to_rc(rng, az)
    return row.astype(np.float32), col.astype(np.float32)
