"""Physics of the radar ADC model: signal convention, radar equation, element pattern, SNR,
Swerling statistics, occlusion, ghosts, artefacts, quantisation, range-Doppler coupling."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from radar.params import N_CHANNELS, N_SAMPLES, RANGE_RESOLUTION
from sim.radar_model import (
    DIRECT,
    GHOST_DOUBLE,
    GHOST_SINGLE,
    RadarConfig,
    RadarModel,
    naive_synthesize,
    quantize,
    trihedral_peak_rcs,
)
from sim.rig import Rig
from sim.world import BARRIER, CAR, CONCRETE, METAL_POLE, POLE, REFLECTOR, TRIHEDRAL, TRUCK, VEHICLE, WorldSnapshot
from store.radar_chunks import counts_to_volts

QUIET = RadarConfig(fluctuation="none", prune_snr_db=-300.0)


def snap_of(rows, velocities=None, ego_velocity=(0.0, 0.0, 0.0)) -> WorldSnapshot:
    """rows: (kind, material, cx, cy, length, width, yaw, z_min, z_max); the ego (and, with an
    identity mount, the radar) sits at the world origin looking along +x."""
    n = len(rows)
    cub = np.array([r[2:] for r in rows], dtype=np.float64).reshape(n, 7)
    vel = np.zeros((n, 3)) if velocities is None else np.asarray(velocities, dtype=np.float64)
    return WorldSnapshot(0.0, np.zeros(3), np.asarray(ego_velocity, dtype=np.float64), cub, vel,
                         np.array([r[0] for r in rows], np.int8), np.arange(1, n + 1, dtype=np.int64),
                         np.full(n, 0.5, np.float32), np.array([r[1] for r in rows], np.int8))


def pole(x, y):
    # The centre nearest the radar is 0.1 m in front of the pole's axis (see _point_centres).
    d = math.hypot(x, y)
    f = (d + 0.1) / d
    return (POLE, METAL_POLE, x * f, y * f, 0.2, 0.2, 0.0, -0.5, 5.0)


def car(x, y, yaw=0.0, cls=CAR, size=(4.6, 1.85, 1.45)):
    return (VEHICLE, cls, x, y, size[0], size[1], yaw, -0.5, size[2] - 0.5)


def paper_adc(counts, volts_per_lsb):
    """The paper radar's (1024, 32) complex snapshot of a frame in the drive format's layout
    (loops, slots, rx, samples, 2)."""
    return counts_to_volts(counts[0, 0].transpose(1, 0, 2), volts_per_lsb)


def spectrum(adc):
    """Unwindowed range FFT and 32-channel beamformer at u: power per (bin, u)."""
    return np.fft.fft(adc, axis=0)


def beam_power(adc, r, az):
    b = int(round(r / RANGE_RESOLUTION))
    spec = np.fft.fft(adc, axis=0)[b]
    steer = np.exp(-1j * np.pi * np.arange(N_CHANNELS) * math.sin(az))
    return float(np.abs(spec @ steer) ** 2)


def test_matrix_product_equals_per_scatterer_sum():
    rng = np.random.default_rng(0)
    r = rng.uniform(0.5, 150.0, 60)
    u = rng.uniform(-1, 1, 60)
    a = rng.standard_normal(60) + 1j * rng.standard_normal(60)
    m = RadarModel(np.eye(4), None, QUIET)
    fast = m.synthesize(r, u, a)
    slow = naive_synthesize(r, u, a)
    assert fast.shape == (N_SAMPLES, N_CHANNELS) and fast.dtype == np.complex64
    assert np.abs(fast - slow).max() < 1e-4 * np.abs(slow).max()


def test_adc_convention_single_scatterer():
    m = RadarModel(np.eye(4), None, QUIET)
    r, az = 21.0, math.radians(30.0)
    adc = m.synthesize(np.array([r]), np.array([math.sin(az)]), np.array([1.0 + 0j]))
    assert int(np.argmax(np.abs(np.fft.fft(adc[:, 0])))) == round(r / RANGE_RESOLUTION)
    ramp = np.angle(adc[0, 1:] / adc[0, :-1])
    assert np.allclose(ramp, math.pi * math.sin(az), atol=1e-4)


def _point_power(m, x, y):
    sc, _ = m.scatterers(snap_of([pole(x, y)]))
    adc = m.synthesize(sc.rng_m, sc.u, m.amplitudes(sc, np.random.default_rng(0)))
    az = math.atan2(y, x)
    return beam_power(adc, math.hypot(x, y), az) / (N_SAMPLES * N_CHANNELS) ** 2


def test_radar_equation_r4_and_element_pattern():
    m = RadarModel(np.eye(4), None, QUIET)
    cfg = m.config
    p = {r: _point_power(m, r, 0.0) for r in (6.0, 12.0, 24.0)}   # integer range bins
    for r in (12.0, 24.0):
        assert 10 * math.log10(p[6.0] / p[r]) == pytest.approx(40 * math.log10(r / 6.0), abs=0.3)
    # Absolute level: the radar equation with the configured link budget, in volts.
    expect = cfg.link_constant() * 2.0 / 6.0 ** 4 * cfg.volts_per_sqrt_watt ** 2
    assert 10 * math.log10(p[6.0] / expect) == pytest.approx(0.0, abs=0.3)
    # Element pattern: two-way cos^(2q) off boresight.
    r = 12.0
    for deg in (30.0, 60.0, 75.0):
        a = math.radians(deg)
        ratio = _point_power(m, r * math.cos(a), r * math.sin(a)) / p[12.0]
        assert 10 * math.log10(ratio) == pytest.approx(
            20 * cfg.pattern_exponent * math.log10(math.cos(a)), abs=0.5)
    assert _point_power(m, -5.0, 3.0) == 0.0   # behind the array: nothing


def test_measured_snr_matches_link_budget():
    cfg = RadarConfig(fluctuation="none")
    m = RadarModel(np.eye(4), None, cfg)
    r = 0.15 * 133   # 19.95 m, on a bin
    rows = [(REFLECTOR, TRIHEDRAL, r + 0.0, 0.0, 0.14, 0.14, math.pi, -0.07, 0.07)]
    snap = snap_of(rows)
    sc, _ = m.scatterers(snap)
    want = 10 * math.log10(sc.power_w.sum() / cfg.noise_power_w * cfg.processing_gain)
    rng = np.random.default_rng(1)
    sig, noise = [], []
    for _ in range(20):
        adc = paper_adc(m.frame(snap, rng).counts, cfg.volts_per_lsb)
        spec = np.fft.fft(adc, axis=0)
        beam = spec @ np.ones(N_CHANNELS)
        sig.append(abs(beam[133]) ** 2)
        noise.append(np.mean(np.abs(beam[300:900]) ** 2))
    got = 10 * math.log10((np.mean(sig) - np.mean(noise)) / np.mean(noise))
    assert got == pytest.approx(want, abs=1.0)
    # The documented table: a 10 dBsm point target at 10/20/30/40 m (boresight).
    table = [10 * math.log10(cfg.snr_point(10.0, rr)) for rr in (10, 20, 30, 40)]
    assert np.all(np.diff(table) < 0)
    assert table[0] - table[1] == pytest.approx(40 * math.log10(2), abs=1e-9)


def test_swerling1_exponential_power_shared_by_a_vehicle():
    m = RadarModel(np.eye(4), None, RadarConfig(prune_snr_db=-300.0))
    sc, _ = m.scatterers(snap_of([car(15.0, 2.0, 0.3)]))
    d = np.flatnonzero(sc.path == DIRECT)
    rng = np.random.default_rng(5)
    scale = m.config.volts_per_sqrt_watt ** 2
    draws = np.array([np.abs(m.amplitudes(sc, rng)[d]) ** 2 / (sc.power_w[d] * scale) for _ in range(3000)])
    e = draws[:, 0]
    assert e.mean() == pytest.approx(1.0, abs=0.06)
    assert e.std() == pytest.approx(1.0, abs=0.1)        # exponential: std = mean
    assert stats.kstest(e, "expon").pvalue > 1e-3
    # One draw per frame and target: every centre of the car fluctuates together.
    assert np.allclose(draws / draws[:, :1], 1.0)
    # ... but the phases are independent per centre.
    ph = np.array([np.angle(m.amplitudes(sc, rng)[d[:2]]) for _ in range(500)])
    assert abs(np.mean(np.exp(1j * (ph[:, 0] - ph[:, 1])))) < 0.15


def test_reflector_is_steady_and_has_trihedral_rcs():
    cfg = RadarConfig()
    m = RadarModel(np.eye(4), None, cfg)
    r = 10.0
    snap = snap_of([(REFLECTOR, TRIHEDRAL, r, 0.0, 0.14, 0.14, math.pi, -0.07, 0.07)])
    sc, _ = m.scatterers(snap)
    sigma = sc.power_w[0] * r ** 4 / cfg.link_constant()
    assert 10 * math.log10(sigma) == pytest.approx(10 * math.log10(trihedral_peak_rcs(0.10)), abs=0.2)
    assert 10 * math.log10(trihedral_peak_rcs(0.10)) == pytest.approx(14.0, abs=1.0)
    rng = np.random.default_rng(0)
    a1, a2 = m.amplitudes(sc, rng), m.amplitudes(sc, rng)
    assert np.allclose(a1, a2)
    # Wide angular response: 20 deg off its boresight it still returns half its peak.
    snap2 = snap_of([(REFLECTOR, TRIHEDRAL, r, 0.0, 0.14, 0.14, math.pi + math.radians(20), -0.07, 0.07)])
    sc2, _ = m.scatterers(snap2)
    assert sc2.power_w[0] / sc.power_w[0] == pytest.approx(0.5, rel=0.02)


def test_car_rcs_varies_with_aspect_and_truck_is_bigger():
    cfg = QUIET
    m = RadarModel(np.eye(4), None, cfg)

    def rcs(row):
        sc, vis = m.scatterers(snap_of([row]))
        return 10 * math.log10(sc.power_w[sc.path == DIRECT].sum() * 20.0 ** 4 / cfg.link_constant())

    car_db = [rcs(car(20.0, 0.0, math.radians(a))) for a in range(0, 181, 10)]
    assert 8.0 < 10 * math.log10(np.mean(10 ** (np.array(car_db) / 10))) < 14.0
    assert max(car_db) - min(car_db) > 8.0
    assert max(car_db) == pytest.approx(rcs(car(20.0, 0.0, math.pi / 2)), abs=0.5)  # broadside peak
    truck_db = [rcs(car(20.0, 0.0, math.radians(a), TRUCK, (10.0, 2.5, 3.5))) for a in range(0, 181, 10)]
    assert 10 * math.log10(np.mean(10 ** (np.array(truck_db) / 10))) >= 19.0


def test_car_behind_truck_is_shadowed_and_partial_occlusion_keeps_lit_centres():
    m = RadarModel(np.eye(4), None, QUIET)
    alone = m.scatterers(snap_of([car(25.0, 0.0, math.pi / 2)]))[1]
    truck = car(12.0, 0.0, math.pi / 2, TRUCK, (10.0, 2.5, 3.5))
    hidden = m.scatterers(snap_of([car(25.0, 0.0, math.pi / 2), truck]))[1]
    assert hidden.snr_db[0] < alone.snr_db[0] - 15.0
    assert hidden.fully_occluded[0] and hidden.occluded_fraction[0] > 0.95
    assert not alone.fully_occluded[0] and alone.occluded_fraction[0] == 0.0
    # A small car in front covers only part of the far car.
    small = car(10.0, 1.2, 0.0, CAR, (1.0, 1.0, 1.45))
    sc, part = m.scatterers(snap_of([car(25.0, 0.0, math.pi / 2), small]))
    assert 0.05 < part.occluded_fraction[0] < 0.95 and not part.fully_occluded[0]
    own = (sc.obj == 1) & (sc.path == DIRECT)
    assert np.any(sc.transmission[own] == 1.0) and np.any(sc.transmission[own] < 0.1)


def test_ghosts_mirror_vehicles_across_a_barrier():
    barrier = (BARRIER, CONCRETE, 20.0, 3.0, 40.0, 0.5, 0.0, -0.5, 0.31)
    veh = car(15.0, 0.5, 0.0)
    m = RadarModel(np.eye(4), None, RadarConfig(fluctuation="none"))
    sc, _ = m.scatterers(snap_of([veh, barrier]))
    g = sc.path == GHOST_DOUBLE
    assert g.any() and (sc.path == GHOST_SINGLE).any()
    face = 3.0 - 0.25
    assert np.all(sc.y[g] > face)                            # behind the barrier's face
    d = (sc.obj == 1) & (sc.path == DIRECT)
    assert sc.power_w[g].max() < sc.power_w[d].max()          # attenuated
    # In the ADC: power at the strongest ghost's position rises well above what is there
    # without multipath.
    k = np.flatnonzero(g)[np.argmax(sc.power_w[g])]
    r, az = float(sc.rng_m[k]), math.atan2(sc.y[k], sc.x[k])
    m_off = RadarModel(np.eye(4), None, RadarConfig(fluctuation="none", ghosts=False))
    rng = np.random.default_rng(3)
    on = np.mean([beam_power(paper_adc(m.frame(snap_of([veh, barrier]), rng).counts, 1.0), r, az)
                  for _ in range(8)])
    off = np.mean([beam_power(paper_adc(m_off.frame(snap_of([veh, barrier]), rng).counts, 1.0), r, az)
                   for _ in range(8)])
    assert 10 * math.log10(on / off) > 10.0


def test_rig_artefacts_fixed_per_rig_and_not_shift_invariant():
    a, b, c = Rig.from_id("rig-a"), Rig.from_id("rig-a"), Rig.from_id("rig-b")
    assert np.array_equal(a.artefacts.fixed_adc, b.artefacts.fixed_adc)
    assert np.array_equal(a.T_ego_radar, b.T_ego_radar)
    assert not np.allclose(a.artefacts.fixed_adc, c.artefacts.fixed_adc)
    cfg = RadarConfig()
    m = RadarModel(np.eye(4), a.artefacts, cfg)
    empty = snap_of([])

    def mean_frame(seed):
        rng = np.random.default_rng(seed)
        return np.mean([paper_adc(m.frame(empty, rng).counts, cfg.volts_per_lsb) for _ in range(32)], axis=0)

    m1, m2 = mean_frame(1), mean_frame(2)   # two "drives" of one rig
    fixed = np.fft.fft(a.artefacts.fixed_adc[0].T, axis=0)
    d = np.fft.fft(m1 - m2, axis=0)
    # The fixed pattern (leakage, mount clutter) is the same in both; what differs is noise/sqrt(32).
    near = slice(0, 4)
    assert np.abs(d[near]).max() < 0.05 * np.abs(fixed[near]).max()
    # Noise floor: raised near the radar (leakage skirt), flat far out.
    rng = np.random.default_rng(4)
    frames = [paper_adc(m.frame(empty, rng).counts, 1.0) - a.artefacts.fixed_adc[0].T / cfg.volts_per_lsb
              for _ in range(16)]
    beams = np.mean([np.abs(np.fft.fft(np.fft.fft(f, axis=0), 64, axis=1)) ** 2 for f in frames], axis=0)
    p = beams.max(axis=1)      # strongest azimuth per range bin
    assert 10 * math.log10(p[3:7].mean() / p[300:900].mean()) > 6.0
    assert 10 * math.log10(p[600:900].mean() / p[300:600].mean()) == pytest.approx(0.0, abs=0.5)


def test_quantisation_noise_lsb_and_clipping_count():
    cfg = RadarConfig()
    m = RadarModel(np.eye(4), None, cfg)
    fr = m.frame(snap_of([]), np.random.default_rng(0))
    assert fr.counts.dtype == np.int16 and fr.counts.shape == (1, 1, N_CHANNELS, N_SAMPLES, 2)
    assert fr.counts.std() == pytest.approx(cfg.noise_std_lsb, rel=0.05)
    assert fr.clipped == 0
    big = np.full((N_SAMPLES, N_CHANNELS), 2.0 * cfg.full_scale_v, dtype=np.complex64)
    counts, clipped = quantize(big, cfg.volts_per_lsb)
    assert clipped == N_SAMPLES * N_CHANNELS and counts.max() == 32767


def test_range_doppler_coupling_shifts_approaching_targets_closer():
    cfg = RadarConfig(fluctuation="none")
    m = RadarModel(np.eye(4), None, cfg)
    rows = [(REFLECTOR, TRIHEDRAL, 30.0, 0.0, 0.14, 0.14, math.pi, -0.07, 0.07)]

    def peak_range(vel, ego_v=(0.0, 0.0, 0.0)):
        snap = snap_of(rows, velocities=[vel], ego_velocity=ego_v)
        sc, _ = m.scatterers(snap)
        r_app = sc.rng_m + sc.rdot * cfg.range_doppler_s
        adc = m.synthesize(r_app, sc.u, m.amplitudes(sc, np.random.default_rng(0)))
        prof = np.abs(np.fft.fft(adc[:, 0], 16 * N_SAMPLES)) ** 2
        return float(np.argmax(prof)) * RANGE_RESOLUTION / 16, sc.rdot[0]

    r0, _ = peak_range((0.0, 0.0, 0.0))
    r1, rdot = peak_range((-25.0, 0.0, 0.0))
    assert rdot == pytest.approx(-25.0)
    assert r1 - r0 == pytest.approx(-25.0 * cfg.range_doppler_s, abs=0.01)
    _, rdot_ego = peak_range((0.0, 0.0, 0.0), ego_v=(10.0, 0.0, 0.0))   # a static target, ego driving at it
    assert rdot_ego == pytest.approx(-10.0)
