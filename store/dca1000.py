"""TI DCA1000 raw captures (`adc_data.bin`, `*_Raw_0.bin`): a headerless stream of little-endian
int16 words, frame after frame, as the capture card received them over LVDS (docs/import.md).

Layouts (TI application note SWRA581 and the reference MATLAB readers):
- 2 lanes (xWR16xx / xWR18xx / xWR68xx): inside a chirp, all samples of the first enabled RX, then
  those of the next, and so on; each two consecutive complex samples a, b are the four words
  I_a, I_b, Q_a, Q_b.
- 4 lanes (xWR14xx, four RX): each group of 8 words is I of RX0..RX3 then Q of RX0..RX3 of one sample.
Chirps follow `frameCfg`'s chirp range inside a loop, loops follow each other inside a frame.

`decode_frames` returns int16 I/Q as (frames, loops, chirps of a loop, RX, samples, 2), the drive
format's radar layout. Several `.bin` files (a capture split at 1 GB) are one stream.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from store.ti_config import ConfigError, TiCapture

__all__ = ["CaptureError", "CaptureStream", "capture_frames", "decode_frames", "read_capture", "LANES"]

LANES = (2, 4)


class CaptureError(ValueError):
    """A raw capture that does not match its configuration (the message names the file)."""


class CaptureStream:
    """The int16 words of a capture split over several .bin files, read by range (one chunk in
    memory at a time; a memory map would keep the whole capture resident)."""

    def __init__(self, paths: Sequence[str | os.PathLike]) -> None:
        self.files: list[tuple[Path, int, int]] = []   # (path, first word, words)
        total = 0
        for p in map(Path, paths):
            try:
                size = p.stat().st_size
            except OSError as exc:
                raise CaptureError(f"{p}: cannot read the capture ({exc.strerror or exc})") from None
            if size % 2:
                raise CaptureError(f"{p}: {size} bytes is not a whole number of int16 words")
            self.files.append((p, total, size // 2))
            total += size // 2
        self.n_words = total

    def take(self, start: int, count: int) -> np.ndarray:
        """`count` words from word `start` on, across file boundaries."""
        parts = []
        for p, off, n in self.files:
            lo, hi = max(start, off), min(start + count, off + n)
            if lo < hi:
                try:
                    parts.append(np.fromfile(p, dtype="<i2", count=hi - lo, offset=2 * (lo - off)))
                except OSError as exc:
                    raise CaptureError(f"{p}: cannot read the capture ({exc.strerror or exc})") from None
        return np.concatenate(parts) if parts else np.zeros(0, "<i2")


def capture_frames(n_words: int, cap: TiCapture, where: str) -> int:
    """Frames in a stream of n_words; raises CaptureError unless it is a whole number of frames."""
    per = cap.words_per_frame
    if n_words == 0 or n_words % per:
        raise CaptureError(f"{where}: {n_words * 2} bytes is not a whole number of frames of {per * 2} bytes "
                           f"({cap.samples} samples x {cap.n_rx} RX x {len(cap.chirp_tx)} chirps x {cap.n_loops} "
                           f"loops x 4 bytes, from {cap.source}); is the configuration the capture's?")
    frames = n_words // per
    if cap.n_frames and frames > cap.n_frames:
        raise CaptureError(f"{where}: holds {frames} frames, but {cap.source} configures {cap.n_frames}")
    return frames


def decode_frames(words: np.ndarray, cap: TiCapture, lanes: int = 2) -> np.ndarray:
    """int16 (frames, loops, chirps, rx, samples, 2 = I/Q) from a whole-frames word stream."""
    if lanes not in LANES:
        raise ConfigError(f"--lanes must be one of {LANES}, got {lanes}")
    n_f = len(words) // cap.words_per_frame
    chirps = n_f * cap.n_loops * len(cap.chirp_tx)
    if lanes == 2:
        if cap.samples % 2:
            raise CaptureError(f"{cap.source}: the 2-lane layout pairs samples; {cap.samples} samples a chirp is odd")
        g = words.reshape(chirps, cap.n_rx, cap.samples // 2, 4)      # I_a I_b Q_a Q_b
        i = g[..., 0:2].reshape(chirps, cap.n_rx, cap.samples)
        q = g[..., 2:4].reshape(chirps, cap.n_rx, cap.samples)
    else:
        if cap.n_rx != 4:
            raise CaptureError(f"{cap.source}: the 4-lane layout carries 4 RX, the configuration enables {cap.n_rx}")
        g = words.reshape(chirps, cap.samples, 2, 4)                  # I of RX0..3, Q of RX0..3
        i = g[:, :, 0, :].transpose(0, 2, 1)
        q = g[:, :, 1, :].transpose(0, 2, 1)
    iq = np.stack([i, q], axis=-1).astype(np.int16, copy=False)
    return np.ascontiguousarray(iq.reshape(n_f, cap.n_loops, len(cap.chirp_tx), cap.n_rx, cap.samples, 2))


def read_capture(paths: Sequence[str | os.PathLike], cap: TiCapture, lanes: int = 2) -> np.ndarray:
    """Decode the .bin files of one capture (in order) with its configuration."""
    cap.check_decodable()
    stream = CaptureStream(paths)
    where = ", ".join(str(p) for p in paths)
    capture_frames(stream.n_words, cap, where)
    return decode_frames(stream.take(0, stream.n_words), cap, lanes)
