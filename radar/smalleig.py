"""Compiled eigensolver for stacks of small real symmetric matrices (MUSIC's 4 x 4 to 16 x 16).

numpy's batched LAPACK eigvalsh costs about 11 us per 16 x 16 matrix on one core, mostly call
overhead and scalar code, and it dominated the vectorised MUSIC. These numba kernels take the
textbook dense path with the matrix index innermost, (L, L, n), so that every arithmetic step
is one vector operation over all n matrices:

1. Householder tridiagonalisation T = Q^T C Q (Q = H_0 ... H_{L-3}, the unit Householder
   vectors kept), backward stable like LAPACK's dsytrd.
2. Eigenvalues of T by the implicit QL method with Wilkinson shifts (EISPACK tql1 /
   Numerical Recipes tqli), absolute accuracy a few eps * |C| like LAPACK's dsterf. All
   matrices iterate in lockstep on the same l; one whose l has converged, or whose sweep is
   shorter, passes the step unchanged (a branch-free select). A matrix not converged after
   60 sweeps of one l is flagged, and the caller uses LAPACK for it.
3. Only the eigenvectors asked for, per matrix: inverse iteration on T (two tridiagonal solves
   with partial pivoting, O(L) each, from a fixed start vector per index), modified
   Gram-Schmidt against the matrix's earlier vectors (which spans clusters of close
   eigenvalues), a residual check |T x - lambda x| <= tol * lambda_max, and the back-transform
   x -> Q x. Matrices whose vectors fail the check are flagged for the caller's LAPACK eigh.

The kernels are compiled on first use and cached next to this file (numba's cache=True): the
first call in a fresh checkout takes tens of seconds, later processes load them in about 1 s.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

EPS = float(np.finfo(np.float64).eps)
FAST = {"reassoc", "contract", "arcp"}   # lets the dot products vectorise; no NaN/Inf assumptions


@njit(cache=True, nogil=True, error_model="numpy", fastmath=FAST)
def _tridiagonalise(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Householder tridiagonalisation of all matrices at once, in place on a (L, L, n) (the
    matrix index innermost, so every step is a vector operation over the n matrices).
    Returns d, e (L, n) (e[i] couples i and i+1, e[L-1] = 0) and the unit Householder vectors
    hv (L, L, n) (hv[j] acts on indices j+1..L-1; zero where no reflection was needed)."""
    L, n = a.shape[0], a.shape[2]
    d = np.empty((L, n))
    e = np.zeros((L, n))
    hv = np.zeros((L, L, n))
    p = np.empty((L, n))
    s2 = np.empty(n)
    kk = np.empty(n)
    for j in range(L - 2):
        s2[:] = 0.0
        for i in range(j + 1, L):
            for b in range(n):
                s2[b] += a[i, j, b] * a[i, j, b]
        for b in range(n):
            d[j, b] = a[j, j, b]
            x0 = a[j + 1, j, b]
            nrm = math.sqrt(s2[b])
            alpha = -nrm if x0 >= 0.0 else nrm
            vn2 = 2.0 * (s2[b] + abs(x0) * nrm)              # |x - alpha e_1|^2
            inv = 1.0 / math.sqrt(vn2) if vn2 > 0.0 else 0.0
            e[j, b] = alpha
            hv[j, j + 1, b] = (x0 - alpha) * inv
            kk[b] = inv
        for i in range(j + 2, L):
            for b in range(n):
                hv[j, i, b] = a[i, j, b] * kk[b]
        # trailing block: A <- A - 2 (v w^T + w v^T), p = A v, w = p - (v.p) v
        kk[:] = 0.0
        for r in range(j + 1, L):
            p[r] = 0.0
            for q in range(j + 1, L):
                for b in range(n):
                    p[r, b] += a[r, q, b] * hv[j, q, b]
            for b in range(n):
                kk[b] += hv[j, r, b] * p[r, b]
        for r in range(j + 1, L):
            for b in range(n):
                p[r, b] -= kk[b] * hv[j, r, b]
        for r in range(j + 1, L):
            for q in range(j + 1, L):
                for b in range(n):
                    a[r, q, b] -= 2.0 * (hv[j, r, b] * p[q, b] + p[r, b] * hv[j, q, b])
    if L >= 2:
        d[L - 2] = a[L - 2, L - 2]
        e[L - 2] = a[L - 1, L - 2]
    d[L - 1] = a[L - 1, L - 1]
    return d, e, hv


@njit(cache=True, nogil=True, error_model="numpy")
def _ql_eigenvalues(d: np.ndarray, e: np.ndarray) -> bool:
    """Eigenvalues of the tridiagonal (d, e) into d, ascending, by implicit QL; False if a
    value did not converge in 60 sweeps. e is destroyed."""
    n = d.shape[0]
    for l in range(n):  # noqa: E741 - the textbook's name
        it = 0
        while True:
            m = l
            while m < n - 1:
                dd = abs(d[m]) + abs(d[m + 1])
                if abs(e[m]) <= EPS * dd:
                    break
                m += 1
            if m == l:
                break
            it += 1
            if it > 60:
                return False
            g = (d[l + 1] - d[l]) / (2.0 * e[l])
            r = math.sqrt(g * g + 1.0)
            g = d[m] - d[l] + e[l] / (g + (r if g >= 0.0 else -r))
            s, c, p = 1.0, 1.0, 0.0
            i = m - 1
            underflow = False
            while i >= l:
                f = s * e[i]
                b = c * e[i]
                r = math.sqrt(f * f + g * g)
                e[i + 1] = r
                if r == 0.0:
                    d[i + 1] -= p
                    e[m] = 0.0
                    underflow = True
                    break
                s = f / r
                c = g / r
                g = d[i + 1] - p
                r = (d[i] - g) * s + 2.0 * c * b
                p = s * r
                d[i + 1] = g + p
                g = c * r - b
                i -= 1
            if underflow:
                continue
            d[l] -= p
            e[l] = g
            e[m] = 0.0
    d.sort()
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def _ql_step(di: np.ndarray, di1: np.ndarray, ei: np.ndarray, ei1: np.ndarray, s: np.ndarray, c: np.ndarray,
             p: np.ndarray, g: np.ndarray, lim: np.ndarray, i: int) -> None:
    """Row i of one QL sweep for every matrix b with i < lim[b] (the others pass unchanged),
    written branch-free so that it compiles to vector operations. An exact underflow (r = 0)
    sets lim[b] = -1: that matrix's sweep stops there."""
    for b in range(di.shape[0]):
        act = i < lim[b]
        sb, cb, pb, gb = s[b], c[b], p[b], g[b]
        f = sb * ei[b]
        bb = cb * ei[b]
        r = math.sqrt(f * f + gb * gb)
        und = act & (r == 0.0)
        step = act & (r != 0.0)
        inv = 1.0 / r
        sn = f * inv
        cn = gb * inv
        gg = di1[b] - pb
        rr = (di[b] - gg) * sn + 2.0 * cn * bb
        pn = sn * rr
        ei1[b] = r if act else ei1[b]
        di1[b] = (gg + pn) if step else ((di1[b] - pb) if und else di1[b])
        s[b] = sn if step else sb
        c[b] = cn if step else cb
        p[b] = pn if step else pb
        g[b] = (cn * rr - bb) if step else gb
        lim[b] = -1 if und else lim[b]


@njit(cache=True, nogil=True, error_model="numpy")
def _ql_lockstep(d: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Implicit QL on all tridiagonals (d, e) (L, n) at once, in place: d gets the (unsorted)
    eigenvalues. The same l for every matrix, each with its own split point m and shift; a
    matrix whose l has converged, or whose sweep is shorter, passes through the step unchanged
    (a select, so the step is a vector operation over the n matrices). False where a
    matrix did not converge in 60 sweeps of one l."""
    L, n = d.shape
    ok = np.ones(n, dtype=np.bool_)
    m = np.empty(n, dtype=np.int64)
    s, c, p, g = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    live = np.empty(n, dtype=np.bool_)
    lim = np.empty(n, dtype=np.int64)
    for l in range(L - 1):  # noqa: E741 - the textbook's name
        for it in range(61):
            top = l
            for b in range(n):
                mb = l
                while mb < L - 1 and abs(e[mb, b]) > EPS * (abs(d[mb, b]) + abs(d[mb + 1, b])):
                    mb += 1
                m[b] = mb
                live[b] = mb > l
                top = max(top, mb)
            if top == l:
                break
            if it == 60:
                for b in range(n):
                    if live[b]:
                        ok[b] = False
                break
            for b in range(n):
                gb = (d[l + 1, b] - d[l, b]) / (2.0 * e[l, b])
                r = math.sqrt(gb * gb + 1.0)
                g[b] = d[m[b], b] - d[l, b] + e[l, b] / (gb + (r if gb >= 0.0 else -r))
                s[b], c[b], p[b] = 1.0, 1.0, 0.0
            for b in range(n):
                lim[b] = m[b] if live[b] else -1
            for i in range(top - 1, l - 1, -1):
                _ql_step(d[i], d[i + 1], e[i], e[i + 1], s, c, p, g, lim, i)
            for b in range(n):
                if live[b] and lim[b] < 0:             # underflow: split there, search again
                    e[m[b], b] = 0.0
                    live[b] = False
            for b in range(n):
                if live[b]:
                    d[l, b] -= p[b]
                    e[l, b] = g[b]
                    e[m[b], b] = 0.0
    return ok


def eigvalsh_tridiag(c: np.ndarray, matrix_axis: int = 0) -> tuple[np.ndarray, tuple[np.ndarray, ...], np.ndarray]:
    """Eigenvalues of a stack of real symmetric matrices, c (n, L, L) (matrix_axis=0) or
    (L, L, n) (matrix_axis=2, the kernels' own layout, no transpose); c is not modified.
    Returns the ascending eigenvalues (n, L), the tridiagonal forms (d, e (n, L), Householder
    vectors (n, L, L)) for `top_eigenvectors`, and a per-matrix convergence flag (False: use
    LAPACK for that matrix)."""
    c = np.asarray(c, dtype=np.float64)
    a = np.array(c.transpose(1, 2, 0) if matrix_axis == 0 else c, order="C")
    d, e, hv = _tridiagonalise(a)
    dw = d.copy()
    ok = _ql_lockstep(dw, e.copy())
    lam = np.sort(dw.T, axis=1)
    return lam, (np.ascontiguousarray(d.T), np.ascontiguousarray(e.T), np.ascontiguousarray(hv.transpose(2, 0, 1))), ok


@njit(cache=True, nogil=True, error_model="numpy")
def _tri_solve(d: np.ndarray, e: np.ndarray, sigma: float, x: np.ndarray, tiny: float,
               dg: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> None:
    """x <- (T - sigma I)^-1 x for the tridiagonal T = (d, e), Gaussian elimination with partial
    pivoting (zero pivots replaced by `tiny`), as in inverse iteration."""
    L = d.shape[0]
    for i in range(L):
        dg[i] = d[i] - sigma
        u1[i] = e[i]
        u2[i] = 0.0
    for i in range(L - 1):
        s = e[i]                                  # row i+1, column i
        if abs(dg[i]) >= abs(s):
            if dg[i] == 0.0:
                dg[i] = tiny
            m = s / dg[i]
            dg[i + 1] -= m * u1[i]
            x[i + 1] -= m * x[i]
        else:                                     # swap rows i and i+1
            m = dg[i] / s
            t_d, t_u = dg[i + 1], u1[i + 1]
            dg[i + 1] = u1[i] - m * t_d
            u1[i + 1] = -m * t_u
            dg[i], u1[i], u2[i] = s, t_d, t_u
            xi = x[i]
            x[i] = x[i + 1]
            x[i + 1] = xi - m * x[i + 1]
    if dg[L - 1] == 0.0:
        dg[L - 1] = tiny
    for i in range(L - 1, -1, -1):
        v = x[i]
        if i + 1 < L:
            v -= u1[i] * x[i + 1]
        if i + 2 < L:
            v -= u2[i] * x[i + 2]
        x[i] = v / dg[i]


@njit(cache=True, nogil=True, error_model="numpy")
def _dot(x: np.ndarray, y: np.ndarray) -> float:
    s = 0.0
    for i in range(x.shape[0]):
        s += x[i] * y[i]
    return s


@njit(cache=True, nogil=True, error_model="numpy")
def _normalise(x: np.ndarray) -> float:
    nrm = math.sqrt(_dot(x, x))
    if nrm > 0.0:
        inv = 1.0 / nrm
        for i in range(x.shape[0]):
            x[i] *= inv
    return nrm


@njit(cache=True, nogil=True, error_model="numpy")
def _top_eigenvectors(d: np.ndarray, e: np.ndarray, hv: np.ndarray, lam: np.ndarray, bins: np.ndarray,
                      k: np.ndarray, start: np.ndarray, shift: float,
                      tol: float) -> tuple[np.ndarray, np.ndarray]:
    ns, L = bins.shape[0], d.shape[1]
    kk = 0
    for j in range(ns):
        kk = max(kk, k[j])
    v = np.zeros((ns, kk, L))
    ok = np.ones(ns, dtype=np.bool_)
    x = np.empty(L)
    dg, u1, u2 = np.empty(L), np.empty(L), np.empty(L)
    for j in range(ns):
        b = bins[j]
        db, eb, top = d[b], e[b], max(abs(lam[b, L - 1]), abs(lam[b, 0]))
        for i in range(k[j]):
            mu = lam[b, L - 1 - i]
            x[:] = start[i]
            for _ in range(2):
                _tri_solve(db, eb, mu + shift * top, x, max(EPS * top, 1e-300), dg, u1, u2)
                _normalise(x)
            for _ in range(2):                    # modified Gram-Schmidt, twice
                for q in range(i):
                    s = _dot(v[j, q], x)
                    for r in range(L):
                        x[r] -= s * v[j, q, r]
            if not _normalise(x) > 0.0:
                ok[j] = False
                continue
            res = 0.0
            for r in range(L):
                t = (db[r] - mu) * x[r]
                if r > 0:
                    t += eb[r - 1] * x[r - 1]
                if r + 1 < L:
                    t += eb[r] * x[r + 1]
                res += t * t
            if not math.sqrt(res) <= tol * top:
                ok[j] = False
            v[j, i] = x
        for h in range(L - 3, -1, -1):            # x -> H_0 (H_1 (... H_{L-3} x))
            w = hv[b, h]
            for i in range(k[j]):
                sc = 2.0 * _dot(w, v[j, i])
                for r in range(L):
                    v[j, i, r] -= sc * w[r]
    return v, ok


def top_eigenvectors(tri: tuple[np.ndarray, ...], lam: np.ndarray, bins: np.ndarray,
                     k: np.ndarray, start: np.ndarray, shift: float = 1e-14,
                     tol: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """The k[j] eigenvectors of the largest eigenvalues of matrix bins[j] (from eigvalsh_tridiag's
    lam and tri), as rows of v (len(bins), max k, L), unused rows zero, and a flag per j: all its
    vectors passed the residual check |T x - lambda x| <= tol * lambda_max (False: use LAPACK).
    Inverse iteration shifts by lambda + shift * lambda_max and starts the i-th largest from
    start[i]."""
    d, e, hv = tri
    return _top_eigenvectors(d, e, hv, lam, np.asarray(bins, dtype=np.int64), np.asarray(k, dtype=np.int64),
                             np.ascontiguousarray(start, dtype=np.float64), float(shift), float(tol))
