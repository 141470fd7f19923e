"""From every chirp of a frame to the virtual array's range spectrum (docs/radar-dsp.md).

A frame is a cube `cube[loop, slot, rx, n]` of complex samples: `loops` repetitions of the TX
order `profile.tx_order` (one chirp per slot), each chirp sampled on every RX. Virtual element
(tx, rx) is the RX's signal in a chirp of that TX. The paper's radar is one loop of one slot.

TDM-MIMO and motion. The TX slots of one loop are transmitted one after the other, so a target
with radial speed v adds the phase 4*pi*v*T_c/lambda per slot (T_c the chirp period): the
sub-arrays of different TX disagree by that phase and the azimuth spectrum smears. Where a frame
has two loops or more, the Doppler of each range bin is estimated from an FFT over the loops (the
bin with the most power summed over the elements), and every element of slot s is rotated back
by that Doppler's phase over s chirp periods. The loops are then integrated coherently at that
Doppler bin, which also adds 10*log10(loops) dB of processing gain. This assumes one dominant
Doppler per range bin and a speed inside the unambiguous interval of a loop (+-lambda / (4 L_s T_c),
L_s the slots per loop); beyond it the correction is wrong by a whole ambiguity, as on any
TDM-MIMO radar. With a single loop there is nothing to estimate Doppler from: the slots are
stacked as they are, and moving targets keep the slot phase error (documented, not corrected).

`loop_snapshots` returns the per-loop virtual vectors after the slot correction instead of
integrating them: MUSIC can use them as several snapshots of one covariance.
"""
from __future__ import annotations

import numpy as np
import scipy.fft

from radar.fft import azimuth_power, range_fft
from radar.grid import PolarGrid
from radar.profile import RadarProfile

__all__ = ["check_cube", "cube_range_spectrum", "virtual_range_spectrum", "loop_snapshots", "doppler_bins",
           "polar_fft_power"]


def check_cube(cube: np.ndarray, profile: RadarProfile) -> np.ndarray:
    """complex64 (loops, slots, rx, samples); raises ValueError naming the mismatch."""
    want = (profile.n_loops, len(profile.tx_order), profile.n_rx, profile.samples_per_chirp)
    arr = np.asarray(cube)
    if arr.shape != want:
        raise ValueError(f"radar frame has shape {arr.shape}, the profile {profile.name!r} wants "
                         f"(loops, slots, rx, samples) = {want}")
    if not np.iscomplexobj(arr):
        raise ValueError(f"radar frame must be complex, got {arr.dtype}")
    if not np.isfinite(arr).all():
        raise ValueError("radar frame holds NaN or infinite samples")
    return arr.astype(np.complex64, copy=False)


def cube_range_spectrum(cube: np.ndarray, n_range: int) -> np.ndarray:
    """complex64 (loops, slots, rx, n_range): radar.fft.range_fft on every chirp of every RX."""
    lo, sl, rx, n = cube.shape
    flat = np.ascontiguousarray(cube.reshape(lo * sl * rx, n).T)          # (samples, chirps*rx)
    spec = range_fft(flat, n_range)                                       # (n_range, chirps*rx)
    return np.ascontiguousarray(spec.T.reshape(lo, sl, rx, n_range))


def _elements(profile: RadarProfile) -> tuple[np.ndarray, np.ndarray]:
    """Slot and RX of each azimuth-row element, in increasing p_y."""
    slot_of_tx = {tx: s for s, tx in enumerate(profile.tx_order)}
    els = [profile.elements[i] for i in profile.azimuth_indices]
    return (np.array([slot_of_tx[e.tx] for e in els], dtype=np.int64),
            np.array([e.rx for e in els], dtype=np.int64))


def doppler_bins(spec: np.ndarray) -> np.ndarray:
    """Signed Doppler bin (cycles per loop x loops) per range bin: the strongest over the elements."""
    lo = spec.shape[0]
    d = scipy.fft.fft(spec, axis=0, workers=1)                             # (loops, slots, rx, n_range)
    power = (d.real ** 2 + d.imag ** 2).sum(axis=(1, 2))                  # (loops, n_range)
    k = power.argmax(axis=0)
    return np.where(k > lo // 2, k - lo, k).astype(np.int64)


def _slot_corrected(spec: np.ndarray, profile: RadarProfile) -> tuple[np.ndarray, np.ndarray]:
    """(spec with each slot rotated back by the range bin's Doppler, the Doppler bins)."""
    lo, sl = spec.shape[0], spec.shape[1]
    if lo < 2 or sl < 2:
        return spec, np.zeros(spec.shape[-1], dtype=np.int64)
    k = doppler_bins(spec)
    # phase per chirp slot = 2*pi*k / (loops * slots); slot s lags s slots behind slot 0
    s = np.arange(sl, dtype=np.float64)[:, None]
    rot = np.exp(-2j * np.pi * s * k[None, :] / (lo * sl)).astype(np.complex64)
    return spec * rot[None, :, None, :], k


def virtual_range_spectrum(cube: np.ndarray, profile: RadarProfile, n_range: int) -> np.ndarray:
    """complex64 (n_range, n_azimuth): the azimuth row's range spectrum, elements by increasing p_y.

    The paper radar (one loop, one slot) is exactly radar.fft.range_fft of its (samples, 32) frame."""
    spec = cube_range_spectrum(cube, n_range)
    spec, k = _slot_corrected(spec, profile)
    slot, rx = _elements(profile)
    if spec.shape[0] > 1:
        # Coherent integration over the loops at each range bin's Doppler.
        lo = spec.shape[0]
        steer = np.exp(-2j * np.pi * np.arange(lo)[:, None] * k[None, :] / lo).astype(np.complex64)
        spec = (spec * steer[:, None, None, :]).sum(axis=0, keepdims=True) / np.float32(lo)
    return np.ascontiguousarray(spec[0][slot, rx, :].T)


def loop_snapshots(cube: np.ndarray, profile: RadarProfile, n_range: int) -> np.ndarray:
    """complex64 (loops, n_range, n_azimuth): one virtual-array vector per loop and range bin."""
    spec = cube_range_spectrum(cube, n_range)
    spec, _ = _slot_corrected(spec, profile)
    slot, rx = _elements(profile)
    return np.ascontiguousarray(spec[:, slot, rx, :].transpose(0, 2, 1))


def polar_fft_power(cube: np.ndarray, profile: RadarProfile, polar: PolarGrid,
                    window: str | None = None) -> np.ndarray:
    """float32 (n_range, n_azimuth) FFT power of one frame on `polar`: the azimuth row's range
    spectrum and the azimuth DFT at its element positions (what data-fft shows, before dB). For
    the calibration's peak finding and the clock sync's response images."""
    spec = virtual_range_spectrum(check_cube(cube, profile), profile, polar.n_range)
    return azimuth_power(spec, polar, window, tuple(float(v) for v in profile.azimuth_positions))
