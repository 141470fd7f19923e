"""The radar profile (radar/profile.py), the virtual array of a multi-chirp frame
(radar/virtual_array.py) and the four formats of any profile (radar/formats.py).

Point targets are written straight from the ADC convention of ../shared/DESIGN.md (element p adds
exp(+j pi p_y sin phi), range r adds the beat frequency 2 S r / c on every complex sample), with a
moving target's phase advancing over the chirp times, not through any of our DSP code.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from radar.formats import compute_all, compute_format
from radar.music import MusicConfig
from radar.profile import ProfileError, RadarProfile, VirtualElement, board_array, paper_profile
from radar.synthetic import point_targets_adc
from radar.virtual_array import virtual_range_spectrum

C = 299_792_458.0


def awr_profile(loops: int = 16) -> RadarProfile:
    """An AWR1843BOOST TDM-MIMO capture: TX0 then TX2, 256 samples at 10 Msps, 25 MHz/us."""
    els = tuple(VirtualElement(int(e["tx"]), int(e["rx"]), float(e["p_y"]), float(e["p_z"]))
                for e in board_array("awr1843boost")["elements"] if e["tx"] in (0, 2))
    return RadarProfile(name="awr-test", samples_per_chirp=256, sample_rate_hz=10e6, slope_hz_per_s=25e12,
                        start_freq_hz=77e9, frame_period_s=0.05, tx_order=(0, 2), n_loops=loops, n_rx=4,
                        chirp_period_s=67e-6, elements=els)


def cube_of(profile: RadarProfile, targets: list[tuple[float, float, float]], noise: float = 0.0,
            seed: int = 0) -> np.ndarray:
    """(loops, slots, rx, samples) for targets (range m, azimuth rad, radial speed m/s)."""
    n = np.arange(profile.samples_per_chirp)
    lam = profile.wavelength_m
    cube = np.zeros((profile.n_loops, len(profile.tx_order), profile.n_rx, profile.samples_per_chirp), complex)
    for loop in range(profile.n_loops):
        for slot, tx in enumerate(profile.tx_order):
            t = (loop * len(profile.tx_order) + slot) * profile.chirp_period_s
            for e in profile.elements:
                if e.tx != tx:
                    continue
                for r0, phi, v in targets:
                    r = r0 + v * t
                    beat = 2 * profile.slope_hz_per_s * r / C
                    cube[loop, slot, e.rx] += (np.exp(2j * np.pi * beat * n / profile.sample_rate_hz)
                                               * np.exp(1j * np.pi * e.p_y * math.sin(phi))
                                               * np.exp(4j * np.pi * r / lam))
    if noise:
        rng = np.random.default_rng(seed)
        cube += noise * (rng.standard_normal(cube.shape) + 1j * rng.standard_normal(cube.shape))
    return cube.astype(np.complex64)


def test_paper_profile_derives_table_1() -> None:
    p = paper_profile()
    assert p.range_resolution_m == pytest.approx(0.15)
    assert p.max_range_m == pytest.approx(153.6)
    assert p.carrier_hz == pytest.approx(77e9)
    assert p.n_azimuth == 32 and p.is_uniform_linear
    assert math.degrees(p.azimuth_resolution_rad) == pytest.approx(3.58, abs=0.01)   # paper: 3.7 deg
    assert RadarProfile.from_dict(p.as_dict()).same_radar(p)


def test_awr1843boost_has_eight_azimuth_elements_and_four_raised() -> None:
    els = [VirtualElement(int(e["tx"]), int(e["rx"]), float(e["p_y"]), float(e["p_z"]))
           for e in board_array("awr1843boost")["elements"]]
    p = RadarProfile(name="awr", samples_per_chirp=256, sample_rate_hz=10e6, slope_hz_per_s=25e12,
                     start_freq_hz=77e9, frame_period_s=0.05, tx_order=(0, 1, 2), n_loops=4, n_rx=4,
                     chirp_period_s=67e-6, elements=tuple(els))
    assert list(p.azimuth_positions) == list(range(8)) and p.is_uniform_linear
    assert sorted(e.p_y for e in p.elements if e.p_z == 1) == [2, 3, 4, 5]
    assert p.range_resolution_m == pytest.approx(C * 10e6 / (2 * 25e12 * 256))


def test_bad_profiles_and_boards_are_refused_with_a_reason(tmp_path) -> None:
    with pytest.raises(ProfileError, match="unknown board 'awr9999'.*awr1843boost"):
        board_array("awr9999")
    bad = tmp_path / "b.yaml"
    bad.write_text("name: x\nelements: 3\n")
    with pytest.raises(ProfileError, match="n_rx"):
        board_array(bad)
    with pytest.raises(ProfileError, match="TX not in tx_order"):
        RadarProfile(name="x", samples_per_chirp=64, sample_rate_hz=1e6, slope_hz_per_s=1e12, start_freq_hz=77e9,
                     frame_period_s=0.1, tx_order=(0,), n_loops=1, n_rx=2, chirp_period_s=1e-4,
                     elements=(VirtualElement(1, 0, 0.0),))
    with pytest.raises(ProfileError, match="incomplete"):
        RadarProfile.from_dict({"name": "x"})


def test_the_paper_profile_gives_exactly_todays_images() -> None:
    adc = point_targets_adc([12.0, 25.0], np.radians([20.0, -35.0]), [1.0, 0.5], noise_std=0.01,
                            rng=np.random.default_rng(0))
    old = compute_all(adc)
    new = compute_all(adc.T.reshape(1, 1, 32, 1024), profile=paper_profile())
    for fmt in old:
        np.testing.assert_array_equal(old[fmt].image, new[fmt].image)


@pytest.mark.parametrize("v", [0.0, 3.0, -5.0])
def test_tdm_slots_are_doppler_compensated(v: float) -> None:
    p = awr_profile()
    spec = virtual_range_spectrum(cube_of(p, [(20.0, math.radians(30.0), v)]), p, 200)
    b = int(np.abs(spec).sum(axis=1).argmax())
    assert abs(b * p.range_resolution_m - 20.0) <= p.range_resolution_m
    u = np.linspace(-1, 1, 4001)
    power = np.abs(spec[b] @ np.exp(-1j * np.pi * np.outer(p.azimuth_positions, u)))
    assert math.degrees(math.asin(u[power.argmax()])) == pytest.approx(30.0, abs=1.5)


@pytest.mark.parametrize("fmt", ["img-fft", "img-music"])
def test_an_eight_element_radar_puts_targets_where_they_are(fmt: str) -> None:
    p = awr_profile(loops=8)
    targets = [(15.0, math.radians(25.0), 2.0), (28.0, math.radians(-40.0), 0.0)]
    img = compute_format(cube_of(p, targets, noise=0.01), fmt, profile=p)
    for r, phi, _ in targets:
        x, y = r * math.cos(phi), r * math.sin(phi)
        rows = np.abs(img.x_m - x) < 1.5
        cols = np.abs(img.y_m - y) < 1.5
        local = img.image[np.ix_(rows, cols)].max()
        assert local > -6.0, f"{fmt}: no peak near ({x:.1f}, {y:.1f}) m: {local:.1f} dB"


def test_music_settings_follow_the_element_count_and_refuse_sparse_arrays() -> None:
    assert MusicConfig.for_elements(32) == MusicConfig()           # the paper radar's documented values
    assert (MusicConfig.for_elements(8).subarray, MusicConfig.for_elements(8).max_order) == (4, 2)
    p = awr_profile(loops=2)
    sparse = RadarProfile(**{**{f: getattr(p, f) for f in p.__dataclass_fields__},
                             "elements": tuple(e for e in p.elements if e.p_y != 3.0)})
    assert not sparse.is_uniform_linear
    cube = cube_of(sparse, [(20.0, 0.3, 0.0)])
    compute_format(cube, "img-fft", profile=sparse)                 # the FFT formats work on any array
    with pytest.raises(ValueError, match="MUSIC needs a filled half-wavelength"):
        compute_format(cube, "img-music", profile=sparse)


def _dip_db(img, r: float, az_deg: tuple[float, float], res: float) -> float:
    """How far the image dips between two azimuths at range r (the weaker peak minus the middle)."""
    b = int(round(r / res))
    row = img.image[b - 1:b + 2].max(axis=0)
    az = np.degrees(img.azimuth_rad)
    at = [row[np.abs(az - a).argmin()] for a in (*az_deg, sum(az_deg) / 2)]
    return float(min(at[0], at[1]) - at[2])


def test_music_over_the_loops_as_snapshots() -> None:
    """Two cars 12 deg apart in one range bin, one of them moving: coherent in a single snapshot,
    told apart better when every loop is a snapshot (their Doppler decorrelates them)."""
    p = awr_profile(loops=16)
    cube = cube_of(p, [(18.0, 0.0, 0.0), (18.0, math.radians(12.0), 1.0)], noise=0.02, seed=1)
    one = compute_format(cube, "data-music", profile=p)
    loops = compute_format(cube, "data-music", profile=p, music_snapshots="loops")
    d_one = _dip_db(one, 18.0, (0.0, 12.0), p.range_resolution_m)
    d_loops = _dip_db(loops, 18.0, (0.0, 12.0), p.range_resolution_m)
    assert d_one > 6.0 and d_loops > d_one + 1.0, (d_one, d_loops)
    with pytest.raises(ValueError, match="music_snapshots"):
        compute_format(cube, "data-music", profile=p, music_snapshots="all")
