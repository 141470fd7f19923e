"""Input checks for raw ADC frames: a bad frame gets a one-line error naming the problem,
never a silent garbage image.

The contract (radar/params.py, docs/conventions.md): complex (1024 samples, 32 channels).
An all-zero frame is valid input; its defined output is documented in radar/scale.py.
"""
from __future__ import annotations

import os

import numpy as np
from numpy.typing import ArrayLike

from radar.params import ADC_DTYPE, ADC_SHAPE

_EXPECTED = f"expected {ADC_SHAPE} complex (samples x channels)"
_NPY_MAGIC = b"\x93NUMPY"


def check_adc(adc: ArrayLike) -> np.ndarray:
    """The frame as a C-contiguous complex64 (1024, 32) array, or ValueError naming the problem."""
    try:
        arr = np.asarray(adc)
    except (ValueError, TypeError) as exc:  # ragged lists and the like
        raise ValueError(f"ADC frame is not an array ({exc}); {_EXPECTED}") from None
    if arr.dtype == object or arr.dtype.kind in "USVMm":
        raise ValueError(f"ADC frame has dtype {arr.dtype}, not numbers; {_EXPECTED}")
    if arr.size == 0:
        raise ValueError(f"ADC frame is empty (shape {arr.shape}); {_EXPECTED}")
    if arr.shape != ADC_SHAPE:
        hint = " (it looks transposed: channels x samples)" if arr.shape == ADC_SHAPE[::-1] else ""
        raise ValueError(f"ADC frame has shape {arr.shape}{hint}; {_EXPECTED}")
    if arr.dtype.kind != "c":
        raise ValueError(f"ADC frame is real-valued ({arr.dtype}); expected complex baseband "
                         f"I/Q samples ({ADC_DTYPE}); a real-sampling rig needs a Hilbert "
                         "transform first")
    n_nan = int(np.count_nonzero(np.isnan(arr)))
    n_inf = int(np.count_nonzero(np.isinf(arr)))
    if n_nan or n_inf:
        raise ValueError(f"ADC frame contains {n_nan} NaN and {n_inf} Inf values "
                         f"(of {arr.size} samples)")
    with np.errstate(over="ignore"):
        out = np.ascontiguousarray(arr, dtype=np.complex64)
    if arr.dtype != np.complex64:
        n_over = int(np.count_nonzero(~np.isfinite(out)))
        if n_over:
            raise ValueError(f"ADC frame has {n_over} values too large for {ADC_DTYPE} "
                             f"(max |value| {float(np.abs(arr).max()):.3g})")
    return out


def load_adc(path: str | os.PathLike) -> np.ndarray:
    """Read and check one ADC frame from a .npy file; errors name the file and the problem."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"ADC file not found: {path}")
    if os.path.isdir(path):
        raise ValueError(f"ADC path is a directory, not a .npy file: {path}")
    if os.path.getsize(path) == 0:
        raise ValueError(f"ADC file is empty (0 bytes): {path}")
    with open(path, "rb") as f:
        magic = f.read(len(_NPY_MAGIC))
    if magic.startswith(b"PK"):
        raise ValueError(f"ADC file is an .npz archive, expected one .npy array: {path}")
    if magic != _NPY_MAGIC:
        if _NPY_MAGIC.startswith(magic):
            raise ValueError(f"ADC file is truncated (no complete .npy header): {path}")
        raise ValueError(f"ADC file is not a valid .npy file (no NUMPY magic at its start): {path}")
    try:
        data = np.load(path, allow_pickle=False)
    except EOFError:
        raise ValueError(f"ADC file is truncated (no complete .npy header): {path}") from None
    except ValueError as exc:
        msg = str(exc)
        if "pickle" in msg.lower() or "object arrays" in msg.lower():
            raise ValueError(f"ADC file holds pickled objects, not a numeric .npy array: {path}") from None
        if "reshape" in msg or "read" in msg or "size" in msg:
            raise ValueError(f"ADC file is truncated or corrupt (the data is shorter than its "
                             f"header says): {path}") from None
        raise ValueError(f"ADC file is not a valid .npy file ({msg.splitlines()[0]}): {path}") from None
    except Exception as exc:  # noqa: BLE001 - a mangled header raises tokenizer/syntax errors
        raise ValueError(f"ADC file is not a valid .npy file (bad header: {type(exc).__name__}): "
                         f"{path}") from None
    try:
        return check_adc(data)
    except ValueError as exc:
        raise ValueError(f"{exc}: {path}") from None
