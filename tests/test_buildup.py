"""Dataset buildup: calibration, re-packing, sync, pairing, arrays, truth import, idempotent rebuild.

Accuracy is checked against the simulator's truth (tests may read it; the pipeline never does).
"""
from __future__ import annotations

import hashlib
import json
import math
import sqlite3
from pathlib import Path

import buildup_fixtures
import numpy as np
import pytest
from buildup_fixtures import MOVING, frame_rows, run_cli

from autolabel.calibration import calibrate, ransac_rigid_2d, rigid_fit_2d
from autolabel.inputs import open_inputs
from autolabel.repack import RawSweep, cut_and_reference, repack_pair, scan_geometry
from geometry.boxes import points_in_boxes
from geometry.frames import Pose2D, apply, invert
from radar.formats import compute_all
from radar.grid import BEVGrid
from sim.lidar import LidarConfig, cast_sweep
from sim.rig import NOMINAL_LIDAR_MOUNT
from sim.truth import open_truth
from sim.world import CAR, VEHICLE, WorldSnapshot
from store.data_folder import load_array, load_sweep_arrays

# The session fixtures of tests/buildup_fixtures.py this module uses (by parameter name).
built_moving = buildup_fixtures.built_moving
moving_drive = buildup_fixtures.moving_drive


# ----------------------------------------------------------------------------- calibration
def test_rigid_fit_and_ransac_reject_outliers():
    rng = np.random.default_rng(3)
    true = Pose2D(-2.3, 1.1, math.radians(-44.0))
    lidar = rng.uniform(-20, 20, (9, 2))
    radar = true.apply_xy(lidar) + rng.normal(0, 0.01, (9, 2))
    assert abs(rigid_fit_2d(lidar, radar).yaw - true.yaw) < math.radians(0.2)
    # two wrong radar detections (side lobes, clutter) and one LiDAR cluster without a reflector
    radar_all = np.vstack([radar, radar[0] + [0.8, 0.3], [5.0, 5.0]])
    lidar_all = np.vstack([lidar, [3.0, -7.0]])
    nominal = Pose2D(-2.33, 1.13, math.radians(-45.0) + math.radians(1.5))   # 1.5 deg off
    pose, inl = ransac_rigid_2d(radar_all, lidar_all, nominal)
    assert len(inl) == 9 and set(inl[:, 0]) == set(range(9)) and set(inl[:, 1]) == set(range(9))
    assert math.hypot(pose.x - true.x, pose.y - true.y) < 0.02
    assert abs(math.degrees(pose.yaw - true.yaw)) < 0.1


def test_calibration_from_reflectors_matches_truth(moving_drive):
    inputs = open_inputs(moving_drive)
    res = calibrate(inputs.calibration, inputs.meta)
    true = Pose2D.from_matrix(open_truth(moving_drive).T_radar_lidar)
    nominal_err = math.hypot(res.nominal.x - true.x, res.nominal.y - true.y)
    err = math.hypot(res.pose.x - true.x, res.pose.y - true.y)
    yaw_err = abs(math.degrees(math.remainder(res.pose.yaw - true.yaw, 2 * math.pi)))
    assert err <= 0.1 and yaw_err <= 0.5, (err, yaw_err)
    assert err < nominal_err or nominal_err < 0.02   # it improved on the CAD mount
    assert res.n_inliers >= 4 and res.rms_m < 0.05
    # height, roll and pitch are the documented mount's
    nom = invert(np.array(inputs.meta["mounts"]["T_ego_radar"])) @ np.array(inputs.meta["mounts"]["T_ego_lidar"])
    assert res.T_radar_lidar[2, 3] == pytest.approx(nom[2, 3])


# ----------------------------------------------------------------------------- re-packing
class _OneCar:
    """A world with one moving car on a flat ground and a moving ego (for controlled seams)."""

    def __init__(self, x0, y0, vx, vy, v_ego, length=4.5):
        self.x0, self.y0, self.vx, self.vy, self.v_ego, self.length = x0, y0, vx, vy, v_ego, length

    def snapshot(self, t):
        heading = math.atan2(self.vy, self.vx)
        cub = np.array([[self.x0 + self.vx * t, self.y0 + self.vy * t, self.length, 1.8, heading, 0.0, 1.5]])
        return WorldSnapshot(t=t, ego_pose=np.array([self.v_ego * t, 0.0, 0.0]),
                             ego_velocity=np.array([self.v_ego, 0.0, 0.0]), cuboids=cub,
                             velocities=np.array([[self.vx, self.vy, 0.0]]), kinds=np.array([VEHICLE], np.int8),
                             ids=np.array([7]), reflectivity=np.array([0.5], np.float32),
                             material=np.array([CAR], np.int8))


def _lengths(world, heading):
    cfg = LidarConfig()
    start = math.radians(45.0)   # the simulator's default: inside the radar's field of view
    sweeps = [cast_sweep(world, 0.1 * k, NOMINAL_LIDAR_MOUNT.matrix(), start, cfg, np.random.default_rng(k))
              for k in range(3)]
    raws = [RawSweep(s.points, s.t, s.column, s.t0) for s in sweeps]
    geom = scan_geometry(sweeps[1].points, sweeps[1].column, cfg.n_columns)
    assert geom.spin == 1 and abs(math.degrees(geom.start_azimuth) - 45.0) < 0.01
    u = np.array([math.cos(heading), math.sin(heading)])

    def extent(p):
        s = p[:, :2] @ u
        return float(s.max() - s.min())

    before = [extent(s.points[s.hit_id == 7]) - world.length for s in sweeps[:2]
              if (s.hit_id == 7).sum() > 20 and np.ptp(s.t[s.hit_id == 7]) > 0.05]
    cut = math.radians(225.0)
    after = []
    for k in range(2):
        rp = repack_pair(raws[k], raws[k + 1], geom, cut, start, (k, k + 1))
        hid = np.empty(len(rp.points), dtype=np.int64)
        a = rp.origin == 0
        hid[a] = sweeps[k].hit_id[rp.index[a]]
        hid[~a] = sweeps[k + 1].hit_id[rp.index[~a]]
        m = hid == 7
        if m.sum() > 20:
            assert np.ptp(rp.t[m]) < 0.02       # one pass of the beam, no seam inside
            after.append(extent(rp.points[m]) - world.length)
        # timestamps: linear interpolation of the neighbouring raw sweeps' starts
        f = geom.column_of(cut) / geom.n_columns
        assert rp.t_start == pytest.approx(raws[k].t_start + f * (raws[k + 1].t_start - raws[k].t_start))
        assert np.all(np.diff(rp.t) >= 0)
    return before, after


@pytest.mark.parametrize("case", ["crossing", "oncoming"])
def test_repacking_removes_the_seam_distortion_of_fast_cars(case):
    # The seam (start azimuth 45 deg) crosses the car at t = 0.1 s; relative speed 30 m/s.
    if case == "crossing":   # moves against the spin: stretched by the seam
        world, heading = _OneCar(17.3, 16.5, 0.0, -15.0, 10.0), -math.pi / 2
    else:                    # oncoming two lanes over, moves with the spin: cut short by the seam
        world, heading = _OneCar(19.3, 15.0, -15.0, 0.0, 15.0), math.pi
    before, after = _lengths(world, heading)
    assert before and after
    if case == "crossing":
        assert max(before) > 1.0          # stretched by about a metre and a half
    else:
        assert min(before) < -1.0         # about a third of the car missing
    assert max(abs(e) for e in after) < 0.2, after


def test_cut_lies_outside_the_radar_view(moving_drive):
    inputs = open_inputs(moving_drive)
    s = inputs.drive.read_sweep(0)
    geom = scan_geometry(s.points, s.column, inputs.meta["lidar"]["columns_per_sweep"])
    T = invert(np.array(inputs.meta["mounts"]["T_ego_radar"])) @ np.array(inputs.meta["mounts"]["T_ego_lidar"])
    cut, ref, clearance = cut_and_reference(geom, invert(T))
    assert math.degrees(clearance) > 45.0
    # every point fired within 10 deg of the new seam lies outside the radar's BEV area
    near = np.abs(np.remainder(np.arctan2(s.points[:, 1], s.points[:, 0]) - cut + math.pi, 2 * math.pi) - math.pi) \
        < math.radians(10)
    pr = apply(T, s.points[near, :3].astype(np.float64))
    assert near.sum() > 100 and not BEVGrid().contains(pr[:, 0], pr[:, 1]).any()


# ----------------------------------------------------------------------------- built drive
def _drive_row(db):
    con = sqlite3.connect(str(db))
    con.row_factory = sqlite3.Row
    try:
        return dict(con.execute("SELECT * FROM drives").fetchone())
    finally:
        con.close()


def test_sync_estimate_within_5ms_with_confidence(built_moving):
    d = _drive_row(built_moving["db"])
    true = -open_truth(built_moving["drive"]).clock_offset      # DB convention: t_radar = t_lidar + offset
    assert abs(d["clock_offset_s"] - true) < 0.005, (d["clock_offset_s"], true)
    assert d["clock_offset_confidence"] >= 0.5
    assert json.loads(d["meta"])["sync"]["confident"] is True


def test_pairing_yields_2s_frames_at_2hz(built_moving):
    rows = frame_rows(built_moving["db"])
    s = MOVING["seconds"]
    assert abs(len(rows) - 2 * s) <= 2
    assert [r["frame_index"] for r in rows] == list(range(len(rows)))
    d = _drive_row(built_moving["db"])
    lidar_t = np.array([r["lidar_t"] for r in rows])
    radar_t = np.array([r["radar_t"] for r in rows])
    assert np.allclose(np.diff(lidar_t), 0.5, atol=0.01)                      # 10 Hz pairs downsampled to 2 Hz
    assert np.all(np.abs(radar_t - (lidar_t + d["clock_offset_s"])) <= 0.0101)  # nearest 50 Hz frame


def test_arrays_on_disk_with_checksums_and_float16_precision(built_moving):
    rows = frame_rows(built_moving["db"])
    data_dir = Path(rows[0]["data_dir"])
    assert data_dir.is_dir() and str(data_dir).startswith(str(Path(built_moving["data"]).resolve()))
    for r in rows:
        for kind in ("data_fft", "data_music", "img_fft", "img_music", "sweep"):
            rel = r[f"{kind}_path"]
            assert not Path(rel).is_absolute()
            assert hashlib.sha256((data_dir / rel).read_bytes()).hexdigest() == r[f"{kind}_sha256"]
    r = rows[1]
    inputs = open_inputs(built_moving["drive"])
    k = int(np.flatnonzero(inputs.drive.radar_t == r["radar_t"])[0])
    ref = compute_all(inputs.drive.read_radar(k), profile=inputs.drive.radar_profile)
    polar = np.load(data_dir / r["data_music_path"])
    assert polar.dtype == np.float16 and polar.shape == ref["data-music"].image.shape
    assert np.max(np.abs(load_array(data_dir / r["data_music_path"]) - ref["data-music"].image)) <= 0.032
    bev = np.load(data_dir / r["img_fft_path"])
    assert bev.dtype == np.float32 and bev.shape == BEVGrid().shape
    assert np.array_equal(bev, ref["img-fft"].image)
    sw = load_sweep_arrays(data_dir / r["sweep_path"])
    assert sw["points"].shape == (r["sweep_n_points"], 4) and sw["T_radar_lidar"].shape == (4, 4)
    assert float(sw["t_ref"]) == pytest.approx(r["lidar_t"])
    assert np.abs(sw["dt"]).max() < 0.11


def test_overlay_lines_up_with_truth(built_moving):
    """The LiDAR sweep in the radar frame falls on the imported truth boxes (the overlay lines up)."""

    rows = frame_rows(built_moving["db"])
    con = sqlite3.connect(str(built_moving["db"]))
    try:
        hits, total = 0, 0
        for r in rows:
            boxes = con.execute("SELECT cx, cy, length, width, yaw, lidar_points FROM truth_boxes WHERE frame_id = ? "
                                "AND in_grid AND lidar_points >= 100", (r["id"],)).fetchall()
            if not boxes:
                continue
            sw = load_sweep_arrays(Path(r["data_dir"]) / r["sweep_path"])
            b = np.array([bx[:5] for bx in boxes])
            inside = points_in_boxes(sw["points"][:, :2], b)           # (P, B)
            counts = inside.sum(axis=0)
            hits += int((counts >= 20).sum())
            total += len(b)
    finally:
        con.close()
    assert total >= 5 and hits >= 0.9 * total, (hits, total)


def test_truth_imported_at_the_radar_timestamps(built_moving):
    truth = open_truth(built_moving["drive"])
    con = sqlite3.connect(str(built_moving["db"]))
    try:
        fid, radar_t = con.execute("SELECT id, radar_t FROM frames ORDER BY frame_index LIMIT 1 OFFSET 2").fetchone()
        got = con.execute("SELECT object_id, cx, cy FROM truth_boxes WHERE frame_id = ? ORDER BY object_id",
                          (fid,)).fetchall()
    finally:
        con.close()
    k = int(np.argmin(np.abs(truth.ego["radar_t_true"] - radar_t)))
    want = truth.radar_frame(int(truth.ego["radar_frame"][k]))
    assert [g[0] for g in got] == sorted(int(i) for i in want["id"])
    i = int(np.flatnonzero(want["id"] == got[0][0])[0])
    assert got[0][1] == pytest.approx(want["radar_box"][i, 0]) and got[0][2] == pytest.approx(want["radar_box"][i, 1])


def test_rebuilding_creates_no_duplicates_and_rewrites_nothing(built_moving, capsys):
    before = frame_rows(built_moving["db"])
    mtimes = {r["id"]: (Path(r["data_dir"]) / r["img_music_path"]).stat().st_mtime_ns for r in before}
    capsys.readouterr()
    assert run_cli(["build", built_moving["drive"], "--db", built_moving["db"], "--workers", "1", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["frames_built"] == 0 and rep["drives"][0]["frames_unchanged"] == len(before)
    after = frame_rows(built_moving["db"])
    assert [(r["id"], r["frame_index"], r["img_music_sha256"]) for r in after] == \
        [(r["id"], r["frame_index"], r["img_music_sha256"]) for r in before]
    assert {r["id"]: (Path(r["data_dir"]) / r["img_music_path"]).stat().st_mtime_ns for r in after} == mtimes

    con = sqlite3.connect(str(built_moving["db"]))
    try:
        assert con.execute("SELECT count(*) FROM drives").fetchone()[0] == 1
        n, d = con.execute("SELECT count(*), count(DISTINCT frame_id || '-' || object_id) FROM truth_boxes").fetchone()
        assert n == d > 0
    finally:
        con.close()
