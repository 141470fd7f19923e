"""The two checks every consumer of a LiDAR sweep (P, >=3) makes, in their fast form.

A sweep has ~10^5 rows of 3 or 4 numbers. numpy reduces such a narrow array along its rows
(`np.isfinite(p[:, :3]).all(axis=1)`, `np.ptp(p[:, :3], axis=0)`) several times slower than
it reduces one column or the whole block, so the common case (every row finite) is one pass
over the block, and the extent is taken column by column. Same answers as the plain forms.
"""
from __future__ import annotations

import numpy as np

__all__ = ["non_finite_rows", "xyz_extent"]


def non_finite_rows(points: np.ndarray, ncols: int = 3) -> np.ndarray | None:
    """None when the first `ncols` columns of points (P, >=ncols) are all finite, else the
    (P,) mask of the rows that are finite there."""
    block = points[:, :ncols]
    if np.isfinite(block).all():
        return None
    return np.isfinite(block).all(axis=1)


def xyz_extent(points: np.ndarray) -> float:
    """The largest extent (max - min) of points (P >= 1, >=3) along x, y or z."""
    return max(float(points[:, k].max() - points[:, k].min()) for k in range(3))
