"""A whole simulated drive: determinism, reader API, clocks, truth, calibration sequence, CLI."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from geometry.boxes import points_in_boxes
from geometry.frames import apply, invert
from radar.grid import BEVGrid
from radar.profile import paper_profile
from sim.rig import NOMINAL_LIDAR_MOUNT, NOMINAL_RADAR_MOUNT
from sim.simulate import SimOptions, simulate_drive
from sim.truth import open_truth
from store.drive import open_drive, validate_drive

ARGS = dict(seconds=1.0, scene="crossing", seed=5, calib_seconds=0.5, progress=False)


@pytest.fixture(scope="session")
def drives(tmp_path_factory):
    root = tmp_path_factory.mktemp("drives")
    out = {}
    for name, kw in (("main", ARGS), ("twin", ARGS), ("other", dict(ARGS, seed=6, scene="mixed"))):
        out[name] = root / name
        out[name + "_summary"] = simulate_drive(out[name], SimOptions(**kw))
    return out


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_files(drives):
    a, b = _digest(drives["main"]), _digest(drives["twin"])
    assert a == b and len(a) > 20
    c = _digest(drives["other"])
    shared = set(a) & set(c)
    assert any(a[k] != c[k] for k in shared)


def test_drive_reads_back_through_the_reader_api(drives):
    d = open_drive(drives["main"])
    assert validate_drive(drives["main"]) == []
    t = d.radar_timestamps()
    assert t.dtype == np.float64 and t.size == 50
    assert np.allclose(np.diff(t), 0.02)
    x = d.read_radar(7)
    assert x.dtype == np.complex64 and x.shape == (1, 1, 32, 1024)   # (loops, slots, rx, samples)
    assert d.radar_profile.same_radar(paper_profile()) and d.meta["version"] == 2
    frames = list(d.iter_radar())
    assert len(frames) == 50 and np.array_equal(frames[7][1], x)
    sw = d.lidar_sweeps()
    assert len(sw) == 10
    s = sw[3]
    assert s.points.dtype == np.float32 and s.points.shape[1] == 4 and len(s) > 10_000
    assert s.t.dtype == np.float64 and s.ring.dtype == np.uint8 and s.column.dtype == np.int32
    assert np.all(np.diff(sw.t_start) > 0.099) and np.allclose(np.diff(sw.t_start), 0.1)
    cal = d.calibration()
    assert cal.n_radar_frames == 25 and len(cal.lidar_sweeps()) == 5
    # The noise is a few LSB and nothing clips in a realistic scene.
    meta = d.meta
    assert meta["radar"]["adc"]["clipped_samples"] == {"drive": 0, "calibration": 0}
    c = d.read_radar_counts(0)[0, 0].transpose(1, 0, 2).astype(np.float64)   # (samples, rx, I/Q)
    w = np.hanning(1024)[:, None]     # a window keeps the leakage's range side lobes out of far bins
    spec = np.fft.fft((c[..., 0] + 1j * c[..., 1]) * w, axis=0)
    sigma = math.sqrt(np.mean(np.abs(spec[700:1000]) ** 2) / np.sum(w ** 2) / 2)   # thermal noise only
    assert sigma == pytest.approx(meta["radar"]["adc"]["noise_std_lsb"], rel=0.1)
    assert np.abs(c).max() < 32767


def test_recording_holds_only_nominal_mounts(drives):
    d = open_drive(drives["main"])
    tr = open_truth(drives["main"])
    text = (drives["main"] / "drive.json").read_text()
    assert np.allclose(d.meta["mounts"]["T_ego_radar"], NOMINAL_RADAR_MOUNT.matrix())
    assert np.allclose(d.meta["mounts"]["T_ego_lidar"], NOMINAL_LIDAR_MOUNT.matrix())
    true_r = tr.T_ego_radar
    for v in (true_r[0, 3], true_r[1, 3]):
        assert f"{v!r}"[:10] not in text
    # True mounts: a few cm and up to 2 deg off nominal; T_radar_lidar is consistent.
    d_xy = np.hypot(*(true_r[:2, 3] - NOMINAL_RADAR_MOUNT.matrix()[:2, 3]))
    d_yaw = math.degrees(math.atan2(true_r[1, 0], true_r[0, 0])) - 45.0
    assert 0.0 < d_xy < 0.12 and abs(d_yaw) <= 2.0
    assert np.allclose(tr.T_radar_lidar, invert(tr.T_ego_radar) @ tr.T_ego_lidar)
    assert not any(p.name == "truth" for p in (drives["main"] / "radar").iterdir())


def test_clock_offset_is_present_and_constant(drives):
    tr = open_truth(drives["main"])
    off = tr.clock_offset
    assert 0.020 <= abs(off) <= 0.080
    lt = tr.lidar_table
    assert np.allclose(lt["t_sensor"] - lt["t_true"], off, atol=1e-9)
    rt = tr.radar_table
    assert np.allclose(rt["t_sensor"], rt["t_true"])
    sw = open_drive(drives["main"]).lidar_sweeps()
    assert np.allclose(sw.t_start - off, tr.ego["lidar_t_true"], atol=1e-9)
    assert abs(open_truth(drives["other"]).clock_offset - off) > 1e-6


def test_truth_tables_hold_what_the_docs_list(drives):
    tr = open_truth(drives["main"])
    rt = tr.radar_table
    need = {"frame", "t_true", "t_sensor", "id", "cls", "parked", "ego_box", "radar_box", "radar_z", "v_ego",
            "yaw_rate", "radar_snr_db", "radar_unoccluded_snr_db", "radar_occluded_fraction", "fully_occluded",
            "in_bev", "radar_visible", "lidar_points"}
    assert need <= set(rt) and need <= set(tr.lidar_table)
    assert set(np.unique(rt["frame"])) == set(range(50))
    b = rt["radar_box"]
    assert np.all(b[:, 2] >= b[:, 3]) and np.all((b[:, 4] >= -math.pi / 2) & (b[:, 4] < math.pi / 2))
    assert np.all(np.isin(rt["cls"], [1, 2, 3]))
    vis = rt["in_bev"] & ~rt["fully_occluded"] & (rt["radar_snr_db"] >= 12.0)
    assert np.array_equal(vis, rt["radar_visible"]) and vis.any() and (~vis).any()
    assert np.array_equal(rt["in_bev"], BEVGrid().contains(b[:, 0], b[:, 1]))
    lt = tr.lidar_table
    near = np.hypot(lt["ego_box"][:, 0], lt["ego_box"][:, 1]) < 30
    assert np.all(lt["lidar_points"][near & ~lt["fully_occluded"]] >= 0) and lt["lidar_points"][near].max() > 50
    assert [s["scene"] for s in tr.segments] == ["crossing"]
    assert tr.scene_at(100.5) == "crossing"
    assert tr.ego["radar_scene"].shape == (50,)
    # Radar frame boxes are the ego boxes moved by the true mount.
    from geometry.boxes import transform_boxes
    assert np.allclose(transform_boxes(rt["ego_box"][:, :5], invert(tr.T_ego_radar)), b, atol=1e-6)


def test_lidar_points_land_in_truth_boxes_at_their_own_time(drives):
    d, tr = open_drive(drives["main"]), open_truth(drives["main"])
    j = 4
    s = d.lidar_sweeps()[j]
    p = apply(tr.T_radar_lidar, s.points[:, :3].astype(np.float64))
    rows = tr.lidar_sweep(j)
    want = dict(zip(rows["id"].tolist(), rows["lidar_points"].tolist(), strict=True))
    got = dict.fromkeys(want, 0)
    for c0 in range(0, int(s.column.max()) + 1, 10):
        m = (s.column >= c0) & (s.column < c0 + 10)
        if not m.any():
            continue
        bx = tr.boxes_at(float(s.t[m].mean()), clock="lidar")
        inside = points_in_boxes(p[m, :2], bx["radar_box"], scale=1.04) & (p[m, 2:3] > -0.45)
        for k, i in enumerate(bx["id"].tolist()):
            if i in got:
                got[i] += int(inside[:, k].sum())
    big = [i for i, n in want.items() if n >= 100]
    assert big
    for i in big:
        assert got[i] == pytest.approx(want[i], rel=0.1), i


def test_calibration_reflectors_are_where_the_radar_sees_peaks(drives):
    d, tr = open_drive(drives["main"]), open_truth(drives["main"])
    refl = tr.reflectors("radar")
    assert 6 <= len(refl) <= 10
    rng = np.hypot(refl[:, 0], refl[:, 1])
    az = np.degrees(np.arctan2(refl[:, 1], refl[:, 0]))
    assert np.all((rng >= 3.0) & (rng <= 25.5)) and np.all(np.abs(az) <= 60.0)
    assert az.max() - az.min() > 60.0
    cal = d.calibration()
    frame = np.mean([cal.read_radar(i)[0, 0].T for i in range(3)], axis=0)   # (samples, rx)
    beams = np.abs(np.fft.fft(np.fft.fft(frame, axis=0), 256, axis=1)) ** 2   # 256 bins in u
    floor = np.median(beams[100:300])
    for r, a in zip(np.linalg.norm(refl, axis=1), np.radians(az), strict=True):
        b = int(round(r / 0.15))
        cols = (int(round(math.sin(a) * 128)) + np.arange(-2, 3)) % 256
        assert 10 * math.log10(beams[b - 1:b + 2][:, cols].max() / floor) > 20.0


def test_cli_simulate_and_validate(tmp_path, capsys):
    from radarlabel.cli import main

    out = tmp_path / "d"
    rc = main(["simulate", "--out", str(out), "--seconds", "0.2", "--scene", "parking-lot", "--seed", "2",
               "--calib-seconds", "0.2", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["radar_frames"] == 10 and res["lidar_sweeps"] == 2
    assert main(["validate", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {"drive": str(out), "ok": True, "problems": []}
    assert main(["simulate", "--out", str(out), "--seconds", "0.2", "--seed", "2"]) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert main(["simulate", "--out", str(tmp_path / "e"), "--seconds", "-1"]) == 1
    assert "--seconds" in capsys.readouterr().err
    assert main(["simulate", "--out", str(tmp_path / "f"), "--seconds", "0.2", "--lidar-start-deg", "nan"]) == 1
    assert "--lidar-start-deg must be a finite angle" in capsys.readouterr().err
    assert not (tmp_path / "f").exists()
