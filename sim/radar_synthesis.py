"""The ADC side of the radar model: the sum of a frame's centres over every chirp and virtual
element of a radar profile, and the converter (quantisation to int16 I/Q codes and back).

A centre at range r(t) = r + rdot t, array direction cosines u = y / r (azimuth) and w = z / r
(elevation) adds to the sample n of chirp (loop l, slot s) on RX k, with t = (l * slots + s) T_c
the chirp's start in the frame,
    a * exp(j 4 pi rdot t / lambda) * exp(j 2 pi (r_app + rdot t) / dR * n / N) * exp(j pi (p_y u + p_z w))
where a already holds the carrier phase 4 pi r / lambda at t = 0, r_app is r plus the FMCW
range-Doppler coupling (the caller's), dR the profile's range bin and (p_y, p_z) the position of
the virtual element (TX of slot s, RX k) in half-wavelengths. The chirps of one TX slot are one
matrix product (loops N x S range phasors) @ (S x RX element phasors). The paper radar is one chirp of one TX, and
its frame is bit for bit what `synthesize_adc` gives.
"""
from __future__ import annotations

import numpy as np

from radar.params import N_CHANNELS, N_SAMPLES, RANGE_RESOLUTION
from radar.profile import RadarProfile

__all__ = ["synthesize_adc", "synthesize_cube", "element_grid", "quantize", "naive_synthesize"]


def _range_phasors(w: np.ndarray, n: int, dtype: type[np.complexfloating]) -> np.ndarray:
    """(n, S) powers w**i, i = 0..n-1, from two small power tables (i = fine_len * c + f)
    instead of n x S complex exponentials."""
    s = w.size
    fine_len = next(f for f in (32, 16, 8, 4, 2, 1) if n % f == 0)
    fine = np.empty((fine_len, s), dtype=np.complex128)
    fine[0] = 1.0
    fine[1:] = w
    np.cumprod(fine, axis=0, out=fine)
    coarse = np.empty((n // fine_len, s), dtype=np.complex128)
    coarse[0] = 1.0
    coarse[1:] = fine[-1] * w
    np.cumprod(coarse, axis=0, out=coarse)
    return (coarse.astype(dtype)[:, None, :] * fine.astype(dtype)[None, :, :]).reshape(n, s)


def _element_phasors(a: np.ndarray, u: np.ndarray, w: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """(E, S) a * exp(j pi (p_y u + p_z w)) for element positions pos (E, 2). Integer p_y >= 0
    (every shipped array) come from one running product a z^k, z = exp(j pi u)."""
    py, pz = pos[:, 0], pos[:, 1]
    if np.all(py >= 0) and np.all(py == np.round(py)):
        table = np.empty((int(py.max()) + 1, a.size), dtype=np.complex128)
        table[0] = a
        table[1:] = np.exp(1j * np.pi * u)
        np.cumprod(table, axis=0, out=table)
        out = table[py.astype(np.int64)]
    else:
        out = a[None, :] * np.exp(1j * np.pi * py[:, None] * u[None, :])
    up = pz != 0.0
    if up.any():
        out[up] *= np.exp(1j * np.pi * pz[up, None] * w[None, :])
    return out


def element_grid(profile: RadarProfile) -> np.ndarray:
    """(slots, rx, 2) (p_y, p_z) of the virtual element every (chirp slot, RX) forms. The
    simulator needs each pair: a profile that leaves one out is refused (ValueError)."""
    where = {(e.tx, e.rx): (e.p_y, e.p_z) for e in profile.elements}
    grid = np.zeros((len(profile.tx_order), profile.n_rx, 2))
    for s, tx in enumerate(profile.tx_order):
        for k in range(profile.n_rx):
            if (tx, k) not in where:
                raise ValueError(f"radar profile {profile.name!r} has no element for TX {tx}, RX {k}; the "
                                 "simulator needs the position of every (TX, RX) pair it transmits")
            grid[s, k] = where[(tx, k)]
    return grid


def synthesize_cube(profile: RadarProfile, rng_m: np.ndarray, rdot: np.ndarray, u: np.ndarray, w: np.ndarray,
                    a: np.ndarray, dtype: type[np.complexfloating] = np.complex128) -> np.ndarray:
    """(loops, slots, rx, samples): the noiseless sum of the centres over every chirp (module
    docstring). rng_m is the apparent range at t = 0 (range-Doppler coupling included).

    Per TX slot, the chirps of all loops are one matrix product (loops*samples x S) @ (S x rx):
    the carrier phase goes into the range phasors, and loop l's are loop l-1's times the step
    over one loop (range and carrier phase advance by rdot * slots * T_c). Synthesised in
    complex128 by default: a multi-threaded BLAS sums in another order, and double precision
    keeps that from changing an int16 code, so a seed gives the same files."""
    lo, sl, nrx, n = profile.n_loops, len(profile.tx_order), profile.n_rx, profile.samples_per_chirp
    s_n = rng_m.size
    if s_n == 0:
        return np.zeros((lo, sl, nrx, n), dtype=dtype)
    out = np.empty((lo, sl, nrx, n), dtype=dtype)
    grid = element_grid(profile)
    lam, dr, tc = profile.wavelength_m, profile.range_resolution_m, profile.chirp_period_s
    step = None
    if lo > 1:   # one loop later: range + rdot * dt, carrier phase + 4 pi rdot dt / lambda
        dt = sl * tc
        step = _range_phasors(np.exp(2j * np.pi * ((rdot * dt) / dr) / n), n, dtype)
        step *= np.exp(4j * np.pi * (rdot * dt) / lam).astype(dtype)[None, :]
    block = max(1, min(lo, (1 << 22) // max(1, n * s_n)))   # loops per product: <= 64 MiB of phasors
    for s in range(sl):
        t0 = s * tc
        r0, a0 = rng_m, a
        if t0 > 0.0:
            r0 = rng_m + rdot * t0
            a0 = a * np.exp(4j * np.pi * (rdot * t0) / lam)
        A = _element_phasors(a0, u, w, grid[s]).T.astype(dtype)          # (S, rx)
        cur = _range_phasors(np.exp(2j * np.pi * (r0 / dr) / n), n, dtype)
        for l0 in range(0, lo, block):
            nb = min(block, lo - l0)
            R = cur[None] if nb == 1 else np.empty((nb, n, s_n), dtype=dtype)
            if nb > 1:
                R[0] = cur
            for j in range(1, nb):
                assert step is not None
                np.multiply(R[j - 1], step, out=R[j])
            out[l0:l0 + nb, s] = (R.reshape(nb * n, s_n) @ A).reshape(nb, n, nrx).transpose(0, 2, 1)
            if l0 + nb < lo:
                assert step is not None
                cur = R[-1] * step
    return out


def synthesize_adc(rng_m: np.ndarray, u: np.ndarray, a: np.ndarray,
                   dtype: type[np.complexfloating] = np.complex64) -> np.ndarray:
    """The paper radar's (1024, 32) frame: sum over centres of a exp(j2pi (r/0.15) n/1024)
    exp(j pi k u), as (1024 x S) @ (S x 32); `synthesize_cube`'s one chirp of the paper profile."""
    s = rng_m.size
    if s == 0:
        return np.zeros((N_SAMPLES, N_CHANNELS), dtype=dtype)
    R = _range_phasors(np.exp(2j * np.pi * (rng_m / RANGE_RESOLUTION) / N_SAMPLES), N_SAMPLES, dtype)
    pos = np.stack([np.arange(N_CHANNELS, dtype=np.float64), np.zeros(N_CHANNELS)], axis=1)
    A = _element_phasors(a, u, np.zeros(s), pos)
    return R @ A.T.astype(dtype)


def quantize(adc: np.ndarray, volts_per_lsb: float) -> tuple[np.ndarray, int]:
    """Complex volts (any shape) -> int16 I/Q codes (shape + (2,), round to nearest), and the
    number of I or Q samples that hit the converter's limits."""
    x = np.empty(adc.shape + (2,), dtype=np.float64)
    x[..., 0] = adc.real
    x[..., 1] = adc.imag
    x *= 1.0 / volts_per_lsb
    np.rint(x, out=x)
    clipped = int(np.count_nonzero((x > 32767) | (x < -32768)))
    np.clip(x, -32768, 32767, out=x)
    return x.astype(np.int16), clipped


def naive_synthesize(rng_m: np.ndarray, u: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The paper radar's sum, one scatterer at a time (the benchmark's baseline)."""
    n = np.arange(N_SAMPLES)[:, None]
    k = np.arange(N_CHANNELS)[None, :]
    out = np.zeros((N_SAMPLES, N_CHANNELS), dtype=np.complex128)
    for r, uu, aa in zip(rng_m, u, a, strict=True):
        out += aa * np.exp(2j * np.pi * (r / RANGE_RESOLUTION) * n / N_SAMPLES) * np.exp(1j * np.pi * k * uu)
    return out.astype(np.complex64)
