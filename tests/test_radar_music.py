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


def _stack(L: int, rng: np.random.Generator) -> np.ndarray:
    """Symmetric test matrices: random Gram matrices at scales 1e-30..1e30, rank-deficient ones,
    zero, identity (one eigenvalue L times), a diagonal and an already tridiagonal one."""
    x = rng.standard_normal((40, L, 2 * L))
    x[:10, :, 2:] = 0.0                                    # rank 2
    c = x @ x.transpose(0, 2, 1)
    c[10:20] *= np.logspace(-30, 30, 10)[:, None, None]
    c[20] = 0.0
    c[21] = np.eye(L)
    c[22] = np.diag(np.arange(L, dtype=float))
    c[23] = np.diag(np.ones(L)) * 2 + np.diag(np.ones(L - 1), 1) + np.diag(np.ones(L - 1), -1)
    return c


@pytest.mark.parametrize("L", [2, 3, 4, 8, 15, 16])
def test_compiled_eigenvalues_match_lapack(L):
    c = _stack(L, np.random.default_rng(L))
    lam, (d, e, hv), conv = eigvalsh_tridiag(c)
    assert conv.all()
    ref = np.linalg.eigvalsh(c)
    scale = np.maximum(np.abs(ref).max(axis=1, keepdims=True), 1e-300)
    assert (np.abs(lam - ref) / scale).max() < 1e-13
    assert (np.diff(lam, axis=1) >= 0).all()               # ascending, as eigvalsh
    # The tridiagonal form is an orthogonal similarity of c: Q^T c Q = T.
    for b in (0, 15, 39):
        q = np.eye(L)
        for j in range(L):
            q = q @ (np.eye(L) - 2.0 * np.outer(hv[b, j], hv[b, j]))
        t = np.diag(d[b]) + np.diag(e[b, :-1], 1) + np.diag(e[b, :-1], -1)
        np.testing.assert_allclose(q.T @ c[b] @ q, t, atol=1e-12 * scale[b, 0])
    # The layout music uses gives the same numbers.
    lam2, _, _ = eigvalsh_tridiag(np.ascontiguousarray(c.transpose(1, 2, 0)), matrix_axis=2)
    np.testing.assert_array_equal(lam2, lam)


@pytest.mark.parametrize("L", [4, 16])
def test_compiled_top_eigenvectors_span_the_signal_subspace(L):
    """For separated top eigenvalues the k vectors span exactly LAPACK's top-k eigenvectors, also
    for a cluster of two equal signal eigenvalues (Gram-Schmidt spans it)."""
    rng = np.random.default_rng(L)
    vecs = np.linalg.qr(rng.standard_normal((30, L, L)))[0]
    lam = np.sort(rng.uniform(1e-3, 1e-2, (30, L)), axis=1)
    lam[:, -3:] = [1.0, 3.0, 9.0]
    lam[:10, -3:] = [1.0, 4.0, 4.0]                        # a cluster in the signal subspace
    c = np.einsum("bij,bj,bkj->bik", vecs, lam, vecs)
    lam_asc, tri, conv = eigvalsh_tridiag(c)
    k = np.full(30, 3)
    v, ok = top_eigenvectors(tri, lam_asc, np.arange(30), k, _start_vectors(L, 3))
    assert ok.all()
    truth = np.einsum("bij,bkj->bik", vecs[:, :, -3:], vecs[:, :, -3:])
    np.testing.assert_allclose(v.transpose(0, 2, 1) @ v, truth, atol=1e-9)


def test_eight_element_music_matches_loop(polar):
    """The AWR1843BOOST-sized array (8 elements: L = 4, cap 2) on a busy scene: the first 8
    channels of the paper radar's frame are an 8-element half-wavelength array."""
    cfg = MusicConfig.for_elements(8)
    y = range_fft(demo_scene_adc(5, noise_std=0.05), polar.n_range)[:, :8]
    fast, slow = music(y, polar, cfg), music_loop(y, polar, cfg)
    np.testing.assert_array_equal(fast.order, slow.order)
    assert np.count_nonzero(fast.order == 2) > 10
    assert np.abs(10 * np.log10(fast.pseudo) - 10 * np.log10(slow.pseudo)).max() < 0.05


def test_snapshot_covariances_are_the_mean(polar):
    """(S, n, channels) input: the covariance is the mean of the S single-snapshot ones."""
    rng = np.random.default_rng(7)
    y3 = rng.standard_normal((3, 20, 8)) + 1j * rng.standard_normal((3, 20, 8))
    c3 = smoothed_covariance_real(y3, 4)
    np.testing.assert_allclose(c3, np.mean([smoothed_covariance_real(ys, 4) for ys in y3], axis=0), atol=1e-14)
