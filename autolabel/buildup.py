"""Dataset buildup of one drive (paper Sec. 3.2 and 3.4): from a drive folder to DB frames.

This module computes and writes array files only; it never opens the DB, so any worker (a Dask
worker on another machine included) runs it. Every DB write is the client's, in
autolabel.build_commit. Stages (docs/buildup.md):
1. `compute_plan` (per drive): validate the drive (store.drive.validate_drive) and leave out what
   is damaged (autolabel.inputs); spatial calibration from the calibration sequence
   (autolabel.calibration) unless a manual one is stored; the scan geometry and the re-packing
   cut (autolabel.repack); the clock offset (autolabel.sync) unless a manual one is stored;
   pairing and 2 Hz downsampling (autolabel.pairing). What the DB knew of the drive comes in as a
   `StoredDrive`; a drive that cannot be built raises `PlanFailure`. The client then upserts the
   drive row (state 'building') and leaves out the frames that are already stored with valid
   checksums and the same derivation (build_commit.commit_plan).
2. `build_frames` (per batch of frames): per kept pair, the four radar formats
   (radar.formats.compute_all) and the re-packed sweep in the radar frame, written atomically to
   the data folder (store.data_folder); returns the frame rows.
3. build_commit.commit_frames: one transaction per batch of rows, so a frame row only ever
   appears with all its arrays on disk. A frame that existed and whose geometry moved (new
   calibration, or another radar frame after a new offset) loses its pending auto boxes (the
   auto-labeller redoes them) and, if a human worked on it, is flagged for a second look.
4. build_commit.finish_drive: state 'built' (or 'failed' with the reason).

The pipeline never reads simulator truth (autolabel/truth_import.py is separate evaluation
support, called by the CLI after a drive is built).
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, NoReturn

import numpy as np

from autolabel.calibration import CalibrationConfig, calibrate, manual_transform, nominal_mounts, nominal_radar_lidar
from autolabel.inputs import DriveInputs, open_inputs
from autolabel.pairing import Pair, downsample_step, pair_frames, repacked_times
from autolabel.repack import RawSweep, ScanGeometry, cut_and_reference, repack_pair, scan_geometry
from autolabel.sync import CONFIDENT, SyncConfig, sync_drive
from geometry.frames import apply, invert
from radar.formats import compute_all
from radar.grid import BEVGrid
from radar.profile import RadarProfile
from store.checksum import sha256_file
from store.data_folder import (
    FORMAT_OF_KIND,
    RADAR_KINDS,
    frame_relpath,
    npy_bytes,
    npz_bytes,
    prepare_drive_dir,
    radar_array,
    sweep_arrays,
    write_atomic,
)
from store.drive import validate_drive

DERIVED_VERSION = 1   # bump when the content of the derived arrays changes
ESTIMATOR_VERSION = 1  # bump when calibration or sync change their results


@dataclass(frozen=True)
class BuildOptions:
    rate_hz: float = 2.0              # kept frames per second (paper: 10 Hz pairs -> 2 Hz)
    resolution_m: float = 0.25        # BEV grid of img-fft / img-music
    sweep_margin_m: float = 10.0      # sweep points kept this far around the BEV area (radar frame)
    max_pair_dt_s: float = 0.012      # radar frame must lie this close to the sweep's reference time
                                      # (or half a frame period for slower radars: pair_tolerance)
    calibration: CalibrationConfig = CalibrationConfig()
    sync: SyncConfig = SyncConfig()

    def estimators(self) -> str:
        """Key of the calibration and sync settings: stored estimates are reused while it holds."""
        payload = {"calibration": asdict(self.calibration), "sync": asdict(self.sync), "v": ESTIMATOR_VERSION}
        return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def derivation(self) -> dict:
        return {"rate_hz": self.rate_hz, "resolution_m": self.resolution_m, "sweep_margin_m": self.sweep_margin_m,
                "version": DERIVED_VERSION}


@dataclass
class DrivePlan:
    """What stage 1 decided for a drive: small and picklable (it travels to worker processes)."""

    name: str
    source: str
    data_dir: str
    drive_id: int
    problems: list                    # store.drive.Problem, so workers need not re-validate
    T_radar_lidar: np.ndarray
    geometry: ScanGeometry
    cut_azimuth: float
    ref_azimuth: float
    offset_s: float
    derivation: str
    derivation_changed: bool
    pairs: list[Pair]                 # all kept pairs
    todo: list[Pair]                  # the ones to (re)build
    existing: dict[int, dict]         # index -> {id, radar_t} of frames stored before this run
    notes: list[str] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    options: BuildOptions = field(default_factory=BuildOptions)


# ----------------------------------------------------------------------------- helpers
def drive_name_of(path: str | Path) -> str:
    return Path(path).resolve().name


def _fingerprint(path: Path) -> str:
    return sha256_file(path / "drive.json")


def _derivation_key(T: np.ndarray, cut: float, ref: float, options: BuildOptions) -> str:
    payload = {"T": np.round(np.asarray(T, dtype=np.float64), 9).tolist(), "cut": round(cut, 9),
               "ref": round(ref, 9), **options.derivation()}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _T_key(T: np.ndarray) -> str:
    return hashlib.sha256(json.dumps(np.round(np.asarray(T, dtype=np.float64), 9).tolist()).encode()).hexdigest()[:16]


def _range_doppler_s(profile: RadarProfile) -> float:
    """f_c / S: FMCW range-Doppler coupling, r_apparent = r + rdot * this."""
    return profile.carrier_hz / profile.slope_hz_per_s


class _SweepCache:
    """Raw sweeps by number, a few at a time (re-packing reads each twice)."""

    def __init__(self, inputs: DriveInputs, size: int = 6):
        self.inputs = inputs
        self.size = size
        self._d: dict[int, RawSweep] = {}

    def __call__(self, j: int) -> RawSweep:
        if j not in self._d:
            if len(self._d) >= self.size:
                self._d.pop(next(iter(self._d)))
            self._d[j] = RawSweep.from_recorded(self.inputs.drive.read_sweep(j))
        return self._d[j]


def _problem_summary(problems: list) -> list[str]:
    return [str(p) for p in problems][:50]


# ----------------------------------------------------------------------------- stage 1
_NOT_CONFIDENT = ("clock offset not confident (confidence {:.2f} < " + str(CONFIDENT) + "): "
                  "check it, or set one with `radarlabel drive set-offset`; if the clocks may differ by "
                  "more than the +-{:g} s searched, widen --sync-window-s")


def window_edge_note(sync_info: dict) -> str | None:
    """The note for a clock offset found at the edge of its search window (autolabel.sync's
    at_edge), from the sync summary a build stores (SyncResult.to_dict()); None otherwise."""
    if not sync_info.get("at_edge"):
        return None
    return (f"clock offset {float(sync_info['offset_s']) * 1e3:+.1f} ms is at the edge of the "
            f"+-{float(sync_info['window_s']):g} s search window: widen it with --sync-window-s "
            "(or set one with `radarlabel drive set-offset`)")


class PlanFailure(ValueError):
    """A drive that cannot be built, raised where it is planned (maybe a worker, which has no DB):
    the caller records the 'failed' state on the drive's row when `keep_row` or the row exists."""

    def __init__(self, name: str, msg: str, path: str, rig_id: str | None, keep_row: bool) -> None:
        super().__init__(f"{name}: {msg}")
        self.name, self.msg, self.path, self.rig_id, self.keep_row = name, msg, path, rig_id, keep_row

    def __reduce__(self) -> tuple:   # travels back from a Dask worker intact
        return (PlanFailure, (self.name, self.msg, self.path, self.rig_id, self.keep_row))


@dataclass
class StoredDrive:
    """What the DB knows about a drive before it is planned: the row's overrides and estimates
    (None for a new drive) and its id. Read by the DB writer and handed to the planner."""

    name: str
    stored: dict | None
    drive_id: int | None


@dataclass
class PlannedDrive:
    """Stage 1's computed result, before any DB write (small and picklable)."""

    name: str
    path: str
    rig_id: str | None
    data_dir: str
    meta_out: dict
    fields: dict[str, Any]
    problems: list
    T: np.ndarray
    geometry: ScanGeometry
    cut: float
    ref: float
    offset: float
    derivation: str
    derivation_changed: bool
    pairs: list[Pair]
    notes: list[str]
    calib_info: dict
    sync_info: dict
    options: BuildOptions


@dataclass
class _Planning:
    """What stage 1 knows about a drive while it plans it: the recording, the stored row's
    overrides and estimates, and the notes gathered so far."""

    path: Path
    name: str
    options: BuildOptions
    say: Callable[[str], None]
    problems: list
    inputs: DriveInputs
    stored: dict | None          # the drive row's overrides and estimates, None for a new drive
    drive_id_known: int | None
    notes: list[str]

    @property
    def meta(self) -> dict:
        return self.inputs.meta

    @property
    def old(self) -> dict:
        """drives.meta of the last build ({} for a new drive)."""
        return self.stored["meta"] if self.stored else {}

    @property
    def reuse(self) -> bool:
        """Estimates of an earlier build of the same recording with the same settings are reused
        (calibration and sync are deterministic; a re-run only has to check the frames)."""
        old = self.old
        return bool(old) and old.get("fingerprint") == _fingerprint(self.path) \
            and old.get("estimators") == self.options.estimators()

    def fail(self, msg: str, keep_row: bool) -> NoReturn:
        """Give up on the drive; the DB writer records it (record_plan_failure)."""
        raise PlanFailure(self.name, msg, str(self.path), self.inputs.rig_id,
                          keep_row or self.drive_id_known is not None)


def compute_plan(path: str | Path, known: StoredDrive, data_root: str | Path, options: BuildOptions = BuildOptions(),
                 log: Callable[[str], None] | None = None) -> PlannedDrive:
    """Stage 1 without the DB (it runs on a worker): validate, calibrate, sync, pair. Raises
    PlanFailure (or FileNotFoundError for a drive that cannot be opened at all)."""
    path = Path(path).resolve()
    problems = validate_drive(path)
    inputs = open_inputs(path, problems)   # raises for an unreadable drive as a whole
    pl = _Planning(path, known.name, options, log or (lambda m: None), problems, inputs, known.stored,
                   known.drive_id, [str(p) for p in problems if not p.fatal])
    step = downsample_step(float(pl.meta.get("lidar", {}).get("rate_hz", 10.0)), options.rate_hz)
    T, calib_info, calib_fields = _calibration(pl)
    geometry, cut, ref, clearance = _scan_cut(pl, T)
    period = 1.0 / float(pl.meta.get("lidar", {}).get("rate_hz", 10.0))
    ref_times = repacked_times(pl.inputs.drive.t_start(), geometry, cut, ref, period)
    offset, sync_info, sync_fields = _clock_offset(pl, T, geometry, cut, ref, ref_times)
    pairs = _pairs(pl, ref_times, offset, step)
    data_dir = prepare_drive_dir(Path(data_root), pl.name, str(pl.path))
    derivation = _derivation_key(T, cut, ref, options)
    derivation_changed = bool(pl.old) and pl.old.get("derivation") != derivation
    meta_out = {"data_root": str(Path(data_root).resolve()), "derivation": derivation,
                "options": options.derivation(), "fingerprint": _fingerprint(pl.path), "step": step,
                "build_options": {"rate_hz": options.rate_hz, "resolution_m": options.resolution_m,
                                  "sweep_margin_m": options.sweep_margin_m, "sync_window_s": options.sync.window_s},
                "scan": geometry.as_dict(), "cut_azimuth": cut, "ref_azimuth": ref, "cut_clearance": clearance,
                "T_radar_lidar": np.asarray(T).tolist(), "calibration": calib_info, "sync": sync_info,
                "radar_profile": pl.inputs.drive.radar_profile.as_dict(),
                "estimators": options.estimators(),
                "T_radar_lidar_estimate": (np.asarray(T).tolist() if calib_info.get("source") == "estimate"
                                           else pl.old.get("T_radar_lidar_estimate")),
                "frames_planned": len(pairs), "notes": pl.notes[:50]}
    return PlannedDrive(pl.name, str(pl.path), pl.inputs.rig_id, str(data_dir), meta_out,
                        {**calib_fields, **sync_fields}, pl.problems, np.asarray(T), geometry, cut, ref, offset,
                        derivation, derivation_changed, pairs, pl.notes, calib_info, sync_info, options)


def _calibration(pl: _Planning) -> tuple[np.ndarray, dict, dict[str, Any]]:
    """T_radar_lidar: the manual one, else the last build's estimate, else the reflector fit.
    Returns (T, what drives.meta records, the drive row's calibration columns)."""
    manual = pl.stored["calibration"] if pl.stored else None
    old = pl.old
    if manual is not None:
        x, y, yaw = manual
        T = manual_transform(x, y, yaw, pl.meta)
        pl.say(f"{pl.name}: manual calibration x={manual[0]:.3f} y={manual[1]:.3f} "
               f"yaw={math.degrees(manual[2]):.3f} deg")
        return T, {"source": "manual", "x": manual[0], "y": manual[1], "yaw": manual[2]}, {}
    if pl.reuse and pl.stored and pl.stored["estimate_calib"] \
            and old.get("calibration", {}).get("source") == "estimate" and old.get("T_radar_lidar_estimate"):
        pl.say(f"{pl.name}: calibration reused from the last build")
        return np.asarray(old["T_radar_lidar_estimate"], dtype=np.float64), dict(old["calibration"]), {}
    calib = pl.inputs.calibration
    if calib is None:   # drive.json "calibration": "none" (a real drive recorded without one)
        try:
            T = nominal_radar_lidar(pl.meta)
        except ValueError as exc:
            pl.fail(str(exc), True)
        pl.say(f"{pl.name}: no calibration sequence: using the rig's nominal mounts "
               "(store a measured one with `radarlabel drive set-calibration`)")
        pl.notes.append("calibration: the rig's nominal mounts (the drive has no calibration sequence)")
        return T, {"source": "nominal"}, {}
    if calib.fatal:
        pl.fail(f"calibration sequence unusable ({calib.fatal[0]}); "
                "store a calibration with `radarlabel drive set-calibration`", True)
    try:
        res = calibrate(calib, pl.meta, pl.options.calibration)
    except ValueError as exc:
        pl.fail(str(exc), True)
    pl.say(f"{pl.name}: calibration from {res.n_inliers} reflectors, rms {res.rms_m * 100:.1f} cm")
    fields = {"calib_x": res.pose.x, "calib_y": res.pose.y, "calib_yaw": res.pose.yaw,
              "calib_residuals": res.to_dict(), "calib_n_reflectors": res.n_inliers}
    return res.T_radar_lidar, {"source": "estimate", **res.to_dict()}, fields


def _scan_cut(pl: _Planning, T: np.ndarray) -> tuple[ScanGeometry, float, float, float]:
    """The LiDAR's scan geometry, the re-packing cut and reference direction (and the cut's
    clearance from the radar's field of view)."""
    sweeps = pl.inputs.drive.usable_sweeps()
    if len(sweeps) < 2:
        pl.fail("fewer than two usable LiDAR sweeps", False)
    first = pl.inputs.drive.read_sweep(sweeps[0])
    n_cols = pl.meta.get("lidar", {}).get("columns_per_sweep")
    try:
        geometry = scan_geometry(first.points, first.column, int(n_cols) if n_cols else None)
        cut, ref, clearance = cut_and_reference(geometry, invert(T), BEVGrid(pl.options.resolution_m))
    except ValueError as exc:
        pl.fail(str(exc), False)
    return geometry, cut, ref, clearance


def _clock_offset(pl: _Planning, T: np.ndarray, geometry: ScanGeometry, cut: float, ref: float,
                  ref_times: dict[int, float]) -> tuple[float, dict, dict[str, Any]]:
    """t_radar - t_lidar: the manual one, else the last build's estimate (same calibration), else
    autolabel.sync's. Returns (offset, what drives.meta records, the row's clock columns)."""
    manual_off = pl.stored["offset"] if pl.stored else None
    old_sync = pl.old.get("sync", {})
    if manual_off is not None:
        offset = float(manual_off)
        pl.say(f"{pl.name}: manual clock offset {offset * 1e3:+.2f} ms")
        return offset, {"source": "manual", "offset_s": offset}, {}
    if pl.reuse and pl.stored and pl.stored["estimate_offset"] is not None \
            and old_sync.get("source") == "estimate" and old_sync.get("T_key") == _T_key(T):
        sync_info = dict(pl.old["sync"])
        edge = window_edge_note(sync_info)
        if edge:
            pl.notes.append(edge)
        elif not sync_info.get("confident", True):
            pl.notes.append(_NOT_CONFIDENT.format(sync_info.get("confidence", 0),
                                                  float(sync_info.get("window_s") or pl.options.sync.window_s)))
        pl.say(f"{pl.name}: clock offset reused from the last build")
        return float(pl.stored["estimate_offset"]), sync_info, {}
    raw = _SweepCache(pl.inputs)

    def sweep_points(j: int) -> tuple[np.ndarray, np.ndarray]:
        r = repack_pair(raw(j), raw(j + 1), geometry, cut, ref, (j, j + 1))
        return apply(T, r.points[:, :3].astype(np.float64)), r.t

    t_er, _ = nominal_mounts(pl.meta)
    drive = pl.inputs.drive
    res = sync_drive(sorted(ref_times), sweep_points, drive.radar_t, drive.read_radar, -float(t_er[2, 3]),
                     pl.options.sync, _range_doppler_s(drive.radar_profile), drive.radar_usable,
                     BEVGrid(pl.options.resolution_m), drive.radar_profile)
    edge = window_edge_note(res.to_dict()) or ""
    pl.say(f"{pl.name}: clock offset {res.offset_s * 1e3:+.2f} ms, confidence {res.confidence:.2f}"
           f"{'' if res.confident else ' (NOT confident)'}{'; ' + edge if edge else ''}")
    if edge:
        pl.notes.append(edge)
    elif not res.confident:
        pl.notes.append(_NOT_CONFIDENT.format(res.confidence, res.window_s))
    return (res.offset_s, {"source": "estimate", "T_key": _T_key(T), **res.to_dict()},
            {"clock_offset_s": res.offset_s, "clock_offset_confidence": res.confidence})


def pair_tolerance(max_pair_dt_s: float, frame_period_s: float) -> float:
    """How far a radar frame may lie from its sweep's reference time: `max_pair_dt_s`, or half a
    frame period (plus 2 ms of timing jitter) for radars too slow to always have a frame that
    close: the nearest frame is then up to half a period away. 12 ms at the paper's 50 Hz."""
    return max(float(max_pair_dt_s), 0.5 * float(frame_period_s) + 0.002)


def _pairs(pl: _Planning, ref_times: dict[int, float], offset: float, step: int) -> list[Pair]:
    """Radar frame <-> re-packed sweep pairs, downsampled to the kept rate."""
    drive = pl.inputs.drive
    period = drive.radar_profile.frame_period_s
    max_dt = pair_tolerance(pl.options.max_pair_dt_s, period)
    pairs, pair_notes = pair_frames(ref_times, drive.radar_t, drive.radar_usable, offset, step, max_dt)
    if max_dt > pl.options.max_pair_dt_s:
        pl.notes.append(f"radar frame period {period * 1e3:.0f} ms: a sweep's reference time and its radar frame "
                        f"may be up to {max_dt * 1e3:.0f} ms apart (a target at 15 m/s moves "
                        f"{15.0 * max_dt:.2f} m in that time)")
    pl.notes.extend(pair_notes)
    if not pairs:
        pl.fail("no frame could be paired (" + "; ".join(pair_notes[:3]) + ")", False)
    return pairs


# ----------------------------------------------------------------------------- stage 2
_INPUTS: dict[str, DriveInputs] = {}


def _inputs_for(plan: DrivePlan) -> DriveInputs:
    """Open a drive once per process (workers build many chunks of one drive)."""
    key = plan.source
    if key not in _INPUTS:
        if len(_INPUTS) > 2:
            _INPUTS.clear()
        _INPUTS[key] = open_inputs(plan.source, plan.problems)
    return _INPUTS[key]


def frame_arrays(plan: DrivePlan, pair: Pair, inputs: DriveInputs | None = None,
                 raw: Callable[[int], RawSweep] | None = None) -> dict[str, Any]:
    """The five arrays of one kept pair (not written): four radar formats, the sweep."""
    inputs = inputs or _inputs_for(plan)
    raw = raw or (lambda j: RawSweep.from_recorded(inputs.drive.read_sweep(j)))
    images = compute_all(inputs.drive.read_radar(pair.radar_index), plan.options.resolution_m,
                         profile=inputs.drive.radar_profile)
    out: dict[str, Any] = {k: radar_array(k, images[FORMAT_OF_KIND[k]].image) for k in RADAR_KINDS}
    rp = repack_pair(raw(pair.sweep), raw(pair.sweep + 1), plan.geometry, plan.cut_azimuth, plan.ref_azimuth,
                     (pair.sweep, pair.sweep + 1))
    pts = rp.points.astype(np.float64)
    pts[:, :3] = apply(plan.T_radar_lidar, pts[:, :3])
    grid = BEVGrid(plan.options.resolution_m)
    m = plan.options.sweep_margin_m
    keep = (pts[:, 0] >= -m) & (pts[:, 0] <= grid.x_max + m) & (np.abs(pts[:, 1]) <= grid.y_half + m)
    out["sweep"] = sweep_arrays(pts[keep], rp.t[keep] - rp.t_ref, plan.T_radar_lidar, rp.t_ref,
                                (pair.sweep, pair.sweep + 1))
    return out


def build_frames(plan: DrivePlan, pairs: list[Pair]) -> list[dict]:
    """Compute and write the arrays of `pairs`; returns their frame rows (for commit_frames)."""
    inputs = _inputs_for(plan)
    cache = _SweepCache(inputs, size=4)
    rows = []
    for p in pairs:
        arrays = frame_arrays(plan, p, inputs, cache)
        row: dict[str, Any] = {"index": p.index, "radar_t": p.radar_t, "lidar_t": p.lidar_t,
                               "sweep_n_points": int(arrays["sweep"]["points"].shape[0])}
        for kind in (*RADAR_KINDS, "sweep"):
            rel = frame_relpath(p.index, kind)
            data = npz_bytes(arrays[kind]) if kind == "sweep" else npy_bytes(arrays[kind])
            row[f"{kind}_path"] = rel
            row[f"{kind}_sha256"] = write_atomic(Path(plan.data_dir) / rel, data)
        rows.append(row)
    return rows


__all__ = ["BuildOptions", "DrivePlan", "PlannedDrive", "PlanFailure", "StoredDrive", "compute_plan", "build_frames",
           "frame_arrays", "drive_name_of", "window_edge_note", "pair_tolerance", "DERIVED_VERSION"]
