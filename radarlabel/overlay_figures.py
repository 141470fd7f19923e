"""The buildup's before/after overlay picture: LiDAR (radar frame) over the radar BEV image.

'Before' is what one gets without the buildup: the raw LiDAR sweep (its seam inside the radar's
view) moved into the radar frame with the nominal (CAD) mount, over the radar frame nearest to
the sweep's time as if both clocks agreed. 'After' is the built frame: the re-packed sweep with
the reflector calibration, over the radar frame paired after the clock-offset estimate. Truth
boxes (simulated drives only; oracle) are drawn thin to show where the vehicles really are.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.engine import Engine

from autolabel.calibration import nominal_mounts, nominal_radar_lidar
from autolabel.inputs import open_inputs
from autolabel.repack import RawSweep, ScanGeometry, reference_time, repack_pair
from db.engine import session_scope
from db.ingest import get_drive
from db.models import Frame
from geometry.frames import apply
from radar.formats import compute_format
from radarlabel.figures import _mpl, _outline, _save, display_window
from sim.truth import open_truth


def overlay_views(drive_path: str | Path, meta: dict, sweep_j: int, offset_s: float) -> dict:
    """Arrays of the before and after views of re-packed sweep j of a built drive."""
    inputs = open_inputs(drive_path)
    scan = meta["scan"]
    geom = ScanGeometry(int(scan["n_columns"]), float(scan["start_azimuth"]), int(scan["spin"]))
    cut, ref = float(meta["cut_azimuth"]), float(meta["ref_azimuth"])
    T = np.asarray(meta["T_radar_lidar"], dtype=np.float64)
    T_nom = nominal_radar_lidar(inputs.meta)
    a = RawSweep.from_recorded(inputs.drive.read_sweep(sweep_j))
    b = RawSweep.from_recorded(inputs.drive.read_sweep(sweep_j + 1))
    rp = repack_pair(a, b, geom, cut, ref, (sweep_j, sweep_j + 1))
    radar_t = inputs.drive.radar_t
    ok = np.flatnonzero(inputs.drive.radar_usable)

    def nearest(t: float) -> int:
        return int(ok[np.argmin(np.abs(radar_t[ok] - t))])

    period = b.t_start - a.t_start
    t_raw = reference_time(a, geom, ref, period)
    i_before, i_after = nearest(t_raw), nearest(rp.t_ref + offset_s)
    img_before = compute_format(inputs.drive.read_radar(i_before), "img-music", profile=inputs.drive.radar_profile)
    img_after = compute_format(inputs.drive.read_radar(i_after), "img-music", profile=inputs.drive.radar_profile)
    return {"before": {"points": apply(T_nom, a.points[:, :3].astype(np.float64)), "image": img_before,
                       "radar_t": float(radar_t[i_before]), "lidar_t": t_raw,
                       "seam": geom.start_azimuth, "T": T_nom},
            "after": {"points": apply(T, rp.points[:, :3].astype(np.float64)), "image": img_after,
                      "radar_t": float(radar_t[i_after]), "lidar_t": rp.t_ref, "seam": cut, "T": T}}


def _seam_line(ax: Any, T_radar_lidar: np.ndarray, azimuth: float, color: str) -> None:
    """The seam direction (LiDAR frame azimuth) drawn from the LiDAR origin in radar coordinates."""
    ray = np.array([[0.0, 0.0, 0.0], [80.0 * math.cos(azimuth), 80.0 * math.sin(azimuth), 0.0]])
    p = apply(T_radar_lidar, ray)
    ax.plot(p[:, 1], p[:, 0], color=color, lw=1.2, ls="--")


def _panel(ax: Any, v: dict, truth: np.ndarray | None, ground_z: float, title: str,
           window: tuple[float, ...] | None = None) -> None:
    img = v["image"]
    res = abs(img.x_m[0] - img.x_m[1])
    extent = (img.y_m[0] + res / 2, img.y_m[-1] - res / 2, img.x_m[-1] - res / 2, img.x_m[0] + res / 2)
    vmin, vmax = display_window(img.image)
    ax.imshow(img.image, origin="upper", extent=extent, vmin=vmin, vmax=vmax, cmap="gray")
    p = v["points"]
    m = (p[:, 2] > ground_z + 0.3) & (p[:, 2] < ground_z + 2.5) & (p[:, 0] > -2) & (p[:, 0] < 42) \
        & (np.abs(p[:, 1]) < 42)
    ax.scatter(p[m, 1], p[m, 0], s=0.6 if window is None else 2.0, c="#00d0ff", alpha=0.7, linewidths=0,
               label="LiDAR (non-ground)")
    if truth is not None and len(truth):
        _outline(ax, truth, "#ffd000", lw=0.9)
        ax.plot([], [], color="#ffd000", label="truth boxes")
    _seam_line(ax, v["T"], v["seam"], "#ff4040")
    ax.plot([], [], color="#ff4040", ls="--", label="LiDAR sweep seam")
    if window is not None:
        ax.set_ylim(window[0], window[1])
        ax.set_xlim(window[3], window[2])
    else:
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("y (m, + left)")
    ax.set_ylabel("x (m, radar boresight)")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="lower left", fontsize=8, markerscale=6 if window is None else 3)


def overlay_png(views: dict, out: str | Path, truth_before: np.ndarray | None = None,
                truth_after: np.ndarray | None = None, ground_z: float = -0.5, title: str = "",
                zoom: tuple[float, float, float, float] | None = None) -> Path:
    """Before | after panels: img-music with the non-ground LiDAR points, the seam, truth outlines.

    zoom: optional (x0, x1, y0, y1) window in metres (radar frame), drawn as a second row.
    """
    plt = _mpl()
    rows = 1 if zoom is None else 2
    height = 4.6 + (0 if zoom is None else 7.0 * (zoom[1] - zoom[0]) / max(zoom[3] - zoom[2], 1e-6))
    fig, axes = plt.subplots(rows, 2, figsize=(16, height + 0.8), squeeze=False,
                             gridspec_kw={"height_ratios": [1] if zoom is None else
                                          [4.6, 7.0 * (zoom[1] - zoom[0]) / max(zoom[3] - zoom[2], 1e-6)]})
    names = {"before": "before: raw sweep, nominal mount, clocks as recorded",
             "after": "after: re-packed sweep, reflector calibration, estimated offset"}
    for col, (key, truth) in enumerate(zip(("before", "after"), (truth_before, truth_after), strict=True)):
        v = views[key]
        _panel(axes[0][col], v, truth, ground_z,
               f"{names[key]}\nradar t={v['radar_t']:.3f} s, LiDAR t={v['lidar_t']:.3f} s")
        if zoom is not None:
            _panel(axes[1][col], v, truth, ground_z, f"{key}, zoom", window=zoom)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, out)


def buildup_overlay(engine: Engine, drive_name: str, out: str | Path, frame: int | None = None,
                    sweep: int | None = None, truth: bool = True, zoom: tuple[float, ...] | None = None) -> dict:
    """Draw the overlay of one frame (or re-packed sweep) of a built drive; returns what was drawn."""

    with session_scope(engine) as s:
        d = get_drive(s, drive_name)
        meta, source, offset = dict(d.meta or {}), d.source_path, d.effective_clock_offset_s or 0.0
        if sweep is None:
            idx = frame if frame is not None else s.scalar(select(Frame.index).where(Frame.drive_id == d.id)
                                                            .order_by(Frame.index))
            if idx is None:
                raise ValueError(f"drive {drive_name!r} has no frames")
            sweep = int(idx) * int(meta.get("step", 5))
    assert source is not None, f"drive {drive_name!r} has no recorded source folder"
    views = overlay_views(source, meta, int(sweep), offset)
    tb = ta = None
    if truth and (Path(source) / "truth" / "meta.json").is_file():
        tr = open_truth(source)
        tb = tr.boxes_at(views["before"]["radar_t"], clock="radar")["radar_box"]
        ta = tr.boxes_at(views["after"]["radar_t"], clock="radar")["radar_box"]

    t_er, _ = nominal_mounts(open_inputs(source).meta)
    path = overlay_png(views, out, tb, ta, ground_z=-float(t_er[2, 3]),
                       title=f"{drive_name}, re-packed sweep {sweep}: LiDAR over img-music",
                       zoom=zoom if zoom is None else (zoom[0], zoom[1], zoom[2], zoom[3]))
    return {"drive": drive_name, "sweep": int(sweep), "out": str(path),
            "before_radar_t": views["before"]["radar_t"], "after_radar_t": views["after"]["radar_t"]}


__all__ = ["overlay_views", "overlay_png", "buildup_overlay"]
