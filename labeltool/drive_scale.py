"""The radar image's colour scale per drive: one dB top for every frame of a drive and format.

Each image is normalised to its own maximum (0 dB), and the label tool used to put the top of
the colour scale at each image's 99.9th percentile, which moves by several dB between frames:
the same "Dynamic range (dB)" setting showed a black floor on one frame and a purple one on the
next. Here the top is labeltool.view.drive_top_db of up to SAMPLE_FRAMES frames spread evenly
over the drive, computed once per server and cached, so a dB value has one colour on every frame
of a drive and the slider moves only the floor.
"""
from __future__ import annotations

import threading
from typing import Any

import numpy as np
from sqlalchemy import select

from db.engine import session_scope
from db.models import Frame
from labeltool.view import drive_top_db
from labeltool.views import FrameView
from store.frame_files import FrameDataError, load_image

SAMPLE_FRAMES = 16

_lock = threading.Lock()
_cache: dict[tuple[str, int, str], float | None] = {}


def _sample_images(engine: Any, data_base_dir: Any, drive_id: int, fmt: str, n: int) -> list[np.ndarray]:
    """Up to n images of the drive in `fmt`, evenly spaced by frame index; unreadable ones skipped."""
    with session_scope(engine) as s:
        frames = list(s.scalars(select(Frame).where(Frame.drive_id == drive_id).order_by(Frame.index)))
        pick = sorted({int(i) for i in np.linspace(0, len(frames) - 1, min(n, len(frames)))}) if frames else []
        files = [FrameView.read(s, frames[i], data_base_dir).files for i in pick]
    images = []
    for f in files:
        try:
            images.append(load_image(f, fmt, cache=False).image)
        except FrameDataError:
            continue
    return images


def drive_scale_top_db(engine: Any, data_base_dir: Any, drive_id: int, fmt: str,
                       n: int = SAMPLE_FRAMES) -> float | None:
    """The cached colour-scale top (dB) of a drive's `fmt` images; None when none can be read
    (the caller then falls back to each image's own top)."""
    key = (str(engine.url), int(drive_id), fmt)
    with _lock:
        if key in _cache:
            return _cache[key]
    images = _sample_images(engine, data_base_dir, drive_id, fmt, n)
    top = drive_top_db(images) if images else None
    with _lock:
        _cache[key] = top
    return top
