"""img-fft and img-music: polar (range x azimuth) dB images resampled onto the Cartesian BEV grid.

The lookup is radar.grid.polar_lookup (the one definition of the mapping), precomputed and
cached per (BEV grid, polar grid) pair, and applied with cv2.remap, bilinear, on the dB
values. Azimuth beyond the outermost column centres (the last half column before +-90 deg)
takes the edge column; pixels beyond the polar grid's last range bin (none, for
PolarGrid.covering) get the floor. The result is shifted so its own maximum is 0 dB again.

Anti-aliasing (peak-preserving): returns are not much wider than a pixel in range (Hann main
lobe, about 0.2 m at -3 dB), and far narrower than a pixel in azimuth at near range (a polar
column is 0.006 rad, 3 cm at 5 m, and a MUSIC peak can be a few columns wide). Plain point
sampling at pixel centres would catch such a peak only where a pixel centre happens to lie
on it, so a target's arc would peak wherever the pixel grid crosses it rather than at the
target (by several pixels for the broad FFT lobe at +-60 deg). So before sampling, the polar
image is max-filtered over +-0.6 pixel in range (on range bins oversampled by linear
interpolation where a pixel is smaller than about two bins) and over +-0.6 pixel of arc in
azimuth (a column count that falls with range, to none beyond about 49 m at 0.25 m/px): every
pixel shows the brightest return within about 0.6 pixel of its centre. Peaks keep their
value and position to within a pixel; the cost is that speckle in noise-only areas near the
radar reads a few dB brighter than a point sample would.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from radar.grid import BEVGrid, PolarGrid, polar_lookup
from radar.scale import FLOOR_DB, renormalise_db

PLATEAU = 0.6   # half-width of the range max filter, in pixels


@lru_cache(maxsize=32)
def range_filter(bev: BEVGrid, polar: PolarGrid) -> tuple[int, int]:
    """(oversampling s, max-filter half-width h in oversampled bins), h / s bins ~ 0.6 pixel."""
    target = PLATEAU * bev.resolution / polar.range_resolution    # half-width in range bins
    s = max(1, int(np.ceil(1.0 / target - 1e-9)))
    return s, max(1, int(np.floor(target * s + 0.5)))


@lru_cache(maxsize=32)
def azimuth_filter_bands(bev: BEVGrid, polar: PolarGrid) -> tuple[tuple[int, int, int], ...]:
    """(half-width in columns, first row, end row) bands of the oversampled polar rows.

    The half-width falls with range, so each width is one contiguous band of rows.
    """
    s, _ = range_filter(bev, polar)
    n_rows = s * (polar.n_range - 1) + 1
    rng = np.arange(n_rows) * (polar.range_resolution / s)
    col_width = np.pi / polar.n_azimuth
    w = np.floor(PLATEAU * bev.resolution / (np.maximum(rng, 1e-12) * col_width) + 0.5)
    w = np.minimum(w, polar.n_azimuth).astype(np.int64)
    bands = []
    for width in np.unique(w[w >= 1]):
        rows = np.flatnonzero(w == width)
        bands.append((int(width), int(rows[0]), int(rows[-1]) + 1))
    return tuple(bands)


@lru_cache(maxsize=16)
def cartesian_maps(bev: BEVGrid, polar: PolarGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """cv2.remap maps (map_x = polar column, map_y = oversampled polar row, float32) and the
    mask of pixels outside the polar grid."""
    row, col = polar_lookup(bev, polar)
    s, _ = range_filter(bev, polar)
    outside = (row < 0) | (row > polar.n_range - 1)
    col = np.clip(col, 0.0, polar.n_azimuth - 1).astype(np.float32)
    row = np.ascontiguousarray(row * s, dtype=np.float32)
    for a in (col, row, outside):
        a.setflags(write=False)
    return col, row, outside


def _oversample_rows(img: np.ndarray, s: int) -> np.ndarray:
    """Linear interpolation onto rows j / s, j = 0 .. s (n - 1)."""
    if s == 1:
        return img
    n, m = img.shape
    out = np.empty((s * (n - 1) + 1, m), dtype=np.float32)
    step = img[1:] - img[:-1]
    for t in range(s):
        out[t:-1:s] = img[:-1] + step * np.float32(t / s)
    out[-1] = img[-1]
    return out


def to_cartesian(polar_db: np.ndarray, bev: BEVGrid, polar: PolarGrid,
                 floor_db: float = FLOOR_DB) -> np.ndarray:
    """float32 bev.shape image: peak-preserving bilinear resampling of a polar dB image,
    max at 0 dB."""
    if polar_db.shape != polar.shape:
        raise ValueError(f"polar image has shape {polar_db.shape}, expected {polar.shape}")
    map_x, map_y, outside = cartesian_maps(bev, polar)
    s, h = range_filter(bev, polar)
    src = _oversample_rows(np.ascontiguousarray(polar_db, dtype=np.float32), s)
    src = cv2.dilate(src, np.ones((2 * h + 1, 1), np.uint8))        # max filter in range
    for width, a, b in azimuth_filter_bands(bev, polar):               # and in azimuth
        src[a:b] = cv2.dilate(src[a:b], np.ones((1, 2 * width + 1), np.uint8))
    out = cv2.remap(src, map_x, map_y, interpolation=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=float(floor_db))
    if outside.any():
        out[outside] = floor_db
    return renormalise_db(out, floor_db)
