"""Radar chunk files of both drive format versions, and the radar profile a drive declares.

Version 2 chunks hold adc (F, loops, slots, rx, samples, 2) int16; version 1 held the paper
radar's (F, 1024, 32, 2) snapshot, which is the paper profile's one loop of one slot with the
sample and channel axes swapped. `load_radar_chunk` gives version 2's layout for either, so
the reader, the validator and the build's damage-aware inputs share one conversion.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from radar.profile import ProfileError, RadarProfile, paper_profile
from store.drive_layout import V1_ADC_SHAPE

__all__ = ["drive_version", "radar_profile_of", "frame_shape", "load_radar_chunk", "v1_to_v2", "counts_to_volts"]


def drive_version(meta: Mapping[str, Any]) -> int:
    try:
        return int(meta.get("version", 1))
    except (TypeError, ValueError):
        return 1


def radar_profile_of(meta: Mapping[str, Any]) -> RadarProfile:
    """The drive's radar profile: drive.json radar.profile, or the paper radar for version 1."""
    radar = meta.get("radar", {}) if isinstance(meta.get("radar", {}), Mapping) else {}
    if "profile" not in radar:
        if drive_version(meta) < 2:
            return paper_profile()
        raise ProfileError("drive.json has no radar.profile (a version 2 drive needs one)")
    return RadarProfile.from_dict(radar["profile"])


def frame_shape(profile: RadarProfile) -> tuple[int, int, int, int, int]:
    """One frame's int16 array shape: (loops, slots, rx, samples, 2)."""
    return (profile.n_loops, len(profile.tx_order), profile.n_rx, profile.samples_per_chirp, 2)


def v1_to_v2(adc: np.ndarray) -> np.ndarray:
    """(F, 1024, 32, 2) -> (F, 1, 1, 32, 1024, 2): version 1 frames in version 2's layout."""
    return np.ascontiguousarray(np.asarray(adc).transpose(0, 2, 1, 3)[:, None, None])


def load_radar_chunk(path: Path, version: int) -> tuple[np.ndarray, np.ndarray]:
    """(adc (F, loops, slots, rx, samples, 2) int16, t (F,) float64) of one chunk file. Raises
    whatever np.load raises for a damaged file (callers name the file)."""
    with np.load(path, allow_pickle=False) as z:
        adc, t = z["adc"], np.asarray(z["t"], dtype=np.float64)
    if version < 2 and adc.ndim == 4 and adc.shape[1:] == V1_ADC_SHAPE:
        adc = v1_to_v2(adc)
    return adc, t


def counts_to_volts(counts: np.ndarray, volts_per_lsb: float) -> np.ndarray:
    """int16 I/Q codes (..., 2) -> complex64 volts at the ADC input."""
    out = counts[..., 0].astype(np.float32) + np.complex64(1j) * counts[..., 1].astype(np.float32)
    return (out * np.float32(volts_per_lsb)).astype(np.complex64)
