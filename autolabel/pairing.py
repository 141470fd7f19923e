"""Pairing re-packed LiDAR sweeps with radar frames, and the 10 Hz -> 2 Hz downsampling.

Re-packed sweep j is made of raw sweeps j and j+1 (autolabel/repack.py); its reference time is
when the beam crosses the centre of the radar's BEV area, interpolated linearly between the two
raw sweeps' start times. After the clock offset (t_radar = t_lidar + offset) it is paired with
the nearest usable radar frame, if one lies within `max_dt_s`.

Downsampling keeps every `step`-th re-packed sweep, step = round(lidar rate / rate) (5 for 10 Hz
-> 2 Hz). The kept frame's index is j // step, so a frame keeps its index whatever happens to
its neighbours (a damaged sweep, a new offset): re-deriving a drive updates frames in place.
An S-second drive has 10 S raw sweeps, 10 S - 1 re-packed ones and so 2 S kept frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from autolabel.repack import ScanGeometry


@dataclass(frozen=True)
class Pair:
    index: int          # frame index (j // step)
    sweep: int          # re-packed sweep j (raw sweeps j and j+1)
    lidar_t: float      # reference time of the re-packed sweep, LiDAR clock
    radar_index: int    # position in the drive's radar index (autolabel.inputs)
    radar_t: float      # radar clock

    @property
    def as_dict(self) -> dict:
        return {"index": self.index, "sweep": self.sweep, "lidar_t": self.lidar_t,
                "radar_index": self.radar_index, "radar_t": self.radar_t}


def downsample_step(lidar_rate_hz: float, rate_hz: float) -> int:
    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise ValueError(f"--rate-hz must be a positive number, got {rate_hz}")
    step = int(round(lidar_rate_hz / rate_hz))
    if step < 1 or abs(lidar_rate_hz / step - rate_hz) > 0.05 * rate_hz:
        ok = ", ".join(f"{lidar_rate_hz / k:g}" for k in range(1, 6))
        raise ValueError(f"--rate-hz {rate_hz:g} is not the LiDAR rate {lidar_rate_hz:g} Hz divided by a whole "
                         f"number (e.g. {ok})")
    return step


def repacked_times(t_start: dict[int, float], geometry: ScanGeometry, cut_azimuth: float,
                   ref_azimuth: float, period_s: float) -> dict[int, float]:
    """Reference time (LiDAR clock) of every re-packed sweep j whose raw sweeps j, j+1 are usable
    and consecutive (no gap: their starts are 0.5..1.5 periods apart)."""
    f_cut = geometry.column_of(cut_azimuth) / geometry.n_columns
    f_ref = geometry.fraction(ref_azimuth)
    if f_ref < f_cut:
        f_ref += 1.0
    out = {}
    for j, ta in t_start.items():
        tb = t_start.get(j + 1)
        if tb is None or not 0.5 * period_s <= tb - ta <= 1.5 * period_s:
            continue
        out[j] = ta + f_ref * (tb - ta)
    return out


def pair_frames(ref_times: dict[int, float], radar_t: np.ndarray, radar_usable: np.ndarray, offset_s: float,
                step: int, max_dt_s: float = 0.012) -> tuple[list[Pair], list[str]]:
    """Pairs for the kept sweeps (j % step == 0) and a note for each kept slot that has none."""
    radar_t = np.asarray(radar_t, dtype=np.float64)
    idx = np.flatnonzero(np.asarray(radar_usable, dtype=bool))
    t_ok = radar_t[idx]
    pairs: list[Pair] = []
    notes: list[str] = []
    if not ref_times:
        return pairs, ["no usable pair of consecutive LiDAR sweeps"]
    last = max(ref_times)
    for j in range(0, last + 1, step):
        if j not in ref_times:
            notes.append(f"frame {j // step}: LiDAR sweeps {j}/{j + 1} unusable or not consecutive")
            continue
        want = ref_times[j] + offset_s
        if not len(t_ok):
            notes.append(f"frame {j // step}: no usable radar frame")
            continue
        k = int(np.clip(np.searchsorted(t_ok, want), 1, len(t_ok) - 1)) if len(t_ok) > 1 else 0
        if len(t_ok) > 1 and abs(t_ok[k - 1] - want) <= abs(t_ok[k] - want):
            k -= 1
        if abs(t_ok[k] - want) > max_dt_s:
            notes.append(f"frame {j // step}: no usable radar frame within {max_dt_s * 1e3:.0f} ms "
                         f"of {want:.3f} s")
            continue
        pairs.append(Pair(j // step, j, float(ref_times[j]), int(idx[k]), float(t_ok[k])))
    return pairs, notes


__all__ = ["Pair", "downsample_step", "repacked_times", "pair_frames"]
