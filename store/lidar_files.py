"""Folders of LiDAR files, one sweep a file: PCD (read with pypcd4) or KITTI `.bin` (float32 x, y,
z, reflectance per point, no per-point time), with one timestamp per file (docs/import.md).

The timestamps file has one line per cloud file in name order: float seconds, or KITTI's
`YYYY-MM-DD HH:MM:SS.fffffffff` (taken as UTC). store.lidar_import makes sweeps of the clouds.
"""
from __future__ import annotations

import calendar
import re
from pathlib import Path

import numpy as np
from pypcd4 import PointCloud

__all__ = ["FileError", "FORMATS", "cloud_files", "read_timestamps", "read_cloud"]

FORMATS = {"pcd": ".pcd", "kitti": ".bin"}
KITTI_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
_KITTI_TIME = re.compile(r"^(\d{4})-(\d\d)-(\d\d)[ T](\d\d):(\d\d):(\d\d)(\.\d+)?$")


class FileError(ValueError):
    """A LiDAR file or timestamps file that cannot be read (the message names it)."""


def cloud_files(folder: str | Path, fmt: str) -> list[Path]:
    """The folder's cloud files of format `fmt`, in name order."""
    if fmt not in FORMATS:
        raise FileError(f"unknown LiDAR file format {fmt!r}; choose one of {', '.join(FORMATS)}")
    d = Path(folder)
    if not d.is_dir():
        raise FileError(f"{d}: no such folder")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() == FORMATS[fmt] and p.is_file())
    if not files:
        raise FileError(f"{d}: no {FORMATS[fmt]} files")
    return files


def _parse_time(text: str, where: str) -> float:
    text = text.strip()
    m = _KITTI_TIME.match(text)
    if m:
        y, mo, d, h, mi, s = (int(g) for g in m.groups()[:6])
        frac = float(m.group(7)) if m.group(7) else 0.0
        return calendar.timegm((y, mo, d, h, mi, s, 0, 0, 0)) + frac
    try:
        return float(text)
    except ValueError:
        raise FileError(f"{where}: {text!r} is neither seconds nor a KITTI timestamp") from None


def read_timestamps(path: str | Path, n_files: int) -> np.ndarray:
    """(n_files,) float64 seconds, strictly increasing; raises FileError naming the problem."""
    p = Path(path)
    try:
        lines = [ln for ln in p.read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise FileError(f"{p}: cannot read the timestamps ({exc})") from None
    if len(lines) != n_files:
        raise FileError(f"{p}: {len(lines)} timestamps for {n_files} cloud files (one line per file, in name order)")
    t = np.array([_parse_time(ln, f"{p}:{i + 1}") for i, ln in enumerate(lines)])
    bad = np.flatnonzero(~(np.diff(t) > 0))
    if bad.size:
        raise FileError(f"{p}: timestamps not strictly increasing at line {int(bad[0]) + 2}")
    return t


def read_cloud(path: str | Path, fmt: str) -> np.ndarray:
    """One file's points as a structured array (PCD: its own fields; KITTI: x, y, z, intensity)."""
    p = Path(path)
    if fmt == "kitti":
        try:
            raw = p.read_bytes()
        except OSError as exc:
            raise FileError(f"{p}: cannot read ({exc.strerror or exc})") from None
        if len(raw) % KITTI_DTYPE.itemsize:
            raise FileError(f"{p}: {len(raw)} bytes is not a whole number of KITTI points (16 bytes each: "
                            "float32 x, y, z, reflectance)")
        return np.frombuffer(raw, dtype=KITTI_DTYPE).copy()
    try:
        return np.asarray(PointCloud.from_path(p).pc_data)
    except (OSError, ValueError, KeyError, IndexError, TypeError) as exc:
        raise FileError(f"{p}: not a readable PCD file ({type(exc).__name__}: {exc})") from None
