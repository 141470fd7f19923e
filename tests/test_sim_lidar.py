"""Spinning-LiDAR simulator: geometry, beam pattern, noise, rolling shutter, occlusion, culling."""
from __future__ import annotations

import math

import numpy as np
import pytest

from geometry.frames import apply, pose_matrix
from sim.lidar import LidarConfig, LidarSweep, cast_sweep, cast_sweep_reference, count_points_per_object
from sim.world import BARRIER, VEHICLE, ObjectTable, StaticWorld, World, WorldSnapshot

CFG = LidarConfig()
T_NOMINAL = pose_matrix(1.30, 0.0, 1.95)
MOUNT_Z = 1.95


class ConstantVelocityWorld(World):
    """Test world: cuboids and ego moving at constant velocity from their state at t_ref."""

    def __init__(self, cuboids, velocities=None, ego_pose=(0.0, 0.0, 0.0),
                 ego_velocity=(0.0, 0.0, 0.0), reflectivity=0.5, t_ref: float = 0.0):
        self.cub = np.asarray(cuboids, dtype=np.float64).reshape(-1, 7)
        n = self.cub.shape[0]
        self.vel = (np.zeros((n, 3)) if velocities is None
                    else np.asarray(velocities, dtype=np.float64).reshape(n, 3))
        self.ego = np.asarray(ego_pose, dtype=np.float64)
        self.ego_v = np.asarray(ego_velocity, dtype=np.float64)
        self.refl = np.broadcast_to(np.asarray(reflectivity, dtype=np.float32), (n,)).copy()
        self.ids = np.arange(n, dtype=np.int64) + 100
        self.t_ref = t_ref

    def ego_pose_at(self, t: float) -> np.ndarray:
        return self.ego + self.ego_v * (t - self.t_ref)

    def cuboids_at(self, t: float) -> np.ndarray:
        c = self.cub.copy()
        c[:, 0] += self.vel[:, 0] * (t - self.t_ref)
        c[:, 1] += self.vel[:, 1] * (t - self.t_ref)
        c[:, 4] += self.vel[:, 2] * (t - self.t_ref)
        return c

    def snapshot(self, t: float) -> WorldSnapshot:
        n = self.cub.shape[0]
        return WorldSnapshot(t=t, ego_pose=self.ego_pose_at(t), ego_velocity=self.ego_v.copy(),
                             cuboids=self.cuboids_at(t), velocities=self.vel.copy(),
                             kinds=np.zeros(n, dtype=np.int8), ids=self.ids.copy(),
                             reflectivity=self.refl.copy())


def sweep(world, start_azimuth: float = 0.0, seed: int = 0, t0: float = 0.0,
          mount: np.ndarray = T_NOMINAL, config: LidarConfig = CFG) -> LidarSweep:
    return cast_sweep(world, t0, mount, start_azimuth, config, np.random.default_rng(seed))


def signed_box_distance(p_local: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Signed distance of box-frame points to the cuboid's surface (negative inside)."""
    half = np.array([0.5 * box[2], 0.5 * box[3], 0.5 * (box[6] - box[5])])
    centre = np.array([0.0, 0.0, 0.5 * (box[5] + box[6])])
    q = np.abs(p_local - centre) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(axis=1), 0.0)


def world_to_box(p_world: np.ndarray, box: np.ndarray) -> np.ndarray:
    """World points into the frame of a cuboid (cx, cy, l, w, yaw, z_min, z_max); z stays."""
    c, s = math.cos(box[4]), math.sin(box[4])
    dx, dy = p_world[:, 0] - box[0], p_world[:, 1] - box[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, p_world[:, 2]], axis=1)


def lidar_points_to_world(sw: LidarSweep, world: ConstantVelocityWorld, mount: np.ndarray) -> np.ndarray:
    """Each point through the mount and the ego pose at its own firing time."""
    p_ego = apply(mount, sw.points[:, :3].astype(np.float64))
    pose = world.ego + world.ego_v[None, :] * (sw.t - world.t_ref)[:, None]
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    return np.stack([pose[:, 0] + c * p_ego[:, 0] - s * p_ego[:, 1],
                     pose[:, 1] + s * p_ego[:, 0] + c * p_ego[:, 1], p_ego[:, 2]], axis=1)


def enclosure(half: float = 30.0, height: float = 40.0, reflectivity=0.8) -> ConstantVelocityWorld:
    """Four tall walls around the sensor: every ray returns from a wall or the ground."""
    t = 0.5
    walls = [[half, 0, t, 2 * half + t, 0, 0, height], [-half, 0, t, 2 * half + t, 0, 0, height],
             [0, half, 2 * half + t, t, 0, 0, height], [0, -half, 2 * half + t, t, 0, 0, height]]
    return ConstantVelocityWorld(walls, reflectivity=reflectivity)


@pytest.fixture(scope="session")
def enclosure_sweep() -> LidarSweep:
    return sweep(enclosure(), start_azimuth=0.3)


# ---------------------------------------------------------------- geometry


def test_points_lie_on_static_cuboids():
    boxes = [[15.0, 4.0, 4.6, 1.9, 0.4, 0.0, 1.5], [-10.0, -6.0, 12.0, 2.5, 1.0, 0.0, 3.8],
             [6.0, -9.0, 0.3, 0.3, 0.0, 0.0, 6.0]]
    world = ConstantVelocityWorld(boxes, ego_pose=(3.0, -2.0, 0.7))
    sw = sweep(world, start_azimuth=2.0)
    p_world = lidar_points_to_world(sw, world, T_NOMINAL)
    counts = count_points_per_object(sw)
    assert set(counts) == {100, 101, 102}
    for k, box in enumerate(world.cuboids_at(0.0)):
        m = sw.hit_id == 100 + k
        d = signed_box_distance(world_to_box(p_world[m], box), box)
        assert np.abs(d).max() < 5 * CFG.range_noise_m
        assert np.quantile(np.abs(d), 0.9) < 2 * CFG.range_noise_m
    # The yawed car shows two faces (its near side and its front), not just one.
    local = world_to_box(p_world[sw.hit_id == 100], world.cuboids_at(0.0)[0])
    on_end = np.abs(np.abs(local[:, 0]) - 2.3) < 0.08
    on_side = np.abs(np.abs(local[:, 1]) - 0.95) < 0.08
    assert on_end.sum() > 50 and on_side.sum() > 50


def test_points_lie_on_moving_cuboids_at_their_firing_time():
    """Ego turning and moving, cars moving and turning: each point, mapped with the ego pose
    at its own timestamp, lies on the car as it was at that timestamp."""
    boxes = [[20.0, -3.5, 4.5, 1.8, 0.0, 0.0, 1.5], [-15.0, 3.5, 4.8, 1.9, 0.1, 0.0, 1.6],
             [5.0, 12.0, 4.4, 1.8, 1.4, 0.0, 1.4]]
    vel = [[-18.0, 0.5, 0.0], [22.0, 0.0, -0.2], [1.0, -10.0, 0.4]]
    world = ConstantVelocityWorld(boxes, vel, ego_pose=(0.0, 0.0, 0.05), ego_velocity=(19.0, 1.0, 0.3),
                                  t_ref=4.0)
    mount = pose_matrix(1.32, 0.03, 1.93, roll=0.01, pitch=-0.015, yaw=0.02)
    sw = sweep(world, start_azimuth=-0.2, t0=4.0, mount=mount)
    p_world = lidar_points_to_world(sw, world, mount)
    for k in range(3):
        m = np.flatnonzero(sw.hit_id == 100 + k)
        assert m.size > 100
        d = np.array([signed_box_distance(world_to_box(p_world[i:i + 1], world.cuboids_at(sw.t[i])[k]),
                                          world.cuboids_at(sw.t[i])[k])[0] for i in m])
        assert np.abs(d).max() < 5 * CFG.range_noise_m
    # Ground points map to z = 0 in the world despite the tilted mount.
    g = sw.hit_id == -1
    assert g.sum() > 20000
    assert abs(float(np.mean(p_world[g, 2]))) < 0.003
    assert np.abs(p_world[g, 2]).max() < 5 * CFG.range_noise_m


def test_sim_world_static_world_with_segmented_barrier():
    """The simulator's own StaticWorld: a 60 m guardrail in 20 m pieces and a parked car."""
    table = ObjectTable()
    table.add_segmented(-30.0, -4.0, 30.0, -4.0, 0.3, 0.0, 0.8, BARRIER, 0.4, 0)
    table.add(12.0, 3.0, 4.5, 1.8, 0.2, 0.0, 1.5, VEHICLE, 0.6, 0)
    world = StaticWorld(table, ego_pose=(5.0, 1.0, 0.1))
    sw = sweep(world, start_azimuth=0.7)
    counts = count_points_per_object(sw)
    snap = world.snapshot(0.0)
    assert set(counts) == set(snap.ids.tolist())
    p_ego = apply(T_NOMINAL, sw.points[:, :3].astype(np.float64))
    c, s = math.cos(0.1), math.sin(0.1)
    p_world = np.stack([5.0 + c * p_ego[:, 0] - s * p_ego[:, 1], 1.0 + s * p_ego[:, 0] + c * p_ego[:, 1],
                        p_ego[:, 2]], axis=1)
    for oid, box in zip(snap.ids, snap.cuboids, strict=True):
        m = sw.hit_id == oid
        d = signed_box_distance(world_to_box(p_world[m], box), box)
        assert np.abs(d).max() < 5 * CFG.range_noise_m


def test_flat_world_ground_at_minus_mount_height():
    sw = sweep(ConstantVelocityWorld(np.zeros((0, 7))), start_azimuth=1.0)
    assert len(sw) > 50000
    assert np.all(sw.hit_id == -1)
    z = sw.points[:, 2].astype(np.float64)
    assert abs(z.mean() + MOUNT_Z) < 0.002
    assert np.abs(z + MOUNT_Z).max() < 5 * CFG.range_noise_m
    # Rings aimed at or above the horizon never reach the ground.
    el = CFG.beam_elevations()
    assert set(np.unique(sw.ring)) <= set(np.flatnonzero(el < 0))
    # Each downward ring draws a circle of ground radius h / tan(-elevation).
    for ring in (63, 50, 40):
        rr = np.hypot(sw.points[sw.ring == ring, 0], sw.points[sw.ring == ring, 1])
        assert abs(np.median(rr) - MOUNT_Z / math.tan(-el[ring])) < 0.05


# ---------------------------------------------------------------- beam pattern and timing


def test_beam_pattern_64_rings_and_column_step(enclosure_sweep):
    sw = enclosure_sweep
    el_true = CFG.beam_elevations()
    assert el_true.shape == (64,) and np.all(np.diff(el_true) < 0)
    assert math.degrees(el_true[0]) == pytest.approx(2.0) and math.degrees(el_true[-1]) == pytest.approx(-24.8)
    # Upper block denser than lower block, as on the HDL-64E.
    assert np.degrees(-np.diff(el_true[:32])).max() < 0.36 < np.degrees(-np.diff(el_true[32:])).min()
    assert set(np.unique(sw.ring)) == set(range(64))
    p = sw.points[:, :3].astype(np.float64)
    el = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    for ring in range(64):
        assert np.abs(el[sw.ring == ring] - el_true[ring]).max() < 1e-5
    n_col = CFG.n_columns
    assert n_col == 2118
    assert np.array_equal(np.unique(sw.column), np.arange(n_col))
    az = np.arctan2(p[:, 1], p[:, 0])
    expect = 0.3 + sw.column * (2 * math.pi / n_col)
    assert np.abs(np.angle(np.exp(1j * (az - expect)))).max() < 1e-5
    assert math.degrees(2 * math.pi / n_col) == pytest.approx(0.17, abs=5e-4)
    # Nearly every ray returns in the enclosure; the few missing ones are the 1 % dropout.
    frac = len(sw) / (n_col * 64)
    assert 0.97 < frac < 0.999


def test_per_column_timestamps(enclosure_sweep):
    sw = enclosure_sweep
    assert sw.t.dtype == np.float64
    assert np.all(np.diff(sw.t) >= 0.0)
    assert np.all(np.diff(sw.column) >= 0)
    n_col = CFG.n_columns
    np.testing.assert_allclose(sw.t, sw.column / (n_col * CFG.rate_hz), atol=1e-12)
    span = sw.t.max() - sw.t.min()
    assert span == pytest.approx(0.1 * (n_col - 1) / n_col, abs=1e-9)
    # All rings of one column share its timestamp.
    for c in (0, 777, n_col - 1):
        assert np.unique(sw.t[sw.column == c]).size == 1


def test_range_noise_statistics():
    """A wall square to the sensor: range residuals are zero-mean with the configured sigma."""
    world = ConstantVelocityWorld([[21.3, 0.0, 0.4, 30.0, 0.0, 0.0, 8.0]], reflectivity=0.8)
    sw = sweep(world, start_azimuth=math.pi)
    m = sw.hit_id == 100
    p = sw.points[m, :3].astype(np.float64)
    r = np.linalg.norm(p, axis=1)
    face_x = 21.3 - 0.2 - 1.30
    resid = r - face_x / (p[:, 0] / r)
    n = resid.size
    assert n > 5000
    assert abs(resid.mean()) < 4 * CFG.range_noise_m / math.sqrt(n)
    assert resid.std() == pytest.approx(CFG.range_noise_m, rel=0.05)
    assert np.mean(np.abs(resid) < CFG.range_noise_m) == pytest.approx(0.6827, abs=0.02)


def test_intensity_follows_reflectivity_and_incidence():
    walls = [[21.3, -16.0, 0.4, 28.0, 0.0, 0.0, 8.0], [21.3, 16.0, 0.4, 28.0, 0.0, 0.0, 8.0]]
    world = ConstantVelocityWorld(walls, reflectivity=np.array([0.2, 0.8]))
    sw = sweep(world, start_azimuth=math.pi)
    inten = sw.points[:, 3]
    assert inten.min() >= 0.0 and inten.max() <= 1.0
    dark, bright = inten[sw.hit_id == 100], inten[sw.hit_id == 101]
    assert np.median(bright) / np.median(dark) == pytest.approx(4.0, rel=0.15)
    # Same wall, grazing vs near-normal incidence: the grazing part is darker.
    p = sw.points[sw.hit_id == 101, :3]
    cos_inc = p[:, 0] / np.linalg.norm(p, axis=1)
    b = inten[sw.hit_id == 101]
    assert np.median(b[cos_inc > 0.9]) > 1.3 * np.median(b[cos_inc < 0.6])


def test_range_limits():
    far = ConstantVelocityWorld([[131.3, 0.0, 0.5, 60.0, 0.0, 0.0, 30.0]], reflectivity=1.0)
    assert (sweep(far).hit_id == 100).sum() == 0
    near = ConstantVelocityWorld([[111.3, 0.0, 0.5, 60.0, 0.0, 0.0, 30.0]], reflectivity=1.0)
    assert (sweep(near).hit_id == 100).sum() > 100
    # A post 0.6 m beside the sensor is inside the minimum range: no returns from it.
    post = ConstantVelocityWorld([[1.3, 0.8, 0.2, 0.2, 0.0, 0.0, 3.0]])
    sw = sweep(post)
    assert (sw.hit_id == 100).sum() == 0
    assert np.linalg.norm(sw.points[:, :3], axis=1).min() >= CFG.min_range_m - 5 * CFG.range_noise_m


# ---------------------------------------------------------------- rolling shutter and occlusion


def _apparent_length(sw: LidarSweep, obj_id: int) -> float:
    x = sw.points[sw.hit_id == obj_id, 0]
    return float(x.max() - x.min())


def test_rolling_shutter_stretches_fast_oncoming_car_at_seam():
    """Ego at 15 m/s, oncoming car at 15 m/s on the next lane: 30 m/s closing, 3 m per sweep."""
    car = [[12.0, -3.5, 4.5, 1.8, 0.0, 0.0, 1.5]]
    world = ConstantVelocityWorld(car, [[-15.0, 0.0, 0.0]], ego_velocity=(15.0, 0.0, 0.0))
    seam = math.atan2(-3.5, 12.0 - 1.30)
    at_seam = _apparent_length(sweep(world, start_azimuth=seam), 100) - 4.5
    assert at_seam > 1.0
    assert at_seam < 3.0 + 0.2  # never more than the distance closed during one sweep
    for offset in (math.pi, 2.0, -2.0):
        away = _apparent_length(sweep(world, start_azimuth=seam + offset), 100) - 4.5
        assert abs(away) < 0.2
    # The same car parked, ego parked: no stretch at the seam.
    still = ConstantVelocityWorld(car)
    assert abs(_apparent_length(sweep(still, start_azimuth=seam), 100) - 4.5) < 0.2


def test_occlusion_shadow_gets_no_points():
    near = [10.0, 0.0, 2.0, 2.0, 0.0, 0.0, 5.0]   # taller than every beam can clear
    far = [30.0, 0.0, 2.0, 14.0, 0.0, 0.0, 2.0]
    world = ConstantVelocityWorld([near, far])
    sw = sweep(world, start_azimuth=math.pi)
    p = sw.points[:, :3]
    az = np.arctan2(p[:, 1], p[:, 0])
    # Azimuth interval of the near box as seen from the LiDAR (x = 1.3): corners at x = 9.
    shadow = math.atan2(1.0, 9.0 - 1.30)
    in_shadow = np.abs(az) < shadow - 0.003
    assert (sw.hit_id == 101).sum() > 200           # the far wall is seen beside the shadow
    assert np.sum(in_shadow & (sw.hit_id == 101)) == 0
    assert np.sum(in_shadow & (sw.hit_id == 100)) > 300
    # Nothing at all comes from beyond the near box inside the shadow.
    r = np.hypot(p[:, 0], p[:, 1])
    assert r[in_shadow].max() < 9.0


# ---------------------------------------------------------------- determinism, culling, API


def test_deterministic_for_seed():
    world = ConstantVelocityWorld([[15.0, 4.0, 4.6, 1.9, 0.4, 0.0, 1.5]], [[5.0, 0.0, 0.0]],
                                  ego_velocity=(10.0, 0.0, 0.1))
    a, b, c = sweep(world, seed=7), sweep(world, seed=7), sweep(world, seed=8)
    for f in ("points", "t", "ring", "hit_id", "column"):
        assert np.array_equal(getattr(a, f), getattr(b, f))
    assert len(a) != len(c) or not np.array_equal(a.points, c.points)
    assert a.points.dtype == np.float32 and a.ring.dtype == np.uint8
    assert a.hit_id.dtype == np.int64 and a.column.dtype == np.int32


@pytest.mark.parametrize("mount", [pose_matrix(1.3, 0.02, 1.95, yaw=0.03),
                                   pose_matrix(1.3, 0.02, 1.95, roll=0.02, pitch=-0.03, yaw=0.03)],
                         ids=["level", "tilted"])
def test_culling_matches_brute_force(mount):
    """Block, azimuth and elevation culling (and, for a level mount, the analytic ring ranges)
    drop no hit: the same output as every ray against every cuboid with a 3D slab test, in a
    moving scene with a turning ego and the seam at +-pi."""
    rng = np.random.default_rng(3)
    boxes, vel = [], []
    for _ in range(10):
        boxes.append([rng.uniform(-70, 70), rng.choice([-7.0, -3.5, 3.5, 7.0]), rng.uniform(4, 12),
                      rng.uniform(1.7, 2.6), rng.normal(0, 0.1), 0.0, rng.uniform(1.4, 3.8)])
        vel.append([rng.uniform(-30, 30), 0.0, rng.normal(0, 0.1)])
    for k in range(-4, 4):
        boxes.append([k * 20.0 + 10.0, -10.0, 20.0, 0.3, 0.0, 0.0, 0.8])
        vel.append([0.0, 0.0, 0.0])
    boxes += [[0.0, 0.0, 3.0, 3.0, 0.0, 30.0, 31.0],     # overhead sign right above the sensor
              [20.0, 12.0, 3.0, 3.0, 0.3, 3.5, 9.0],     # a floating box (bridge deck)
              [300.0, 0.0, 4.0, 2.0, 0.0, 0.0, 1.5],     # beyond max range
              [3.0, -1.8, 0.3, 0.3, 0.0, 0.0, 2.5]]      # close post
    vel += [[0.0, 0.0, 0.0]] * 4
    world = ConstantVelocityWorld(boxes, vel, ego_velocity=(20.0, 0.5, 0.25))
    fast = cast_sweep(world, 0.0, mount, math.pi - 0.01, CFG, np.random.default_rng(5))
    slow = cast_sweep_reference(world, 0.0, mount, math.pi - 0.01, CFG, np.random.default_rng(5))
    for f in ("t", "ring", "hit_id", "column"):
        assert np.array_equal(getattr(fast, f), getattr(slow, f))
    np.testing.assert_allclose(fast.points, slow.points, rtol=0, atol=1e-5)
    assert len(count_points_per_object(fast)) >= 13


def test_count_points_per_object_and_far_object():
    world = ConstantVelocityWorld([[15.0, 4.0, 4.6, 1.9, 0.0, 0.0, 1.5], [200.0, 0.0, 4.6, 1.9, 0.0, 0.0, 1.5]])
    sw = sweep(world)
    counts = count_points_per_object(sw)
    assert set(counts) == {100}
    assert counts[100] == int(np.sum(sw.hit_id == 100))
    assert -1 not in counts


def test_bad_mount_is_rejected():
    with pytest.raises(ValueError, match="T_ego_lidar"):
        cast_sweep(ConstantVelocityWorld(np.zeros((0, 7))), 0.0, np.eye(3), 0.0, CFG,
                   np.random.default_rng(0))
