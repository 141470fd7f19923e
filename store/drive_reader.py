"""The drive reader (docs/drive-format.md): `open_drive` and the lazy views of its sequences.

Nothing is read beyond drive.json until it is asked for; a damaged file raises one ValueError
that names it.
"""
from __future__ import annotations

import contextlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence, overload

import numpy as np

from radar.profile import RadarProfile
from store.drive_layout import (
    CHUNK_RE,
    DRIVE_JSON,
    FORMAT_NAME,
    FORMAT_VERSION,
    LIDAR_DIR,
    NO_CALIBRATION,
    RADAR_DIR,
    SEQUENCES,
    SWEEP_RE,
)
from store.messages import exception_line
from store.radar_chunks import counts_to_volts, drive_version, load_radar_chunk, radar_profile_of

__all__ = ["open_drive", "Drive", "Recording", "LidarSweep", "LidarSweeps", "numbered_files"]


@contextlib.contextmanager
def _reading(path: Path) -> Iterator[None]:
    """Any failure while reading a drive file becomes one ValueError that names the file: a
    truncated or damaged .npz raises zipfile / numpy / EOF errors that name nothing."""
    try:
        yield
    except Exception as exc:  # noqa: BLE001 - whatever a damaged file raises, the file is the problem
        raise ValueError(f"{path} cannot be read ({exception_line(exc)}); "
                         "`radarlabel validate` lists the drive's problems") from None


@dataclass
class LidarSweep:
    """One recorded sweep (LiDAR frame, LiDAR clock)."""

    index: int
    t_start: float
    points: np.ndarray   # (P, 4) float32 x, y, z, intensity
    t: np.ndarray        # (P,) float64 per-point firing time
    ring: np.ndarray     # (P,) uint8
    column: np.ndarray   # (P,) int32

    def __len__(self) -> int:
        return int(self.points.shape[0])


class LidarSweeps(Sequence[LidarSweep]):
    """Lazy, indexable list of a sequence's sweeps: a sweep is read when it is accessed."""

    def __init__(self, files: list[Path]):
        self._files = files
        self._t_start: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self._files)

    @overload
    def __getitem__(self, i: int) -> LidarSweep: ...

    @overload
    def __getitem__(self, i: slice) -> list[LidarSweep]: ...

    def __getitem__(self, i: int | slice) -> LidarSweep | list[LidarSweep]:
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        with _reading(self._files[i]), np.load(self._files[i], allow_pickle=False) as z:
            return LidarSweep(int(i), float(z["t_start"]), z["points"], z["t"], z["ring"], z["column"])

    @property
    def t_start(self) -> np.ndarray:
        """Start time of every sweep (LiDAR clock); reads only that field of each file."""
        if self._t_start is None:
            out = np.empty(len(self._files))
            for i, f in enumerate(self._files):
                with _reading(f), np.load(f, allow_pickle=False) as z:
                    out[i] = float(z["t_start"])
            self._t_start = out
        return self._t_start


def numbered_files(folder: Path, pattern: re.Pattern) -> list[Path]:
    if not folder.is_dir():
        return []
    items = [(int(m.group(1)), p) for p in folder.iterdir() if (m := pattern.match(p.name))]
    return [p for _, p in sorted(items)]


class Recording:
    """One recorded sequence (the drive, or its calibration sequence)."""

    def __init__(self, root: Path, meta: dict, name: str):
        self.root = root
        self.meta = meta
        self.name = name
        self._chunks = numbered_files(root / RADAR_DIR, CHUNK_RE)
        self._index: list[tuple[int, int]] | None = None   # per chunk (first frame, count)
        self._t: np.ndarray | None = None
        self._cache: tuple[int, np.ndarray] | None = None
        adc = meta.get("radar", {}).get("adc", {})
        self.volts_per_lsb = float(adc.get("volts_per_lsb", 1.0))
        self.version = drive_version(meta)
        self._profile: RadarProfile | None = None

    @property
    def radar_profile(self) -> RadarProfile:
        """The radar that recorded this drive (drive.json radar.profile; the paper radar for a
        version 1 drive). Every consumer of the frames takes its numbers from here."""
        if self._profile is None:
            self._profile = radar_profile_of(self.meta)
        return self._profile

    def _build_index(self) -> tuple[list[tuple[int, int]], np.ndarray]:
        """Per chunk (first frame, count), and every frame's timestamp; read once."""
        if self._index is not None and self._t is not None:
            return self._index, self._t
        ts, idx, first = [], [], 0
        for f in self._chunks:
            with _reading(f), np.load(f, allow_pickle=False) as z:
                t = np.asarray(z["t"], dtype=np.float64)
            idx.append((first, t.size))
            ts.append(t)
            first += t.size
        self._index = idx
        self._t = np.concatenate(ts) if ts else np.zeros(0)
        return self._index, self._t

    def radar_timestamps(self) -> np.ndarray:
        """(F,) float64 radar-clock timestamps of every frame."""
        return self._build_index()[1].copy()

    @property
    def n_radar_frames(self) -> int:
        return int(self._build_index()[1].size)

    def frame_number(self, k: int, what: str = "--frame") -> int:
        """Radar frame k (counted from 0 in this sequence's radar stream), checked: a negative or
        too large k is refused with one line naming the valid range."""
        n = self.n_radar_frames
        if not 0 <= int(k) < n:
            raise ValueError(f"{what} {k} is out of range: {self.root} has {n} radar frames"
                             + (f" (0..{n - 1})" if n else ""))
        return int(k)

    def _locate(self, i: int) -> tuple[int, int]:
        index, t = self._build_index()
        n = t.size
        if not -n <= i < n:
            raise IndexError(f"radar frame {i} out of range (0..{n - 1})")
        if i < 0:
            i += n
        starts = np.array([a for a, _ in index])
        c = int(np.searchsorted(starts, i, side="right") - 1)
        return c, i - index[c][0]

    def read_radar_counts(self, i: int) -> np.ndarray:
        """Raw ADC codes of frame i: (loops, slots, rx, samples, 2) int16, I then Q (a version 1
        frame comes as the paper radar's (1, 1, 32, 1024, 2))."""
        c, j = self._locate(i)
        if self._cache is None or self._cache[0] != c:
            with _reading(self._chunks[c]):
                self._cache = (c, load_radar_chunk(self._chunks[c], self.version)[0])
        return self._cache[1][j]

    def read_radar(self, i: int) -> np.ndarray:
        """Frame i as the complex64 cube (loops, slots, rx, samples) of every chirp, in volts at
        the ADC input (codes x volts_per_lsb); radar.formats.compute_all(x, profile=
        self.radar_profile) turns it into images."""
        return counts_to_volts(self.read_radar_counts(i), self.volts_per_lsb)

    def iter_radar(self) -> Iterator[tuple[float, np.ndarray]]:
        """(timestamp, complex64 frame) for every frame in order, one chunk in memory at a time."""
        t = self.radar_timestamps()
        for i in range(t.size):
            yield float(t[i]), self.read_radar(i)

    def lidar_sweeps(self) -> LidarSweeps:
        return LidarSweeps(numbered_files(self.root / LIDAR_DIR, SWEEP_RE))


class Drive(Recording):
    """A complete drive folder: metadata, the drive's own sequence and its calibration."""

    def __init__(self, path: Path, meta: dict):
        super().__init__(path, meta, "drive")
        self.path = path

    @property
    def rig_id(self) -> str:
        return str(self.meta.get("rig_id", ""))

    @property
    def has_calibration(self) -> bool:
        """False for a real drive recorded without a calibration sequence (drive.json
        "calibration": "none"): the build then uses the nominal or a set calibration."""
        return self.meta.get("calibration") != NO_CALIBRATION

    def calibration(self) -> Recording:
        if not self.has_calibration:
            raise ValueError(f"{self.path} has no calibration sequence (drive.json calibration: none); "
                             "the build uses the rig's nominal mounts or `radarlabel drive set-calibration`")
        return Recording(self.path / SEQUENCES["calibration"], self.meta, "calibration")


def open_drive(path: str | Path) -> Drive:
    """Open a complete drive folder (one with drive.json). Nothing is read beyond the metadata."""
    p = Path(path)
    if not p.is_dir():
        raise FileNotFoundError(f"drive folder {p} does not exist")
    j = p / DRIVE_JSON
    if not j.is_file():
        raise FileNotFoundError(f"{p} has no {DRIVE_JSON}: the recording is incomplete or not a drive "
                                "(drive.json is written last)")
    try:
        meta = json.loads(j.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{j} is not valid JSON: {exc}") from None
    if meta.get("format") != FORMAT_NAME:
        raise ValueError(f"{j} is not a {FORMAT_NAME} file (format={meta.get('format')!r})")
    if int(meta.get("version", -1)) > FORMAT_VERSION:
        raise ValueError(f"{j} has format version {meta.get('version')}, newer than this reader ({FORMAT_VERSION})")
    return Drive(p, meta)
