"""Scenes and traffic: the world contract, scene mix, speeds, density, no overlaps, determinism."""
from __future__ import annotations

import math

import numpy as np
import pytest

from geometry.boxes import rotated_iou
from sim.scenes import SCENE_SHARES, SCENES, build_drive, plan_segments, vehicles_near
from sim.world import BARRIER, VEHICLE, WALL, WorldSnapshot

SECONDS = 30.0


@pytest.fixture(scope="session")
def layouts():
    return {s: build_drive(s, SECONDS, seed=4) for s in SCENES}


def _times(lay, step=1.0):
    return np.arange(lay.t_start, lay.t_end, step)


def test_snapshot_follows_the_contract(layouts):
    snap = layouts["highway"].world.snapshot(layouts["highway"].t_start + 3.0)
    assert isinstance(snap, WorldSnapshot)
    n = len(snap)
    assert snap.cuboids.shape == (n, 7) and snap.cuboids.dtype == np.float64
    assert snap.velocities.shape == (n, 3) and snap.kinds.dtype == np.int8
    assert snap.ids.dtype == np.int64 and len(np.unique(snap.ids)) == n
    assert snap.reflectivity.dtype == np.float32 and np.all((snap.reflectivity >= 0) & (snap.reflectivity <= 1))
    assert snap.ego_pose.shape == (3,) and snap.ego_velocity.shape == (3,)
    assert np.all(snap.cuboids[:, 6] > snap.cuboids[:, 5]) and np.all(snap.cuboids[:, 5] >= 0)
    static = snap.kinds != VEHICLE
    assert np.all(snap.velocities[static] == 0)
    # Long barriers are segments of at most ~20 m.
    assert np.all(snap.cuboids[(snap.kinds == BARRIER) | (snap.kinds == WALL), 2] <= 21.0)


def test_velocities_are_the_slope_of_positions(layouts):
    w = layouts["local"].world
    t = layouts["local"].t_start + 5.03
    a, b = w.snapshot(t), w.snapshot(t + 0.04)
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    moving = np.hypot(a.velocities[ia, 0], a.velocities[ia, 1]) > 1.0
    assert moving.sum() >= 1
    fd = (b.cuboids[ib, :2] - a.cuboids[ia, :2]) / 0.04
    assert np.allclose(fd[moving], a.velocities[ia][moving, :2], atol=0.05)
    fe = (b.ego_pose[:2] - a.ego_pose[:2]) / 0.04
    assert np.allclose(fe, a.ego_velocity[:2], atol=0.05)


def test_ego_speed_fits_the_scene(layouts):
    lo_hi = {"highway": (25, 33.5), "local": (8, 14.5), "parking-lot": (2, 5.1), "other": (12, 22.5)}
    for scene, (lo, hi) in lo_hi.items():
        w = layouts[scene].world
        v = [math.hypot(*w.snapshot(t).ego_velocity[:2]) for t in _times(layouts[scene])]
        assert lo <= min(v) and max(v) <= hi, scene
    w = layouts["crossing"].world
    v = np.array([math.hypot(*w.snapshot(t).ego_velocity[:2]) for t in _times(layouts["crossing"], 0.5)])
    assert v.min() < 0.05 and v.max() > 8.0          # stops at the intersection, then drives on


def test_scene_populated_and_collision_free(layouts):
    for scene, lay in layouts.items():
        w = lay.world
        counts = [vehicles_near(w, t) for t in _times(lay, 2.0)]
        assert 3 <= np.mean(counts) <= 25, (scene, counts)
        for t in _times(lay, 3.0):
            s = w.snapshot(t)
            b = s.cuboids[s.kinds == VEHICLE, :5]
            iou = rotated_iou(b, b)
            np.fill_diagonal(iou, 0.0)
            assert iou.max() == 0.0, (scene, t)
            e = s.ego_pose
            ego = np.array([[e[0] + 1.4 * math.cos(e[2]), e[1] + 1.4 * math.sin(e[2]), 4.9, 1.9, e[2]]])
            assert rotated_iou(ego, b).max() == 0.0, (scene, t)


def test_traffic_has_oncoming_same_direction_and_crossing_motion(layouts):
    def headings(scene):
        lay = layouts[scene]
        out = []
        for t in _times(lay, 2.0):
            s = lay.world.snapshot(t)
            m = (s.kinds == VEHICLE) & (np.hypot(s.velocities[:, 0], s.velocities[:, 1]) > 1.0)
            rel = np.mod(np.arctan2(s.velocities[m, 1], s.velocities[m, 0]) - s.ego_pose[2] + np.pi, 2 * np.pi) - np.pi
            out.extend(np.degrees(np.abs(rel)).tolist())
        return np.array(out)

    h = headings("highway")
    assert np.any(h < 20) and np.any(h > 160)
    c = headings("crossing")
    assert np.any((c > 70) & (c < 110))                 # crossing traffic at the intersection
    parked = [np.sum((s.kinds == VEHICLE) & (s.ids < 1_000_000))
              for s in [layouts["parking-lot"].world.snapshot(layouts["parking-lot"].t_start)]]
    assert parked[0] >= 10


def test_vehicle_sizes_are_realistic(layouts):
    sizes = []
    for lay in layouts.values():
        s = lay.world.snapshot(lay.t_start)
        m = s.kinds == VEHICLE
        sizes.append(np.column_stack([s.cuboids[m, 2], s.cuboids[m, 3], s.cuboids[m, 6] - s.cuboids[m, 5]]))
    sz = np.concatenate(sizes)
    cars = (sz[:, 0] >= 4.2) & (sz[:, 0] <= 5.0) & (sz[:, 1] >= 1.75) & (sz[:, 1] <= 1.95)
    trucks = sz[:, 0] >= 8.0
    assert cars.mean() > 0.55
    assert np.all(sz[trucks, 1] >= 2.4) and np.all(sz[trucks, 2] >= 3.2)
    assert np.all((sz[:, 0] >= 4.2) & (sz[:, 0] <= 12.0))


def test_world_is_deterministic_per_seed():
    a = build_drive("mixed", 12.0, seed=9).world.snapshot(104.0)
    b = build_drive("mixed", 12.0, seed=9).world.snapshot(104.0)
    c = build_drive("mixed", 12.0, seed=10).world.snapshot(104.0)
    assert np.array_equal(a.cuboids, b.cuboids) and np.array_equal(a.ids, b.ids)
    assert not (a.cuboids.shape == c.cuboids.shape and np.allclose(a.cuboids, c.cuboids))


def _mixed_shares(n_seeds: int, seconds: float) -> dict[str, float]:
    """Share of the time each scene type gets over `n_seeds` mixed drives of `seconds`."""
    total = {s: 0.0 for s in SCENES}
    for seed in range(n_seeds):
        for name, dur in plan_segments("mixed", seconds, seed):
            total[name] += dur
    return {k: v / (n_seeds * seconds) for k, v in total.items()}


def test_mixed_drive_follows_the_paper_shares():
    share = _mixed_shares(4, 3600.0)
    for k, want in SCENE_SHARES.items():
        assert share[k] == pytest.approx(want, abs=0.015), (k, share)
    # Short drives: one draw from the seed, different orders for different seeds.
    assert sum(d for _, d in plan_segments("mixed", 5.0, 1)) == pytest.approx(5.0)
    orders = {tuple(n for n, _ in plan_segments("mixed", 120.0, s)) for s in range(8)}
    assert len(orders) > 2
    assert plan_segments("mixed", 120.0, 3) == plan_segments("mixed", 120.0, 3)
    # Over many short drives each type turns up in roughly its share of the time.
    frac = _mixed_shares(400, 30.0)
    for k, want in SCENE_SHARES.items():
        assert frac[k] == pytest.approx(want, abs=0.04), (k, frac)
    with pytest.raises(ValueError, match="unknown scene"):
        plan_segments("motorway", 10.0, 0)
