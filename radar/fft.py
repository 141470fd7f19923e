"""data-fft: range FFT (window, DC removal) and azimuth DFT onto the polar grid.

Range: the mean over fast time is removed per channel (DC and the static part of the
leakage), a Hann window is applied, and a 1024-point FFT gives bin b at r = 0.15 b; only the
bins the BEV grid needs are kept (PolarGrid.covering). The window is normalised to unit sum,
so a point scatterer of amplitude a has range-spectrum magnitude a at its bin.

Azimuth: channel k carries phase +pi k sin(phi), so the steering vector is
exp(j pi k u), u = sin(phi). The zero-padded azimuth FFT is uniform in u, while the polar
grid's columns are uniform in phi. Rather than zero-pad and resample, we evaluate the DFT
directly at each column's u = sin(phi_j): that is the limit of infinite zero padding, exact at
every column, and one (n_range, 32) @ (32, n_azimuth) product. No azimuth window by default,
so the -13 dB side lobes of the 32-element aperture show, as in the paper; pass
``azimuth_window="hann"`` (any scipy.signal.get_window name) to taper. The DFT is divided by the
window sum, so a point scatterer of amplitude a peaks at power |a|^2.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.fft
import scipy.signal

from radar.grid import PolarGrid
from radar.params import N_CHANNELS

RANGE_WINDOW = "hann"


@lru_cache(maxsize=8)
def _window(name: str, n: int) -> np.ndarray:
    w = scipy.signal.get_window(name, n, fftbins=True).astype(np.float64)
    w = (w / w.sum()).astype(np.float32)
    w.setflags(write=False)
    return w


def range_fft(adc: np.ndarray, n_range: int, window: str = RANGE_WINDOW) -> np.ndarray:
    """complex64 (n_range, channels) range spectrum of a checked (samples, channels) complex64
    frame (the paper radar's (1024, 32); any radar profile's virtual array)."""
    if not 0 < n_range <= adc.shape[0]:
        raise ValueError(f"n_range must be in 1..{adc.shape[0]} (the samples per chirp), got {n_range}")
    # The mean in float64 is exact for a constant channel, so a pure-DC frame becomes exactly 0.
    mean = adc.mean(axis=0, dtype=np.complex128, keepdims=True)
    x = (adc - mean).astype(np.complex64)
    x *= _window(window, adc.shape[0])[:, None]
    spec = scipy.fft.fft(x, axis=0, workers=1)
    return np.ascontiguousarray(spec[:n_range])


@lru_cache(maxsize=16)
def azimuth_dft_matrix(polar: PolarGrid, window: str | None = None,
                       n_channels: int = N_CHANNELS, positions: tuple[float, ...] | None = None) -> np.ndarray:
    """complex64 (n_channels, n_az) matrix D with (Y @ D)[b, j] = sum_k w_k Y[b, k] e^{-j pi p_k u_j}.

    p_k are the elements' positions in half-wavelengths (a radar profile's azimuth row);
    without them, 0..n_channels-1 (a filled half-wavelength array such as the paper's).
    Normalised by the window sum (1/32 without a window). Cached per grid; read-only.
    """
    u = np.sin(polar.azimuth_rad)
    if positions is not None and len(positions) != n_channels:
        raise ValueError(f"{len(positions)} element positions for {n_channels} channels")
    k = (np.arange(n_channels, dtype=np.float64) if positions is None
         else np.asarray(positions, dtype=np.float64))[:, None]
    w = np.ones(n_channels) if window is None else scipy.signal.get_window(window, n_channels, fftbins=False)
    d = (w / w.sum())[:, None] * np.exp(-1j * np.pi * k * u[None, :])
    d = d.astype(np.complex64)
    d.setflags(write=False)
    return d


def azimuth_power(range_spec: np.ndarray, polar: PolarGrid,
                  window: str | None = None, positions: tuple[float, ...] | None = None) -> np.ndarray:
    """float32 (n_range, n_az) power |DFT|^2 at the polar grid's azimuth columns; `positions`
    as in azimuth_dft_matrix."""
    d = azimuth_dft_matrix(polar, window, range_spec.shape[1], positions)
    f = range_spec @ d
    return (f.real * f.real + f.imag * f.imag).astype(np.float32, copy=False)
