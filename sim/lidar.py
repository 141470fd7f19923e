"""Spinning 64-beam LiDAR (HDL-64E class) with a rolling shutter, vectorised in numpy.

A sweep is one counter-clockwise turn that starts at `start_azimuth` (LiDAR frame). Column j
fires at t0 + j / (n_columns * rate_hz); all 64 beams of a column fire together. The world is
extrapolated linearly from its snapshot at t0 to each column's own firing time (ego and
objects alike), and every point is given in the LiDAR frame at its own firing time, as a real
sensor reports it. That is what makes fast movers stretch or shrink at the scan seam.

Speed comes from casting in the ego frame at each column's time, where the ground is the fixed
plane z = 0 (so ground ranges are precomputed once per mount) and each cuboid is an oriented
box whose pose is exact per column. Per cuboid: a coarse pass over 16-column blocks keeps the
columns whose azimuth can meet the box's angular interval (from its corners, widened by the
motion inside a block); then, for a level mount, a 2D slab test of each column's vertical
half-plane against the footprint gives the horizontal entry/exit distances, from which the
range of rings that meet the box's height band follows analytically, so only rays that really
hit are expanded. A tilted mount falls back to a 3D slab test over the culled columns x rings.
`cast_sweep_reference` is the brute force (every ray against every cuboid, 3D slab), used to
check that the culling drops nothing and as the benchmark baseline.

Beam model, intensity and dropout are documented in docs/lidar-sim.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:  # sim.world is the scene's single source; imported for types only
    from sim.world import WorldSnapshot


class _HasSnapshot(Protocol):
    def snapshot(self, t: float) -> "WorldSnapshot": ...


# Columns per block of the coarse (conservative) azimuth cull. The block only decides which
# columns are worth an exact per-column test, so it causes no geometric error; 16 columns
# (0.76 ms, 2.7 deg) keeps the (objects x blocks) table small.
_CULL_BLOCK = 16


@dataclass(frozen=True)
class LidarConfig:
    """HDL-64E class sensor. The first eight fields are the shared sim contract."""

    n_beams: int = 64
    elev_max_deg: float = 2.0
    elev_min_deg: float = -24.8
    azimuth_step_deg: float = 0.17
    rate_hz: float = 10.0
    range_noise_m: float = 0.02
    max_range_m: float = 120.0
    min_range_m: float = 1.0
    # Two laser blocks as on the HDL-64E: the upper half of the beams spans elev_max..upper_min
    # (~1/3 deg apart), the lower half lower_max..elev_min (~1/2 deg apart).
    upper_block_min_deg: float = -8.33
    lower_block_max_deg: float = -8.83
    # Return model: power ~ reflectivity * cos(incidence) / range^2 times a log-normal speckle
    # factor; a return needs the power of a 10 % Lambertian target at normal incidence at
    # `detect_range_10pct_m`. On top, each return is lost with probability `dropout_prob`.
    detect_range_10pct_m: float = 100.0
    speckle_sigma: float = 0.3
    dropout_prob: float = 0.01
    ground_reflectivity: float = 0.2

    @property
    def n_columns(self) -> int:
        """Firings per turn: 360 / 0.17 deg -> 2118 columns."""
        return int(round(360.0 / self.azimuth_step_deg))

    def beam_elevations(self) -> np.ndarray:
        """(n_beams,) elevation of each ring in radians, ring 0 highest, strictly decreasing."""
        n_up = self.n_beams // 2
        n_lo = self.n_beams - n_up
        up = np.linspace(self.elev_max_deg, self.upper_block_min_deg, n_up)
        lo = np.linspace(self.lower_block_max_deg, self.elev_min_deg, n_lo)
        return np.deg2rad(np.concatenate([up, lo]))


@dataclass
class LidarSweep:
    """One turn of returns, in firing order (column-major, then ring).

    points: (P, 4) float32 x, y, z, intensity in the LiDAR frame at each point's firing time.
    t: (P,) float64 true firing time. ring: (P,) uint8, 0 = highest beam. hit_id: (P,) int64
    cuboid id, -1 for the ground (truth only: never written into a recording).
    column: (P,) int32 firing column, 0 at `start_azimuth`.
    """

    points: np.ndarray
    t: np.ndarray
    ring: np.ndarray
    hit_id: np.ndarray
    column: np.ndarray
    t0: float = 0.0
    start_azimuth: float = 0.0
    n_columns: int = 0

    def __len__(self) -> int:
        return int(self.points.shape[0])


def count_points_per_object(sweep: LidarSweep) -> dict[int, int]:
    """Number of returns on each cuboid id (ground excluded): the truth's LiDAR visibility."""
    ids, counts = np.unique(sweep.hit_id[sweep.hit_id >= 0], return_counts=True)
    return {int(i): int(c) for i, c in zip(ids, counts, strict=True)}


@dataclass(frozen=True)
class _Rays:
    """Ray table of one (config, mount, start azimuth). A ray is (column, ring); flat index
    column * n_beams + ring. LiDAR-frame direction: (cos_el cos_az, cos_el sin_az, sin_el)."""

    cos_az: np.ndarray    # (C,) LiDAR-frame column azimuth
    sin_az: np.ndarray
    cos_el: np.ndarray    # (B,) ring elevation
    sin_el: np.ndarray
    dex: np.ndarray       # (C, B) ego-frame direction components
    dey: np.ndarray
    dez: np.ndarray
    level: bool           # mount without roll/pitch: ego-frame elevation = ring elevation
    t_ground: np.ndarray  # (C*B,) range to the plane z = 0 (inf when the ray never reaches it)
    col_az_ego: np.ndarray  # (C,) ego-frame azimuth of each column's horizontal heading
    head_x: np.ndarray    # (C,) that heading as a unit vector (exact ray heading when level)
    head_y: np.ndarray
    elev: np.ndarray      # (B,) ring elevations in the LiDAR frame, decreasing
    tan_el: np.ndarray    # (B,) per-ring tan, 1/cos and 1/sin of the elevation
    sec_el: np.ndarray
    csc_el: np.ndarray
    tilt: float           # angle between the LiDAR z axis and the ego z axis
    origin: np.ndarray    # (3,) LiDAR origin in the ego frame


@lru_cache(maxsize=8)
def _ray_table_cached(config: LidarConfig, mount: bytes, start_azimuth: float) -> _Rays:
    t_ego_lidar = np.frombuffer(mount, dtype=np.float64).reshape(4, 4)
    c = config.n_columns
    az = start_azimuth + np.arange(c) * (2.0 * math.pi / c)
    el = config.beam_elevations()
    ca, sa, ce, se = np.cos(az), np.sin(az), np.cos(el), np.sin(el)
    r = t_ego_lidar[:3, :3]
    lx, ly, lz = ca[:, None] * ce[None, :], sa[:, None] * ce[None, :], np.broadcast_to(se, (c, el.size))
    dex = r[0, 0] * lx + r[0, 1] * ly + r[0, 2] * lz
    dey = r[1, 0] * lx + r[1, 1] * ly + r[1, 2] * lz
    dez = r[2, 0] * lx + r[2, 1] * ly + r[2, 2] * lz
    origin = t_ego_lidar[:3, 3].copy()
    with np.errstate(divide="ignore"):
        tg = np.where(dez < 0.0, -origin[2] / dez, np.inf)
    tilt = float(math.acos(min(1.0, max(-1.0, r[2, 2]))))
    hx, hy = r[0, 0] * ca + r[0, 1] * sa, r[1, 0] * ca + r[1, 1] * sa
    norm = np.hypot(hx, hy)
    with np.errstate(divide="ignore"):
        csc = 1.0 / se
    out = _Rays(cos_az=ca, sin_az=sa, cos_el=ce, sin_el=se, dex=dex, dey=dey, dez=dez,
                level=abs(r[2, 2] - 1.0) < 1e-12, t_ground=tg.reshape(-1),
                col_az_ego=np.arctan2(hy, hx), head_x=hx / norm, head_y=hy / norm,
                elev=el, tan_el=np.tan(el), sec_el=1.0 / ce, csc_el=csc, tilt=tilt, origin=origin)
    for f in ("cos_az", "sin_az", "cos_el", "sin_el", "dex", "dey", "dez", "t_ground", "col_az_ego",
              "head_x", "head_y", "elev", "tan_el", "sec_el", "csc_el", "origin"):
        getattr(out, f).setflags(write=False)
    return out


def _ray_table(config: LidarConfig, t_ego_lidar: np.ndarray, start_azimuth: float) -> _Rays:
    t = np.ascontiguousarray(t_ego_lidar, dtype=np.float64)
    if t.shape != (4, 4) or not np.all(np.isfinite(t)):
        raise ValueError(f"T_ego_lidar must be a finite 4x4 pose, got shape {t.shape}")
    return _ray_table_cached(config, t.tobytes(), float(start_azimuth))


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.mod(a + np.pi, 2.0 * np.pi) - np.pi


class _Motion:
    """Linear extrapolation of the snapshot: ego pose and cuboid poses at any firing time."""

    def __init__(self, snap: "WorldSnapshot", origin_xy: np.ndarray):
        self.ego = np.asarray(snap.ego_pose, dtype=np.float64)
        self.ego_v = np.asarray(snap.ego_velocity, dtype=np.float64)
        cub = np.asarray(snap.cuboids, dtype=np.float64).reshape(-1, 7)
        vel = np.asarray(snap.velocities, dtype=np.float64).reshape(-1, 3)
        self.cub, self.vel = cub, vel
        self.origin_xy = origin_xy

    def relative(self, tau: np.ndarray, obj: np.ndarray | slice | int = slice(None)):
        """Cuboid centres relative to the LiDAR origin, in the ego frame, and their yaw.

        tau broadcasts against the selected objects: (k,) with a scalar obj index gives one
        object at k times; (1, k) with obj of shape (n, 1) gives an (n, k) table.
        """
        ex = self.ego[0] + self.ego_v[0] * tau
        ey = self.ego[1] + self.ego_v[1] * tau
        eyaw = self.ego[2] + self.ego_v[2] * tau
        cub, vel = self.cub[obj], self.vel[obj]
        dx = cub[..., 0] + vel[..., 0] * tau - ex
        dy = cub[..., 1] + vel[..., 1] * tau - ey
        c, s = np.cos(eyaw), np.sin(eyaw)
        rx = c * dx + s * dy - self.origin_xy[0]
        ry = -s * dx + c * dy - self.origin_xy[1]
        yaw = cub[..., 4] + vel[..., 2] * tau - eyaw
        return rx, ry, yaw


def _slab(cols: np.ndarray, b0: int, b1: int, rays: _Rays, rx: np.ndarray, ry: np.ndarray,
          yaw: np.ndarray, box: np.ndarray, best: np.ndarray):
    """Ray/oriented-box slab test for columns `cols` x rings b0:b1, box pose per column.

    best: (k, m) current nearest range of those rays. Returns (closer mask, t_near, lx, ly,
    t_near_x, t_near_y), all (k, m), with lx, ly the ray direction in the box frame.
    """
    c = np.cos(yaw)[:, None]
    s = np.sin(yaw)[:, None]
    dx = rays.dex[cols, b0:b1]
    dy = rays.dey[cols, b0:b1]
    dz = rays.dez[:1, b0:b1] if rays.level else rays.dez[cols, b0:b1]
    # Into the box frame: rotate by -yaw; the ray origin (the LiDAR) sits at -centre.
    lx = c * dx + s * dy
    ly = c * dy - s * dx
    ox = -(c * rx[:, None] + s * ry[:, None])
    oy = s * rx[:, None] - c * ry[:, None]
    hl, hw = 0.5 * box[2], 0.5 * box[3]
    oz = rays.origin[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ix = 1.0 / lx
        iy = 1.0 / ly
        ax = np.copysign(hl, lx)
        ay = np.copysign(hw, ly)
        tnx = (-ax - ox) * ix
        tfx = (ax - ox) * ix
        tny = (-ay - oy) * iy
        tfy = (ay - oy) * iy
        tz1 = (box[5] - oz) / dz
        tz2 = (box[6] - oz) / dz
        tn = np.maximum(np.maximum(tnx, tny), np.minimum(tz1, tz2))
        tf = np.minimum(np.minimum(tfx, tfy), np.maximum(tz1, tz2))
        closer = (tn <= tf) & (tn > 0.0) & (tn < best)
    return closer, tn, lx, ly, tnx, tny


def _corner_interval(rx: np.ndarray, ry: np.ndarray, yaw: np.ndarray, hl: np.ndarray, hw: np.ndarray):
    """An oriented footprint seen from the origin (the LiDAR): its angular interval relative
    to the direction of its centre (lo, hi), whether the origin is inside it, and its nearest
    and farthest horizontal distances (bounds over every direction)."""
    c, s = np.cos(yaw), np.sin(yaw)
    lo = hi = None
    for sx, sy in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)):
        px = rx + c * (sx * hl) - s * (sy * hw)
        py = ry + s * (sx * hl) + c * (sy * hw)
        ang = np.arctan2(rx * py - ry * px, rx * px + ry * py)
        lo = ang if lo is None else np.minimum(lo, ang)
        hi = ang if hi is None else np.maximum(hi, ang)
    ox = -(c * rx + s * ry)
    oy = s * rx - c * ry
    inside = (np.abs(ox) <= hl) & (np.abs(oy) <= hw)
    near = np.hypot(np.maximum(np.abs(ox) - hl, 0.0), np.maximum(np.abs(oy) - hw, 0.0))
    far = np.hypot(np.abs(ox) + hl, np.abs(oy) + hw)
    return lo, hi, inside, near, far


def _candidate_pairs(rays: _Rays, motion: _Motion, col_tau: np.ndarray,
                     max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """(cuboid, column) pairs worth an exact test, sorted by cuboid then column.

    A pass over (cuboid x 16-column block): a block is kept when its azimuths meet the
    cuboid's footprint interval at the block's middle time, the footprint widened by the most
    any of its points can move relative to the LiDAR within half a block (so nothing is lost),
    and the footprint is within max range. All columns of a kept block are returned.
    """
    nc = col_tau.shape[0]
    cub, vel = motion.cub, motion.vel
    radius = 0.5 * np.hypot(cub[:, 2], cub[:, 3])
    speed = np.hypot(vel[:, 0], vel[:, 1]) + math.hypot(motion.ego_v[0], motion.ego_v[1])
    turn = abs(motion.ego_v[2])
    lever = radius + float(np.hypot(*motion.origin_xy))  # ego turns about its own origin
    # Range pre-cull over the whole sweep: drop what stays beyond max range.
    rx0, ry0, _ = motion.relative(np.zeros(1), slice(None))
    d0 = np.hypot(rx0, ry0)
    sweep_t = float(col_tau[-1]) + 1e-9
    reach = d0 - radius - sweep_t * (speed + turn * (d0 + lever) * math.exp(turn * sweep_t))
    sel = np.flatnonzero(reach <= max_range)
    if sel.size == 0:
        return np.empty(0, dtype=np.intp), np.empty(0, dtype=np.intp)

    nb = -(-nc // _CULL_BLOCK)
    starts = np.arange(nb) * _CULL_BLOCK
    ends = np.minimum(starts + _CULL_BLOCK, nc) - 1
    tau_b = 0.5 * (col_tau[starts] + col_tau[ends])
    dt_half = 0.5 * (col_tau[ends] - col_tau[starts]).max() + 1e-9
    az0 = rays.col_az_ego[starts]
    span = _wrap(rays.col_az_ego[ends] - az0)
    az_mid = az0 + 0.5 * span
    half_blk = 0.5 * np.abs(span) + 2.0 * rays.tilt + 1e-9
    rx, ry, yaw = motion.relative(tau_b[None, :], sel[:, None])
    far = np.hypot(rx, ry).max(axis=1) + lever[sel]
    margin = dt_half * (speed[sel] + turn * far + (np.abs(vel[sel, 2]) + turn) * radius[sel])
    hl = (0.5 * cub[sel, 2] + margin)[:, None]
    hw = (0.5 * cub[sel, 3] + margin)[:, None]
    lo, hi, inside, near, _ = _corner_interval(rx, ry, yaw, hl, hw)
    diff = _wrap(az_mid[None, :] - np.arctan2(ry, rx))
    ok = inside | ((diff + half_blk >= lo) & (diff - half_blk <= hi))
    ok &= near <= max_range
    row, blk = np.nonzero(ok)
    obj = sel[row]
    cols = (starts[blk][:, None] + np.arange(_CULL_BLOCK)[None, :]).reshape(-1)
    obj = np.repeat(obj, _CULL_BLOCK)
    inr = cols < nc
    return obj[inr], cols[inr]


def _beam_slice(rays: _Rays, box: np.ndarray, d_lo: float, d_hi: float) -> tuple[int, int]:
    """Contiguous ring range whose elevation can meet the box's height band at ground
    distances d_lo..d_hi (rings are sorted by decreasing elevation; tilt is the margin)."""
    h_top = box[6] - rays.origin[2]
    h_bot = box[5] - rays.origin[2]
    el_hi = math.atan2(h_top, d_lo if h_top > 0 else d_hi)
    el_lo = math.atan2(h_bot, d_hi if h_bot > 0 else d_lo)
    m = rays.tilt + 1e-9
    el = rays.elev
    b0 = int(np.searchsorted(-el, -(el_hi + m), side="left"))
    b1 = int(np.searchsorted(-el, -(el_lo - m), side="right"))
    return b0, b1


def _level_hits(rays: _Rays, motion: _Motion, obj: np.ndarray, cols: np.ndarray,
                col_tau: np.ndarray, n_beams: int):
    """Every hit of every (cuboid, column) pair for a level mount, all pairs at once.

    Per pair: the cuboid's pose at the column's firing time, a 2D slab test of the column's
    vertical half-plane against the footprint (horizontal entry/exit distances hn, hf), then
    the rings whose elevation meets the height band somewhere in [hn, hf]: tan(el) in
    [a / h, b / h] for some h there, a and b the band's limits relative to the LiDAR.
    Returns (flat ray index, t_near, cos_incidence, cuboid index) per hit, occluded ones included.
    """
    rx, ry, yaw = motion.relative(col_tau[cols], obj)
    box = motion.cub[obj]
    c, s = np.cos(yaw), np.sin(yaw)
    hx, hy = rays.head_x[cols], rays.head_y[cols]
    lx = c * hx + s * hy            # column heading in the box frame
    ly = c * hy - s * hx
    ox = -(c * rx + s * ry)         # the LiDAR in the box frame
    oy = s * rx - c * ry
    hl, hw = 0.5 * box[:, 2], 0.5 * box[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        ax = np.copysign(hl, lx)
        ay = np.copysign(hw, ly)
        ix, iy = 1.0 / lx, 1.0 / ly
        tnx, tfx = (-ax - ox) * ix, (ax - ox) * ix
        tny, tfy = (-ay - oy) * iy, (ay - oy) * iy
        hn = np.maximum(tnx, tny)   # horizontal entry / exit distances
        hf = np.minimum(tfx, tfy)
        j = np.flatnonzero((hn <= hf) & (hf > 0.0))
        hn, hf = np.maximum(hn[j], 0.0), hf[j]
        a = box[j, 5] - rays.origin[2]
        b = box[j, 6] - rays.origin[2]
        lo = np.where(a < 0.0, a / hn, a / hf)
        hi = np.where(b > 0.0, b / hn, b / hf)
    neg_tan = -rays.tan_el
    r0 = np.searchsorted(neg_tan, -hi, side="left")
    r1 = np.searchsorted(neg_tan, -lo, side="right")
    cnt = np.maximum(r1 - r0, 0)
    total = int(cnt.sum())
    rep = np.repeat(np.arange(j.size), cnt)
    ring = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt - r0, cnt)
    t_side = hn[rep] * rays.sec_el[ring]
    csc = rays.csc_el[ring]
    with np.errstate(invalid="ignore"):
        t_z = np.minimum(a[rep] * csc, b[rep] * csc)
    t_near = np.maximum(t_side, t_z)
    side_cos = np.where(tnx[j] >= tny[j], np.abs(lx[j]), np.abs(ly[j]))
    cos_inc = np.where(t_side >= t_z, side_cos[rep] * rays.cos_el[ring], np.abs(rays.sin_el[ring]))
    jj = j[rep]
    return cols[jj] * n_beams + ring, t_near, cos_inc, obj[jj]


def _nearest_hits(rays: _Rays, snap: "WorldSnapshot", col_tau: np.ndarray, config: LidarConfig,
                  cull: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest true hit per ray: (range, cuboid index or -1 for ground, cos incidence),
    flat over (column, ring). Noise-free geometry."""
    nc, nbm = config.n_columns, config.n_beams
    motion = _Motion(snap, rays.origin[:2])
    n_obj = motion.cub.shape[0]
    best_t = rays.t_ground.copy()
    best_t[best_t > config.max_range_m] = np.inf
    best_obj = np.full(best_t.shape, -1, dtype=np.int64)
    best_cos = np.abs(rays.dez).reshape(-1)  # ground normal is ego +z (a fresh array)
    if n_obj == 0:
        return best_t, best_obj, best_cos

    if cull:
        obj, cols = _candidate_pairs(rays, motion, col_tau, config.max_range_m)
        if rays.level:
            gi, t_hit, cos_inc, hobj = _level_hits(rays, motion, obj, cols, col_tau, nbm)
            np.minimum.at(best_t, gi, t_hit)          # nearest over cuboids and the ground
            win = t_hit == best_t[gi]
            best_obj[gi[win]] = hobj[win]
            best_cos[gi[win]] = cos_inc[win]
            return best_t, best_obj, best_cos
        bounds = np.searchsorted(obj, np.arange(n_obj + 1))
        per_obj = [cols[bounds[i]:bounds[i + 1]] for i in range(n_obj)]
    else:
        per_obj = [np.arange(nc)] * n_obj

    # Tilted mount, or the brute-force reference: a 3D slab per cuboid over its columns x rings.
    bt2 = best_t.reshape(nc, nbm)  # a view: writes through best_t
    for i in range(n_obj):
        cols = per_obj[i]
        if cols.size == 0:
            continue
        box = motion.cub[i]
        rx, ry, yaw = motion.relative(col_tau[cols], i)
        if cull:
            lo, hi, inside, near, far = _corner_interval(rx, ry, yaw, 0.5 * box[2], 0.5 * box[3])
            diff = _wrap(rays.col_az_ego[cols] - np.arctan2(ry, rx))
            m = 2.0 * rays.tilt + 1e-9
            keep = inside | ((diff + m >= lo) & (diff - m <= hi))
            if not keep.any():
                continue
            cols, rx, ry, yaw = cols[keep], rx[keep], ry[keep], yaw[keep]
            b0, b1 = _beam_slice(rays, box, float(near[keep].min()), float(far[keep].max()))
            if b1 <= b0:
                continue
        else:
            b0, b1 = 0, nbm
        closer, tn, lx, ly, tnx, tny = _slab(cols, b0, b1, rays, rx, ry, yaw, box, bt2[cols, b0:b1])
        ri, ci = np.nonzero(closer)
        if ri.size == 0:
            continue
        t_hit = tn[ri, ci]
        # Incidence: the entry face is the slab whose near distance is the entry distance.
        cos_inc = np.where(t_hit == tnx[ri, ci], np.abs(lx[ri, ci]),
                           np.where(t_hit == tny[ri, ci], np.abs(ly[ri, ci]),
                                    np.abs(rays.dez[cols[ri], b0 + ci])))
        gi = cols[ri] * nbm + (b0 + ci)
        best_t[gi] = t_hit
        best_obj[gi] = i
        best_cos[gi] = cos_inc
    return best_t, best_obj, best_cos


def _cast(world: _HasSnapshot, t0: float, t_ego_lidar: np.ndarray, start_azimuth: float,
          config: LidarConfig, rng: np.random.Generator, cull: bool) -> LidarSweep:
    rays = _ray_table(config, t_ego_lidar, start_azimuth)
    snap = world.snapshot(t0)
    nc, nbm = config.n_columns, config.n_beams
    col_tau = np.arange(nc) / (nc * config.rate_hz)
    best_t, best_obj, best_cos = _nearest_hits(rays, snap, col_tau, config, cull)
    # Per-object tables with the ground appended, so index -1 (ground) picks the last entry.
    ids = np.append(np.asarray(snap.ids, dtype=np.int64).reshape(-1), -1)
    refl = np.append(np.asarray(snap.reflectivity, dtype=np.float32).reshape(-1),
                     np.float32(config.ground_reflectivity))

    # One set of random numbers per ray (not per return): a ray's noise does not depend on
    # which other rays hit.
    n_rays = nc * nbm
    noise = rng.standard_normal(n_rays, dtype=np.float32)
    u = rng.random((2, n_rays), dtype=np.float32)
    # Speckle: a log-uniform power factor whose log has standard deviation speckle_sigma.
    speckle = np.exp(np.float32(config.speckle_sigma * math.sqrt(12.0)) * (u[0] - np.float32(0.5)))
    echo = refl[best_obj] * best_cos.astype(np.float32) * speckle  # range-compensated strength
    p_min = 0.1 / config.detect_range_10pct_m ** 2
    with np.errstate(invalid="ignore"):
        keep = ((best_t >= config.min_range_m) & (best_t <= config.max_range_m)
                & (u[1] >= config.dropout_prob) & (echo >= p_min * (best_t * best_t)))
    valid = np.flatnonzero(keep)
    r_meas = best_t[valid] + config.range_noise_m * noise[valid]

    col, ring = np.divmod(valid, nbm)
    pts = np.empty((valid.size, 4), dtype=np.float32)
    rc = r_meas * rays.cos_el[ring]
    pts[:, 0] = rc * rays.cos_az[col]
    pts[:, 1] = rc * rays.sin_az[col]
    pts[:, 2] = r_meas * rays.sin_el[ring]
    pts[:, 3] = np.round(np.float32(255.0) * np.minimum(echo[valid], np.float32(1.0))) / np.float32(255.0)
    hit_id = ids[best_obj[valid]]
    return LidarSweep(points=pts, t=t0 + col_tau[col], ring=ring.astype(np.uint8),
                      hit_id=hit_id, column=col.astype(np.int32), t0=float(t0),
                      start_azimuth=float(start_azimuth), n_columns=nc)


def cast_sweep(world: _HasSnapshot, t0: float, T_ego_lidar: np.ndarray, start_azimuth: float,
               config: LidarConfig, rng: np.random.Generator) -> LidarSweep:
    """Simulate one sweep starting at true time t0 (rolling shutter, no motion compensation).

    world.snapshot(t0) is read once; ego and cuboids move linearly from it to every column's
    firing time. T_ego_lidar maps LiDAR-frame points into the ego frame. Deterministic for a
    given rng state.
    """
    return _cast(world, t0, T_ego_lidar, start_azimuth, config, rng, cull=True)


def cast_sweep_reference(world: _HasSnapshot, t0: float, T_ego_lidar: np.ndarray,
                         start_azimuth: float, config: LidarConfig,
                         rng: np.random.Generator) -> LidarSweep:
    """Brute force: every ray against every cuboid, no culling. Same output as cast_sweep;
    exists to verify the culling and as the benchmark's baseline."""
    return _cast(world, t0, T_ego_lidar, start_azimuth, config, rng, cull=False)
