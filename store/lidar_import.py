"""Turn recorded LiDAR clouds into the drive format's sweeps (docs/drive-format.md, docs/import.md).

The drive format wants, per sweep: points (P, 4) float32 x, y, z, intensity in the LiDAR frame, in
firing order; a firing time per point on the LiDAR clock; `ring` with 0 = the highest beam; the
firing `column` counted from the sweep's start; and the sweep's start time. Drivers record these
in different ways, so this module normalises them:

- **Per-point time**, from whichever field the cloud has (TIME_FIELDS): Velodyne `time` (float32
  seconds relative to the message stamp; drivers stamp the first or the last packet, so offsets can
  be negative), Ouster `t` (uint32 ns after the stamp), Hesai / RoboSense `timestamp` (float64
  absolute seconds). A cloud without any gets a rolling-shutter time derived from its azimuth over
  one sweep period, and the result says so (`time_field: "azimuth"`).
- **Ring**: whatever the driver numbers, rings are ranked by their median elevation, highest
  first, so Velodyne's "0 = lowest" and Ouster's "0 = highest" both come out right. A cloud without
  a ring field gets rings from its elevation clusters.
- **Dropped points**: NaN or infinite coordinates and all-zero points (Ouster's organised clouds
  hold zeros for missing returns) are dropped and counted.
- Points are sorted into firing order by time, and `column = floor((t - t_start) / period * columns)`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["ImportedSweep", "CloudError", "TIME_FIELDS", "normalise_sweep", "estimate_columns", "lidar_meta"]

# field name -> how its value becomes an absolute time
TIME_FIELDS = {"time": "relative_s", "t": "relative_ns", "timestamp": "absolute_s"}
INTENSITY_FIELDS = ("intensity", "reflectivity", "i")
_RING_FIELDS = ("ring", "channel", "laser_id", "line")


class CloudError(ValueError):
    """A point cloud that cannot become a sweep (the message names the cloud)."""


@dataclass
class ImportedSweep:
    """One sweep in the drive format's arrays, with what normalising it did."""

    points: np.ndarray
    t: np.ndarray
    ring: np.ndarray
    column: np.ndarray
    t_start: float
    time_field: str
    dropped_nan: int = 0
    dropped_zero: int = 0
    stats: dict = field(default_factory=dict)


def _xyz(cloud: np.ndarray, where: str) -> np.ndarray:
    names = cloud.dtype.names or ()
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise CloudError(f"{where}: the cloud has no {'/'.join(missing)} field (fields: {', '.join(names) or 'none'})")
    return np.stack([np.asarray(cloud[c], dtype=np.float64) for c in "xyz"], axis=1)


def _times(cloud: np.ndarray, stamp: float, xyz: np.ndarray, period: float) -> tuple[np.ndarray, str]:
    names = cloud.dtype.names or ()
    for name, kind in TIME_FIELDS.items():
        if name in names:
            v = np.asarray(cloud[name], dtype=np.float64)
            if kind == "relative_s":
                return stamp + v, name
            if kind == "relative_ns":
                return stamp + v * 1e-9, name
            return v, name
    # No time: one rotation over `period`, starting at the first point's azimuth, in the direction
    # the points run in storage order (drivers store firing order).
    az = np.unwrap(np.arctan2(xyz[:, 1], xyz[:, 0]))
    head = np.diff(az[: min(len(az), 2000)])
    spin = 1.0 if np.median(head) >= 0 else -1.0 if len(head) else 1.0
    frac = np.mod(spin * (az - az[0]), 2 * np.pi) / (2 * np.pi)
    return stamp + frac * period, "azimuth"


_BEAM_COUNTS = (1, 2, 4, 8, 16, 32, 40, 64, 128)   # spinning LiDARs have one of these beam counts


def _rings(cloud: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """uint8 ring per point, 0 = the highest beam.

    A ring field whose ids run monotonically with elevation keeps its numbering, flipped where the
    driver counts from the lowest beam (Velodyne): ring = N - 1 - id, N the smallest usual beam
    count above every id, so a beam that saw nothing in one sweep does not renumber the others.
    Otherwise (no field, or ids out of elevation order) the rings are ranked by median elevation."""
    names = cloud.dtype.names or ()
    elev = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
    raw = next((np.asarray(cloud[n]).astype(np.int64) for n in _RING_FIELDS if n in names), None)
    field = raw is not None
    if raw is None:
        # Elevation clusters: beams of a spinning LiDAR sit at fixed elevations.
        deg = np.degrees(elev)
        order = np.sort(deg)
        gaps = np.flatnonzero(np.diff(order) > 0.15)
        edges = (order[gaps] + order[gaps + 1]) / 2.0
        raw = np.searchsorted(edges, deg)
    ids, inv = np.unique(raw, return_inverse=True)
    med = np.array([np.median(elev[inv == k]) for k in range(len(ids))])
    if field and len(ids) > 1 and ids.min() >= 0:
        step = np.diff(med)
        n = next((c for c in _BEAM_COUNTS if c > ids.max()), int(ids.max()) + 1)
        if np.all(step > 0) and n <= 256:          # id 0 the lowest beam
            return (n - 1 - raw).astype(np.uint8)
        if np.all(step < 0) and ids.max() < 256:   # id 0 the highest beam already
            return raw.astype(np.uint8)
    rank = np.empty(len(ids), dtype=np.int64)
    rank[np.argsort(-med, kind="stable")] = np.arange(len(ids))
    if len(ids) > 256:
        raise CloudError(f"the cloud has {len(ids)} rings; at most 256 are supported")
    return rank[inv].astype(np.uint8)


def estimate_columns(ring: np.ndarray, t: np.ndarray, period: float) -> int:
    """Firing columns per sweep. Each ring fires once a column, so the typical time between two
    consecutive points of one ring is the column period (the median over rings, robust to
    columns without a return); without distinct times, the point count of the fullest ring."""
    if not ring.size:
        return 0
    steps = []
    for r in np.unique(ring):
        tr = np.sort(t[ring == r])
        d = np.diff(tr)
        d = d[d > 0]
        if d.size >= 8:
            steps.append(float(np.median(d)))
    if steps and period > 0:
        n = int(round(period / float(np.median(steps))))
        if n >= 1:
            return n
    return int(np.bincount(ring).max())


def normalise_sweep(cloud: np.ndarray, stamp: float, period: float, where: str,
                    columns: int | None = None) -> ImportedSweep:
    """A structured point array (PointCloud2, PCD or KITTI fields) as one drive-format sweep.

    `stamp` is the message or file time, `period` the sweep period (for azimuth-derived times and
    the columns), `columns` the firing columns per sweep (estimated from the fullest ring if None)."""
    cloud = np.asarray(cloud).reshape(-1)
    xyz = _xyz(cloud, where)
    finite = np.isfinite(xyz).all(axis=1)
    zero = finite & (np.abs(xyz).sum(axis=1) == 0.0)
    keep = finite & ~zero
    if not keep.any():
        raise CloudError(f"{where}: no valid point (all NaN or zero)")
    cloud, xyz = cloud[keep], xyz[keep]
    t, time_field = _times(cloud, float(stamp), xyz, float(period))
    if not np.isfinite(t).all():
        raise CloudError(f"{where}: non-finite per-point times in field {time_field!r}")
    order = np.argsort(t, kind="stable")
    cloud, xyz, t = cloud[order], xyz[order], t[order]
    names = cloud.dtype.names or ()
    inten_name = next((n for n in INTENSITY_FIELDS if n in names), None)
    inten = np.asarray(cloud[inten_name], dtype=np.float64) if inten_name else np.zeros(len(cloud))
    top = float(np.max(inten)) if inten.size else 0.0
    if top > 1.0:                      # 0..255 (Velodyne) or raw counts: scale into [0, 1]
        inten = inten / (255.0 if top <= 255.0 else top)
    ring = _rings(cloud, xyz)
    n_cols = int(columns) if columns else estimate_columns(ring, t, float(period))
    t_start = float(t[0])
    frac = (t - t_start) / float(period)
    # A thousandth of a column of slack: a time stored as float32 seconds after the stamp is off
    # by a few ns, which must not move a point at a column's first instant into the column before
    # (a laser's own firing offset inside a column is microseconds, far above it).
    column = np.clip(np.floor(frac * n_cols + 1e-3), 0, n_cols - 1).astype(np.int32)
    points = np.column_stack([xyz, np.clip(inten, 0.0, 1.0)]).astype(np.float32)
    return ImportedSweep(points, t, ring, column, t_start, time_field, int((~finite).sum()), int(zero.sum()),
                         {"columns": n_cols, "span_s": float(t[-1] - t[0])})


def lidar_meta(sweeps: list[ImportedSweep], model: str, period: float) -> dict:
    """drive.json's `lidar` section estimated from imported sweeps (what a simulator states)."""
    rings = max(int(s.ring.max()) + 1 for s in sweeps)
    elev = np.zeros(rings)
    sample = sweeps[len(sweeps) // 2]
    xyz = sample.points[:, :3].astype(np.float64)
    e = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    for r in range(rings):
        m = sample.ring == r
        elev[r] = float(np.median(e[m])) if m.any() else float("nan")
    cols = int(np.median([s.stats["columns"] for s in sweeps]))
    rng = np.linalg.norm(xyz, axis=1)
    return {"model": model, "n_beams": rings, "rate_hz": 1.0 / period, "columns_per_sweep": cols,
            "azimuth_step_deg": 360.0 / cols if cols else None,
            "elevation_deg": [None if np.isnan(v) else round(float(v), 3) for v in elev],
            "min_range_m": round(float(rng.min()), 3), "max_range_m": round(float(rng.max()), 3),
            "clock": "lidar", "points": "x, y, z, intensity in the LiDAR frame; imported"}
