"""LiDAR re-packing (paper Sec. 3.2): re-cut the point stream so each sweep starts outside the
radar's field of view.

A spinning LiDAR's sweep boundary (its initial scan angle) is where the rolling shutter shows:
an object seen at the end of one sweep and the start of the next is sampled 0.1 s apart, so a
fast oncoming car straddling the seam comes out stretched or split. Re-cutting at an angle the
radar never looks at moves that seam out of everything we label.

New sweep i holds the points of raw sweep i whose scan angle lies at or after the cut, then the
points of raw sweep i+1 before the cut. Its timestamps are linear interpolations between the
neighbouring raw sweep timestamps, as in the paper: start = t_i + f (t_{i+1} - t_i) with f the
cut's fraction of a turn past the raw start, and a reference time (when the beam crosses a
chosen direction, the radar boresight by default) interpolated the same way.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class RawSweep:
    """One sweep as recorded: points in the LiDAR frame, per-point LiDAR-clock times."""

    points: np.ndarray      # (P, 4) float32 x, y, z, intensity
    t: np.ndarray           # (P,) float64
    t_start: float          # time of the sweep's first column (LiDAR clock)
    start_azimuth: float    # scan angle of the first column, LiDAR frame, radians


@dataclass
class RepackedSweep:
    points: np.ndarray      # (P, 4) float32, LiDAR frame
    t: np.ndarray           # (P,) float64 per-point times (LiDAR clock)
    t_start: float          # interpolated start time of the new sweep
    t_ref: float            # interpolated time the beam crosses the reference direction
    source: tuple[int, int] # raw sweep indices the points came from


def scan_offset(points: np.ndarray, start_azimuth: float, spin: int = 1) -> np.ndarray:
    """Angle each point's column lies past the sweep's start, in [0, 2 pi), along the spin."""
    az = np.arctan2(points[:, 1], points[:, 0])
    return np.mod(spin * (az - start_azimuth), 2 * math.pi)


def repack(sweeps: list[RawSweep], cut_azimuth: float, ref_azimuth: float, spin: int = 1) -> list[RepackedSweep]:
    """Re-cut consecutive raw sweeps at `cut_azimuth`; returns len(sweeps) - 1 new sweeps.

    All raw sweeps must share one start azimuth (a sensor's scan phase is fixed). `spin` is +1 for
    counter-clockwise rotation seen from above, -1 for clockwise.
    """
    if len(sweeps) < 2:
        return []
    start = sweeps[0].start_azimuth
    for i, s in enumerate(sweeps):
        if abs(math.remainder(s.start_azimuth - start, 2 * math.pi)) > 1e-3:
            raise ValueError(f"raw sweep {i} starts at a different scan angle ({math.degrees(s.start_azimuth):.2f} deg vs {math.degrees(start):.2f} deg)")
        if i and not s.t_start > sweeps[i - 1].t_start:
            raise ValueError(f"raw sweep {i} does not start after sweep {i - 1} (timestamps not increasing)")
    f_cut = float(np.mod(spin * (cut_azimuth - start), 2 * math.pi)) / (2 * math.pi)
    f_ref = float(np.mod(spin * (ref_azimuth - cut_azimuth), 2 * math.pi)) / (2 * math.pi)
    out = []
    for i in range(len(sweeps) - 1):
        a, b = sweeps[i], sweeps[i + 1]
        off_a = scan_offset(a.points, start, spin) / (2 * math.pi)
        off_b = scan_offset(b.points, start, spin) / (2 * math.pi)
        ma, mb = off_a >= f_cut, off_b < f_cut
        oa = np.argsort(off_a[ma], kind="stable")
        ob = np.argsort(off_b[mb], kind="stable")
        pts = np.concatenate([a.points[ma][oa], b.points[mb][ob]])
        ts = np.concatenate([a.t[ma][oa], b.t[mb][ob]])
        period = b.t_start - a.t_start
        t_start = a.t_start + f_cut * period
        # the reference direction is f_ref of a turn past the cut; it may fall in sweep b's part
        c = sweeps[i + 2].t_start - b.t_start if i + 2 < len(sweeps) else period
        frac = f_cut + f_ref
        t_ref = a.t_start + frac * period if frac < 1 else b.t_start + (frac - 1) * c
        out.append(RepackedSweep(pts.astype(np.float32, copy=False), ts, float(t_start), float(t_ref), (i, i + 1)))
    return out


def reference_time(sweep: RawSweep, ref_azimuth: float, period: float, spin: int = 1) -> float:
    """Time the beam of a raw (not re-packed) sweep crosses `ref_azimuth` (for the 'before' view)."""
    f = float(np.mod(spin * (ref_azimuth - sweep.start_azimuth), 2 * math.pi)) / (2 * math.pi)
    return sweep.t_start + f * period
