"""The one reader of a frame's arrays on disk: radar images and LiDAR sweeps, checked.

The frames table holds, per array kind, a path relative to the drive's data folder and the file's
sha256 (db/models.py). Every load checks that the file exists and that its bytes hash to the
stored checksum (store.checksum's policy), so a truncated or replaced file is reported instead of
used. A problem raises FrameDataError with a one-line message naming the file: the label tool
shows it in an error panel and keeps serving, the detector and the auto-labeller report it like
any other bad input (it is a ValueError; and a RuntimeError, as the label tool first knew it).

A drive's data folder is stored absolute, or relative to a base folder the caller passes (the
SQLite file's folder: this layer imports no db, so the caller finds it from the DB URL).

The label tool's verified arrays are kept in a small LRU cache keyed on (path, size, mtime,
sha256): switching back to a frame costs no second read or hash, and a file changed on disk is
read and checked again. The detector and the auto-labeller read each file once and skip it.

File layouts read (docs/data-folder.md is the build's):
- radar images: the build's `.npy`, a (rows, cols) dB array (float16 polar, float32 BEV); a BEV
  one lies on the grid radar.grid.BEVGrid(resolution) with the resolution from the drive's build
  options (drives.meta["options"]["resolution_m"]; if absent it follows from the row count); or
  store.radar_images's `.npz`, which names its format and carries its own axes;
- sweeps: the build's `.npz` with the points under `points` (x, y, z[, intensity] in the radar
  frame), or a `.npy` (P, >=3) array.
"""
from __future__ import annotations

import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, TypeVar

import numpy as np

from radar.formats import CARTESIAN_FORMATS, RadarImage
from radar.grid import X_MAX, BEVGrid
from store.checksum import sha256_file
from store.data_folder import KIND_OF_FORMAT, load_sweep_arrays
from store.radar_images import load_radar_image

__all__ = ["IMAGE_FORMATS", "FrameDataError", "FrameFiles", "resolve_data_dir", "frame_array_path",
           "read_checked", "read_radar_array", "read_sweep_arrays", "load_image", "load_sweep", "clear_cache"]

IMAGE_FORMATS = CARTESIAN_FORMATS  # ("img-fft", "img-music"): the label tool draws Cartesian BEV images
# The label tool's files of a frame: its two BEV images and the sweep, by name -> array kind.
_KIND = {**{fmt: KIND_OF_FORMAT[fmt] for fmt in IMAGE_FORMATS}, "sweep": "sweep"}
T = TypeVar("T")


class FrameDataError(ValueError, RuntimeError):
    """A frame's array file is missing, unreadable, corrupt or not what the DB says it is."""


def resolve_data_dir(data_dir: str | os.PathLike | None, base_dir: str | os.PathLike | None = None) -> Path | None:
    """A drive's data folder: absolute as stored, else relative to base_dir (the SQLite file's
    folder) when it exists there, else to the working directory."""
    if not data_dir:
        return None
    p = Path(data_dir).expanduser()
    if p.is_absolute():
        return p
    if base_dir is not None and (Path(base_dir) / p).exists():
        return Path(base_dir) / p
    return p.resolve()


def frame_array_path(relpath: str | os.PathLike | None, root: Path | None) -> Path | None:
    """A frame file's path from its DB entry: absolute as stored, else under the drive's data
    folder `root` (resolve_data_dir), else under the working directory. None when there is none."""
    if not relpath:
        return None
    p = Path(relpath)
    if p.is_absolute():
        return p
    return root / p if root is not None else p.resolve()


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
        """From a Frame row and its drive's data_dir (and meta, for the BEV resolution); a
        relative data_dir is found as resolve_data_dir finds it."""
        root = resolve_data_dir(data_dir, base_dir)
        paths = {name: frame_array_path(getattr(frame, f"{kind}_path", None), root) for name, kind in _KIND.items()}
        sums = {name: getattr(frame, f"{kind}_sha256", None) for name, kind in _KIND.items()}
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


def _cannot_read(what: str, path: Path, exc: OSError) -> FrameDataError:
    return FrameDataError(f"{what} file cannot be read: {path} ({exc.strerror or exc})")


def read_checked(path: Path | None, sha256: str | None, loader: Callable[[Path], T], what: str, *,
                 verify: bool = True, cache_key: tuple | None = None) -> T:
    """loader(path) after the checks every frame file gets: a DB entry, the file there, its bytes
    hashing to `sha256` (unless verify is False or the DB has none). Any failure, the loader's
    too, is one FrameDataError naming `what` and the file. With a cache_key the result is kept
    in the LRU cache (and must then not be modified)."""
    if path is None:
        raise FrameDataError(f"{what} has no file in the database (the frame was not built for it)")
    try:
        st = path.stat()
    except FileNotFoundError:
        raise FrameDataError(f"{what} file is missing: {path}") from None
    except OSError as exc:
        raise _cannot_read(what, path, exc) from None
    key = None
    if cache_key is not None:
        key = (*cache_key, str(path), st.st_size, st.st_mtime_ns, sha256)
        hit = _CACHE.get(key)
        if hit is not None:
            return hit
    if verify and sha256:
        try:
            actual = sha256_file(path)
        except OSError as exc:
            raise _cannot_read(what, path, exc) from None
        if actual != sha256.lower():
            raise FrameDataError(f"{what} file is corrupt or was replaced: {path} has sha256 {actual[:12]}..., "
                                 f"the database expects {sha256[:12]}...")
    try:
        value = loader(path)
    except FrameDataError:
        raise
    except Exception as exc:  # noqa: BLE001 - any parse error of a damaged file becomes one message
        raise FrameDataError(f"{what} file is unreadable: {path} ({type(exc).__name__}: {exc})") from None
    if key is not None:
        _CACHE.put(key, value)
    return value


def _radar_file(path: Path, fmt: str) -> tuple[np.ndarray, RadarImage | None]:
    """The one .npy / .npz branch: the build's bare dB array (no axes), or a store.radar_images
    file, which must hold `fmt`."""
    if path.suffix == ".npy":
        arr = np.load(path, allow_pickle=False)
        if arr.ndim != 2 or arr.shape[0] == 0:
            raise FrameDataError(f"{path}: a radar image must be a 2-D array, got shape {arr.shape}")
        return arr, None
    img = load_radar_image(path)
    if img.format != fmt:
        raise FrameDataError(f"{path} holds a {img.format} image, not {fmt}")
    return np.asarray(img.image), img


def read_radar_array(path: Path | None, fmt: str, sha256: str | None, what: str, *, verify: bool = True) -> np.ndarray:
    """A frame's radar image in `fmt` as its stored array (float16 or float32 dB), checked and not
    cached: the detector's and the auto-labeller's reader."""
    return read_checked(path, sha256, lambda p: _radar_file(p, fmt)[0], what, verify=verify)


def read_sweep_arrays(path: Path | None, sha256: str | None, what: str) -> dict[str, np.ndarray]:
    """Every array of a frame's sweep file (store.data_folder.load_sweep_arrays), checked."""
    return read_checked(path, sha256, load_sweep_arrays, what)


def _load_image(path: Path, fmt: str, resolution: float | None) -> RadarImage:
    arr, img = _radar_file(path, fmt)
    if img is None:   # the build's .npy: its axes are the BEV grid of the build's resolution
        res = resolution if resolution else X_MAX / arr.shape[0]
        try:
            grid = BEVGrid(res)
        except ValueError as exc:
            raise FrameDataError(f"{path}: {exc}") from None
        if grid.shape != arr.shape:
            raise FrameDataError(f"{path}: image {arr.shape} does not match the {res} m BEV grid {grid.shape}")
        img = RadarImage(fmt, np.asarray(arr, dtype=np.float32), x_m=grid.x_m, y_m=grid.y_m)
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


def load_image(files: FrameFiles, fmt: str = "img-music", *, cache: bool = True) -> RadarImage:
    """The frame's Cartesian BEV image in `fmt` (img-music or img-fft), checksum-verified.
    cache=False reads past the LRU cache (a scan over many frames must not evict the open ones)."""
    if fmt not in IMAGE_FORMATS:
        raise ValueError(f"the label tool shows {', '.join(IMAGE_FORMATS)}, not {fmt!r}")
    return read_checked(files.paths.get(fmt), files.sha256.get(fmt), lambda p: _load_image(p, fmt, files.resolution),
                        f"frame {files.frame_id}: {fmt}", cache_key=(fmt, files.resolution) if cache else None)


def load_sweep(files: FrameFiles) -> np.ndarray:
    """The re-packed sweep's points (P, 3) float32 in the radar frame, checksum-verified.
    Non-finite rows are dropped. The array is read-only (it is shared through the cache)."""
    return read_checked(files.paths.get("sweep"), files.sha256.get("sweep"), _load_sweep,
                        f"frame {files.frame_id}: sweep", cache_key=("sweep", files.resolution))


def clear_cache() -> None:
    """Forget the cached arrays (tests that rewrite files in place)."""
    with _CACHE.lock:
        _CACHE.items.clear()
