"""Bad ADC input gets a clear error; an all-zero frame a defined output; the rig adaptation."""
from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from radar.formats import FORMATS, compute_all, compute_format
from radar.rig import adapt_adc
from radar.scale import FLOOR_DB
from radar.synthetic import point_targets_adc
from radar.validate import check_adc, load_adc


def _good() -> np.ndarray:
    return point_targets_adc([10.0], [0.3], [1.0], noise_std=0.01, rng=np.random.default_rng(0))


def test_check_adc_accepts_and_converts():
    out = check_adc(_good().astype(np.complex128))
    assert out.dtype == np.complex64 and out.shape == (1024, 32) and out.flags.c_contiguous


@pytest.mark.parametrize("arr,match", [
    (np.zeros((1024, 16), np.complex64), r"shape \(1024, 16\); expected \(1024, 32\)"),
    (np.zeros((32, 1024), np.complex64), r"transposed"),
    (np.zeros(1024 * 32, np.complex64), r"shape \(32768,\)"),
    (np.zeros((1024, 32, 2), np.complex64), r"shape \(1024, 32, 2\)"),
    (np.zeros((1024, 32), np.float64), r"real-valued \(float64\)"),
    (np.zeros((1024, 32), np.int16), r"real-valued \(int16\)"),
    (np.zeros((0, 32), np.complex64), r"empty"),
    (np.array([], np.complex64), r"empty"),
    (np.array([["a"] * 32] * 1024), r"not numbers"),
])
def test_check_adc_rejects(arr, match):
    with pytest.raises(ValueError, match=match):
        check_adc(arr)


def test_check_adc_counts_nan_and_inf():
    adc = _good()
    adc[3, 4] = np.nan
    adc[5, 6] = complex(np.nan, 1.0)
    adc[7, 8] = np.inf
    with pytest.raises(ValueError, match="2 NaN and 1 Inf"):
        check_adc(adc)


def test_check_adc_overflow_into_complex64():
    adc = _good().astype(np.complex128)
    adc[0, 0] = 1e300
    with pytest.raises(ValueError, match="too large"):
        check_adc(adc)


def test_every_format_rejects_bad_input():
    for fmt in FORMATS:
        with pytest.raises(ValueError, match="real-valued"):
            compute_format(np.ones((1024, 32)), fmt)
    with pytest.raises(ValueError, match="unknown radar format"):
        compute_format(_good(), "img-capon")


@pytest.mark.parametrize("frame", ["zeros", "constant"])
def test_all_zero_frame_defined_output(frame):
    adc = np.zeros((1024, 32), np.complex64)
    if frame == "constant":            # pure DC, which DC removal zeroes
        adc[:] = 3.0 - 2.0j
    images = compute_all(adc)
    for fmt, img in images.items():
        assert np.isfinite(img.image).all(), fmt
        assert (img.image == FLOOR_DB).all(), fmt
        assert img.image.dtype == np.float32


def test_tiny_and_huge_frames_are_finite():
    for scale in (1e-30, 1e30):
        adc = (_good().astype(np.complex128) * scale)
        if scale > 1:
            adc = adc.astype(np.complex64)   # 1e30 still fits complex64; its power does not
        for img in compute_all(adc).values():
            assert np.isfinite(img.image).all() and img.image.max() == 0.0


# --- files ---------------------------------------------------------------------------------

def test_load_adc_roundtrip(tmp_path):
    p = tmp_path / "f.npy"
    np.save(p, _good())
    np.testing.assert_array_equal(load_adc(p), _good())


def test_load_adc_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_adc(tmp_path / "nope.npy")


def test_load_adc_directory(tmp_path):
    with pytest.raises(ValueError, match="directory"):
        load_adc(tmp_path)


def test_load_adc_empty_file(tmp_path):
    p = tmp_path / "e.npy"
    p.write_bytes(b"")
    with pytest.raises(ValueError, match="empty"):
        load_adc(p)


@pytest.mark.parametrize("keep", [10, 100, 5000, -8])
def test_load_adc_truncated(tmp_path, keep):
    full = tmp_path / "full.npy"
    np.save(full, _good())
    data = full.read_bytes()
    p = tmp_path / "t.npy"
    p.write_bytes(data[:keep])
    with pytest.raises(ValueError, match=r"truncated|not a valid"):
        load_adc(p)


def test_load_adc_mangled_header(tmp_path):
    full = tmp_path / "full.npy"
    np.save(full, _good())
    data = bytearray(full.read_bytes())
    data[20:40] = b"garbage{{{{{{{{{{{{{"
    p = tmp_path / "m.npy"
    p.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="bad header"):
        load_adc(p)


def test_load_adc_garbage(tmp_path):
    p = tmp_path / "g.npy"
    p.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ValueError, match="not a valid .npy"):
        load_adc(p)


def test_load_adc_pickle_and_npz(tmp_path):
    p = tmp_path / "o.npy"
    np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="pickled objects"):
        load_adc(p)
    z = tmp_path / "z.npy"
    with open(z, "wb") as f:
        np.savez(f, adc=_good())
    with pytest.raises(ValueError, match="npz archive"):
        load_adc(z)
    q = tmp_path / "p.npy"
    q.write_bytes(pickle.dumps(_good()))
    with pytest.raises(ValueError, match="not a valid .npy"):
        load_adc(q)


def test_load_adc_wrong_content_names_file(tmp_path):
    p = tmp_path / "real.npy"
    np.save(p, np.zeros((1024, 32)))
    with pytest.raises(ValueError, match=r"real-valued.*real\.npy"):
        load_adc(p)


# --- rig adaptation -------------------------------------------------------------------------

@pytest.mark.parametrize("reverse,conj", [(False, True), (True, False), (True, True)])
def test_rig_adaptation_restores_contract(reverse, conj):
    r, az = 14.0, math.radians(25.0)
    truth = point_targets_adc([r], [az], [1.0], noise_std=0.01, rng=np.random.default_rng(9))
    rig = truth
    if reverse:
        rig = rig[:, ::-1]
    if conj:
        rig = np.conj(rig)
    raw_peak = compute_format(rig, "data-fft").peak()
    assert abs(raw_peak["range_m"] - r) > 1.0 or abs(raw_peak["azimuth_deg"] - 25.0) > 5.0
    fixed = compute_format(adapt_adc(rig, reverse_channels=reverse, conjugate=conj), "data-fft")
    np.testing.assert_allclose(fixed.image, compute_format(truth, "data-fft").image, atol=1e-3)


def test_rig_adaptation_checks_input():
    with pytest.raises(ValueError, match="shape"):
        adapt_adc(np.zeros((10, 10), np.complex64), reverse_channels=True)
