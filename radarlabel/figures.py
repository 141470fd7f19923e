"""Pictures for people: the four radar formats of a frame, overlays, and the docs' PNGs.

Kept out of the library packages so that matplotlib is only imported when a picture is asked for.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from geometry.boxes import box_corners
from radar.grid import BEVGrid
from store.atomic import atomic_replace

FORMAT_TITLES = {"data-fft": "data-fft (polar)", "img-fft": "img-fft (BEV)",
                 "data-music": "data-music (polar)", "img-music": "img-music (BEV)"}


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def display_window(image_db: np.ndarray, span_db: float = 45.0) -> tuple[float, float]:
    """Colour range for a radar image: from its median (the noise level) to `span_db` above it.

    The frame's 0 dB is usually the Tx leakage at the first range bins, some 70 dB above the
    noise, so a fixed window either hides the cars or the noise; this one shows both.
    """
    lo = float(np.median(image_db))
    return lo, min(0.0, lo + span_db)


def draw_format(ax: Any, img: Any, fmt: str, boxes: np.ndarray | None = None,
                box_color: str = "lime") -> None:
    """Draw one radar image with metric axes; polar formats show azimuth (deg) x range (m)."""
    vmin, vmax = display_window(img.image)
    if fmt.startswith("data-"):
        az = np.degrees(img.azimuth_rad)
        extent = (az[0], az[-1], img.range_m[0], img.range_m[-1])
        ax.imshow(img.image, origin="lower", aspect="auto", extent=extent, vmin=vmin, vmax=vmax, cmap="inferno")
        ax.set_xlabel("azimuth (deg, + left)")
        ax.set_ylabel("range (m)")
        ax.set_xlim(az[-1], az[0])  # left is positive azimuth, as seen from above
    else:
        res = abs(img.x_m[0] - img.x_m[1])
        extent = (img.y_m[0] + res / 2, img.y_m[-1] - res / 2, img.x_m[-1] - res / 2, img.x_m[0] + res / 2)
        ax.imshow(img.image, origin="upper", extent=extent, vmin=vmin, vmax=vmax, cmap="inferno")
        ax.set_xlabel("y (m, + left)")
        ax.set_ylabel("x (m, forward)")
        if boxes is not None and len(boxes):
            for poly in box_corners(np.asarray(boxes)[:, :5]):
                p = np.vstack([poly, poly[:1]])
                ax.plot(p[:, 1], p[:, 0], color=box_color, lw=0.8)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
    ax.set_title(FORMAT_TITLES.get(fmt, fmt), fontsize=9)


def four_formats_png(images: dict, out: str | os.PathLike, title: str = "",
                     truth_boxes: np.ndarray | None = None) -> Path:
    """One PNG with the four formats of a frame side by side (written atomically)."""
    plt = _mpl()
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.2), gridspec_kw={"width_ratios": [1, 1.6, 1, 1.6]})
    for ax, fmt in zip(axes, ("data-fft", "img-fft", "data-music", "img-music"), strict=True):
        draw_format(ax, images[fmt], fmt, boxes=truth_boxes if fmt.startswith("img") else None)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, out)


def scenes_grid_png(rows: list[tuple[str, dict, np.ndarray | None]], out: str | os.PathLike) -> Path:
    """A grid: one row per scene type, the four formats across."""
    plt = _mpl()
    fig, axes = plt.subplots(len(rows), 4, figsize=(18, 4.0 * len(rows)),
                             gridspec_kw={"width_ratios": [1, 1.6, 1, 1.6]}, squeeze=False)
    for (label, images, boxes), axrow in zip(rows, axes, strict=True):
        for ax, fmt in zip(axrow, ("data-fft", "img-fft", "data-music", "img-music"), strict=True):
            draw_format(ax, images[fmt], fmt, boxes=boxes if fmt.startswith("img") else None)
        axrow[0].annotate(label, xy=(-0.32, 0.5), xycoords="axes fraction", rotation=90,
                          va="center", ha="center", fontsize=13, weight="bold")
    fig.tight_layout()
    return _save(fig, out)


def _save(fig: Any, out: str | os.PathLike) -> Path:
    plt = _mpl()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.png")
    try:
        with atomic_replace(tmp, out):
            fig.savefig(tmp, dpi=90)
    finally:
        plt.close(fig)
    return out


def _outline(ax: Any, boxes: np.ndarray, color: str, lw: float = 1.0, ls: str = "-") -> None:
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, np.shape(boxes)[-1] if np.size(boxes) else 5)
    if len(b) == 0:
        return
    for poly in box_corners(b[:, :5]):
        p = np.vstack([poly, poly[:1]])
        ax.plot(p[:, 1], p[:, 0], color=color, lw=lw, ls=ls)


def autolabel_filter_png(images: dict, grid: BEVGrid, points_radar: np.ndarray, fused: np.ndarray,
                         kept: np.ndarray, auc: np.ndarray, out: str | os.PathLike, truth: np.ndarray | None = None,
                         title: str = "", threshold: str | None = None, filter_format: str = "img-fft",
                         scores: np.ndarray | None = None) -> Path:
    """Auto boxes before (top row) and after (bottom row) the false-positive filter, over the
    radar images in `images` ({format: dB image on `grid`}, the filter's format first) and the
    LiDAR sweep (last column, radar frame, same axes). Kept boxes green, dropped ones red, with
    their AUC on the filter's image; truth (radar-visible vehicles) thin cyan dashes when given."""
    plt = _mpl()
    fused = np.asarray(fused, dtype=np.float64).reshape(-1, 6)
    kept = np.asarray(kept, dtype=bool)
    extent = (grid.y_half, -grid.y_half, 0.0, grid.x_max)
    pts = np.asarray(points_radar)
    inside = (pts[:, 0] >= 0) & (pts[:, 0] < grid.x_max) & (np.abs(pts[:, 1]) < grid.y_half)
    pts = pts[inside]
    above = pts[:, 2] > np.percentile(pts[:, 2], 5) + 0.3 if len(pts) else np.zeros(0, bool)
    names = list(images)
    ncol = len(names) + 1
    fig, axes = plt.subplots(2, ncol, figsize=(6.4 * ncol, 7.6), squeeze=False)
    for r, label in enumerate(("before the filter", "after the filter")):
        show = np.ones(len(fused), bool) if r == 0 else kept
        for c in range(ncol):
            ax = axes[r, c]
            if c < len(names):
                img = images[names[c]]
                vmin, vmax = display_window(img)
                ax.imshow(img, origin="upper", extent=extent, vmin=vmin, vmax=vmax, cmap="inferno")
                ax.set_title(f"{names[c]}, auto boxes {label}", fontsize=10)
            else:
                ax.set_facecolor("black")
                ax.scatter(pts[~above, 1], pts[~above, 0], s=0.05, c="#555555", linewidths=0)
                ax.scatter(pts[above, 1], pts[above, 0], s=0.4, c="#eeeeee", linewidths=0)
                ax.set_title(f"LiDAR sweep (radar frame), auto boxes {label}", fontsize=10)
            if truth is not None:
                _outline(ax, truth, "cyan", 0.8, "--")
            _outline(ax, fused[show & kept], "lime", 1.4)
            if r == 0:
                _outline(ax, fused[~kept], "red", 1.2)
                if c == 0:
                    sc = fused[:, 5] if scores is None else np.asarray(scores)
                    for b, a, v in zip(fused[~kept], np.asarray(auc)[~kept], sc[~kept], strict=True):
                        if 0 <= b[0] < grid.x_max - 2.5 and abs(b[1]) < grid.y_half:
                            ax.text(b[1], b[0] + 2.2, f"{v:.2f} | {a:.3f}", color="red", fontsize=6, ha="center",
                                    clip_on=True)
            ax.set_xlim(extent[0], extent[1])
            ax.set_ylim(extent[2], extent[3])
            ax.set_xlabel("y (m, + left)")
            ax.set_ylabel("x (m, forward)")
            ax.set_aspect("equal")
    thr = f" ({threshold})" if threshold else ""
    fig.suptitle((title + "\n" if title else "") + "green: kept, red: dropped by the false-positive filter" + thr
                 + f"; red numbers: label score | AUC on {filter_format}; cyan dashed: truth (radar-visible)",
                 fontsize=10)
    fig.tight_layout()
    return _save(fig, out)
