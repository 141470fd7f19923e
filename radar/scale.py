"""The value scale of every radar image: dB relative to the image's maximum, with a floor.

``image = 10 log10(power / max(power))`` so the brightest pixel is 0 dB, with no other
rescaling, clamped below at FLOOR_DB so no pixel is ever -inf or NaN.

All-zero convention: a frame with no power at all (an all-zero ADC frame, or one that is
constant over fast time, which DC removal zeroes) has no maximum to normalise by; every format
then returns an image filled with exactly FLOOR_DB. That is the only case in which an image's
maximum is not 0 dB.
"""
from __future__ import annotations

import numpy as np

FLOOR_DB = -120.0
"""Lowest value of any image, in dB below the image maximum."""


def power_to_db(power: np.ndarray, floor_db: float = FLOOR_DB) -> np.ndarray:
    """float32 dB image of a non-negative power array, max at 0 dB, clamped at `floor_db`."""
    p = np.asarray(power)
    peak = float(p.max()) if p.size else 0.0
    if not np.isfinite(peak):
        raise ValueError("power image is not finite; the ADC frame must be checked first")
    if peak <= 0.0:
        return np.full(p.shape, floor_db, dtype=np.float32)
    p32 = p.astype(np.float32, copy=False)
    rel = np.maximum(p32 / p32.dtype.type(peak),          # the maximum becomes exactly 1: 0 dB
                     np.float32(10.0 ** (floor_db / 10.0)))
    out = np.log10(rel)
    out *= np.float32(10.0)
    np.maximum(out, np.float32(floor_db), out=out)   # log10 rounding must not dip below it
    return out


def renormalise_db(image: np.ndarray, floor_db: float = FLOOR_DB) -> np.ndarray:
    """Shift a dB image so its maximum is 0 dB again (after resampling) and re-apply the floor.

    An all-floor image stays all-floor (the all-zero convention).
    """
    top = float(image.max())
    if top <= floor_db:
        return np.full(image.shape, floor_db, dtype=np.float32)
    out = image - np.float32(top)
    np.maximum(out, np.float32(floor_db), out=out)
    return out.astype(np.float32, copy=False)
