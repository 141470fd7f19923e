"""Angle wrapping: the one implementation of each period the project uses.

A BEV box has no front, so its yaw lives modulo pi in [-pi/2, pi/2); headings and azimuths live
modulo 2*pi in [-pi, pi). Scalars come back as float, arrays as float64 arrays.
"""
from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

__all__ = ["HALF_PI", "wrap_angle", "wrap_half_pi"]

HALF_PI = 0.5 * math.pi


def wrap_angle(a: npt.ArrayLike) -> np.ndarray | float:
    """Wrap angles (float or array) to [-pi, pi)."""
    out = np.mod(np.asarray(a, dtype=np.float64) + np.pi, 2 * np.pi) - np.pi
    return float(out) if np.ndim(out) == 0 else out


def wrap_half_pi(a: npt.ArrayLike) -> np.ndarray | float:
    """Wrap yaws (float or array) to [-pi/2, pi/2). Values already in range are kept exactly, and
    the float rounding that np.mod can land on +pi/2 is folded back."""
    arr = np.asarray(a, dtype=np.float64)
    out = np.mod(arr + HALF_PI, math.pi) - HALF_PI
    out = np.where(out >= HALF_PI, out - math.pi, out)
    out = np.where((arr >= -HALF_PI) & (arr < HALF_PI), arr, out)
    return float(out) if out.ndim == 0 else out
