"""Correctness of the four radar formats against point scatterers built from the ADC contract."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from radar.formats import CARTESIAN_FORMATS, FORMATS, POLAR_FORMATS, compute_all, compute_format, grids
from radar.params import RANGE_RESOLUTION
from radar.scale import FLOOR_DB
from radar.synthetic import point_targets_adc

NOISE = 0.1          # complex noise std per sample, target amplitude 1: 20 dB per sample
MAX_AZ = math.radians(60.0)


def _positions(n: int, seed: int) -> list[tuple[float, float]]:
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(3.0, 40.0)), float(rng.uniform(-MAX_AZ, MAX_AZ))) for _ in range(n)]


def _frame(r: float, az: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return point_targets_adc([r], [az], [np.exp(2j * np.pi * rng.uniform())], noise_std=NOISE, rng=rng)


def _truth_pixel(bev, r: float, az: float) -> tuple[int, int]:
    row, col = bev.xy_to_rc(r * math.cos(az), r * math.sin(az))
    return int(math.floor(float(row) + 0.5)), int(math.floor(float(col) + 0.5))


@pytest.fixture(scope="session")
def sweep():
    """A seeded sweep of single scatterers over 3-40 m and +-60 deg, all four formats each."""
    out = []
    for i, (r, az) in enumerate(_positions(30, seed=11)):
        out.append((r, az, compute_all(_frame(r, az, seed=100 + i))))
    return out


def _check_polar(images: dict, r: float, az: float) -> None:
    for fmt, tol_deg in (("data-fft", 2.0), ("data-music", 1.0)):
        p = images[fmt].peak()
        assert abs(p["range_m"] - r) <= RANGE_RESOLUTION, (fmt, r, az, p)
        assert abs(p["azimuth_deg"] - math.degrees(az)) <= tol_deg, (fmt, r, az, p)
        assert p["value_db"] == 0.0


def test_point_scatterer_polar_sweep(sweep):
    for r, az, images in sweep:
        _check_polar(images, r, az)


@settings(max_examples=12, deadline=None, derandomize=True)
@given(r=st.floats(3.0, 40.0), az=st.floats(-MAX_AZ, MAX_AZ), seed=st.integers(0, 2**31 - 1))
def test_point_scatterer_polar_property(r, az, seed):
    _check_polar(compute_all(_frame(r, az, seed)), r, az)


def test_point_scatterer_cartesian_within_one_pixel(sweep):
    bev, _ = grids(0.25)
    for r, az, images in sweep:
        tr, tc = _truth_pixel(bev, r, az)
        for fmt in CARTESIAN_FORMATS:
            p = images[fmt].peak()
            assert abs(p["row"] - tr) <= 1 and abs(p["col"] - tc) <= 1, (fmt, r, math.degrees(az), (tr, tc), p)


@pytest.mark.parametrize("resolution", [0.125, 0.5])
def test_cartesian_peak_other_resolutions(resolution):
    bev, _ = grids(resolution)
    for i, (r, az) in enumerate(_positions(8, seed=5)):
        images = compute_all(_frame(r, az, seed=i), resolution=resolution)
        tr, tc = _truth_pixel(bev, r, az)
        for fmt in CARTESIAN_FORMATS:
            img = images[fmt]
            assert img.image.shape == bev.shape
            p = img.peak()
            assert abs(p["row"] - tr) <= 1 and abs(p["col"] - tc) <= 1, (fmt, resolution, r, az, p)


def test_shapes_axes_and_scale(sweep):
    bev, polar = grids(0.25)
    assert bev.shape == (160, 320)
    _, _, images = sweep[0]
    assert tuple(images) == FORMATS
    for fmt, img in images.items():
        assert img.image.dtype == np.float32
        assert np.isfinite(img.image).all()
        assert img.image.max() == 0.0 and img.image.min() >= FLOOR_DB
        if fmt in POLAR_FORMATS:
            assert img.image.shape == polar.shape
            np.testing.assert_allclose(img.range_m, np.arange(polar.n_range) * RANGE_RESOLUTION)
            assert img.azimuth_rad[0] > -math.pi / 2 and img.azimuth_rad[-1] < math.pi / 2
            assert np.all(np.diff(img.azimuth_rad) > 0)
            assert set(img.axes()) == {"range_m", "azimuth_rad"}
        else:
            assert img.image.shape == bev.shape
            np.testing.assert_allclose(img.x_m, bev.x_m)
            np.testing.assert_allclose(img.y_m, bev.y_m)
            assert set(img.axes()) == {"x_m", "y_m"}


def test_compute_format_matches_compute_all(sweep):
    r, az, images = sweep[3]
    adc = _frame(r, az, seed=103)
    for fmt in FORMATS:
        np.testing.assert_array_equal(compute_format(adc, fmt).image, images[fmt].image)


def test_scale_is_invariant_and_relative():
    adc = _frame(17.0, 0.2, seed=1)
    a = compute_all(adc)
    b = compute_all(adc.astype(np.complex128) * 1e-20)
    for fmt in FORMATS:
        np.testing.assert_allclose(a[fmt].image, b[fmt].image, atol=0.01)


def _row_profile(img, r_m: float):
    """The azimuth profile of the brightest row within a bin of range r_m."""
    rows = np.flatnonzero(np.abs(img.range_m - r_m) <= RANGE_RESOLUTION * 1.01)
    row = rows[np.argmax(img.image[rows].max(axis=1))]
    return img.image[row]


def _peaks_and_dip(profile, az_deg, lo, hi):
    sel = np.flatnonzero((az_deg >= lo) & (az_deg <= hi))
    p = profile[sel]
    maxima = [i for i in range(1, len(p) - 1) if p[i] >= p[i - 1] and p[i] > p[i + 1]]
    top = sorted(sorted(maxima, key=lambda i: -p[i])[:2])
    if len(top) < 2:
        return az_deg[sel][top], None
    a, b = top
    return az_deg[sel][top], float(min(p[a], p[b]) - p[a:b + 1].min())


@pytest.mark.parametrize("centre_deg", [0.0, 17.0, -25.0, 40.0])
def test_two_coherent_scatterers_4deg_apart(centre_deg):
    """Equal, coherent, in phase at the array centre, same range, 4 deg apart: MUSIC resolves
    them (two peaks, dip >= 3 dB below the smaller), the plain FFT does not."""
    phis = np.radians([centre_deg - 2.0, centre_deg + 2.0])
    rng = np.random.default_rng(int(centre_deg) + 50)
    adc = point_targets_adc([20.0, 20.0], phis, [1.0, 1.0], noise_std=0.05, rng=rng, phase_centre=15.5)
    images = compute_all(adc)
    lo, hi = centre_deg - 4.0, centre_deg + 4.0
    az_deg = np.degrees(images["data-music"].azimuth_rad)
    peaks, dip = _peaks_and_dip(_row_profile(images["data-music"], 20.0), az_deg, lo, hi)
    assert dip is not None and dip >= 3.0, (peaks, dip)
    assert np.all(np.abs(np.sort(peaks) - np.degrees(phis)) <= 1.0), peaks
    peaks_fft, dip_fft = _peaks_and_dip(_row_profile(images["data-fft"], 20.0), az_deg, lo, hi)
    assert dip_fft is None or dip_fft < 3.0, (peaks_fft, dip_fft)


def _sidelobe_level(img, az0: float) -> float:
    """Highest pixel outside the FFT main-lobe band |sin(phi) - sin(phi0)| < 2/32, all rows."""
    outside = np.abs(np.sin(img.azimuth_rad) - math.sin(az0)) >= 2.0 / 32
    return float(img.image[:, outside].max())


@pytest.mark.parametrize("r,az_deg", [(20.0, 10.0), (8.3, -35.0), (33.0, 50.0)])
def test_fft_sidelobes_visible_and_suppressed_by_music(r, az_deg):
    az = math.radians(az_deg)
    adc = point_targets_adc([r], [az], [1.0], noise_std=0.05, rng=np.random.default_rng(3))
    images = compute_all(adc)
    fft_sl = _sidelobe_level(images["data-fft"], az)
    music_sl = _sidelobe_level(images["data-music"], az)
    assert -16.0 <= fft_sl <= -10.0      # the 32-element aperture's first side lobe, -13.3 dB
    assert music_sl <= fft_sl - 15.0, (fft_sl, music_sl)


def test_azimuth_window_lowers_fft_sidelobes():
    az = math.radians(10.0)
    adc = point_targets_adc([20.0], [az], [1.0], noise_std=0.01, rng=np.random.default_rng(4))
    plain = compute_format(adc, "data-fft")
    tapered = compute_format(adc, "data-fft", azimuth_window="hann")
    # Hann's main lobe is twice as wide; measure outside it.
    outside = np.abs(np.sin(plain.azimuth_rad) - math.sin(az)) >= 4.0 / 32
    assert tapered.image[:, outside].max() < plain.image[:, outside].max() - 10.0
    assert abs(tapered.peak()["azimuth_deg"] - 10.0) <= 1.0


def test_range_bin_convention_and_sign():
    """Bin b is r = 0.15 b; positive azimuth (left) comes out positive."""
    adc = point_targets_adc([0.15 * 200], [math.radians(30.0)], [1.0])
    p = compute_format(adc, "data-fft").peak()
    assert p["row"] == 200
    assert abs(p["azimuth_deg"] - 30.0) < 0.5
    q = compute_format(adc, "img-fft").peak()
    assert q["y_m"] > 0 and q["x_m"] > 0


def test_music_rows_scaled_to_fft_peak_power():
    """A range bin where MDL finds a source peaks at its FFT peak power; everything else sits
    at the frame's noise level (the median FFT power), so noise-only bins never peak as high
    as the car and show no bright rings."""
    adc = point_targets_adc([20.0], [0.2], [1.0], noise_std=NOISE, rng=np.random.default_rng(8))
    images = compute_all(adc)
    fft, mus = images["data-fft"].image, images["data-music"].image
    order = images["data-music"].meta["music_order"]
    noise_db = float(np.median(fft))
    src = order > 0
    assert src.any() and (~src).any()
    np.testing.assert_allclose(mus[src].max(axis=1), np.maximum(fft[src].max(axis=1), noise_db), atol=1e-3)
    np.testing.assert_allclose(mus[~src], noise_db, atol=1e-3)
    assert mus.min() >= noise_db - 1e-3
    far = np.abs(images["data-fft"].range_m - 20.0) > 3.0
    assert mus[far].max() < -25.0
    assert mus.max() == 0.0
