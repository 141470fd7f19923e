"""Road geometry: a tangent-continuous chain of straight and circular pieces, indexed by the
arc length s of its centre line, with lateral offset d (positive to the left of travel in +s).

Everything that lies along a road (lanes, barriers, parked cars, walls) is placed in (s, d)
and mapped to the world here, so a curved highway and a straight street share one code path.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Piece:
    s0: float
    length: float
    x0: float
    y0: float
    h0: float          # heading at s0
    kappa: float       # curvature (1/m), 0 for straight, > 0 turning left


class Path:
    """A chain of pieces starting at (x0, y0) with heading h0 at arc length s_start."""

    def __init__(self, x0: float = 0.0, y0: float = 0.0, h0: float = 0.0, s_start: float = 0.0):
        self.pieces: list[Piece] = []
        self._end = (x0, y0, h0, s_start)
        self._s0 = np.zeros(0)

    @property
    def s_start(self) -> float:
        return self.pieces[0].s0 if self.pieces else self._end[3]

    @property
    def s_end(self) -> float:
        return self._end[3]

    def append(self, length: float, kappa: float = 0.0) -> "Path":
        """Add a piece of `length` metres with constant curvature `kappa`."""
        if length <= 0:
            return self
        x0, y0, h0, s0 = self._end
        self.pieces.append(Piece(s0, float(length), x0, y0, h0, float(kappa)))
        x1, y1, h1 = self._eval_piece(self.pieces[-1], np.array([s0 + length]))
        self._end = (float(x1[0]), float(y1[0]), float(h1[0]), s0 + length)
        self._s0 = np.array([p.s0 for p in self.pieces])
        self._arr = np.array([[p.s0, p.x0, p.y0, p.h0, p.kappa] for p in self.pieces])
        return self

    @staticmethod
    def _eval_piece(p: Piece, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        u = s - p.s0
        h = p.h0 + p.kappa * u
        if abs(p.kappa) < 1e-12:
            return p.x0 + u * math.cos(p.h0), p.y0 + u * math.sin(p.h0), h
        return (p.x0 + (np.sin(h) - math.sin(p.h0)) / p.kappa,
                p.y0 - (np.cos(h) - math.cos(p.h0)) / p.kappa, h)

    def frame(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Centre-line x, y, heading and curvature at arc lengths s (extrapolated straight
        beyond both ends)."""
        s = np.asarray(s, dtype=np.float64)
        idx = np.clip(np.searchsorted(self._s0, s, side="right") - 1, 0, len(self.pieces) - 1)
        a = self._arr[idx]
        s0, x0, y0, h0, k = a[..., 0], a[..., 1], a[..., 2], a[..., 3], a[..., 4]
        # Beyond the ends the road continues straight along its end tangents.
        before = s < self.s_start
        after = s > self.s_end
        k = np.where(before | after, 0.0, k)
        if np.any(after):
            xe, ye, he, se = self._end
            s0 = np.where(after, se, s0)
            x0 = np.where(after, xe, x0)
            y0 = np.where(after, ye, y0)
            h0 = np.where(after, he, h0)
        u = s - s0
        h = h0 + k * u
        straight = np.abs(k) < 1e-12
        ks = np.where(straight, 1.0, k)
        x = np.where(straight, x0 + u * np.cos(h0), x0 + (np.sin(h) - np.sin(h0)) / ks)
        y = np.where(straight, y0 + u * np.sin(h0), y0 - (np.cos(h) - np.cos(h0)) / ks)
        return x, y, h, k

    def point(self, s: np.ndarray | float, d: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World x, y and the road heading at (s, d)."""
        x, y, h, _ = self.frame(s)
        d = np.asarray(d, dtype=np.float64)
        return x - d * np.sin(h), y + d * np.cos(h), h

    def project(self, x: float, y: float, s_guess: float, iters: int = 4) -> tuple[float, float]:
        """(s, d) of a world point near the road (Newton steps from s_guess)."""
        s = float(s_guess)
        for _ in range(iters):
            px, py, h, _ = (float(v) for v in self.frame(s))
            ds = (x - px) * math.cos(h) + (y - py) * math.sin(h)
            s += ds
            if abs(ds) < 1e-6:
                break
        px, py, h, _ = (float(v) for v in self.frame(s))
        return s, -(x - px) * math.sin(h) + (y - py) * math.cos(h)
