"""Radar images on disk: one .npz per image with `image` (float32 dB) and its axes.

Polar formats store `range_m` and `azimuth_rad`; Cartesian ones `x_m` (one per row) and
`y_m` (one per column). `format` (a string) and `floor_db` are stored too. Writes are
atomic: a temporary file in the same folder, then os.replace, so an interrupted write never
leaves a file that reads as a valid image.
"""
from __future__ import annotations

import os
import tempfile
from typing import Any

import numpy as np

from radar.formats import FORMATS, RadarImage
from store.atomic import atomic_replace


def save_radar_image(path: str | os.PathLike, img: RadarImage) -> str:
    """Write `img` to `path` atomically; returns the path written."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"output folder does not exist: {folder}")
    arrays: dict[str, Any] = {"image": np.asarray(img.image, dtype=np.float32),
              "format": np.array(img.format), "floor_db": np.float64(img.floor_db)}
    arrays.update({k: np.asarray(v, dtype=np.float64) for k, v in img.axes().items()})
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=folder)
    with atomic_replace(tmp, path):
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
    return path


def load_radar_image(path: str | os.PathLike) -> RadarImage:
    """Read an image written by save_radar_image."""
    path = os.fspath(path)
    with np.load(path, allow_pickle=False) as z:
        fmt = str(z["format"])
        if fmt not in FORMATS:
            raise ValueError(f"{path}: unknown radar format {fmt!r}")
        axes = {k: z[k] for k in ("range_m", "azimuth_rad", "x_m", "y_m") if k in z.files}
        return RadarImage(fmt, z["image"], floor_db=float(z["floor_db"]), **axes)
