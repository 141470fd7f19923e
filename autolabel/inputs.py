"""A drive's inputs as the buildup reads them: tolerant of the damage validate_drive reports.

store.drive defines the layout and the validator; its `Recording` reader indexes every radar
chunk up front, so one unreadable chunk makes the whole sequence unreadable. Here every file
validate_drive found unreadable (missing, corrupt, truncated, wrong shape or dtype) is left out,
and every radar frame / LiDAR sweep a problem names is marked unusable, so the rest of the drive
can still be built. Frames are read the way the drive format documents them (docs/drive-format.md):
I/Q int16 codes times radar.adc.volts_per_lsb.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from radar.profile import RadarProfile
from store.drive import (
    CHUNK_RE,
    LIDAR_DIR,
    NO_CALIBRATION,
    RADAR_DIR,
    SEQUENCES,
    SWEEP_RE,
    LidarSweep,
    Problem,
    open_drive,
    radar_profile_of,
    validate_drive,
)
from store.radar_chunks import counts_to_volts, drive_version, load_radar_chunk

UNREADABLE = {"missing_file", "corrupt_file", "truncated_file", "bad_shape", "bad_dtype"}


def _numbered(folder: Path, pattern: re.Pattern) -> dict[int, Path]:
    if not folder.is_dir():
        return {}
    return {int(m.group(1)): p for p in sorted(folder.iterdir()) if (m := pattern.match(p.name))}


class SequenceInputs:
    """One sequence (the drive or its calibration) with the damage of `problems` excluded."""

    def __init__(self, root: Path, meta: dict, name: str, problems: list[Problem]):
        self.root = root
        self.name = name
        self.base = root / SEQUENCES[name] if SEQUENCES[name] else root
        self.volts_per_lsb = float(meta.get("radar", {}).get("adc", {}).get("volts_per_lsb", 1.0))
        self.radar_profile: RadarProfile = radar_profile_of(meta)
        self._version = drive_version(meta)
        mine = [p for p in problems if (p.sequence or "drive") == name]
        self.fatal = [p for p in mine if p.fatal]
        bad_files = {(self.root / p.path).resolve() for p in mine if p.code in UNREADABLE}
        bad_radar = {int(i) for p in mine for i in (p.radar_frames or [])}
        bad_sweeps = {int(i) for p in mine for i in (p.lidar_sweeps or [])}
        # Radar: index the readable chunks only. `vnum` is each frame's number as the validator
        # counts them (it advances over an unreadable chunk by the first readable chunk's
        # length), so the frames its problems name can be marked.
        self._chunks: list[Path] = []
        ts, loc, vnums = [], [], []
        self.skipped_chunks: list[str] = []
        frame0, chunk_len = 0, None
        for f in _numbered(self.base / RADAR_DIR, CHUNK_RE).values():
            t = None
            if f.resolve() not in bad_files:
                try:
                    with np.load(f, allow_pickle=False) as z:
                        t = np.asarray(z["t"], dtype=np.float64).reshape(-1)
                except Exception:  # noqa: BLE001 - unreadable despite validation: leave it out
                    t = None
            if t is None:
                self.skipped_chunks.append(f.name)
                frame0 += chunk_len or 0
                continue
            c = len(self._chunks)
            self._chunks.append(f)
            ts.append(t)
            loc.append(np.stack([np.full(t.size, c), np.arange(t.size)], axis=1))
            vnums.append(frame0 + np.arange(t.size))
            chunk_len = t.size if chunk_len is None else chunk_len
            frame0 += t.size
        self.radar_t = np.concatenate(ts) if ts else np.zeros(0)
        self._loc = np.concatenate(loc) if loc else np.zeros((0, 2), dtype=np.int64)
        vnum = np.concatenate(vnums) if vnums else np.zeros(0, dtype=np.int64)
        usable = np.isfinite(self.radar_t) & ~np.isin(vnum, list(bad_radar))
        if self.radar_t.size > 1:   # usable frames must be in time order: drop any frame not
            prev_max = np.fmax.accumulate(np.r_[-np.inf, self.radar_t[:-1]])   # after all before it
            usable &= self.radar_t > prev_max
        self.radar_usable = usable
        self._cache: tuple[int, np.ndarray] | None = None
        # LiDAR: sweeps by their file number.
        self._sweeps = {n: f for n, f in _numbered(self.base / LIDAR_DIR, SWEEP_RE).items()
                        if f.resolve() not in bad_files and n not in bad_sweeps}
        self.bad_sweeps = sorted(bad_sweeps | {n for n, f in _numbered(self.base / LIDAR_DIR, SWEEP_RE).items()
                                               if f.resolve() in bad_files})
        self._t_start: dict[int, float] | None = None

    # ------------------------------------------------------------------ radar
    @property
    def n_radar_frames(self) -> int:
        return int(self.radar_t.size)

    def usable_radar_frames(self) -> list[int]:
        return [int(i) for i in np.flatnonzero(self.radar_usable)]

    def read_radar(self, i: int) -> np.ndarray:
        """Frame i (of this index) as the complex64 cube (loops, slots, rx, samples) in volts."""
        c, j = (int(v) for v in self._loc[int(i)])
        if self._cache is None or self._cache[0] != c:
            self._cache = (c, load_radar_chunk(self._chunks[c], self._version)[0])
        return counts_to_volts(self._cache[1][j], self.volts_per_lsb)

    # ------------------------------------------------------------------ LiDAR
    def usable_sweeps(self) -> list[int]:
        return sorted(self._sweeps)

    @property
    def n_sweep_numbers(self) -> int:
        """One more than the highest sweep number on disk (usable or not)."""
        nums = list(_numbered(self.base / LIDAR_DIR, SWEEP_RE))
        return max(nums) + 1 if nums else 0

    def read_sweep(self, j: int) -> LidarSweep:
        with np.load(self._sweeps[int(j)], allow_pickle=False) as z:
            return LidarSweep(int(j), float(z["t_start"]), z["points"], z["t"], z["ring"], z["column"])

    def t_start(self) -> dict[int, float]:
        """Start time of every usable sweep (reads only that field)."""
        if self._t_start is None:
            out = {}
            for n, f in self._sweeps.items():
                with np.load(f, allow_pickle=False) as z:
                    out[n] = float(z["t_start"])
            self._t_start = out
        return self._t_start


@dataclass
class DriveInputs:
    path: Path
    meta: dict
    problems: list[Problem]
    drive: SequenceInputs
    calibration: SequenceInputs | None   # None: a real drive without a calibration sequence

    @property
    def rig_id(self) -> str:
        return str(self.meta.get("rig_id", ""))


def open_inputs(path: str | Path, problems: list[Problem] | None = None) -> DriveInputs:
    """Validate (unless `problems` are given) and open a drive; raises ValueError / FileNotFoundError
    with a one-line message when the drive as a whole is unusable."""
    p = Path(path)
    if problems is None:
        problems = validate_drive(p)
    meta_fatal = [q for q in problems if q.fatal and q.sequence is None]
    if meta_fatal:
        raise ValueError(f"{p}: {meta_fatal[0]}")
    d = open_drive(p)
    drive = SequenceInputs(p, d.meta, "drive", problems)
    calib = (SequenceInputs(p, d.meta, "calibration", problems)
             if d.meta.get("calibration") != NO_CALIBRATION else None)
    if drive.fatal:
        raise ValueError(f"{p}: drive sequence unusable: {drive.fatal[0]}")
    return DriveInputs(p, d.meta, problems, drive, calib)


__all__ = ["SequenceInputs", "DriveInputs", "open_inputs", "UNREADABLE"]
