"""Radar <-> LiDAR spatial calibration from trihedral corner reflectors (paper Sec. 3.2).

The radar measures range and azimuth but no elevation, so only the ground-plane part of the
transform (x, y, yaw) is observable; height, roll and pitch come from the documented (nominal)
mounts in drive.json. The estimate is `T_radar_lidar`: LiDAR points -> radar frame.

Steps (docs/buildup.md):
1. Radar: the calibration sequence is static, so the polar FFT power (Hann taper in azimuth,
   which pushes the side lobes to -31 dB) is averaged over up to `max_radar_frames` frames.
   Local maxima above a floor relative to the brightest pixel are the candidate reflectors;
   each is refined to sub-bin accuracy by a parabola through its neighbours (in dB) in range
   and in azimuth. That gives millimetres in range and a few hundredths of a degree in azimuth.
2. LiDAR: the points of a few sweeps (the ego is parked, so they stack) above the ground are
   clustered (single linkage: points closer than `cluster_eps_m` belong together); small,
   short clusters are reflectors on their poles. The
   reflector is the top `reflector_size_m` of its cluster. Its centroid lies on the faces the
   LiDAR sees, so it is pushed 0.43 x the reflector size away from the LiDAR (the visible-face
   centroid of a cube lies between s/(2 sqrt 2), two faces, and s/2, one face, in front of its
   centre).
3. Association seeded by the nominal mount, then a RANSAC over pairs of candidate pairs
   (every radar/LiDAR pair within `gate_m` of each other once the LiDAR points are mapped with
   the nominal mount), scored by one-to-one inliers within `inlier_m`; the winner is refined by
   least squares (2D Kabsch/Umeyama without scale) on its inliers, re-associated, refined again.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.ndimage import maximum_filter
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from geometry.frames import Pose2D, invert, pose_matrix
from radar.grid import PolarGrid
from radar.profile import RadarProfile
from radar.virtual_array import polar_fft_power


@dataclass(frozen=True)
class CalibrationConfig:
    """Parameters of the reflector calibration (metres, radians, dB)."""

    max_radar_frames: int = 40          # evenly spread over the calibration sequence
    n_azimuth: int = 1024               # columns of the polar grid used for peak finding
    min_range_m: float = 2.5            # nearer peaks are mount clutter / leakage
    max_range_m: float = 45.0
    peak_floor_db: float = -50.0        # below the brightest peak
    peak_neighbourhood: tuple[int, int] = (5, 15)   # (range bins, azimuth columns) of the local max
    max_peaks: int = 40
    max_lidar_sweeps: int = 8
    ground_clearance_m: float = 0.25    # LiDAR points this far above the nominal ground
    lidar_max_range_m: float = 45.0
    cluster_eps_m: float = 0.3
    cluster_min_points: int = 3
    max_cluster_extent_m: float = 0.6   # a reflector on a pole is compact ...
    max_cluster_height_m: float = 1.5   # ... and short (lamp posts, walls are not)
    reflector_size_m: float = 0.14      # edge of the reflector housing the LiDAR sees
    gate_m: float = 2.0                 # association gate around the nominal mount
    inlier_m: float = 0.15
    min_pairs: int = 3
    max_hypotheses: int = 4000


@dataclass
class RadarPeaks:
    xy: np.ndarray          # (K, 2) radar frame
    range_m: np.ndarray     # (K,)
    azimuth: np.ndarray     # (K,) radians
    power_db: np.ndarray    # (K,) relative to the brightest


@dataclass
class CalibrationResult:
    """The fitted ground-plane transform and how well it fits."""

    pose: Pose2D                      # T_radar_lidar in the ground plane
    T_radar_lidar: np.ndarray         # 4x4: fitted x, y, yaw; nominal z, roll, pitch
    nominal: Pose2D                   # the nominal (CAD) ground-plane transform
    residuals_m: list[float]          # per inlier pair, after the fit
    n_radar: int
    n_lidar: int
    n_inliers: int
    radar_points: np.ndarray = field(repr=False)   # (K, 2) inlier reflector positions, radar frame
    lidar_points: np.ndarray = field(repr=False)   # (K, 2) matching LiDAR positions, LiDAR frame

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.residuals_m)))) if self.residuals_m else float("nan")

    def to_dict(self) -> dict:
        """JSON-ready summary (stored as drives.calib_residuals)."""
        return {"x": self.pose.x, "y": self.pose.y, "yaw": self.pose.yaw,
                "residuals_m": [round(float(r), 5) for r in self.residuals_m], "rms_m": self.rms_m,
                "max_residual_m": float(max(self.residuals_m)) if self.residuals_m else None,
                "n_radar": self.n_radar, "n_lidar": self.n_lidar, "n_inliers": self.n_inliers,
                "nominal": {"x": self.nominal.x, "y": self.nominal.y, "yaw": self.nominal.yaw},
                "pairs": [[round(float(v), 4) for v in (*rp, *lp)]
                          for rp, lp in zip(self.radar_points, self.lidar_points, strict=True)]}


# ----------------------------------------------------------------------------- mounts
def nominal_mounts(meta: dict) -> tuple[np.ndarray, np.ndarray]:
    """(T_ego_radar, T_ego_lidar) documented in drive.json's `mounts`."""
    try:
        m = meta["mounts"]
        t_er = np.asarray(m["T_ego_radar"], dtype=np.float64).reshape(4, 4)
        t_el = np.asarray(m["T_ego_lidar"], dtype=np.float64).reshape(4, 4)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"drive.json lacks usable nominal mounts (mounts.T_ego_radar / T_ego_lidar): {exc}") from None
    if not (np.all(np.isfinite(t_er)) and np.all(np.isfinite(t_el))):
        raise ValueError("drive.json's nominal mounts are not finite")
    return t_er, t_el


def _roll_pitch(r: np.ndarray) -> tuple[float, float]:
    """Roll and pitch of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    roll = math.atan2(r[2, 1], r[2, 2])
    return roll, pitch


def full_transform(pose: Pose2D, nominal_T: np.ndarray) -> np.ndarray:
    """4x4 T_radar_lidar: x, y, yaw from `pose`; z, roll and pitch from the nominal transform."""
    roll, pitch = _roll_pitch(nominal_T[:3, :3])
    return pose_matrix(pose.x, pose.y, float(nominal_T[2, 3]), roll, pitch, pose.yaw)


def nominal_radar_lidar(meta: dict) -> np.ndarray:
    """Nominal 4x4 T_radar_lidar from drive.json."""
    t_er, t_el = nominal_mounts(meta)
    return invert(t_er) @ t_el


# ----------------------------------------------------------------------------- least squares
def rigid_fit_2d(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> Pose2D:
    """Least-squares rigid transform (rotation + translation, no scale) with dst ~ T(src)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2 or len(src) < 2:
        raise ValueError(f"rigid_fit_2d needs two (N>=2, 2) arrays of equal shape, got {src.shape} and {dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    cov = (dst - mu_d).T @ ((src - mu_s) * w[:, None])
    u, _, vt = np.linalg.svd(cov)
    d = 1.0 if np.linalg.det(u @ vt) >= 0 else -1.0
    rot = u @ np.diag([1.0, d]) @ vt
    t = mu_d - rot @ mu_s
    return Pose2D(float(t[0]), float(t[1]), math.atan2(rot[1, 0], rot[0, 0]))


def _one_to_one(radar_xy: np.ndarray, mapped: np.ndarray, inlier_m: float) -> np.ndarray:
    """Greedy one-to-one matching by distance below inlier_m -> (K, 2) (radar_idx, lidar_idx)."""
    d = np.linalg.norm(radar_xy[:, None, :] - mapped[None, :, :], axis=2)
    cand = np.argwhere(d < inlier_m)
    if not len(cand):
        return np.zeros((0, 2), dtype=int)
    cand = cand[np.argsort(d[cand[:, 0], cand[:, 1]], kind="stable")]
    used_r, used_l, out = set(), set(), []
    for i, j in cand:
        if i in used_r or j in used_l:
            continue
        used_r.add(int(i))
        used_l.add(int(j))
        out.append((int(i), int(j)))
    return np.array(sorted(out), dtype=int).reshape(-1, 2)


def ransac_rigid_2d(radar_xy: np.ndarray, lidar_xy: np.ndarray, init: Pose2D, gate_m: float = 2.0,
                    inlier_m: float = 0.15, min_pairs: int = 3, max_hypotheses: int = 4000,
                    seed: int = 0) -> tuple[Pose2D, np.ndarray]:
    """Associate reflectors and fit T_radar_lidar (LiDAR xy -> radar xy), rejecting outliers.

    Candidate correspondences are the (radar, LiDAR) pairs closer than `gate_m` once the LiDAR
    points are mapped with the nominal mount `init`. Two candidate pairs whose inter-point
    distances agree propose a transform; the proposal with the most one-to-one inliers within
    `inlier_m` (ties: the smaller summed residual) wins and is refined by least squares on its
    inliers, re-associated and refined until the inlier set is stable. Returns the pose and the
    (K, 2) array of (radar index, LiDAR index).
    """
    radar_xy = np.asarray(radar_xy, dtype=np.float64).reshape(-1, 2)
    lidar_xy = np.asarray(lidar_xy, dtype=np.float64).reshape(-1, 2)
    if len(radar_xy) < min_pairs or len(lidar_xy) < min_pairs:
        raise ValueError(f"calibration needs at least {min_pairs} reflectors seen by each sensor, found "
                         f"{len(radar_xy)} radar peaks and {len(lidar_xy)} LiDAR clusters")
    guess = init.apply_xy(lidar_xy)
    d = np.linalg.norm(radar_xy[:, None, :] - guess[None, :, :], axis=2)
    cand = np.argwhere(d < gate_m)
    if len(cand) < min_pairs:
        raise ValueError(f"calibration: only {len(cand)} radar/LiDAR reflector pairs lie within {gate_m} m of "
                         "each other under the nominal mount; check drive.json's mounts or the calibration sequence")

    def score(pose: Pose2D) -> tuple[int, float, np.ndarray]:
        mapped = pose.apply_xy(lidar_xy)
        inl = _one_to_one(radar_xy, mapped, inlier_m)
        res = float(np.linalg.norm(radar_xy[inl[:, 0]] - mapped[inl[:, 1]], axis=1).sum()) if len(inl) else 0.0
        return len(inl), res, inl

    best_n, best_res, best_in = score(init)
    best_pose = init
    combos = [(a, b) for a, b in itertools.combinations(range(len(cand)), 2)
              if cand[a][0] != cand[b][0] and cand[a][1] != cand[b][1]]
    if len(combos) > max_hypotheses:
        rng = np.random.default_rng(seed)
        combos = [combos[i] for i in rng.choice(len(combos), max_hypotheses, replace=False)]
    for a, b in combos:
        (ia, ja), (ib, jb) = cand[a], cand[b]
        dr = np.linalg.norm(radar_xy[ia] - radar_xy[ib])
        dl = np.linalg.norm(lidar_xy[ja] - lidar_xy[jb])
        if abs(dr - dl) > 2 * inlier_m or dr < 0.5:
            continue
        pose = rigid_fit_2d(lidar_xy[[ja, jb]], radar_xy[[ia, ib]])
        n, res, inl = score(pose)
        if n > best_n or (n == best_n and res < best_res):
            best_pose, best_n, best_res, best_in = pose, n, res, inl
    if best_n < min_pairs:
        raise ValueError(f"calibration: no consistent set of {min_pairs} reflector pairs found "
                         f"(best {best_n}, inlier distance {inlier_m} m)")
    for _ in range(5):  # refine on the inliers, re-associate
        best_pose = rigid_fit_2d(lidar_xy[best_in[:, 1]], radar_xy[best_in[:, 0]])
        _, _, new_in = score(best_pose)
        if len(new_in) < min_pairs or np.array_equal(new_in, best_in):
            break
        best_in = new_in
    return best_pose, best_in


# ----------------------------------------------------------------------------- detection
def _parabola_offset(left: float, mid: float, right: float) -> float:
    den = left - 2 * mid + right
    if not np.isfinite(den) or den >= 0:
        return 0.0
    return float(np.clip(0.5 * (left - right) / den, -0.5, 0.5))


def radar_peaks_polar(power_db: np.ndarray, polar: PolarGrid, config: CalibrationConfig = CalibrationConfig()
                      ) -> RadarPeaks:
    """Strong local maxima of a polar dB image (max 0 dB) -> sub-bin refined reflector positions."""
    img = np.asarray(power_db, dtype=np.float64)
    rng = polar.range_m
    az = polar.azimuth_rad
    is_max = (img == maximum_filter(img, size=config.peak_neighbourhood, mode="nearest"))
    is_max &= img >= config.peak_floor_db
    is_max &= ((rng >= config.min_range_m) & (rng <= config.max_range_m))[:, None]
    is_max[[0, -1], :] = False
    is_max[:, [0, -1]] = False
    rows, cols = np.nonzero(is_max)
    order = np.argsort(img[rows, cols], kind="stable")[::-1][:config.max_peaks]
    out = []
    for r, c in zip(rows[order], cols[order], strict=True):
        dr = _parabola_offset(img[r - 1, c], img[r, c], img[r + 1, c])
        dc = _parabola_offset(img[r, c - 1], img[r, c], img[r, c + 1])
        rr = (r + dr) * polar.range_resolution
        aa = float(np.interp(c + dc, np.arange(len(az)), az))
        out.append((rr * math.cos(aa), rr * math.sin(aa), rr, aa, img[r, c]))
    a = np.array(out, dtype=np.float64).reshape(-1, 5)
    return RadarPeaks(a[:, :2], a[:, 2], a[:, 3], a[:, 4])


def average_radar_power(recording: Any, frames: list[int], polar: PolarGrid, profile: RadarProfile) -> np.ndarray:
    """Mean polar FFT power (Hann in azimuth) of the given radar frames of a static sequence."""
    acc = np.zeros(polar.shape, dtype=np.float64)
    for i in frames:
        acc += polar_fft_power(recording.read_radar(int(i)), profile, polar, "hann")
    return acc / max(len(frames), 1)


def _components(pts: np.ndarray, eps: float) -> np.ndarray:
    """Single-linkage clusters: points closer than eps are connected (labels 0..n-1)."""
    pairs = cKDTree(pts).query_pairs(eps, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pts), len(pts)))
    return connected_components(g, directed=False)[1]


def lidar_reflector_clusters(points: np.ndarray, ground_z: float,
                             config: CalibrationConfig = CalibrationConfig()) -> np.ndarray:
    """Small, short clusters above the ground -> (K, 2) reflector centres (x, y), LiDAR frame."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    keep = (pts[:, 2] > ground_z + config.ground_clearance_m) & \
        (np.hypot(pts[:, 0], pts[:, 1]) < config.lidar_max_range_m) & np.all(np.isfinite(pts), axis=1)
    pts = pts[keep]
    if len(pts) < config.cluster_min_points:
        return np.zeros((0, 2))
    labels = _components(pts, config.cluster_eps_m)
    size = config.reflector_size_m
    centres = []
    order = np.argsort(labels, kind="stable")
    bounds = np.r_[0, np.flatnonzero(np.diff(labels[order])) + 1, len(labels)]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if b - a < config.cluster_min_points:
            continue
        p = pts[order[a:b]]
        ext = p.max(0) - p.min(0)
        if ext[0] > config.max_cluster_extent_m or ext[1] > config.max_cluster_extent_m \
                or ext[2] > config.max_cluster_height_m:
            continue
        top = p[p[:, 2] >= p[:, 2].max() - size]
        c = top[:, :2].mean(0)
        n = float(np.hypot(*c))
        if n > 0:
            c = c + 0.43 * size * c / n
        centres.append(c)
    return np.array(centres, dtype=np.float64).reshape(-1, 2)


def _spread(indices: list[int], n: int) -> list[int]:
    if len(indices) <= n:
        return list(indices)
    pick = np.linspace(0, len(indices) - 1, n).round().astype(int)
    return [indices[i] for i in pick]


def calibrate(sequence: Any, meta: dict,
              config: CalibrationConfig = CalibrationConfig()) -> CalibrationResult:
    """Fit T_radar_lidar from a calibration sequence.

    `sequence` is an autolabel.inputs.SequenceInputs (damaged frames and sweeps already left
    out) or a store.drive.Recording. Raises ValueError with a message naming what is missing
    when the reflectors cannot be found or matched.
    """
    nominal_T = nominal_radar_lidar(meta)
    nominal = Pose2D.from_matrix(nominal_T)
    _, t_el = nominal_mounts(meta)
    if hasattr(sequence, "usable_radar_frames"):
        good_frames = sequence.usable_radar_frames()
        good_sweeps = sequence.usable_sweeps()
        read_sweep = sequence.read_sweep
    else:   # a plain Recording
        good_frames = list(range(sequence.n_radar_frames))
        sweeps = sequence.lidar_sweeps()
        good_sweeps = list(range(len(sweeps)))
        read_sweep = sweeps.__getitem__
    if not good_frames:
        raise ValueError("calibration sequence has no readable radar frame")
    if not good_sweeps:
        raise ValueError("calibration sequence has no readable LiDAR sweep")
    profile = sequence.radar_profile
    n_range = min(int(math.ceil(config.max_range_m / profile.range_resolution_m)) + 2, profile.samples_per_chirp)
    polar = PolarGrid(n_range=n_range, n_azimuth=config.n_azimuth, range_resolution=profile.range_resolution_m)
    power = average_radar_power(sequence, _spread(good_frames, config.max_radar_frames), polar, profile)
    top = float(power.max())
    if not top > 0:
        raise ValueError("calibration sequence: the radar frames hold no signal")
    peaks = radar_peaks_polar(10.0 * np.log10(np.maximum(power / top, 1e-30)), polar, config)
    pts = np.concatenate([read_sweep(j).points for j in _spread(good_sweeps, config.max_lidar_sweeps)])
    ground_z = -float(t_el[2, 3])   # the ground plane z = 0 of the ego frame, level mount
    clusters = lidar_reflector_clusters(pts, ground_z, config)
    try:
        pose, inl = ransac_rigid_2d(peaks.xy, clusters, nominal, gate_m=config.gate_m, inlier_m=config.inlier_m,
                                    min_pairs=config.min_pairs, max_hypotheses=config.max_hypotheses)
    except ValueError as exc:
        raise ValueError(f"{exc} (set one by hand with `radarlabel drive set-calibration`)") from None
    r_xy, l_xy = peaks.xy[inl[:, 0]], clusters[inl[:, 1]]
    res = np.linalg.norm(r_xy - pose.apply_xy(l_xy), axis=1)
    return CalibrationResult(pose=pose, T_radar_lidar=full_transform(pose, nominal_T), nominal=nominal,
                             residuals_m=[float(v) for v in res], n_radar=len(peaks.xy), n_lidar=len(clusters),
                             n_inliers=len(inl), radar_points=r_xy, lidar_points=l_xy)


def manual_transform(x: float, y: float, yaw: float, meta: dict) -> np.ndarray:
    """4x4 T_radar_lidar of a manual (x, y, yaw) with the nominal z, roll and pitch."""
    return full_transform(Pose2D(float(x), float(y), float(yaw)), nominal_radar_lidar(meta))


__all__ = ["CalibrationConfig", "CalibrationResult", "RadarPeaks", "calibrate", "rigid_fit_2d", "ransac_rigid_2d",
           "radar_peaks_polar", "lidar_reflector_clusters", "average_radar_power", "nominal_mounts",
           "nominal_radar_lidar", "full_transform", "manual_transform"]
