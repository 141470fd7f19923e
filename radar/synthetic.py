"""Point-scatterer ADC frames straight from the ADC contract (docs/conventions.md).

A scatterer at range r and azimuth phi with complex amplitude a contributes
``a * exp(j 2 pi (r / 0.15) n / 1024) * exp(j pi k sin(phi))`` to ``adc[n, k]``. Tests, the
benchmark and the docs use this to check the DSP against known truth; the physically modelled
simulator lives in sim/ and follows the same contract.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from radar.params import N_CHANNELS, N_SAMPLES, RANGE_RESOLUTION


def point_targets_adc(ranges_m: ArrayLike, azimuths_rad: ArrayLike, amplitudes: ArrayLike = 1.0, noise_std: float = 0.0,
                      rng: np.random.Generator | None = None,
                      phase_centre: float = 0.0) -> np.ndarray:
    """complex64 (1024, 32) frame of point scatterers plus circular white noise.

    `noise_std` is the standard deviation of the complex noise per sample (real and imaginary
    parts each get noise_std / sqrt(2)). `phase_centre` is the channel index at which each
    scatterer's azimuth phase is zero (0: channel 0, as in the contract; 15.5: array centre).
    """
    r = np.atleast_1d(np.asarray(ranges_m, dtype=np.float64))
    phi = np.atleast_1d(np.asarray(azimuths_rad, dtype=np.float64))
    a = np.broadcast_to(np.asarray(amplitudes, dtype=np.complex128), r.shape)
    if r.shape != phi.shape:
        raise ValueError(f"ranges and azimuths differ in shape: {r.shape} vs {phi.shape}")
    n = np.arange(N_SAMPLES)[:, None]
    k = np.arange(N_CHANNELS)[None, :] - phase_centre
    fast = np.exp(2j * np.pi * (r / RANGE_RESOLUTION)[None, :] * n / N_SAMPLES)      # (1024, T)
    spatial = np.exp(1j * np.pi * np.sin(phi)[:, None] * k)                            # (T, 32)
    adc = (fast * a[None, :]) @ spatial
    if noise_std > 0:
        rng = np.random.default_rng() if rng is None else rng
        adc = adc + (noise_std / np.sqrt(2.0)) * (rng.standard_normal(adc.shape)
                                                  + 1j * rng.standard_normal(adc.shape))
    return adc.astype(np.complex64)


def demo_scene_adc(seed: int = 0, noise_std: float = 0.05) -> np.ndarray:
    """A busy highway-like frame of point scatterers: a guardrail along y = +3 m (one scatterer
    every 0.45 m out to 56 m) and ten car-sized clusters of six scatterers, amplitudes falling
    as 1/r^2 (power as r^-4), random phases. Most range bins then hold one to six sources,
    which is the hard case for MUSIC's per-bin work (benchmarks, docs, tests)."""
    rng = np.random.default_rng(seed)
    r, a, amp = [], [], []
    for x in np.arange(2.0, 56.0, 0.45):
        r.append(float(np.hypot(x, 3.0)))
        a.append(float(np.arctan2(3.0, x)))
        amp.append(0.3 * (10.0 / r[-1]) ** 2 * np.exp(2j * np.pi * rng.uniform()))
    for _ in range(10):
        cx, cy = rng.uniform(3.0, 45.0), rng.uniform(-35.0, 35.0)
        for _ in range(6):
            x, y = cx + rng.uniform(-2.3, 2.3), cy + rng.uniform(-1.0, 1.0)
            if x > 0.5:
                r.append(float(np.hypot(x, y)))
                a.append(float(np.arctan2(y, x)))
                amp.append(rng.uniform(0.3, 2.0) * (10.0 / r[-1]) ** 2 * np.exp(2j * np.pi * rng.uniform()))
    return point_targets_adc(r, a, amp, noise_std=noise_std, rng=rng)
