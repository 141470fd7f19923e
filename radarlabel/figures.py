"""Pictures for people: the four radar formats of a frame, overlays, and the docs' PNGs.

Kept out of the library packages so that matplotlib is only imported when a picture is asked for.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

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


def draw_format(ax, img, fmt: str, boxes: np.ndarray | None = None,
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
            from detector.boxes import box_corners

            for poly in box_corners(np.asarray(boxes)[:, :5]):
                p = np.vstack([poly, poly[:1]])
                ax.plot(p[:, 1], p[:, 0], color=box_color, lw=0.8)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
    ax.set_title(FORMAT_TITLES.get(fmt, fmt), fontsize=9)


def four_formats_png(images: dict, out: str | os.PathLike, title: str = "", truth_boxes: np.ndarray | None = None) -> Path:
    """One PNG with the four formats of a frame side by side (written atomically)."""
    plt = _mpl()
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.2), gridspec_kw={"width_ratios": [1, 1.6, 1, 1.6]})
    for ax, fmt in zip(axes, ("data-fft", "img-fft", "data-music", "img-music")):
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
    for (label, images, boxes), axrow in zip(rows, axes):
        for ax, fmt in zip(axrow, ("data-fft", "img-fft", "data-music", "img-music")):
            draw_format(ax, images[fmt], fmt, boxes=boxes if fmt.startswith("img") else None)
        axrow[0].annotate(label, xy=(-0.32, 0.5), xycoords="axes fraction", rotation=90,
                          va="center", ha="center", fontsize=13, weight="bold")
    fig.tight_layout()
    return _save(fig, out)


def _save(fig, out) -> Path:
    plt = _mpl()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, out)
    return out
