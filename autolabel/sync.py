"""Automatic radar <-> LiDAR clock-offset estimation (beyond the paper's manual offset).

Convention (the DB's, db/models.py): `t_radar = t_lidar + offset`.

The offset shows wherever something moves relative to the sensors: a LiDAR point fired at
LiDAR time t is where its object was at radar time t + offset. For a candidate offset, the
LiDAR points of each moving object are carried with the object's velocity to the two radar
frames that bracket t + offset, and the radar's response there is read (blended linearly in
time, so the score is continuous in the offset). The offset where the objects' responses agree
best over a search window wins (`estimate_offset`); `sync_drive` picks the sweeps and frames.

* Objects: the re-packed sweep's points between `min_height_m` and `max_height_m` above the
  nominal ground (bumper to shoulder height: no roofs, which the radar does not see), in the
  radar frame and its BEV area, grouped by connected cells of a `cell_m` occupancy grid.
  Clusters longer than `max_cluster_extent_m` (walls, guardrails: their visible part slides
  along them) and clusters at the edge of the BEV area or beyond +-`max_azimuth_deg` (partly
  seen) are dropped. Of each cluster only its radar-facing edge is scored: per 0.5 deg of
  azimuth, the points within `edge_depth_m` of the nearest, because the radar ranges the
  nearest surface.
* Velocities (relative to the sensors, so a parked car seen from a moving ego moves too, which
  is what makes the offset observable without traffic): each cluster is matched to the nearest
  cluster of the previous and of the next re-packed sweep (mutual nearest, similar size); the
  translation between them is refined by a few trimmed point-to-point ICP steps; velocity =
  translation / time between the clusters' mean firing times. Clusters slower than
  `min_speed_m_s` carry no timing information and are left out.
* Radar response: per radar frame, the polar FFT power in dB over each range bin's median (its
  background), mapped to [0, 1] over 0..`response_span_db`. Apparent range includes the FMCW
  range-Doppler shift, r + rdot f_c / S (4 ms x rdot for this radar; drive.json gives f_c and S):
  left out, it would bias the offset by about that much. Radar returns fluctuate from scan to
  scan (Swerling 1), so each frame's response is divided by its maximum around the object's
  possible path: only *where* the radar responds counts, not how strongly.
* Voting: each object's curve over the window is scaled to [0, 1] and raised to the power
  `sharpen` (its best offsets dominate, a second peak from a neighbouring structure matters
  less), weighted by min(speed / `speed_ref_m_s`, 1) (fast objects time the offset more
  sharply), and the curves are averaged. Coarse grid over [-window, +window], then a fine grid
  around the best, then a parabola through the three best fine samples.

Confidence in [0, 1] (docs/buildup.md):

    confidence = motion * precision
    motion     = clip(n_moving / 10, 0, 1)          (moving-object observations used)
    precision  = exp(-0.5 (sigma / 5 ms)^2)         (sigma: bootstrap standard deviation of the
                                                     best coarse offset over the objects)

With nothing moving there is no moving object: motion = 0, the confidence is 0 and the offset
(then 0) is flagged as not confident (confidence < 0.5).

The window: +-`window_s` (0.15 s by default; `radarlabel build --sync-window-s`). An offset
within one coarse step of the window's edge, or whose best coarse offset is the grid's first or
last (`at_edge`), is flagged as not confident whatever its confidence: the best score lies at the
border, so the true offset may lie outside. Clocks that are only roughly aligned (a start time
typed in for a DCA1000 capture) need a wider window. The cost grows with it: 2 W / coarse_step
offsets are scored, and the radar frames within W of the runs' sweeps are read.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from scipy import ndimage
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from radar.grid import BEVGrid, PolarGrid
from radar.profile import RadarProfile, paper_profile
from radar.virtual_array import polar_fft_power

CONFIDENT = 0.5


@dataclass(frozen=True)
class SyncConfig:
    window_s: float = 0.15            # search +-window around 0 (`radarlabel build --sync-window-s`)
    coarse_step_s: float = 0.003
    fine_step_s: float = 0.00025
    run_length: int = 4               # consecutive re-packed sweeps per run (they share repacks and frames)
    min_runs: int = 3
    max_runs: int = 10
    target_weight: float = 60.0       # stop adding runs once the moving objects weigh this much
    min_height_m: float = 0.3         # object points: this far above the nominal ground ...
    max_height_m: float = 1.6         # ... and at most this high (no roofs)
    cell_m: float = 0.3               # occupancy cell for clustering
    min_cluster_points: int = 10
    max_cluster_extent_m: float = 9.0
    border_m: float = 2.0             # clusters this close to the BEV area's edge are partly seen
    max_azimuth_deg: float = 75.0
    edge_bin_deg: float = 0.5
    edge_depth_m: float = 0.3
    max_points_per_cluster: int = 64
    min_speed_m_s: float = 1.0
    max_speed_m_s: float = 45.0
    match_gate_m: float = 5.0
    response_span_db: float = 30.0
    n_azimuth: int = 256              # polar columns of the response images
    sharpen: float = 4.0
    speed_ref_m_s: float = 10.0
    bootstrap: int = 64
    seed: int = 0


@dataclass
class Cluster:
    xy: np.ndarray          # (P, 2) radar frame
    t: np.ndarray           # (P,) LiDAR clock
    centre: np.ndarray      # (2,)
    t_mean: float
    extent: float
    edge_xy: np.ndarray     # the points nearest the radar per azimuth bin (what it ranges)
    edge_t: np.ndarray
    tree: cKDTree | None = None


@dataclass
class ObjectPoints:
    """Radar-facing points of the moving objects of one sweep (radar frame) with velocities."""

    xy: np.ndarray          # (P, 2)
    t: np.ndarray           # (P,) LiDAR clock
    v: np.ndarray           # (P, 2) m/s, relative to the sensors
    n_clusters: int
    cid: np.ndarray         # (P,) object index within the sweep, 0..n_clusters-1

    @classmethod
    def empty(cls) -> "ObjectPoints":
        return cls(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), 0, np.zeros(0, np.int64))


@dataclass
class SyncResult:
    offset_s: float                 # t_radar = t_lidar + offset
    confidence: float
    confident: bool
    sigma_s: float                  # bootstrap standard deviation (inf when unknown)
    n_moving: int
    n_points: int
    n_sweeps: int
    median_speed_m_s: float
    n_radar_frames: int
    offsets_s: np.ndarray = field(repr=False)
    scores: np.ndarray = field(repr=False)
    window_s: float = 0.0           # the +- search window
    at_edge: bool = False           # the best offset lies at the window's edge (the truth may lie beyond)

    def to_dict(self) -> dict:
        return {"offset_s": self.offset_s, "confidence": self.confidence, "confident": self.confident,
                "window_s": self.window_s, "at_edge": self.at_edge,
                "sigma_s": self.sigma_s if math.isfinite(self.sigma_s) else None, "n_moving": self.n_moving,
                "n_points": self.n_points, "n_sweeps": self.n_sweeps, "median_speed_m_s": self.median_speed_m_s,
                "n_radar_frames": self.n_radar_frames}


# ----------------------------------------------------------------------------- LiDAR objects
def object_points_radar(points_radar: np.ndarray, t: np.ndarray, ground_z: float,
                        config: SyncConfig = SyncConfig(), grid: BEVGrid = BEVGrid()) -> tuple[np.ndarray, np.ndarray]:
    """The sweep's points (already in the radar frame) in the object height band and BEV area."""
    p = np.asarray(points_radar)
    z = p[:, 2]
    keep = (z > ground_z + config.min_height_m) & (z < ground_z + config.max_height_m)
    keep &= grid.contains(p[:, 0], p[:, 1]) & (np.hypot(p[:, 0], p[:, 1]) > 1.5)
    return p[keep, :2].astype(np.float64), np.asarray(t)[keep]


def clusters_of(xy: np.ndarray, t: np.ndarray, config: SyncConfig = SyncConfig(),
                grid: BEVGrid = BEVGrid()) -> list[Cluster]:
    """Connected-cell clusters of BEV points (radar frame) that are object-sized and fully seen."""
    if len(xy) == 0:
        return []
    cell = config.cell_m
    x0, y0 = -1.0, -grid.y_half - 1.0
    ix = np.floor((xy[:, 0] - x0) / cell).astype(np.int64)
    iy = np.floor((xy[:, 1] - y0) / cell).astype(np.int64)
    shape = (int((grid.x_max + 2.0) / cell) + 2, int((2 * grid.y_half + 2.0) / cell) + 2)
    ok = (ix >= 0) & (ix < shape[0]) & (iy >= 0) & (iy < shape[1])
    occ = np.zeros(shape, dtype=bool)
    occ[ix[ok], iy[ok]] = True
    lab, n = ndimage.label(occ, structure=np.ones((3, 3), bool))
    plab = np.zeros(len(xy), dtype=np.int64)
    plab[ok] = lab[ix[ok], iy[ok]]
    # The radar ranges the surfaces nearest to it: keep, per cluster and azimuth bin, only the
    # points within edge_depth_m of the nearest one (a far side is not what it sees).
    rng = np.hypot(xy[:, 0], xy[:, 1])
    az = np.arctan2(xy[:, 1], xy[:, 0])
    abin = np.floor(az / math.radians(config.edge_bin_deg)).astype(np.int64)
    key = plab * 100000 + (abin - abin.min())
    order = np.lexsort((rng, key))
    ks = key[order]
    first = np.r_[True, ks[1:] != ks[:-1]]
    rmin = rng[order][first][np.cumsum(first) - 1]
    edge = np.zeros(len(xy), dtype=bool)
    edge[order] = rng[order] <= rmin + config.edge_depth_m
    out = []
    order = np.argsort(plab, kind="stable")
    bounds = np.searchsorted(plab[order], np.arange(1, n + 2))
    b = config.border_m
    max_az = math.radians(config.max_azimuth_deg)
    for k in range(n):
        idx = order[bounds[k]:bounds[k + 1]]
        if idx.size < config.min_cluster_points:
            continue
        p = xy[idx]
        lo, hi = p.min(0), p.max(0)
        ext = float(np.hypot(*(hi - lo)))
        if ext > config.max_cluster_extent_m:
            continue
        if lo[0] < b or hi[0] > grid.x_max - b or lo[1] < -grid.y_half + b or hi[1] > grid.y_half - b \
                or np.abs(az[idx]).max() > max_az:
            continue
        e = idx[edge[idx]]
        out.append(Cluster(p, t[idx], p.mean(0), float(t[idx].mean()), ext, xy[e], t[e]))
    return out


def _icp_translation(src: np.ndarray, dst: np.ndarray, init: np.ndarray, iters: int = 4,
                     trim_m: float = 0.6, tree: cKDTree | None = None) -> np.ndarray:
    """Translation aligning src onto dst (trimmed nearest-neighbour means), from `init`."""
    tree = cKDTree(dst) if tree is None else tree
    if len(src) > 150:
        src = src[np.linspace(0, len(src) - 1, 150).astype(int)]
    t = np.asarray(init, dtype=np.float64).copy()
    for _ in range(iters):
        d, j = tree.query(src + t)
        ok = d < trim_m
        if ok.sum() < max(5, 0.3 * len(src)):
            break
        t = t + np.mean(dst[j[ok]] - (src[ok] + t), axis=0)
    return t


def _match(a: Cluster, others: list[Cluster], centres: np.ndarray, gate: float) -> int | None:
    d = np.linalg.norm(centres - a.centre, axis=1)
    k = int(np.argmin(d))
    if d[k] > gate:
        return None
    b = others[k]
    if not 0.5 <= len(b.xy) / len(a.xy) <= 2.0 or not 0.6 <= (b.extent + 0.5) / (a.extent + 0.5) <= 1.6:
        return None
    return k


def moving_objects(prev: list[Cluster] | None, cur: list[Cluster], nxt: list[Cluster] | None,
                   config: SyncConfig = SyncConfig(), seed: int = 0) -> ObjectPoints:
    """Velocity per cluster of `cur` from its neighbours in the previous / next sweep; the
    radar-facing points of those that move."""
    if not cur:
        return ObjectPoints.empty()
    rng = np.random.default_rng(seed)
    cur_c = np.array([c.centre for c in cur])
    sides = [(s, np.array([c.centre for c in s])) for s in (prev, nxt) if s]
    xs, ts, vs, cs = [], [], [], []
    n = 0
    for ci, c in enumerate(cur):
        vels = []
        for side, cen in sides:
            k = _match(c, side, cen, config.match_gate_m)
            if k is None:
                continue
            o = side[k]
            if int(np.argmin(np.linalg.norm(cur_c - o.centre, axis=1))) != ci:
                continue   # not mutual nearest
            dt = o.t_mean - c.t_mean
            if abs(dt) < 1e-3:
                continue
            if o.tree is None:
                o.tree = cKDTree(o.xy)
            vels.append(_icp_translation(c.xy, o.xy, o.centre - c.centre, tree=o.tree) / dt)
        if not vels:
            continue
        v = np.mean(vels, axis=0)
        if len(vels) == 2 and np.linalg.norm(vels[0] - vels[1]) > max(2.0, 0.3 * np.linalg.norm(v)):
            continue   # the two sides disagree: a mismatch or a change of shape
        speed = float(np.linalg.norm(v))
        if not config.min_speed_m_s <= speed <= config.max_speed_m_s or not len(c.edge_xy):
            continue
        idx = np.arange(len(c.edge_xy))
        if idx.size > config.max_points_per_cluster:
            idx = np.sort(rng.choice(idx.size, config.max_points_per_cluster, replace=False))
        xs.append(c.edge_xy[idx])
        ts.append(c.edge_t[idx])
        vs.append(np.repeat(v[None, :], idx.size, axis=0))
        cs.append(np.full(idx.size, n, dtype=np.int64))
        n += 1
    if not xs:
        return ObjectPoints.empty()
    return ObjectPoints(np.concatenate(xs), np.concatenate(ts), np.concatenate(vs), n, np.concatenate(cs))


# ----------------------------------------------------------------------------- radar response
def response_grid(config: SyncConfig = SyncConfig(), grid: BEVGrid = BEVGrid(),
                  profile: RadarProfile | None = None) -> PolarGrid:
    """The polar grid of the response images: the BEV area's ranges in the profile's range bins
    (the paper radar's by default), `n_azimuth` columns."""
    prof = profile or paper_profile()
    return PolarGrid.covering(grid, n_azimuth=config.n_azimuth, range_resolution=prof.range_resolution_m,
                              max_bins=prof.samples_per_chirp)


def polar_response(adc: np.ndarray, polar: PolarGrid, config: SyncConfig = SyncConfig(),
                   profile: RadarProfile | None = None) -> np.ndarray:
    """(n_range, n_az) float32 in [0, 1]: FFT power over each range bin's median, 0..span dB.
    `adc` is a frame cube (loops, slots, rx, samples) of `profile` (the paper radar's by default)."""
    p = polar_fft_power(adc, profile or paper_profile(), polar)
    bg = np.maximum(np.median(p[:, ::4], axis=1, keepdims=True), 1e-30)   # every 4th column: enough
    db = 10.0 * np.log10(np.maximum(p, 1e-30) / bg)
    return np.clip(db * (1.0 / config.response_span_db), 0.0, 1.0).astype(np.float32)


# ----------------------------------------------------------------------------- scoring
@dataclass
class _Problem:
    """Everything the score needs, concatenated over the sweeps used."""

    radar_t: np.ndarray
    row_of: np.ndarray      # radar frame index -> layer of `cube`, -1 when not loaded
    cube: np.ndarray        # (L, n_range, n_az) responses
    polar: PolarGrid
    xy: np.ndarray
    t: np.ndarray
    v: np.ndarray
    cid: np.ndarray         # global object id per point
    n_clusters: int
    range_doppler_s: float
    norm: np.ndarray | None = None   # (n_clusters, L) response maximum around each object's path


def _apparent_rc(pb: _Problem, xy: np.ndarray, v: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Polar (row, col) where the radar shows points xy moving with v, dt seconds later; the
    range includes the FMCW range-Doppler shift (apparent range = r + rdot f_c / S)."""
    p = xy + v * dt[:, None]
    rng = np.hypot(p[:, 0], p[:, 1])
    rdot = (p[:, 0] * v[:, 0] + p[:, 1] * v[:, 1]) / np.maximum(rng, 1e-6)
    return pb.polar.ra_to_rc(rng + rdot * pb.range_doppler_s, np.arctan2(p[:, 1], p[:, 0]))


def _normalisers(pb: _Problem, reach_s: float) -> np.ndarray:
    """Per object and loaded frame, the response maximum over the object's possible path."""
    norm = np.ones((pb.n_clusters, pb.cube.shape[0]), dtype=np.float64)
    nr, na = pb.cube.shape[1:]
    for c in range(pb.n_clusters):
        m = pb.cid == c
        if not m.any():
            continue
        xy, v = pb.xy[m], pb.v[m]
        rows, cols = [], []
        for dt in (-reach_s, 0.0, reach_s):
            r, cc = _apparent_rc(pb, xy, v, np.full(len(xy), dt))
            rows.append(r)
            cols.append(cc)
        r0 = int(max(0, np.floor(min(a.min() for a in rows)) - 3))
        r1 = int(min(nr, np.ceil(max(a.max() for a in rows)) + 4))
        c0 = int(max(0, np.floor(min(a.min() for a in cols)) - 3))
        c1 = int(min(na, np.ceil(max(a.max() for a in cols)) + 4))
        if r1 <= r0 or c1 <= c0:
            continue
        norm[c] = np.maximum(pb.cube[:, r0:r1, c0:c1].reshape(pb.cube.shape[0], -1).max(axis=1), 1e-3)
    return norm


def _cluster_curves(pb: _Problem, offsets: np.ndarray) -> np.ndarray:
    """(len(offsets), n_clusters) mean normalised response of each object's points.

    A point fired at LiDAR time t is at radar time tau = t + offset; it is carried (with its
    velocity) to the two radar frames that bracket tau, and their normalised responses are
    blended linearly in time, so the curve is continuous in the offset.
    """
    out = np.zeros((len(offsets), pb.n_clusters))
    if len(pb.xy) == 0:
        return out
    norm = pb.norm
    assert norm is not None, "_normalisers first"
    rt = pb.radar_t
    counts = np.maximum(np.bincount(pb.cid, minlength=pb.n_clusters), 1)
    for i, off in enumerate(offsets):
        tau = pb.t + off
        k = np.clip(np.searchsorted(rt, tau) - 1, 0, len(rt) - 2)
        a = np.clip((tau - rt[k]) / (rt[k + 1] - rt[k]), 0.0, 1.0)
        vals = np.zeros(len(pb.xy))
        for kk, w in ((k, 1.0 - a), (k + 1, a)):
            layer = pb.row_of[kk]
            ok = (layer >= 0) & (w > 0)
            if not ok.any():
                continue
            r, c = _apparent_rc(pb, pb.xy[ok], pb.v[ok], rt[kk[ok]] - tau[ok])
            got = map_coordinates(pb.cube, np.vstack([layer[ok], r, c]), order=1, mode="constant", cval=0.0)
            vals[ok] += w[ok] * got / norm[pb.cid[ok], layer[ok]]
        out[i] = np.bincount(pb.cid, weights=vals, minlength=pb.n_clusters) / counts
    return out


def _votes(curves: np.ndarray, lo: np.ndarray, span: np.ndarray, sharpen: float) -> np.ndarray:
    """Each object's curve scaled to [0, 1] by its coarse-window range, sharpened."""
    return np.clip((curves - lo) / span, 0.0, None) ** sharpen


def _parabola(offsets: np.ndarray, s: np.ndarray, k: int) -> float:
    off = float(offsets[k])
    if 0 < k < len(s) - 1:
        left, mid, right = s[k - 1:k + 2]
        den = left - 2 * mid + right
        if den < 0:
            off += float(offsets[k + 1] - offsets[k]) * float(np.clip(0.5 * (left - right) / den, -0.5, 0.5))
    return off


def confidence_of(n_moving: int, sigma_s: float) -> float:
    """The documented confidence formula (module docstring)."""
    motion = min(max(n_moving / 10.0, 0.0), 1.0)
    precision = math.exp(-0.5 * (sigma_s / 0.005) ** 2) if math.isfinite(sigma_s) else 0.0
    return float(motion * precision)


def estimate_offset(objects: Sequence[ObjectPoints], radar_t: np.ndarray,
                    response: Callable[[int], np.ndarray], polar: PolarGrid,
                    config: SyncConfig = SyncConfig(), range_doppler_s: float = 0.0,
                    usable_frames: np.ndarray | None = None) -> SyncResult:
    """Search the offset that best aligns moving LiDAR objects with the radar response.

    objects: one ObjectPoints per sweep used (LiDAR clock times, radar-frame points).
    radar_t: (F,) radar timestamps of the whole drive; response(i): the response image of radar
    frame i on `polar` (only frames within reach of some point and the window are requested;
    frames where usable_frames is False are never requested). range_doppler_s: the radar's
    f_c / chirp slope (drive.json), 0 to ignore the coupling.
    """
    radar_t = np.asarray(radar_t, dtype=np.float64)
    used = [o for o in objects if len(o.xy)]
    n_moving = int(sum(o.n_clusters for o in used))
    empty = np.zeros(0)
    if not used or len(radar_t) < 2:
        return SyncResult(0.0, 0.0, False, float("inf"), 0, 0, len(objects), 0.0, 0, empty, empty, config.window_s)
    need: set[int] = set()
    reach = config.window_s + 0.03
    for o in used:
        lo = np.searchsorted(radar_t, o.t.min() - reach)
        hi = np.searchsorted(radar_t, o.t.max() + reach, side="right")
        need.update(range(max(0, lo - 1), min(len(radar_t), hi + 1)))
    if usable_frames is not None:
        need = {i for i in need if usable_frames[i]}
    frame_ids = np.array(sorted(need), dtype=np.int64)
    row_of = np.full(len(radar_t), -1, dtype=np.int64)
    row_of[frame_ids] = np.arange(len(frame_ids))
    cube = (np.stack([response(int(i)) for i in frame_ids]) if len(frame_ids)
            else np.zeros((1,) + polar.shape, np.float32))
    base, cids = 0, []
    for o in used:
        cids.append(o.cid + base)
        base += o.n_clusters
    pb = _Problem(radar_t, row_of, cube, polar, np.concatenate([o.xy for o in used]),
                  np.concatenate([o.t for o in used]), np.concatenate([o.v for o in used]),
                  np.concatenate(cids), base, float(range_doppler_s))
    pb.norm = _normalisers(pb, reach)
    speed = np.zeros(base)
    speed[pb.cid] = np.hypot(pb.v[:, 0], pb.v[:, 1])
    weight = np.minimum(speed / config.speed_ref_m_s, 1.0)

    coarse = np.arange(-config.window_s, config.window_s + 0.5 * config.coarse_step_s, config.coarse_step_s)
    cc = _cluster_curves(pb, coarse)
    lo = cc.min(0)
    span = np.maximum(cc.max(0) - lo, 1e-6)
    valid = (cc.max(0) - lo) > 1e-6
    weight = np.where(valid, weight, 0.0)
    if weight.sum() <= 0:
        return SyncResult(0.0, 0.0, False, float("inf"), n_moving, int(len(pb.xy)), len(objects),
                          float(np.median(speed)), len(frame_ids), coarse, np.zeros(len(coarse)), config.window_s)
    votes = _votes(cc, lo, span, config.sharpen)
    s = votes @ weight / weight.sum()
    k = int(np.argmax(s))
    fine = np.arange(coarse[k] - 2 * config.coarse_step_s, coarse[k] + 2 * config.coarse_step_s + 1e-9,
                     config.fine_step_s)
    fs = _votes(_cluster_curves(pb, fine), lo, span, config.sharpen) @ weight / weight.sum()
    off = _parabola(fine, fs, int(np.argmax(fs)))
    # Bootstrap over the objects: how much would the best coarse offset move with other objects?
    rng = np.random.default_rng(config.seed)
    ids = np.flatnonzero(weight > 0)
    boots = []
    for _ in range(config.bootstrap):
        pick = rng.choice(ids, size=ids.size, replace=True)
        w = np.bincount(pick, minlength=base) * weight
        sb = votes @ w
        boots.append(_parabola(coarse, sb, int(np.argmax(sb))))
    sigma = float(np.std(boots)) if len(ids) >= 2 else float("inf")
    conf = confidence_of(n_moving, sigma)
    offs = np.concatenate([coarse, fine])
    sc = np.concatenate([s, fs])
    by_offset = np.argsort(offs, kind="stable")
    edge = k in (0, len(coarse) - 1) or at_window_edge(float(off), config)
    return SyncResult(float(off), conf, conf >= CONFIDENT and not edge, sigma, n_moving, int(len(pb.xy)),
                      len(objects), float(np.median(speed)), len(frame_ids), offs[by_offset], sc[by_offset],
                      config.window_s, edge)


def at_window_edge(offset_s: float, config: SyncConfig = SyncConfig()) -> bool:
    """Whether an offset lies within one coarse step of the search window's edge (or beyond it:
    the fine search reaches two coarse steps past the best coarse offset): the score still rose
    towards the edge, so the true offset may lie beyond it (a DCA1000 capture's approximate
    --start-time, say) and the window should be widened."""
    return abs(offset_s) >= config.window_s - config.coarse_step_s


# ----------------------------------------------------------------------------- a whole drive
def run_starts(valid: Sequence[int], run_length: int, max_runs: int) -> list[int]:
    """Starts of runs of `run_length` consecutive valid sweep indices (with a valid neighbour on
    each side), in an order that spreads any prefix over the drive (0.5, 0.25, 0.75, ...)."""
    ok = set(int(v) for v in valid)
    starts = [j for j in sorted(ok) if all(j + d in ok for d in range(-1, run_length + 1))]
    if not starts:
        return []
    order: list[int] = []
    seen: set[int] = set()
    n = len(starts)
    denom = 2
    while len(order) < min(max_runs, n) and denom <= 4 * n:
        for num in range(1, denom, 2):
            i = min(n - 1, int(num / denom * n))
            # keep runs apart so they do not overlap
            if i not in seen and all(abs(starts[i] - starts[j]) > run_length + 1 for j in seen):
                seen.add(i)
                order.append(starts[i])
                if len(order) >= min(max_runs, n):
                    break
        denom *= 2
    return order


def sync_drive(valid_sweeps: Sequence[int], sweep_points: Callable[[int], tuple[np.ndarray, np.ndarray]],
               radar_t: np.ndarray, radar_adc: Callable[[int], np.ndarray], ground_z: float,
               config: SyncConfig = SyncConfig(), range_doppler_s: float = 0.0,
               usable_frames: np.ndarray | None = None, grid: BEVGrid = BEVGrid(),
               profile: RadarProfile | None = None) -> SyncResult:
    """Estimate the clock offset of a drive.

    valid_sweeps: indices of re-packed sweeps that exist; sweep_points(j): re-packed sweep j's
    points in the radar frame (P, >=3) and their LiDAR-clock times; radar_adc(i): radar frame i
    (the cube of every chirp of `profile`, the paper radar's by default).
    Runs of consecutive sweeps are added, spread over the drive, until the moving objects seen
    weigh `target_weight` (each min(speed / speed_ref, 1); at least `min_runs`, at most `max_runs`).
    """
    polar = response_grid(config, grid, profile)
    clusters: dict[int, list[Cluster]] = {}

    def cl(j: int) -> list[Cluster]:
        if j not in clusters:
            pts, t = sweep_points(j)
            xy, tt = object_points_radar(pts, t, ground_z, config, grid)
            clusters[j] = clusters_of(xy, tt, config, grid)
        return clusters[j]

    objects: list[ObjectPoints] = []
    gathered = 0.0
    for r, j0 in enumerate(run_starts(valid_sweeps, config.run_length, config.max_runs)):
        if r >= config.min_runs and gathered >= config.target_weight:
            break
        for j in range(j0, j0 + config.run_length):
            o = moving_objects(cl(j - 1), cl(j), cl(j + 1), config, seed=config.seed + j)
            objects.append(o)
            if o.n_clusters:
                sp = np.zeros(o.n_clusters)
                sp[o.cid] = np.hypot(o.v[:, 0], o.v[:, 1])
                gathered += float(np.minimum(sp / config.speed_ref_m_s, 1.0).sum())
        for j in [k for k in clusters if k < j0 - 1]:   # bounded memory
            del clusters[j]
    cache: dict[int, np.ndarray] = {}

    def response(i: int) -> np.ndarray:
        if i not in cache:
            cache[i] = polar_response(radar_adc(i), polar, config, profile)
        return cache[i]

    return estimate_offset(objects, radar_t, response, polar, config, range_doppler_s, usable_frames)


__all__ = ["SyncConfig", "SyncResult", "ObjectPoints", "Cluster", "clusters_of", "moving_objects",
           "object_points_radar", "polar_response", "response_grid", "estimate_offset", "confidence_of",
           "run_starts", "sync_drive", "at_window_edge", "CONFIDENT"]
