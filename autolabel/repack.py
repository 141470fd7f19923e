"""LiDAR re-packing (paper Sec. 3.2): re-cut the point stream so each sweep starts outside the
radar's field of view.

A spinning LiDAR's sweep boundary (its initial scan angle) is where the rolling shutter shows:
an object at the end of one sweep and the start of the next is sampled 0.1 s apart, so a fast
car straddling the seam comes out stretched or cut short (which of the two depends on whether
it moves against or with the spin). Re-cutting at an angle the radar never looks at moves that
seam out of everything we label.

Scan geometry: a point's firing column (recorded per point) gives its scan angle exactly:
column c of a sweep fires at azimuth start + spin * 2 pi c / n_columns. The start azimuth and
the spin direction are estimated from the points themselves (`scan_geometry`), so nothing but
the drive format is assumed.

New sweep i holds the points of raw sweep i from the cut column on, then the points of raw
sweep i+1 before the cut column, in firing order. Its timestamps are linear interpolations of
its two neighbouring raw sweeps' timestamps, as in the paper: start = t_i + f (t_{i+1} - t_i)
with f the cut's fraction of a turn past the raw start, and a reference time (when the beam
crosses the reference direction, the centre of the radar's BEV grid) interpolated the same way.
Per-point firing times are kept.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from geometry.frames import apply
from radar.grid import BEVGrid

TWO_PI = 2.0 * math.pi


@dataclass
class RawSweep:
    """One sweep as recorded: points in the LiDAR frame, per-point LiDAR-clock times, columns."""

    points: np.ndarray      # (P, 4) float32 x, y, z, intensity
    t: np.ndarray           # (P,) float64
    column: np.ndarray      # (P,) int32 firing column, 0 at the sweep start
    t_start: float          # time of the sweep's first column (LiDAR clock)

    @classmethod
    def from_recorded(cls, sweep: Any) -> RawSweep:
        """From a store.drive.LidarSweep (or anything with points, t, column, t_start)."""
        return cls(sweep.points, sweep.t, sweep.column, float(sweep.t_start))


@dataclass
class RepackedSweep:
    points: np.ndarray      # (P, 4) float32, LiDAR frame
    t: np.ndarray           # (P,) float64 per-point times (LiDAR clock)
    t_start: float          # interpolated start time of the new sweep (LiDAR clock)
    t_ref: float            # interpolated time the beam crosses the reference direction
    source: tuple[int, int] # raw sweep indices the points came from
    origin: np.ndarray      # (P,) int8: 0 from the first raw sweep, 1 from the second
    index: np.ndarray       # (P,) int64 index of each point in its raw sweep


@dataclass(frozen=True)
class ScanGeometry:
    """How a sensor's columns map to scan angles (LiDAR frame)."""

    n_columns: int
    start_azimuth: float    # azimuth of column 0
    spin: int               # +1 counter-clockwise seen from above, -1 clockwise

    def fraction(self, azimuth: float) -> float:
        """Fraction of a turn, in [0, 1), past the sweep start at which the beam points at `azimuth`."""
        return float(np.mod(self.spin * (azimuth - self.start_azimuth), TWO_PI) / TWO_PI)

    def column_of(self, azimuth: float) -> int:
        return int(round(self.fraction(azimuth) * self.n_columns)) % self.n_columns

    def azimuth_of(self, column: np.ndarray) -> np.ndarray:
        return self.start_azimuth + self.spin * TWO_PI * np.asarray(column, dtype=np.float64) / self.n_columns

    def as_dict(self) -> dict:
        return {"n_columns": self.n_columns, "start_azimuth": self.start_azimuth, "spin": self.spin}


def _circ_mean(a: np.ndarray) -> tuple[float, float]:
    """Circular mean and mean resultant length."""
    c, s = float(np.mean(np.cos(a))), float(np.mean(np.sin(a)))
    return math.atan2(s, c), math.hypot(c, s)


def scan_geometry(points: np.ndarray, column: np.ndarray, n_columns: int | None = None) -> ScanGeometry:
    """Estimate start azimuth and spin direction of a sensor from one sweep's points."""
    pts = np.asarray(points)
    col = np.asarray(column, dtype=np.int64)
    r = np.hypot(pts[:, 0], pts[:, 1])
    ok = r > 0.5
    if ok.sum() < 10:
        raise ValueError("LiDAR sweep has too few points to find its scan geometry")
    step = max(1, int(ok.sum() // 20000))
    idx = np.flatnonzero(ok)[::step]
    az = np.arctan2(pts[idx, 1], pts[idx, 0]).astype(np.float64)
    n = int(n_columns) if n_columns else int(col.max()) + 1
    best: tuple[int, float, float] | None = None
    for spin in (1, -1):
        start, strength = _circ_mean(az - spin * TWO_PI * col[idx] / n)
        if best is None or strength > best[2]:
            best = (spin, start, strength)
    assert best is not None
    spin, start, strength = best
    if strength < 0.9:
        raise ValueError(f"LiDAR columns do not map to scan angles consistently (coherence {strength:.2f}); "
                         "is lidar.columns_per_sweep right?")
    return ScanGeometry(n, float(math.remainder(start, TWO_PI)), int(spin))


def cut_and_reference(geometry: ScanGeometry, T_lidar_radar: np.ndarray, grid: BEVGrid = BEVGrid(),
                      margin_m: float = 2.0) -> tuple[float, float, float]:
    """(cut azimuth, reference azimuth, clearance) in the LiDAR frame.

    The cut is the middle of the widest angular gap (seen from the LiDAR) in the radar's BEV area
    (grown by `margin_m`), so the new seam is as far from everything we label as it can be;
    `clearance` is the angle from the cut to the nearest BEV point. The reference direction
    points at the centre of the BEV grid.
    """
    xs = np.linspace(-margin_m, grid.x_max + margin_m, 60)
    ys = np.linspace(-grid.y_half - margin_m, grid.y_half + margin_m, 120)
    edge = np.concatenate([np.c_[xs, np.full_like(xs, ys[0])], np.c_[xs, np.full_like(xs, ys[-1])],
                           np.c_[np.full_like(ys, xs[0]), ys], np.c_[np.full_like(ys, xs[-1]), ys]])
    pl = apply(T_lidar_radar, np.c_[edge, np.zeros(len(edge))])
    az = np.sort(np.mod(np.arctan2(pl[:, 1], pl[:, 0]), TWO_PI))
    gaps = np.diff(np.r_[az, az[0] + TWO_PI])
    k = int(np.argmax(gaps))
    if gaps[k] < math.radians(20):
        raise ValueError("the LiDAR sees the radar's BEV area all around it: no cut angle lies outside it")
    cut = float(math.remainder(az[k] + 0.5 * gaps[k], TWO_PI))
    c = apply(T_lidar_radar, np.array([[0.5 * grid.x_max, 0.0, 0.0]]))[0]
    ref = math.atan2(c[1], c[0])
    return cut, ref, float(0.5 * gaps[k])


def repack_pair(a: RawSweep, b: RawSweep, geometry: ScanGeometry, cut_azimuth: float, ref_azimuth: float,
                source: tuple[int, int] = (0, 1)) -> RepackedSweep:
    """One new sweep from consecutive raw sweeps a, b (b must start after a)."""
    if not b.t_start > a.t_start:
        raise ValueError(f"raw sweep {source[1]} does not start after sweep {source[0]} (timestamps not increasing)")
    n = geometry.n_columns
    c_cut = geometry.column_of(cut_azimuth)
    f_cut = c_cut / n
    f_ref = geometry.fraction(ref_azimuth)
    if f_ref < f_cut:
        f_ref += 1.0
    ma = np.asarray(a.column) >= c_cut
    mb = np.asarray(b.column) < c_cut
    ia, ib = np.flatnonzero(ma), np.flatnonzero(mb)
    pts = np.concatenate([a.points[ia], b.points[ib]]).astype(np.float32, copy=False)
    ts = np.concatenate([a.t[ia], b.t[ib]])
    period = b.t_start - a.t_start
    origin = np.concatenate([np.zeros(ia.size, np.int8), np.ones(ib.size, np.int8)])
    return RepackedSweep(pts, ts, float(a.t_start + f_cut * period), float(a.t_start + f_ref * period),
                         (int(source[0]), int(source[1])), origin, np.concatenate([ia, ib]).astype(np.int64))


def repack(sweeps: list[RawSweep], geometry: ScanGeometry, cut_azimuth: float,
           ref_azimuth: float) -> list[RepackedSweep]:
    """Re-cut consecutive raw sweeps at `cut_azimuth`; returns len(sweeps) - 1 new sweeps."""
    return [repack_pair(sweeps[i], sweeps[i + 1], geometry, cut_azimuth, ref_azimuth, (i, i + 1))
            for i in range(len(sweeps) - 1)]


def reference_time(sweep: RawSweep, geometry: ScanGeometry, ref_azimuth: float, period: float) -> float:
    """Time the beam of a raw (not re-packed) sweep crosses `ref_azimuth` (for the 'before' view)."""
    return sweep.t_start + geometry.fraction(ref_azimuth) * period


__all__ = ["RawSweep", "RepackedSweep", "ScanGeometry", "scan_geometry", "cut_and_reference", "repack_pair",
           "repack", "reference_time"]
