"""The ADC side of the radar model: the sum of a frame's centres in the ADC contract of
radar/params.py, and the converter (quantisation to int16 I/Q codes and back)."""
from __future__ import annotations

import numpy as np

from radar.params import N_CHANNELS, N_SAMPLES, RANGE_RESOLUTION

__all__ = ["synthesize_adc", "quantize", "counts_to_complex", "naive_synthesize"]


def synthesize_adc(rng_m: np.ndarray, u: np.ndarray, a: np.ndarray,
                   dtype: type[np.complexfloating] = np.complex64) -> np.ndarray:
    """(1024, 32): sum over centres of a exp(j2pi (r/0.15) n/1024) exp(j pi k u), as
    (1024 x S) @ (S x 32). The range phasors are built from two 32 x S power tables
    (n = 32 i + j) instead of 1024 x S complex exponentials. Frames are synthesised in
    complex128: a multi-threaded BLAS sums in another order, and double precision keeps
    that from ever changing an int16 code, so a seed gives the same files with any thread
    setting."""
    s = rng_m.size
    if s == 0:
        return np.zeros((N_SAMPLES, N_CHANNELS), dtype=dtype)
    w = np.exp(2j * np.pi * (rng_m / RANGE_RESOLUTION) / N_SAMPLES)
    fine = np.empty((32, s), dtype=np.complex128)
    fine[0] = 1.0
    fine[1:] = w
    np.cumprod(fine, axis=0, out=fine)
    coarse = np.empty((N_SAMPLES // 32, s), dtype=np.complex128)
    coarse[0] = 1.0
    coarse[1:] = fine[-1] * w
    np.cumprod(coarse, axis=0, out=coarse)
    R = (coarse.astype(dtype)[:, None, :] * fine.astype(dtype)[None, :, :]).reshape(N_SAMPLES, s)
    z = np.exp(1j * np.pi * u)
    A = np.empty((N_CHANNELS, s), dtype=np.complex128)
    A[0] = a
    A[1:] = z
    np.cumprod(A, axis=0, out=A)
    return R @ A.T.astype(dtype)


def quantize(adc: np.ndarray, volts_per_lsb: float) -> tuple[np.ndarray, int]:
    """Complex volts -> (1024, 32, 2) int16 I/Q codes (round to nearest), and the number of
    I or Q samples that hit the converter's limits."""
    x = np.empty(adc.shape + (2,), dtype=np.float64)
    x[..., 0] = adc.real
    x[..., 1] = adc.imag
    x *= 1.0 / volts_per_lsb
    np.rint(x, out=x)
    clipped = int(np.count_nonzero((x > 32767) | (x < -32768)))
    np.clip(x, -32768, 32767, out=x)
    return x.astype(np.int16), clipped


def counts_to_complex(counts: np.ndarray, volts_per_lsb: float) -> np.ndarray:
    """int16 I/Q (..., 2) -> complex64 volts."""
    c = np.asarray(counts)
    out = c[..., 0].astype(np.float32) + 1j * c[..., 1].astype(np.float32)
    return (out * np.float32(volts_per_lsb)).astype(np.complex64)


def naive_synthesize(rng_m: np.ndarray, u: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The same sum, one scatterer at a time (the benchmark's baseline)."""
    n = np.arange(N_SAMPLES)[:, None]
    k = np.arange(N_CHANNELS)[None, :]
    out = np.zeros((N_SAMPLES, N_CHANNELS), dtype=np.complex128)
    for r, uu, aa in zip(rng_m, u, a, strict=True):
        out += aa * np.exp(2j * np.pi * (r / RANGE_RESOLUTION) * n / N_SAMPLES) * np.exp(1j * np.pi * k * uu)
    return out.astype(np.complex64)
