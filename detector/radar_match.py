"""Whether a detector fits the drives it meets: the same radar profile and the same grid.

A detector learns the images of one radar on one grid. The radar profile of its training data
and its BEV grid live in its config (detector/config.py, `radar_profile`, `bev_resolution`,
`x_max`, `y_half`; a config without a profile is the paper radar's). A drive's radar is the
profile the build stored in the drive row (drives.meta["radar_profile"], autolabel/buildup.py),
so the check needs no drive folder; a row built before that falls back to the drive's
drive.json, and to the paper radar when the folder is gone. The drive's grid is the build's
(drives.meta["build_options"]["resolution_m"] through radar.formats.grids); rows without it
are checked by the input shape alone (detector.dataset.check_input).

Profiles are compared with RadarProfile.same_radar (the name may differ); Cartesian formats
compare the BEV grid, polar formats the polar grid (a polar image does not depend on the BEV
resolution it was built at). Every refusal is one line that names both sides.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from sqlalchemy import select
from sqlalchemy.orm import Session

from db.models import Drive
from detector.config import DetectorConfig
from radar.formats import grids
from radar.grid import BEVGrid, PolarGrid
from radar.profile import ProfileError, RadarProfile, paper_profile
from store.drive import open_drive

__all__ = ["DriveRadar", "describe_profile", "describe_grid", "drive_radars", "drive_radar_of_meta",
           "check_radar", "check_drives", "common_radar"]


@dataclass(frozen=True)
class DriveRadar:
    """The radar and the build grid of one drive, as the detector compares them."""

    drive: str
    profile: RadarProfile
    resolution_m: float | None      # the build's BEV metres per pixel (None: not recorded)
    source: str                     # "drive row", "drive.json" or "assumed (paper radar)"


def describe_profile(p: RadarProfile) -> str:
    """`name (0.15 m range bins, 32 elements)`: what a refusal names of a profile."""
    return f"{p.name} ({p.range_resolution_m:.4g} m range bins, {len(p.elements)} elements)"


def describe_grid(g: BEVGrid | PolarGrid) -> str:
    if isinstance(g, BEVGrid):
        return f"BEV {g.resolution:g} m/px over x 0..{g.x_max:g} m, y +-{g.y_half:g} m ({g.rows} x {g.cols})"
    return f"polar {g.n_range} x {g.n_azimuth} ({g.range_resolution:.4g} m range bins)"


def drive_radar_of_meta(name: str, meta: Mapping[str, Any] | None, source_path: str | None) -> DriveRadar:
    """A drive row's radar: its stored profile, else its drive.json's, else the paper radar."""
    meta = meta if isinstance(meta, Mapping) else {}
    res = (meta.get("build_options") or {}).get("resolution_m")
    resolution = float(res) if res is not None else None
    stored = meta.get("radar_profile")
    if isinstance(stored, Mapping):
        try:
            return DriveRadar(name, RadarProfile.from_dict(stored), resolution, "drive row")
        except ProfileError as exc:
            raise ValueError(f"drive {name}: the radar profile stored in its DB row is malformed ({exc}); "
                             "rebuild the drive") from None
    if source_path:
        try:
            return DriveRadar(name, open_drive(source_path).radar_profile, resolution, "drive.json")
        except (OSError, ValueError):
            pass   # the folder moved or went: a row built before profiles were stored is the paper radar's
    return DriveRadar(name, paper_profile(), resolution, "assumed (paper radar)")


def drive_radars(session: Session, drive_ids: Iterable[int] | None = None) -> dict[int, DriveRadar]:
    """DriveRadar by drive id, of the given drives (None: all)."""
    q = select(Drive.id, Drive.name, Drive.meta, Drive.source_path)
    if drive_ids is not None:
        q = q.where(Drive.id.in_(sorted({int(i) for i in drive_ids})))
    return {int(i): drive_radar_of_meta(n, m, src) for i, n, m, src in session.execute(q)}


def check_radar(cfg: DetectorConfig, radar: DriveRadar | RadarProfile, model: str, data: str = "") -> None:
    """Refuse a detector whose radar profile or grid differs from a drive's (or a frame's profile).

    `model` names the checkpoint, `data` the drive or frame (default: the DriveRadar's drive)."""
    if isinstance(radar, RadarProfile):
        radar = DriveRadar(data or "the frame", radar, None, "frame")
    data = data or f"drive {radar.drive}"
    mine = cfg.radar()
    if not mine.same_radar(radar.profile):
        raise ValueError(f"{model} was trained for the radar {describe_profile(mine)}, but {data} was recorded "
                         f"by {describe_profile(radar.profile)}: train a detector on this radar's drives")
    if radar.resolution_m is None or cfg.data_format == "lidar-bev":
        return
    bev, polar = grids(radar.resolution_m, radar.profile)
    want, got = (cfg.polar_grid(), polar) if cfg.is_polar else (cfg.bev_grid(), bev)
    if not _same_grid(want, got):
        raise ValueError(f"{model} was trained on the {describe_grid(want)} grid, but {data} was built on the "
                         f"{describe_grid(got)} grid: rebuild it with that grid or train on this one")


def _same_grid(a: BEVGrid | PolarGrid, b: BEVGrid | PolarGrid) -> bool:
    if isinstance(a, BEVGrid) and isinstance(b, BEVGrid):
        return all(math.isclose(x, y, rel_tol=1e-9) for x, y in
                   ((a.resolution, b.resolution), (a.x_max, b.x_max), (a.y_half, b.y_half)))
    if isinstance(a, PolarGrid) and isinstance(b, PolarGrid):
        return a.shape == b.shape and math.isclose(a.range_resolution, b.range_resolution, rel_tol=1e-6)
    return False


def check_drives(cfg: DetectorConfig, radars: Iterable[DriveRadar], model: str) -> None:
    """check_radar for every drive (the first mismatch is reported)."""
    for r in radars:
        check_radar(cfg, r, model)


def common_radar(radars: Iterable[DriveRadar], what: str) -> DriveRadar:
    """The one radar of a set of drives (training data must come from one radar and one grid)."""
    radars = list(radars)
    if not radars:
        raise ValueError(f"{what}: no drive")
    first = radars[0]
    for r in radars[1:]:
        if not first.profile.same_radar(r.profile):
            raise ValueError(f"{what} mixes radars: drive {first.drive} is {describe_profile(first.profile)}, "
                             f"drive {r.drive} is {describe_profile(r.profile)}; train one detector per radar")
        if first.resolution_m is not None and r.resolution_m is not None and first.resolution_m != r.resolution_m:
            raise ValueError(f"{what} mixes BEV grids: drive {first.drive} was built at {first.resolution_m:g} m/px, "
                             f"drive {r.drive} at {r.resolution_m:g} m/px")
    return first
