"""`simulate --radar-profile`: the awr1843boost profile's cfg, its every-chirp synthesis, its
drive, and the paper radar kept as it was (docs/sim.md)."""
from __future__ import annotations

import dataclasses
import hashlib
import math

import numpy as np
import pytest

from autolabel.calibration import calibrate
from radar.formats import compute_all
from radar.grid import BEVGrid
from radar.profile import RadarProfile, VirtualElement, board_array, paper_profile
from radarlabel.cli import main
from sim.radar_model import RadarConfig, RadarModel
from sim.radar_profiles import SIM_PROFILES, profile_cfg_path, radar_config, sim_profile
from sim.radar_synthesis import synthesize_adc, synthesize_cube
from sim.rig import Rig
from sim.simulate import SimOptions, simulate_drive
from sim.truth import open_truth
from sim.world import BARRIER, CAR, CONCRETE, METAL_POLE, POLE, REFLECTOR, TRIHEDRAL, TRUCK, VEHICLE, WorldSnapshot
from store.drive import open_drive, validate_drive
from store.ti_config import read_config

C = 299792458.0


def snap_of(rows, velocities=None, ego_velocity=(0.0, 0.0, 0.0)) -> WorldSnapshot:
    """rows: (kind, material, cx, cy, length, width, yaw, z_min, z_max); radar at the origin."""
    n = len(rows)
    cub = np.array([r[2:] for r in rows], dtype=np.float64).reshape(n, 7)
    vel = np.zeros((n, 3)) if velocities is None else np.asarray(velocities, dtype=np.float64)
    return WorldSnapshot(0.0, np.zeros(3), np.asarray(ego_velocity, dtype=np.float64), cub, vel,
                         np.array([r[0] for r in rows], np.int8), np.arange(100, 100 + n, dtype=np.int64),
                         np.ones(n, np.float32), np.array([r[1] for r in rows], np.int8))


def car_row(r, az_deg, yaw):
    az = math.radians(az_deg)
    return (VEHICLE, CAR, r * math.cos(az), r * math.sin(az), 4.6, 1.85, yaw, -0.5, 0.95)


def cube_of(counts):
    return (counts[..., 0].astype(np.float32) + 1j * counts[..., 1].astype(np.float32)).astype(np.complex64)


def box_span(box) -> tuple[float, float, float, float]:
    """(min range, max range, min azimuth, max azimuth) of a box (x, y, l, w, yaw) in the radar frame."""
    x, y, length, w, yaw = box[:5]
    c, s = math.cos(yaw), math.sin(yaw)
    pts = [(x + c * a - s * b, y + s * a + c * b) for a in (-length / 2, length / 2) for b in (-w / 2, w / 2)]
    r = [math.hypot(*p) for p in pts]
    az = [math.atan2(p[1], p[0]) for p in pts]
    return min(r), max(r), min(az), max(az)


def peak_near(img, box, margin_m: float = 2.0, margin_deg: float = 8.0) -> tuple[float, float]:
    """(range, azimuth) of the brightest pixel within a margin around the box: the rig's leakage
    at the first range bins and other objects may be brighter elsewhere in the frame."""
    if img.polar:
        rr, aa = np.meshgrid(img.range_m, img.azimuth_rad, indexing="ij")
    else:
        xx, yy = np.meshgrid(img.x_m, img.y_m, indexing="ij")
        rr, aa = np.hypot(xx, yy), np.arctan2(yy, xx)
    r0, r1, a0, a1 = box_span(box)
    m = math.radians(margin_deg)
    near = (rr > r0 - margin_m) & (rr < r1 + margin_m) & (aa > a0 - m) & (aa < a1 + m)
    k = np.unravel_index(np.argmax(np.where(near, img.image, -np.inf)), img.image.shape)
    return float(rr[k]), float(aa[k])


def assert_on_box(img, box, dr: float, deg: float = 3.0) -> None:
    """The car's peak lies within a range bin and `deg` of its box (range and azimuth span)."""
    rng, az = peak_near(img, box)
    r0, r1, a0, a1 = box_span(box)
    assert r0 - dr <= rng <= r1 + dr, (img.format, rng, r0, r1)
    assert a0 - math.radians(deg) <= az <= a1 + math.radians(deg), (img.format, math.degrees(az),
                                                                    math.degrees(a0), math.degrees(a1))


# ------------------------------------------------------------------ the profile


def test_awr1843boost_cfg_is_a_mmwave_cfg_covering_the_bev_grid():
    cap = read_config(profile_cfg_path("awr1843boost"))
    cap.check_decodable()
    assert cap.chirp_tx == (0, 2) and cap.rx == (0, 1, 2, 3) and cap.n_loops == 16
    p = sim_profile("awr1843boost")
    assert (p.samples_per_chirp, p.sample_rate_hz, p.n_rx, p.n_loops, p.tx_order) == (256, 10e6, 4, 16, (0, 2))
    assert p.is_uniform_linear and p.n_azimuth == 8 and list(p.azimuth_positions) == list(range(8))
    cfg = radar_config("awr1843boost")
    bev = BEVGrid()
    corner = math.hypot(bev.x_max, bev.y_half)
    assert cfg.max_range_m >= corner and cfg.max_range_m < p.max_range_m     # IF filter inside fs
    assert p.frame_period_s == pytest.approx(0.02)
    # the link budget follows the profile: 10 MHz of noise bandwidth, 256 x 8 x 16 processing gain
    assert cfg.noise_power_w / RadarConfig().noise_power_w == pytest.approx(0.5 * 10 ** 0.1)
    assert cfg.processing_gain == 256 * 8 * 16 and cfg.wavelength == pytest.approx(C / p.carrier_hz)
    assert SIM_PROFILES == ("paper", "awr1843boost")


# ------------------------------------------------------------------ synthesis


def test_paper_profile_cube_is_the_paper_frame_bit_for_bit():
    rng = np.random.default_rng(3)
    s = 40
    r, u = rng.uniform(1, 140, s), rng.uniform(-0.95, 0.95, s)
    a = rng.standard_normal(s) + 1j * rng.standard_normal(s)
    cube = synthesize_cube(paper_profile(), r, rng.uniform(-20, 20, s), u, rng.uniform(-0.1, 0.1, s), a)
    assert cube.shape == (1, 1, 32, 1024)
    assert np.array_equal(cube[0, 0].T, synthesize_adc(r, u, a, np.complex128))


def test_cube_follows_the_per_chirp_formula_with_motion_and_elevation():
    arr = board_array("awr1843boost")                   # all three TX: TX1's elements sit one row up
    p = RadarProfile(name="awr-3tx", samples_per_chirp=64, sample_rate_hz=10e6, slope_hz_per_s=23e12,
                     start_freq_hz=77.1e9, frame_period_s=0.02, tx_order=(0, 2, 1), n_loops=3, n_rx=4,
                     chirp_period_s=40e-6, elements=tuple(VirtualElement(int(e["tx"]), int(e["rx"]), float(e["p_y"]),
                                                                         float(e["p_z"])) for e in arr["elements"]))
    rng = np.random.default_rng(5)
    s = 5
    r, rdot = rng.uniform(2, 50, s), rng.uniform(-30, 30, s)
    u, w = rng.uniform(-0.8, 0.8, s), rng.uniform(-0.3, 0.3, s)
    a = rng.standard_normal(s) + 1j * rng.standard_normal(s)
    got = synthesize_cube(p, r, rdot, u, w, a)
    pos = {(e.tx, e.rx): (e.p_y, e.p_z) for e in p.elements}
    n = np.arange(64)
    want = np.zeros_like(got)
    for lp in range(3):
        for sl, tx in enumerate(p.tx_order):
            t = (lp * 3 + sl) * 40e-6
            for k in range(4):
                py, pz = pos[(tx, k)]
                for i in range(s):
                    ri = r[i] + rdot[i] * t
                    want[lp, sl, k] += (a[i] * np.exp(4j * np.pi * rdot[i] * t / p.wavelength_m)
                                        * np.exp(2j * np.pi * (2 * p.slope_hz_per_s * ri / C) * n / p.sample_rate_hz)
                                        * np.exp(1j * np.pi * (py * u[i] + pz * w[i])))
    assert np.allclose(got, want, rtol=0, atol=1e-9 * np.abs(want).max())


def test_paper_radar_frames_are_what_they_were():
    """A fixed scene, rig and seed: the paper radar's int16 frames hash as before the profile
    change (computed with the one-snapshot model of drive format version 1)."""
    rows = [(VEHICLE, CAR, 14.0, 6.0, 4.6, 1.85, 0.3, -0.5, 0.95),
            (VEHICLE, TRUCK, 30.0, -8.0, 10.0, 2.5, 1.2, -0.5, 3.0),
            (BARRIER, CONCRETE, 20.0, 12.0, 40.0, 0.5, 0.1, -0.5, 0.3),
            (POLE, METAL_POLE, 9.0, -4.0, 0.2, 0.2, 0.0, -0.5, 6.0),
            (REFLECTOR, TRIHEDRAL, 6.0, 1.0, 0.14, 0.14, math.pi, -0.07, 0.07)]
    vel = [[-6.0, 1.0, 0.0], [8.0, 0.0, 0.0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]
    snap = snap_of(rows, vel, ego_velocity=(5.0, 0.0, 0.0))
    m = RadarModel(np.eye(4), Rig.from_id("pin").artefacts, RadarConfig())
    rng = np.random.default_rng(11)
    h = hashlib.sha256()
    for _ in range(3):
        fr = m.frame(snap, rng)
        assert fr.counts.shape == (1, 1, 32, 1024, 2) and len(fr.scatterers) > 50
        h.update(np.ascontiguousarray(fr.counts[0, 0].transpose(1, 0, 2)).tobytes())
    assert h.hexdigest() == "0e9a77887ea71e0e0e03f93011d730b5316c38ef8520b0d568d437ce802b9f6b"


# ------------------------------------------------------------------ images of the board's frames


@pytest.fixture(scope="module")
def board():
    cfg = radar_config("awr1843boost")
    return cfg, RadarModel(np.eye(4), Rig.from_id("profile-test", cfg).artefacts, cfg)


def test_a_car_lands_within_a_bin_and_degrees_in_fft_and_music(board):
    cfg, m = board
    for r, az in ((12.0, -35.0), (25.0, 20.0)):
        row = car_row(r, az, math.radians(az) + 0.6)
        fr = m.frame(snap_of([row]), np.random.default_rng(2))
        assert fr.counts.shape == (16, 2, 4, 256, 2) and fr.clipped == 0
        imgs = compute_all(cube_of(fr.counts), profile=cfg.profile)
        for fmt in ("data-fft", "img-fft", "data-music", "img-music"):
            assert_on_box(imgs[fmt], np.array(row[2:7]), cfg.profile.range_resolution_m)


def test_a_moving_cars_azimuth_is_kept_by_the_slot_compensation(board):
    cfg, m = board
    az = math.radians(30.0)
    row = car_row(15.0, 30.0, az)                                # driving straight away from the radar
    box = np.array(row[2:7])
    prof1 = dataclasses.replace(cfg.profile, n_loops=1)         # one loop: no Doppler to compensate with

    def azimuths(v):
        fr = m.frame(snap_of([row], [[v * math.cos(az), v * math.sin(az), 0.0]]), np.random.default_rng(4))
        cube = cube_of(fr.counts)
        full = compute_all(cube, profile=cfg.profile)["data-fft"]
        single = compute_all(cube[:1], profile=prof1)["data-fft"]
        return peak_near(full, box)[1], peak_near(single, box)[1]

    still, _ = azimuths(0.0)
    for v in (-9.0, 9.0):        # inside +-lambda / (4 x 2 x 40 us) = +-12.1 m/s
        comp, raw = azimuths(v)
        assert abs(math.degrees(comp - still)) < 1.0
        assert abs(math.degrees(raw - still)) > 3.0              # the uncorrected TX2 half-array tilts it


# ------------------------------------------------------------------ a drive


AWR = dict(seconds=0.2, scene="highway", seed=4, calib_seconds=0.4, progress=False, radar_profile="awr1843boost")


@pytest.fixture(scope="module")
def awr_drive(tmp_path_factory):
    out = tmp_path_factory.mktemp("awr") / "drive"
    return out, simulate_drive(out, SimOptions(**AWR))


def _digest(folder) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_awr_drive_same_seed_same_files(awr_drive, tmp_path):
    twin = tmp_path / "twin"
    simulate_drive(twin, SimOptions(**AWR))
    a, b = _digest(awr_drive[0]), _digest(twin)
    assert a == b and any(k.startswith("radar/") for k in a)


def test_awr_drive_validates_and_describes_its_radar(awr_drive):
    path, res = awr_drive
    assert validate_drive(path) == [] and res["radar_profile"] == "awr1843boost"
    d = open_drive(path)
    assert d.read_radar_counts(0).shape == (16, 2, 4, 256, 2) and d.read_radar(0).shape == (16, 2, 4, 256)
    assert d.radar_profile.same_radar(sim_profile("awr1843boost")) and d.n_radar_frames == 10
    radar = d.meta["radar"]
    assert radar["n_samples"] == 256 and radar["n_rx"] == 4 and radar["n_virtual"] == 8 and "n_channels" not in radar
    assert radar["range_resolution_m"] == pytest.approx(d.radar_profile.range_resolution_m)
    assert radar["frame_rate_hz"] == pytest.approx(50.0)


def test_awr_drive_puts_the_strongest_visible_car_where_the_truth_has_it(awr_drive):
    path, _ = awr_drive
    d, truth = open_drive(path), open_truth(path)
    prof = d.radar_profile
    rows = truth.radar_frame(3)
    vis = np.flatnonzero(rows["radar_visible"])
    assert vis.size, "the drive should have a radar-visible vehicle in frame 3"
    k = vis[np.argmax(rows["radar_snr_db"][vis])]
    box = rows["radar_box"][k]
    cube = d.read_radar(3)
    imgs = compute_all(cube, profile=prof)
    for fmt in ("data-fft", "img-fft"):
        assert_on_box(imgs[fmt], box, prof.range_resolution_m)
    # MUSIC with the 16 loops as snapshots: with their coherent sum as its one snapshot, the
    # MDL order of this car's range bins comes out 0 on 8 elements and the rows are floor.
    imgs = compute_all(cube, profile=prof, music_snapshots="loops")
    for fmt in ("data-music", "img-music"):
        assert_on_box(imgs[fmt], box, prof.range_resolution_m)


def test_awr_calibration_sequence_calibrates_on_the_profiles_polar_fft(awr_drive):
    path, _ = awr_drive
    d = open_drive(path)
    res = calibrate(d.calibration(), d.meta)
    T = open_truth(path).T_radar_lidar
    assert res.n_inliers >= 5
    assert abs(res.pose.x - T[0, 3]) < 0.05 and abs(res.pose.y - T[1, 3]) < 0.05
    assert abs(math.degrees(res.pose.yaw - math.atan2(T[1, 0], T[0, 0]))) < 0.5


def test_unknown_radar_profile_is_one_line_naming_the_known_ones(tmp_path, capsys):
    rc = main(["simulate", "--out", str(tmp_path / "d"), "--seconds", "0.2", "--radar-profile", "awr9999"])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and len(err.splitlines()) == 1
    assert "awr9999" in err and "paper" in err and "awr1843boost" in err
    assert not (tmp_path / "d").exists()
