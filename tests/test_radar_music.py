"""The vectorised MUSIC against its per-bin oracle, and the algebra it rests on."""
from __future__ import annotations

import numpy as np
import pytest
from numpy.lib.stride_tricks import sliding_window_view

from radar.fft import range_fft
from radar.formats import grids
from radar.music import (
    MusicConfig,
    _signal_projectors,
    _start_vectors,
    _trig_basis,
    _trig_map,
    music,
    music_loop,
    smoothed_covariance_real,
    steering,
    unitary_q,
)
from radar.smalleig import eigvalsh_tridiag, top_eigenvectors
from radar.synthetic import demo_scene_adc, point_targets_adc


@pytest.fixture(scope="module")
def polar():
    return grids(0.25)[1]


@pytest.mark.parametrize("case", ["busy", "busy-noise-free", "noise-only", "two-targets-noise-free"])
def test_vectorised_music_matches_loop(case, polar):
    if case == "busy":
        adc = demo_scene_adc(1, noise_std=0.05)
    elif case == "busy-noise-free":
        adc = demo_scene_adc(2, noise_std=0.0)
    elif case == "noise-only":
        adc = point_targets_adc([], [], noise_std=1.0, rng=np.random.default_rng(3))
    else:
        adc = point_targets_adc([12.0, 12.0], np.radians([5.0, 9.0]), [1.0, 0.5])
    y = range_fft(adc, polar.n_range)
    fast, slow = music(y, polar), music_loop(y, polar)
    np.testing.assert_array_equal(fast.order, slow.order)
    assert fast.pseudo.dtype == np.float32 and fast.pseudo.shape == polar.shape
    assert np.isfinite(fast.pseudo).all() and (fast.pseudo > 0).all()
    np.testing.assert_allclose(fast.pseudo.max(axis=1), 1.0)
    diff_db = np.abs(10 * np.log10(fast.pseudo) - 10 * np.log10(slow.pseudo))
    assert diff_db.max() < 0.05, diff_db.max()
    if case.startswith("busy"):
        assert np.count_nonzero(fast.order >= 2) > 20      # the comparison covers multi-source bins


def test_orders(polar):
    y = range_fft(point_targets_adc([], [], noise_std=1.0, rng=np.random.default_rng(0)), polar.n_range)
    assert np.mean(music(y, polar).order == 0) > 0.95   # noise alone is (nearly) always order 0
    y = range_fft(point_targets_adc([15.0] * 3, np.radians([-30.0, 0.0, 25.0]), [1.0, 1.0, 1.0],
                                    noise_std=0.01, rng=np.random.default_rng(1)), polar.n_range)
    res = music(y, polar)
    assert res.order[100] == 3
    capped = music(y, polar, MusicConfig(max_order=2))
    assert capped.order.max() == 2


def test_config_checks(polar):
    y = np.zeros((polar.n_range, 32), np.complex64)
    for bad in (MusicConfig(subarray=1), MusicConfig(subarray=40), MusicConfig(loading=0.0),
                MusicConfig(max_order=16)):
        with pytest.raises(ValueError):
            music(y, polar, bad)
    with pytest.raises(ValueError, match="complex"):
        music(np.zeros((10, 32)), polar)


def test_zero_bins_are_flat(polar):
    y = np.zeros((polar.n_range, 32), np.complex64)
    res = music(y, polar)
    assert (res.order == 0).all() and (res.pseudo == 1.0).all()


@pytest.mark.parametrize("L", [16, 15, 12])
def test_real_transform_preserves_the_covariance(L):
    """C = Q^H R_fb Q is real and has R_fb's eigenvalues; b(u) = Q^H a(u) is real."""
    rng = np.random.default_rng(L)
    y = rng.standard_normal((5, 32)) + 1j * rng.standard_normal((5, 32))
    q = unitary_q(L)
    np.testing.assert_allclose(q.conj().T @ q, np.eye(L), atol=1e-12)
    ex = np.eye(L)[::-1]
    np.testing.assert_allclose(ex @ q, q.conj(), atol=1e-12)
    c = smoothed_covariance_real(y, L)
    for b in range(5):
        sub = sliding_window_view(y[b], L)
        r = sub.T @ sub.conj() / sub.shape[0]
        r = 0.5 * (r + ex @ r.conj() @ ex)
        np.testing.assert_allclose(q.conj().T @ r @ q, c[b], atol=1e-12)
        np.testing.assert_allclose(np.linalg.eigvalsh(c[b]), np.linalg.eigvalsh(r), atol=1e-10)
    u = np.linspace(-1, 1, 37)
    bu = q.conj().T @ steering(L, u)
    assert np.abs(bu.imag).max() < 1e-12


def test_trig_polynomial_map():
    """b^T G b equals the trigonometric-polynomial evaluation for a random symmetric G."""
    L = 16
    rng = np.random.default_rng(0)
    g = rng.standard_normal((L, L))
    g = g + g.T
    u = rng.uniform(-1, 1, 50)
    b = np.real(unitary_q(L).conj().T @ steering(L, u))
    direct = np.einsum("pu,pq,qu->u", b, g, b)
    poly = (g.ravel() @ _trig_map(L)) @ _trig_basis(L, u)
    np.testing.assert_allclose(poly, direct, rtol=1e-10, atol=1e-10)


def test_signal_projector_safety_net():
    """A bin whose inverse iteration cannot converge (here: a wrong eigenvalue) falls back to a
    full eigh, so the projector is still exact."""
    rng = np.random.default_rng(0)
    vecs = np.linalg.qr(rng.standard_normal((16, 16)))[0]
    lam = np.array([5.0, 2.0] + [1e-3] * 14)
    c = (vecs * lam) @ vecs.T
    c = np.stack([c, c], axis=-1)                 # (L, L, n): the layout music works in
    lam_asc, tri, conv = eigvalsh_tridiag(c, matrix_axis=2)
    assert conv.all()
    np.testing.assert_allclose(lam_asc, np.stack([np.sort(lam)] * 2), atol=1e-14)
    lam_asc[1, -2] = 3.0                          # bin 1 gets a wrong second eigenvalue
    _, ok = top_eigenvectors(tri, lam_asc, np.arange(2), np.array([2, 2]), _start_vectors(16, 6))
    assert ok.tolist() == [True, False]           # the residual check catches it
    g = _signal_projectors(c, tri, lam_asc, np.arange(2), np.array([2, 2]), 6)
    truth = vecs[:, :2] @ vecs[:, :2].T
    np.testing.assert_allclose(g[0], truth, atol=1e-9)
    np.testing.assert_allclose(g[1], truth, atol=1e-9)


@pytest.mark.parametrize("L", [12, 15])
def test_other_subarray_lengths_match_loop(L, polar):
    cfg = MusicConfig(subarray=L, max_order=4)
    y = range_fft(demo_scene_adc(4, noise_std=0.05), polar.n_range)
    fast, slow = music(y, polar, cfg), music_loop(y, polar, cfg)
    np.testing.assert_array_equal(fast.order, slow.order)
    assert np.abs(10 * np.log10(fast.pseudo) - 10 * np.log10(slow.pseudo)).max() < 0.05
