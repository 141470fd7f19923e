"""Spinning-LiDAR sweep (sim.lidar.cast_sweep) on a highway scene: culled and vectorised
against the brute-force sweep (every ray against every cuboid) and a per-ray Python loop,
all in the same run."""
from __future__ import annotations

import math
import time

import numpy as np

from benchmarks.common import median_time, row
from geometry.frames import pose_matrix
from sim.lidar import LidarConfig, cast_sweep, cast_sweep_reference, count_points_per_object
from sim.world import WorldSnapshot


class _HighwayWorld:
    """~20 vehicles on a 4-lane highway (two oncoming lanes), guardrails, a median barrier
    and light poles; ego at 25 m/s with a slight yaw rate."""

    def __init__(self, seed: int = 0):
        rng = np.random.default_rng(seed)
        cub, vel, kinds = [], [], []
        for lane_y, speed in ((-1.75, 27.0), (1.75, 30.0), (7.25, -28.0), (10.75, -25.0)):
            for x in np.sort(rng.uniform(-90.0, 90.0, 5)):
                length = rng.choice([4.5, 4.8, 5.2, 12.0], p=[0.45, 0.3, 0.15, 0.1])
                width = 2.5 if length > 10 else rng.uniform(1.75, 1.95)
                height = 3.6 if length > 10 else rng.uniform(1.4, 1.9)
                cub.append([x, lane_y + rng.normal(0, 0.2), length, width, 0.0, 0.0, height])
                vel.append([speed + rng.normal(0, 1.0), 0.0, 0.0])
                kinds.append(0)
        for y, h in ((-4.5, 0.8), (4.5, 1.0), (13.5, 0.8)):       # guardrails and the median wall
            for x in np.arange(-130.0, 130.0, 20.0):
                cub.append([x + 10.0, y, 20.0, 0.3, 0.0, 0.0, h])
                vel.append([0.0, 0.0, 0.0])
                kinds.append(1)
        for x in np.arange(-120.0, 121.0, 40.0):                   # light poles behind the rail
            cub.append([x, -5.5, 0.25, 0.25, 0.0, 0.0, 9.0])
            vel.append([0.0, 0.0, 0.0])
            kinds.append(3)
        self.cub = np.array(cub)
        self.vel = np.array(vel)
        self.kinds = np.array(kinds, dtype=np.int8)
        self.refl = rng.uniform(0.2, 0.8, len(cub)).astype(np.float32)
        self.ego = np.array([0.0, 0.0, 0.0])
        self.ego_v = np.array([25.0, 0.0, 0.02])

    def snapshot(self, t: float):
        c = self.cub.copy()
        c[:, :2] += self.vel[:, :2] * t
        c[:, 4] += self.vel[:, 2] * t
        return WorldSnapshot(t=t, ego_pose=self.ego + self.ego_v * t, ego_velocity=self.ego_v.copy(),
                             cuboids=c, velocities=self.vel.copy(), kinds=self.kinds.copy(),
                             ids=np.arange(len(c), dtype=np.int64), reflectivity=self.refl.copy())


def _per_ray_loop(world, t_ego_lidar, start_azimuth, config, n_rays: int, rng) -> float:
    """Seconds per ray of a plain Python loop: one ray at a time against every cuboid."""
    snap = world.snapshot(0.0)
    nc = config.n_columns
    el = config.beam_elevations()
    r = t_ego_lidar[:3, :3]
    o = t_ego_lidar[:3, 3]
    cols = rng.integers(0, nc, n_rays)
    rings = rng.integers(0, config.n_beams, n_rays)
    t_start = time.perf_counter()
    for col, ring in zip(cols.tolist(), rings.tolist(), strict=True):
        tau = col / (nc * config.rate_hz)
        az = start_azimuth + col * 2 * math.pi / nc
        d_l = (math.cos(el[ring]) * math.cos(az), math.cos(el[ring]) * math.sin(az), math.sin(el[ring]))
        d = [sum(r[i][j] * d_l[j] for j in range(3)) for i in range(3)]
        best = -o[2] / d[2] if d[2] < 0 else math.inf
        ex = snap.ego_pose[0] + snap.ego_velocity[0] * tau
        ey = snap.ego_pose[1] + snap.ego_velocity[1] * tau
        eyaw = snap.ego_pose[2] + snap.ego_velocity[2] * tau
        ce, se = math.cos(eyaw), math.sin(eyaw)
        for (cx, cy, ln, wd, yaw, z0, z1), (vx, vy, w) in zip(snap.cuboids.tolist(), snap.velocities.tolist(),
                                                               strict=True):
            dx, dy = cx + vx * tau - ex, cy + vy * tau - ey
            rx, ry = ce * dx + se * dy - o[0], -se * dx + ce * dy - o[1]
            byaw = yaw + w * tau - eyaw
            c, s = math.cos(byaw), math.sin(byaw)
            lo = (-(c * rx + s * ry), s * rx - c * ry, o[2])
            ld = (c * d[0] + s * d[1], c * d[1] - s * d[0], d[2])
            tn, tf = -math.inf, math.inf
            for a, b, lo_i, ld_i in ((-ln / 2, ln / 2, lo[0], ld[0]), (-wd / 2, wd / 2, lo[1], ld[1]),
                                     (z0, z1, lo[2], ld[2])):
                if ld_i == 0.0:
                    if not a <= lo_i <= b:
                        tn = math.inf
                        break
                    continue
                t1, t2 = (a - lo_i) / ld_i, (b - lo_i) / ld_i
                tn, tf = max(tn, min(t1, t2)), min(tf, max(t1, t2))
            if tn <= tf and 0 < tn < best:
                best = tn
    return (time.perf_counter() - t_start) / n_rays


def run(quick: bool = False) -> dict:
    world = _HighwayWorld()
    cfg = LidarConfig()
    mount = pose_matrix(1.30, 0.0, 1.95)
    start = math.radians(45.0)   # seam inside the radar's field of view, as the drives default
    reps = 3 if quick else 9
    fast = lambda: cast_sweep(world, 0.0, mount, start, cfg, np.random.default_rng(0))  # noqa: E731
    slow = lambda: cast_sweep_reference(world, 0.0, mount, start, cfg, np.random.default_rng(0))  # noqa: E731
    sw, ref = fast(), slow()
    same = (all(np.array_equal(getattr(sw, f), getattr(ref, f)) for f in ("hit_id", "t", "ring", "column"))
            and np.allclose(sw.points, ref.points, rtol=0.0, atol=1e-5))
    if not same:
        raise AssertionError("culled sweep differs from the brute-force sweep")
    t_fast = median_time(fast, repeats=reps)
    t_slow = median_time(slow, repeats=1 if quick else 3)
    n_rays = cfg.n_columns * cfg.n_beams
    t_loop_ray = _per_ray_loop(world, mount, start, cfg, 300 if quick else 1500, np.random.default_rng(1))
    n_obj = len(world.cub)
    seen = count_points_per_object(sw)
    rows = [
        row("sweep (culled, vectorised)", 1e3 * t_fast, "ms", 1e3 * t_slow,
            "brute force: all rays x all cuboids, vectorised"),
        row("sweep (culled, vectorised)", 1e3 * t_fast, "ms", 1e3 * t_loop_ray * n_rays,
            "per-ray Python loop, timed on a subsample, scaled"),
        row("10 sweeps = one simulated second of LiDAR", 10e3 * t_fast, "ms", 2000.0,
            "the whole simulator's budget per simulated second"),
        row("points per sweep", float(len(sw)), "points"),
    ]
    notes = (f"Scene: {int((world.kinds == 0).sum())} vehicles (two lanes each way, 25-30 m/s), "
             f"{int((world.kinds == 1).sum())} guardrail/median segments, {int((world.kinds == 3).sum())} poles "
             f"({n_obj} cuboids, {len(seen)} of them hit); ego at 25 m/s; {cfg.n_columns} columns x "
             f"{cfg.n_beams} rings = {n_rays} rays. One core (numpy elementwise). The culled and "
             "brute-force sweeps were checked to give the same returns (points within 1e-5 m) in this run.")
    return {"title": "Spinning LiDAR sweep (sim.lidar)",
            "command": ".venv/bin/python -m benchmarks.run --only bench_lidar", "rows": rows, "notes": notes}
