"""data-music: single-snapshot MUSIC per range bin, vectorised over range bins.

Each range bin of the range spectrum is one snapshot y (32 channels) of the array. MUSIC needs
a covariance, so (all documented in docs/radar-dsp.md):

1. Spatial smoothing: the 32 channels give M = 32 - L + 1 overlapping subarrays of length L
   (default 16, so M = 17): R_f = (1/M) sum_m y[m:m+L] y[m:m+L]^H. This decorrelates coherent
   scatterers in the same range bin (a car's corners, a guardrail), which a single snapshot
   otherwise merges into one rank-1 covariance.
2. Forward-backward averaging: R = (R_f + J conj(R_f) J) / 2 (J the exchange matrix), which
   doubles the effective number of subarrays.
3. Diagonal loading: R += loading * trace(R) / L * I (default loading 1e-3, relative to the
   mean eigenvalue). It leaves the eigenvectors alone but puts a floor under the noise
   eigenvalues, so noise-free or nearly noise-free bins get a well-defined model order.
4. Model order: MDL (Wax & Kailath) with the M subarrays standing in for the snapshot count
   (the forward-backward copies are not independent, so they are not counted):
       MDL(k) = M (L - k) log(a_k / g_k) + k (2L - k) log(M) / 2,
   a_k and g_k the arithmetic and geometric means of the L - k smallest eigenvalues,
   minimised over k = 0..max_order (default cap 6).
5. Pseudo-spectrum P(phi) = 1 / (a^H (I - Es Es^H) a), a the length-L steering vector
   exp(j pi l sin(phi)) (centred, |a|^2 = L), Es the k signal eigenvectors. k = 0 gives a flat
   row. The denominator is clamped at L * 1e-10, so P spans at most 100 dB. Each row is
   returned divided by its own maximum; radar.formats multiplies it by that bin's FFT peak
   power (the MUSIC pseudo-spectrum carries no power of its own).

Vectorised implementation (`music`), all bins at once, no Python loop per bin:
- Forward-backward averaged covariances are centro-Hermitian, so with the unitary matrix Q of
  Huarng & Yeh (J Q = conj(Q)), C = Q^H R Q is real symmetric: C = Re(Z Z^H) / M with
  Z = Q^H [subarrays]. Real arithmetic throughout, and the real steering vector
  b(u) = Q^H a(u) has the same projections as a(u). A compiled kernel builds all bins' C in
  the (L, L, n_bins) layout.
- Eigenvalues come from radar.smalleig (numba): Householder tridiagonalisation and implicit QL
  with every range bin in lockstep (vector operations over the bins), about 3-5x cheaper than
  one batched LAPACK eigvalsh, which is call overhead for 16 x 16 matrices. MDL then picks k.
- Only the k <= 6 signal eigenvectors are computed: inverse iteration on the tridiagonal form
  with the eigenvalue as shift, Gram-Schmidt per bin (which also spans clusters of close
  eigenvalues), back-transform. A residual check sends any bin that did not converge to a full
  LAPACK eigh, and a tridiagonal whose QL did not converge gets LAPACK's eigenvalues.
- b^T G b with G = Es Es^T is a trigonometric polynomial in u = sin(phi) of degree L - 1, whose
  2L - 1 coefficients are a fixed linear map of G's entries. The whole pseudo-spectrum is then
  (n_bins, L*L) @ (L*L, 2L-1) @ (2L-1, n_azimuth).

`music_loop` is the straightforward per-range-bin version of the same MUSIC in complex
arithmetic with a full eigh per bin: the benchmark baseline and the test oracle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit
from numpy.lib.stride_tricks import sliding_window_view

from radar.grid import PolarGrid
from radar.smalleig import eigvalsh_tridiag, top_eigenvectors

DEN_FLOOR = 1e-10   # denominators are clamped at L * DEN_FLOOR: 100 dB of pseudo-spectrum range


@dataclass(frozen=True)
class MusicConfig:
    """MUSIC settings; defaults are the documented ones."""

    subarray: int = 16        # L: subarray length for spatial smoothing
    loading: float = 1e-3     # diagonal loading relative to trace / L
    max_order: int = 6        # cap on the MDL model order

    @classmethod
    def for_elements(cls, n: int, loading: float = 1e-3) -> "MusicConfig":
        """The documented choice for an n-element uniform linear array: subarrays of
        L = ceil(n / 2) elements (M = n - L + 1 of them, as many as L, which balances the
        aperture against the averaging of smoothing), and the MDL cap min(6, L // 2), since
        more sources than half the subarray cannot be told apart from noise with M subarrays.
        n = 32 gives the paper radar's L = 16, cap 6; n = 8 (AWR1843BOOST) gives L = 4, cap 2."""
        if n < 3:
            raise ValueError(f"MUSIC needs at least 3 array elements, got {n}")
        L = (n + 1) // 2
        return cls(subarray=L, loading=loading, max_order=min(6, L // 2))

    def check(self, n_channels: int) -> None:
        if not 2 <= self.subarray <= n_channels:
            raise ValueError(f"MUSIC subarray length must be in 2..{n_channels}, got {self.subarray}")
        if not (self.loading > 0 and np.isfinite(self.loading)):
            raise ValueError(f"MUSIC diagonal loading must be positive, got {self.loading}")
        if not 0 <= self.max_order < self.subarray:
            raise ValueError(f"MUSIC max order must be in 0..{self.subarray - 1}, got {self.max_order}")


@dataclass
class MusicResult:
    """Peak-normalised pseudo-spectrum (each row's max is 1) and the MDL order per range bin."""

    pseudo: np.ndarray   # float32 (n_range, n_azimuth)
    order: np.ndarray    # int64 (n_range,)


# ---------------------------------------------------------------------------------------------
# Fixed matrices, cached per subarray length / grid

@lru_cache(maxsize=8)
def unitary_q(L: int) -> np.ndarray:
    """The L x L unitary Q with J Q = conj(Q): Q^H R Q is real for centro-Hermitian R."""
    n = L // 2
    eye, ex = np.eye(n), np.eye(n)[::-1]
    q = np.zeros((L, L), dtype=np.complex128)
    q[:n, :n] = eye
    q[:n, L - n:] = 1j * eye
    q[L - n:, :n] = ex
    q[L - n:, L - n:] = -1j * ex
    if L % 2:
        q[n, n] = np.sqrt(2.0)
    q /= np.sqrt(2.0)
    q.setflags(write=False)
    return q


def steering(L: int, u: np.ndarray) -> np.ndarray:
    """Centred complex steering vectors (L, len(u)): exp(j pi (l - (L-1)/2) u)."""
    pos = np.arange(L) - (L - 1) / 2.0   # element l's offset from the array centre
    return np.exp(1j * np.pi * np.outer(pos, np.asarray(u, dtype=np.float64)))


def _trig_basis(L: int, u: np.ndarray) -> np.ndarray:
    """(2L-1, len(u)) rows 1, cos(pi d u), sin(pi d u) for d = 1..L-1."""
    d = np.arange(1, L)[:, None] * np.pi * np.asarray(u, dtype=np.float64)[None, :]
    return np.concatenate([np.ones((1, d.shape[1])), np.cos(d), np.sin(d)], axis=0)


@lru_cache(maxsize=8)
def _trig_map(L: int) -> np.ndarray:
    """(L*L, 2L-1) map T: for symmetric G, b(u)^T G b(u) = G.ravel() @ T @ basis(u).

    b_p(u) b_q(u) is a trigonometric polynomial of degree L-1 in pi*u; T is found by fitting
    at 4L points, where the fit is exact, and checked.
    """
    u = np.linspace(-1.0, 1.0, 4 * L, endpoint=False) + 0.5 / (4 * L)
    b = np.real(unitary_q(L).conj().T @ steering(L, u))          # (L, S)
    prods = (b[:, None, :] * b[None, :, :]).reshape(L * L, -1)   # (L*L, S)
    basis = _trig_basis(L, u)                                     # (2L-1, S)
    t, *_ = np.linalg.lstsq(basis.T, prods.T, rcond=None)         # (2L-1, L*L)
    if np.abs(t.T @ basis - prods).max() > 1e-9:
        raise AssertionError("trigonometric map of the MUSIC denominator is not exact")
    t = np.ascontiguousarray(t.T)
    t.setflags(write=False)
    return t


@lru_cache(maxsize=16)
def _basis_for(L: int, polar: PolarGrid) -> np.ndarray:
    f = _trig_basis(L, np.sin(polar.azimuth_rad))
    f.setflags(write=False)
    return f


@lru_cache(maxsize=8)
def _start_vectors(L: int, k: int) -> np.ndarray:
    v = np.random.default_rng(20240607).standard_normal((k, L))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v.setflags(write=False)
    return v


# ---------------------------------------------------------------------------------------------
# Shared pieces

def _mdl(lam_asc: np.ndarray, M: int, max_order: int) -> np.ndarray:
    """MDL order per row of ascending eigenvalues (n, L)."""
    L = lam_asc.shape[-1]
    lam = np.maximum(lam_asc, np.finfo(np.float64).tiny)
    ks = np.arange(max_order + 1)
    tail_n = L - ks                                        # sizes of the noise tails
    s = np.cumsum(lam, axis=-1)[..., tail_n - 1]           # sum of the L-k smallest
    sl = np.cumsum(np.log(lam), axis=-1)[..., tail_n - 1]  # sum of their logs
    mdl = M * (tail_n * np.log(s / tail_n) - sl) + 0.5 * ks * (2 * L - ks) * np.log(M)
    return np.argmin(mdl, axis=-1)


def _check(range_spec: np.ndarray, cfg: MusicConfig) -> np.ndarray:
    y = np.asarray(range_spec)
    if y.ndim not in (2, 3) or y.dtype.kind != "c":
        raise ValueError("range spectrum must be complex (n_range, n_channels) or (snapshots, n_range, "
                         f"n_channels), got {y.dtype} {y.shape}")
    cfg.check(y.shape[-1])
    return y.astype(np.complex128, copy=False)


def _snapshots(range_spec: np.ndarray, cfg: MusicConfig) -> tuple[np.ndarray, int, int, int, int]:
    """The checked snapshots y ((S,) n range bins x channels) and the sizes both MUSIC versions
    use: n, the sub-array length L, the largest model order kmax, and the number of sub-arrays
    M (times the S snapshots of a multi-chirp frame: MDL counts every averaged outer product)."""
    y = _check(range_spec, cfg)
    n, n_ch = y.shape[-2:]
    s = y.shape[0] if y.ndim == 3 else 1
    return y, n, cfg.subarray, cfg.max_order, (n_ch - cfg.subarray + 1) * s


# ---------------------------------------------------------------------------------------------
# Vectorised MUSIC

@njit(cache=True, nogil=True)
def _covariance_kernel(yr: np.ndarray, yi: np.ndarray, L: int) -> np.ndarray:
    """C (L, L, n) from Re y and Im y (S, n_ch, n): the bin index innermost, so each step is a
    vector operation over the bins. Row p of X holds Re z_p and Im z_p of every subarray, times
    sqrt 2 (the mirrored sums and differences of Q^H, see smoothed_covariance_real)."""
    S, n_ch, n = yr.shape
    M = n_ch - L + 1
    h = L // 2
    x = np.empty((L, 2 * M, n))
    c = np.zeros((L, L, n))
    r2 = math.sqrt(2.0)
    for s in range(S):
        for m in range(M):
            for p in range(h):
                lo, hi = m + p, m + L - 1 - p
                for b in range(n):
                    x[p, m, b] = yr[s, lo, b] + yr[s, hi, b]             # Re z_p
                    x[p, M + m, b] = yi[s, lo, b] + yi[s, hi, b]         # Im z_p
                    x[L - h + p, m, b] = yi[s, lo, b] - yi[s, hi, b]     # Re z_{L-h+p}
                    x[L - h + p, M + m, b] = yr[s, hi, b] - yr[s, lo, b]  # Im z_{L-h+p}
            if L % 2:
                for b in range(n):
                    x[h, m, b] = r2 * yr[s, m + h, b]
                    x[h, M + m, b] = r2 * yi[s, m + h, b]
        for p in range(L):
            for q in range(p, L):
                for t in range(2 * M):
                    for b in range(n):
                        c[p, q, b] += x[p, t, b] * x[q, t, b]
    scale = 0.5 / (M * S)
    for p in range(L):
        for q in range(p, L):
            for b in range(n):
                c[p, q, b] *= scale
                c[q, p, b] = c[p, q, b]
    return c


def _covariances(y: np.ndarray, L: int) -> np.ndarray:
    """Real C (L, L, n) for y (n, n_ch) or (S, n, n_ch), the mean over the S snapshots."""
    y3 = y[None] if y.ndim == 2 else y
    yt = y3.transpose(0, 2, 1)
    return _covariance_kernel(np.ascontiguousarray(yt.real), np.ascontiguousarray(yt.imag), L)


def smoothed_covariance_real(y: np.ndarray, L: int) -> np.ndarray:
    """Real symmetric (n, L, L) C = Q^H R_fb Q of the smoothed, forward-backward covariances.

    C = Re(Z Z^H) / M with Z = Q^H [y_0 .. y_{M-1}] the transformed subarrays, i.e. the
    Gram matrix of the 2M real vectors Re z_m, Im z_m (Q^H J conj(R_f) J Q = conj(Q^H R_f Q),
    so the backward half only takes the real part). Q^H only adds and subtracts mirrored
    elements (z_p = (x_p + x_{L-1-p}) / sqrt 2, z_{L-h+p} = j (x_{L-1-p} - x_p) / sqrt 2 for
    p < h = L // 2, and z_h = x_h for odd L), so the real vectors need no matrix product.
    music works on the (L, L, n) layout of the same numbers.
    """
    return np.ascontiguousarray(_covariances(np.asarray(y, dtype=np.complex128), L).transpose(2, 0, 1))


def music(range_spec: np.ndarray, polar: PolarGrid, config: MusicConfig = MusicConfig()) -> MusicResult:
    """Vectorised MUSIC over all range bins (no Python loop per bin); see the module doc."""
    cfg = config
    y, n, L, kmax, M = _snapshots(range_spec, cfg)
    n_az = polar.n_azimuth

    c = _covariances(y, L)                 # (L, L, n); several snapshots per bin are averaged
    diag = np.arange(L)
    tr = c[diag, diag].sum(axis=0)
    live = tr > 0.0                        # an all-zero bin has order 0, flat row
    c[diag, diag] += (cfg.loading / L) * tr
    order = np.zeros(n, dtype=np.int64)

    cand = np.flatnonzero(live) if kmax > 0 else np.zeros(0, dtype=np.int64)

    g = None
    if cand.size:
        cs = c if cand.size == n else c[:, :, cand]
        lam, tri, conv = eigvalsh_tridiag(cs, matrix_axis=2)          # ascending (nc, L)
        if not conv.all():
            lam[~conv] = np.linalg.eigvalsh(cs[:, :, ~conv].transpose(2, 0, 1))
        k = _mdl(lam, M, kmax)
        order[cand] = k
        rows = np.flatnonzero(k > 0)
        cand = cand[rows]
    if cand.size:
        g = _signal_projectors(cs, tri, lam, rows, k[rows], kmax)   # (ns, L, L)

    pseudo = np.ones((n, n_az), dtype=np.float32)
    if g is not None:
        # den = L - b^T G b, as one product: negated coefficients with L added to the constant.
        coef = g.reshape(len(cand), L * L) @ _trig_map(L)          # (ns, 2L-1)
        np.negative(coef, out=coef)
        coef[:, 0] += L
        den = coef @ _basis_for(L, polar)                          # float64: it cancels near peaks
        np.maximum(den, L * DEN_FLOOR, out=den)
        np.divide(den.min(axis=1, keepdims=True), den, out=den)
        pseudo[cand] = den
    return MusicResult(pseudo=pseudo, order=order)


def _signal_projectors(c: np.ndarray, tri: tuple[np.ndarray, ...], lam: np.ndarray,
                       rows: np.ndarray, k: np.ndarray, kmax: int) -> np.ndarray:
    """G = Es Es^T of the k signal eigenvectors of the matrices `rows` of c (L, L, n), given all of
    c's ascending eigenvalues lam and tridiagonal forms tri (radar.smalleig.eigvalsh_tridiag).

    Compiled inverse iteration on the tridiagonal form: shift lambda_i + 1e-14 lambda_1
    (the eigenvalues are accurate to a few 1e-16 lambda_1), a fixed random start vector per
    index i, Gram-Schmidt against the bin's earlier vectors (which spans a cluster of close
    signal eigenvalues). Any bin with a vector whose residual |(T - lambda_i) x| exceeds
    1e-10 lambda_1 gets a full LAPACK eigh instead.
    """
    v, ok = top_eigenvectors(tri, lam, rows, k, _start_vectors(c.shape[0], kmax))
    bad = ~ok | ~np.isfinite(v).all(axis=(1, 2))
    if bad.any():
        kk = v.shape[1]
        _, vecs = np.linalg.eigh(c[:, :, rows[bad]].transpose(2, 0, 1))
        full = vecs[:, :, ::-1][:, :, :kk].transpose(0, 2, 1)         # top kk as rows
        keep = np.arange(kk)[None, :, None] < k[bad][:, None, None]
        v[bad] = np.where(keep, full, 0.0)
    return np.matmul(v.transpose(0, 2, 1), v)


# ---------------------------------------------------------------------------------------------
# Straightforward per-bin MUSIC: baseline and oracle

def music_loop(range_spec: np.ndarray, polar: PolarGrid, config: MusicConfig = MusicConfig()) -> MusicResult:
    """The same MUSIC, one range bin at a time, in complex arithmetic with a full eigh per bin."""
    cfg = config
    y, n, L, kmax, M = _snapshots(range_spec, cfg)
    if y.ndim != 2:
        raise ValueError("music_loop, the reference, takes one snapshot per range bin (n_range, n_channels)")
    a = steering(L, np.sin(polar.azimuth_rad))                     # (L, n_az)
    ex = np.eye(L)[::-1]
    pseudo = np.ones((n, polar.n_azimuth), dtype=np.float32)
    order = np.zeros(n, dtype=np.int64)
    for b in range(n):
        sub = sliding_window_view(y[b], L)                         # (M, L)
        r = sub.T @ sub.conj() / M                                 # sum_m y_m y_m^H / M
        r = 0.5 * (r + ex @ r.conj() @ ex)
        tr = float(np.trace(r).real)
        if tr <= 0.0:
            continue
        r += cfg.loading * tr / L * np.eye(L)
        lam, vecs = np.linalg.eigh(r)
        k = int(_mdl(lam, M, kmax))
        order[b] = k
        if k == 0:
            continue
        en = vecs[:, : L - k]
        den = np.sum(np.abs(en.conj().T @ a) ** 2, axis=0)
        den = np.maximum(den, L * DEN_FLOOR)
        pseudo[b] = den.min() / den
    return MusicResult(pseudo=pseudo, order=order)
