"""The data folder: the large arrays of built frames, outside the DB (docs/data-folder.md).

Layout under the data root given to `radarlabel build --data DIR`:

    DIR/<drive name>/                 = drives.data_dir (absolute), the DB records it
        .radarlabel-drive.json        marker: which drive and source this folder belongs to
        frames/<index:06d>/data_fft.npy     float16 (n_range, n_azimuth) polar, dB (max 0)
                           data_music.npy   float16 (n_range, n_azimuth) polar, dB (max 0)
                           img_fft.npy      float32 (rows, cols) BEV, dB (max 0)
                           img_music.npy    float32 (rows, cols) BEV, dB (max 0)
                           sweep.npz        the re-packed LiDAR sweep in the radar frame

Frame rows hold each file's path relative to the drive's data_dir and its sha256. Every file is
serialised in memory (deterministically: fixed zip timestamps), hashed, written to a temporary
name in its own folder and moved into place with os.replace, so a killed build leaves no file
that reads as valid under a name the DB points at; files whose checksum no longer matches are
rebuilt on the next run.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np

from store.atomic import atomic_replace
from store.checksum import sha256_bytes

MARKER = ".radarlabel-drive.json"
RADAR_KINDS = ("data_fft", "data_music", "img_fft", "img_music")
KINDS = RADAR_KINDS + ("sweep",)
# The one table between a radar format's name ("img-music") and its array kind, the prefix of the
# frames table's columns and of the file names ("img_music").
FORMAT_OF_KIND = {"data_fft": "data-fft", "data_music": "data-music", "img_fft": "img-fft", "img_music": "img-music"}
KIND_OF_FORMAT = {fmt: kind for kind, fmt in FORMAT_OF_KIND.items()}
POLAR_DTYPE = np.float16      # 11-bit mantissa: <= 0.031 dB rounding error on [-120, 0] dB
BEV_DTYPE = np.float32
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_TMP = ".tmp"


def array_kind(data_format: str) -> str:
    """The array kind of a radar format ("img-music" -> "img_music"); ValueError for another name."""
    try:
        return KIND_OF_FORMAT[data_format]
    except KeyError:
        raise ValueError(f"unknown radar format {data_format!r} (one of {', '.join(KIND_OF_FORMAT)})") from None


def frame_relpath(index: int, kind: str) -> str:
    """A frame file's path relative to the drive's data folder."""
    if kind not in KINDS:
        raise ValueError(f"unknown array kind {kind!r}")
    return f"frames/{int(index):06d}/{kind}.{'npz' if kind == 'sweep' else 'npy'}"


def npy_bytes(arr: np.ndarray) -> bytes:
    """The .npy serialisation of an array (no pickles)."""
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
    return buf.getvalue()


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An uncompressed .npz (readable by np.load) with fixed zip timestamps: same arrays, same bytes."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, mode="w", compression=zipfile.ZIP_STORED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(name + ".npy", date_time=_ZIP_DATE)
            info.external_attr = 0o644 << 16
            zf.writestr(info, npy_bytes(np.asanyarray(arr)))
    return buf.getvalue()


def write_atomic(path: Path, data: bytes) -> str:
    """Write bytes via a temporary file and os.replace; returns their sha256. When the write
    fails (a full disk, a read-only folder) the temporary file is removed and the OSError names
    `path`, not the temporary name (write(2) errors carry no file name at all)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + _TMP)
    with atomic_replace(tmp, path):
        with open(tmp, "wb") as fh:
            fh.write(data)
    return sha256_bytes(data)


def radar_array(kind: str, image_db: np.ndarray) -> np.ndarray:
    """A radar image in its kind's stored dtype (polar float16, BEV float32)."""
    return np.asarray(image_db, dtype=POLAR_DTYPE if kind.startswith("data") else BEV_DTYPE)


def sweep_arrays(points_radar: np.ndarray, dt: np.ndarray, T_radar_lidar: np.ndarray, t_ref: float,
                 source: tuple[int, int]) -> dict[str, np.ndarray]:
    """The sweep file's arrays (see docs/data-folder.md)."""
    return {"points": np.ascontiguousarray(points_radar, dtype=np.float32),
            "dt": np.ascontiguousarray(dt, dtype=np.float32),
            "T_radar_lidar": np.asarray(T_radar_lidar, dtype=np.float64),
            "t_ref": np.array(t_ref, dtype=np.float64), "source": np.asarray(source, dtype=np.int64)}


def load_array(path: str | os.PathLike) -> np.ndarray:
    """A radar image as float32 (polar images are stored as float16), unchecked: the checked
    reader of a frame's files is store.frame_files."""
    return np.load(path, allow_pickle=False).astype(np.float32)


def load_sweep_arrays(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every array of a sweep file (points, dt, T_radar_lidar, t_ref, source), unchecked; the
    label tool's points-only reader is store.frame_files.load_sweep."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def frame_file(data_dir: str | os.PathLike, relpath: str) -> Path:
    """A frame file's path under its drive's data folder."""
    return Path(data_dir) / relpath


# ----------------------------------------------------------------------------- drive folders
def prepare_drive_dir(data_root: Path, name: str, source: str) -> Path:
    """Create (or reuse) the drive's folder; refuses one that belongs to another drive."""
    d = Path(data_root).resolve() / name
    marker = d / MARKER
    if marker.is_file():
        try:
            info = json.loads(marker.read_text())
        except ValueError:
            info = {}
        if info.get("drive") != name:
            raise ValueError(f"data folder {d} belongs to drive {info.get('drive')!r}, not {name!r}")
    elif d.exists() and any(d.iterdir()):
        raise ValueError(f"data folder {d} exists and is not a radarlabel drive folder; refusing to write into it")
    d.mkdir(parents=True, exist_ok=True)
    write_atomic(marker, (json.dumps({"drive": name, "source": source}, sort_keys=True) + "\n").encode())
    if (d / "frames").is_dir():
        for tmp in (d / "frames").rglob("*" + _TMP):   # left by a killed build
            tmp.unlink(missing_ok=True)
    return d


def remove_drive_dir(data_dir: str | os.PathLike, name: str) -> bool:
    """Delete a drive's folder, only when its marker says it is that drive's. Returns whether it did."""
    d = Path(data_dir)
    marker = d / MARKER
    if not marker.is_file():
        return False
    try:
        info = json.loads(marker.read_text())
    except ValueError:
        return False
    if info.get("drive") != name:
        return False
    shutil.rmtree(d)
    return True


__all__ = ["MARKER", "KINDS", "RADAR_KINDS", "FORMAT_OF_KIND", "KIND_OF_FORMAT", "array_kind", "frame_relpath",
           "npy_bytes", "npz_bytes", "write_atomic", "radar_array", "sweep_arrays", "load_array", "load_sweep_arrays",
           "frame_file", "prepare_drive_dir", "remove_drive_dir"]
