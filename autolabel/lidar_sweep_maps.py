"""What the whole sweep tells the box fit of one cluster (autolabel.lidar_geometric, step 4):
where a nearer return cuts a side off (`OcclusionMap`) and where the ground was seen, so that no
vehicle can stand there (`FreeSpaceMap`)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["OcclusionMap", "FreeSpaceMap", "SweepContext"]


class OcclusionMap:
    """Nearest non-ground return per azimuth bin, to tell a cut-off side from a real end.

    A visible side of a vehicle ends either at the vehicle's corner (beyond it, in azimuth, the
    sensor sees farther things or nothing) or where something nearer hides the rest (beyond it
    is a nearer return). `ends_occluded` answers that for the two azimuth extremes of a cluster.
    The sensor is at the origin of the points' frame.
    """

    def __init__(self, xy: np.ndarray, bin_deg: float = 0.25, window_bins: int = 4, margin: float = 0.3):
        self.n_bins = int(round(360.0 / bin_deg))
        self.bin = 2.0 * math.pi / self.n_bins
        self.window = int(window_bins)
        self.margin = float(margin)
        self.nearest = np.full(self.n_bins, np.inf)
        xy = np.asarray(xy, dtype=np.float64)
        if len(xy):
            np.minimum.at(self.nearest, self._bins(np.arctan2(xy[:, 1], xy[:, 0])), np.hypot(xy[:, 0], xy[:, 1]))

    def _bins(self, az: np.ndarray) -> np.ndarray:
        return np.floor((np.asarray(az) + math.pi) / self.bin).astype(np.int64) % self.n_bins

    def fraction_shadowed(self, xy: np.ndarray) -> float:
        """Share of the points (n, 2) behind a nearer return (in their own azimuth bin or a
        neighbour): places the sensor could not have seen. 1 for no points."""
        if len(xy) == 0:
            return 1.0
        b = self._bins(np.arctan2(xy[:, 1], xy[:, 0]))
        r = np.hypot(xy[:, 0], xy[:, 1]) - self.margin
        near = np.minimum(np.minimum(self.nearest[b], self.nearest[(b + 1) % self.n_bins]),
                          self.nearest[(b - 1) % self.n_bins])
        return float(np.mean(near < r))

    def ends_occluded(self, xy: np.ndarray) -> tuple[tuple[bool, bool], np.ndarray]:
        """((occluded beyond the clockwise end, beyond the counter-clockwise end), the two end
        points (2, 2)) of a cluster's points (n, 2)."""
        az = np.arctan2(xy[:, 1], xy[:, 0])
        ref = math.atan2(xy[:, 1].mean(), xy[:, 0].mean())
        rel = np.mod(az - ref + math.pi, 2 * math.pi) - math.pi
        ends = (int(np.argmin(rel)), int(np.argmax(rel)))
        out = []
        for end, sign in zip(ends, (-1.0, 1.0), strict=True):
            r_end = math.hypot(xy[end, 0], xy[end, 1])
            beyond = az[end] + sign * self.bin * np.arange(1, self.window + 1)
            out.append(bool((self.nearest[self._bins(beyond)] < r_end - self.margin).any()))
        return (out[0], out[1]), xy[list(ends)]


class FreeSpaceMap:
    """BEV cells where the sensor saw the ground: a vehicle box cannot cover them.

    A ray that reached the ground inside a box's footprint passed through where the vehicle's
    body would be, so a hypothesis box over such cells is contradicted by the sweep. Used to
    choose between the ways of completing a partly seen vehicle (`fit_cluster_box`). The grid
    is aligned to the sensor origin, so it commutes with the test-time augmentations.
    """

    def __init__(self, ground_xy: np.ndarray, half_extent: float, cell: float = 0.2, margin: float = 0.3):
        self.cell = float(cell)
        self.margin = float(margin)
        self.n = int(math.ceil(half_extent / self.cell)) + 1      # cells per half axis
        self.hit = np.zeros((2 * self.n, 2 * self.n), dtype=bool)
        i, j = self._index(np.asarray(ground_xy, dtype=np.float64).reshape(-1, 2)[:, 0],
                           np.asarray(ground_xy, dtype=np.float64).reshape(-1, 2)[:, 1])
        ok = (i >= 0) & (i < 2 * self.n) & (j >= 0) & (j < 2 * self.n)
        self.hit[i[ok], j[ok]] = True

    def _index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (np.floor(x / self.cell).astype(np.int64) + self.n,
                np.floor(y / self.cell).astype(np.int64) + self.n)

    def violations(self, box: np.ndarray) -> int:
        """Ground-hit cells inside `box` (cx, cy, length, width, yaw) shrunk by `margin` per side."""
        hl, hw = 0.5 * box[2] - self.margin, 0.5 * box[3] - self.margin
        if hl <= 0 or hw <= 0:
            return 0
        u = np.arange(-hl, hl + 1e-9, 0.5 * self.cell)
        v = np.arange(-hw, hw + 1e-9, 0.5 * self.cell)
        uu, vv = np.meshgrid(u, v, indexing="ij")
        c, s = math.cos(box[4]), math.sin(box[4])
        i, j = self._index(box[0] + c * uu - s * vv, box[1] + s * uu + c * vv)
        ok = (i >= 0) & (i < 2 * self.n) & (j >= 0) & (j < 2 * self.n)
        key = np.unique(i[ok] * (2 * self.n) + j[ok])
        return int(self.hit.reshape(-1)[key].sum())


@dataclass
class SweepContext:
    """What a cluster fit may consult about the rest of the sweep (all optional)."""

    occlusion: OcclusionMap | None = None     # nearest return per azimuth
    free_space: FreeSpaceMap | None = None    # where the ground was seen
    band_xy: np.ndarray | None = None         # every non-ground point in the height band
