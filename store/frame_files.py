"""A frame's arrays on disk for the label tool: the BEV radar image and the re-packed LiDAR sweep.

The frames table holds, per array kind, a path relative to the drive's data folder and the file's
sha256 (db/models.py). Every load checks that the file exists and that its bytes hash to the
stored checksum, so a truncated or replaced file is reported instead of drawn. A problem raises
FrameDataError with a one-line message naming the file; the app shows it in an error panel and
keeps serving.

Verified arrays are kept in a small LRU cache keyed on (path, size, mtime, sha256): switching
back to a frame costs no second read or hash, and a file changed on disk is read and checked
again.

File layouts read (docs/data-folder.md is the build's):
- radar images: the build's `.npy`, a float32 (rows, cols) BEV dB array on the grid
  radar.grid.BEVGrid(resolution) with the resolution from the drive's build options
  (drives.meta["options"]["resolution_m"]; if absent it follows from the row count), or
  store.radar_images's `.npz`, which carries its own axes;
- sweeps: the build's `.npz` with the points under `points` (x, y, z[, intensity] in the radar
  frame), or a `.npy` (P, >=3) array.
"""
from __future__ import annotations

import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from radar.formats import CARTESIAN_FORMATS, RadarImage
from radar.grid import X_MAX, BEVGrid
from store.checksum import sha256_file
from store.radar_images import load_radar_image

IMAGE_FORMATS = CARTESIAN_FORMATS  # ("img-fft", "img-music"): the label tool draws Cartesian BEV images
_KIND = {"img-fft": "img_fft", "img-music": "img_music", "sweep": "sweep"}


class FrameDataError(RuntimeError):
    """A frame's array file is missing, unreadable, corrupt or not what the DB says it is."""


@dataclass(frozen=True)
class FrameFiles:
    """Where one frame's arrays are: absolute paths (None when the DB has none) and checksums."""

    frame_id: int
    data_dir: Path | None
    paths: dict[str, Path | None]
    sha256: dict[str, str | None]
    resolution: float | None = None   # BEV metres per pixel of the build (None: from the shape)

    @classmethod
    def from_rows(cls, frame: Any, data_dir: str | os.PathLike | None,
                  base_dir: str | os.PathLike | None = None, drive_meta: Any = None) -> "FrameFiles":
        """From a Frame row and its drive's data_dir (and meta, for the BEV resolution). A
        relative data_dir is taken relative to base_dir (the DB file's folder, say), else to the
        working directory."""
        root: Path | None = None
        if data_dir:
            root = Path(data_dir).expanduser()
            if not root.is_absolute() and base_dir is not None:
                root = Path(base_dir) / root
        paths: dict[str, Path | None] = {}
        sums: dict[str, str | None] = {}
        for name, kind in _KIND.items():
            rel = getattr(frame, f"{kind}_path", None)
            sums[name] = getattr(frame, f"{kind}_sha256", None)
            if not rel:
                paths[name] = None
                continue
            p = Path(rel)
            if not p.is_absolute():
                p = (root / p) if root is not None else p
            paths[name] = p
        res = None
        if isinstance(drive_meta, dict):
            opts = drive_meta.get("options")
            v = opts.get("resolution_m") if isinstance(opts, dict) else None
            if isinstance(v, (int, float)) and v > 0:
                res = float(v)
        return cls(int(frame.id), root, paths, sums, res)


class _Cache:
    def __init__(self, size: int) -> None:
        self.size = size
        self.items: OrderedDict[tuple, Any] = OrderedDict()
        self.lock = threading.Lock()

    def get(self, key: tuple) -> Any:
        with self.lock:
            if key in self.items:
                self.items.move_to_end(key)
                return self.items[key]
        return None

    def put(self, key: tuple, value: Any) -> None:
        with self.lock:
            self.items[key] = value
            self.items.move_to_end(key)
            while len(self.items) > self.size:
                self.items.popitem(last=False)


_CACHE = _Cache(24)


def _checked(files: FrameFiles, name: str, loader) -> Any:  # noqa: ANN001 - loader(path) -> value
    path = files.paths.get(name)
    what = f"frame {files.frame_id}: {name}"
    if path is None:
        raise FrameDataError(f"{what} has no file in the database (the frame was not built for it)")
    try:
        st = path.stat()
    except FileNotFoundError:
        raise FrameDataError(f"{what} file is missing: {path}") from None
    except OSError as exc:
        raise FrameDataError(f"{what} file cannot be read: {path} ({exc.strerror or exc})") from None
    expected = files.sha256.get(name)
    key = (name, str(path), st.st_size, st.st_mtime_ns, expected, files.resolution)
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    try:
        actual = sha256_file(path)
    except OSError as exc:
        raise FrameDataError(f"{what} file cannot be read: {path} ({exc.strerror or exc})") from None
    if expected and actual != expected.lower():
        raise FrameDataError(f"{what} file is corrupt or was replaced: {path} has sha256 {actual[:12]}..., "
                             f"the database expects {expected[:12]}...")
    try:
        value = loader(path)
    except FrameDataError:
        raise
    except Exception as exc:  # noqa: BLE001 - any parse error of a damaged file becomes one message
        raise FrameDataError(f"{what} file is unreadable: {path} ({type(exc).__name__}: {exc})") from None
    _CACHE.put(key, value)
    return value


def _load_image(path: Path, fmt: str, resolution: float | None) -> RadarImage:
    if path.suffix == ".npy":
        arr = np.load(path, allow_pickle=False)
        if arr.ndim != 2 or arr.shape[0] == 0:
            raise FrameDataError(f"{path}: a BEV image must be a 2-D array, got shape {arr.shape}")
        res = resolution if resolution else X_MAX / arr.shape[0]
        try:
            grid = BEVGrid(res)
        except ValueError as exc:
            raise FrameDataError(f"{path}: {exc}") from None
        if grid.shape != arr.shape:
            raise FrameDataError(f"{path}: image {arr.shape} does not match the {res} m BEV grid {grid.shape}")
        img = RadarImage(fmt, np.asarray(arr, dtype=np.float32), x_m=grid.x_m, y_m=grid.y_m)
    else:
        img = load_radar_image(path)
    if img.format != fmt:
        raise FrameDataError(f"{path} holds a {img.format} image, not {fmt}")
    im = np.asarray(img.image)
    if im.ndim != 2 or img.x_m is None or img.y_m is None or im.shape != (len(img.x_m), len(img.y_m)):
        raise FrameDataError(f"{path}: image {im.shape} does not match its axes")
    if not np.isfinite(im).all():
        raise FrameDataError(f"{path}: image holds non-finite values")
    return img


def _load_sweep(path: Path) -> np.ndarray:
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            key = next((k for k in ("points", "xyz") if k in z.files), None)
            if key is None:
                raise FrameDataError(f"{path}: no 'points' array in the sweep file (has {', '.join(z.files)})")
            pts = np.asarray(z[key])
    else:
        pts = np.load(path, allow_pickle=False)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise FrameDataError(f"{path}: sweep must have shape (P, >=3), got {pts.shape}")
    xyz = np.ascontiguousarray(pts[:, :3], dtype=np.float32)
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        xyz = xyz[finite]
    xyz.setflags(write=False)
    return xyz


def load_image(files: FrameFiles, fmt: str = "img-music") -> RadarImage:
    """The frame's Cartesian BEV image in `fmt` (img-music or img-fft), checksum-verified."""
    if fmt not in IMAGE_FORMATS:
        raise ValueError(f"the label tool shows {', '.join(IMAGE_FORMATS)}, not {fmt!r}")
    return _checked(files, fmt, lambda p: _load_image(p, fmt, files.resolution))


def load_sweep(files: FrameFiles) -> np.ndarray:
    """The re-packed sweep's points (P, 3) float32 in the radar frame, checksum-verified.
    Non-finite rows are dropped. The array is read-only (it is shared through the cache)."""
    return _checked(files, "sweep", _load_sweep)


def clear_cache() -> None:
    with _CACHE.lock:
        _CACHE.items.clear()
