"""Dataset buildup of one drive (paper Sec. 3.2 and 3.4): from a drive folder to DB frames.

Stages (docs/buildup.md):
1. `plan_drive` (serial per drive): validate the drive (store.drive.validate_drive) and leave
   out what is damaged (autolabel.inputs); spatial calibration from the calibration sequence
   (autolabel.calibration) unless a manual one is stored; the scan geometry and the re-packing
   cut (autolabel.repack); the clock offset (autolabel.sync) unless a manual one is stored;
   pairing and 2 Hz downsampling (autolabel.pairing). The drive row is upserted (state
   'building') and the frames that are already stored with valid checksums and the same
   derivation are left out of the work list.
2. `build_frames` (parallel, any process): per kept pair, the four radar formats
   (radar.formats.compute_all) and the re-packed sweep in the radar frame, written atomically to
   the data folder (store.data_folder); returns the frame rows. Nothing touches the DB here.
3. `commit_frames`: one transaction per batch of rows, so a frame row only ever appears with all
   its arrays on disk. A frame that existed and whose geometry moved (new calibration, or another
   radar frame after a new offset) loses its pending auto boxes (the auto-labeller redoes them)
   and, if a human worked on it, is flagged for a second look.
4. `finish_drive`: state 'built' (or 'failed' with the reason), notes about skipped frames.

The pipeline never reads simulator truth (autolabel/truth_import.py is separate evaluation
support, called by the CLI after a drive is built).
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, NoReturn, Sequence

import numpy as np
from sqlalchemy import select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from autolabel.calibration import CalibrationConfig, calibrate, manual_transform, nominal_mounts, nominal_radar_lidar
from autolabel.inputs import DriveInputs, open_inputs
from autolabel.pairing import Pair, downsample_step, pair_frames, repacked_times
from autolabel.repack import RawSweep, ScanGeometry, cut_and_reference, repack_pair, scan_geometry
from autolabel.sync import CONFIDENT, SyncConfig, sync_drive
from db.engine import run_write, session_scope
from db.ingest import flag_geometry_changed, replace_pending_auto_boxes, upsert_drive, upsert_frames
from db.models import Drive, Frame
from geometry.frames import apply, invert
from radar.formats import compute_all
from radar.grid import BEVGrid
from radar.profile import RadarProfile
from store.checksum import sha256_file, sha256_file_or_none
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
_KINDS = ("data_fft", "data_music", "img_fft", "img_music", "sweep")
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


@dataclass
class _Planning:
    """What stage 1 knows about a drive while it plans it: the recording, the stored row's
    overrides and estimates, and the notes gathered so far."""

    path: Path
    name: str
    engine: Engine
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
        """Give up on the drive: a 'failed' state on its row (when it has one or `keep_row`)."""
        if keep_row or self.drive_id_known is not None:
            run_write(self.engine, upsert_drive, self.name, rig_id=self.inputs.rig_id, source_path=str(self.path),
                      build_state="failed", build_error=msg)
        raise ValueError(f"{self.name}: {msg}")


def plan_drive(path: str | Path, engine: Engine, data_root: str | Path, options: BuildOptions = BuildOptions(),
               log: Callable[[str], None] | None = None) -> DrivePlan:
    """Validate, calibrate, sync and pair a drive; upsert its row; list the frames to build.

    Raises ValueError / FileNotFoundError with a one-line message when the drive cannot be built
    (then nothing of it is written, except a 'failed' state on a drive row that already existed
    or whose calibration failed, so a manual calibration can be stored for it).
    """
    pl = _start_planning(Path(path).resolve(), engine, options, log or (lambda m: None))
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
    drive_id, rows = run_write(engine, _upsert_building, pl, data_dir, meta_out, {**calib_fields, **sync_fields})
    existing = {int(r[1]): {"id": int(r[0]), "radar_t": r[2]} for r in rows}
    todo = _frames_to_build(pairs, {int(r[1]): r for r in rows}, Path(data_dir), derivation_changed)
    summary = {"drive": pl.name, "path": str(pl.path), "drive_id": drive_id, "frames_planned": len(pairs),
               "frames_to_build": len(todo), "calibration": calib_info, "sync": sync_info,
               "problems": len(pl.problems), "derivation_changed": derivation_changed}
    return DrivePlan(pl.name, str(pl.path), str(data_dir), drive_id, pl.problems, np.asarray(T), geometry, cut, ref,
                     offset, derivation, derivation_changed, pairs, todo, existing, pl.notes, summary, options)


def _start_planning(path: Path, engine: Engine, options: BuildOptions, say: Callable[[str], None]) -> _Planning:
    """Validate the drive folder, open what is usable, and read the stored drive row."""
    problems = validate_drive(path)
    inputs = open_inputs(path, problems)   # raises for an unreadable drive as a whole
    name = drive_name_of(path)
    with session_scope(engine) as s:
        row = s.scalar(select(Drive).where(Drive.name == name))
        stored = None
        drive_id_known = None
        if row is not None:
            if row.source_path and Path(row.source_path).resolve() != path:
                raise ValueError(f"drive name {name!r} is already used by {row.source_path}; "
                                 "rename the drive folder or remove the other drive first")
            stored = {"calibration": row.effective_calibration if row.override_calib_x is not None else None,
                      "offset": row.override_clock_offset_s, "meta": dict(row.meta or {}),
                      "estimate_offset": row.clock_offset_s, "estimate_conf": row.clock_offset_confidence,
                      "estimate_calib": row.calib_x is not None}
            drive_id_known = row.id
    notes = [str(p) for p in problems if not p.fatal]
    return _Planning(path, name, engine, options, say, problems, inputs, stored, drive_id_known, notes)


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


def _upsert_building(session: Session, pl: _Planning, data_dir: Path, meta_out: dict,
                     fields: dict[str, Any]) -> tuple[int, Sequence[Any]]:
    """Upsert the drive row (state 'building'); returns its id and its stored frames' paths and
    checksums."""
    d = upsert_drive(session, pl.name, rig_id=pl.inputs.rig_id, source_path=str(pl.path), data_dir=str(data_dir),
                     build_state="building", build_error=None, meta=meta_out, **fields)
    rows = session.execute(select(Frame.id, Frame.index, Frame.radar_t, Frame.lidar_t,
                                  *[getattr(Frame, f"{k}_path") for k in _KINDS],
                                  *[getattr(Frame, f"{k}_sha256") for k in _KINDS])
                           .where(Frame.drive_id == d.id)).all()
    return d.id, rows


def _frames_to_build(pairs: list[Pair], stored: dict[int, Any], data_dir: Path,
                     derivation_changed: bool) -> list[Pair]:
    """The pairs whose frame is not stored as it would be built now (same times, same derivation,
    every array on disk with its checksum)."""
    n = len(_KINDS)
    todo = []
    for p in pairs:
        r = stored.get(p.index)
        if r is not None and not derivation_changed and r[2] == p.radar_t and r[3] == p.lidar_t \
                and all(r[4 + i] and r[4 + n + i] and sha256_file_or_none(data_dir / r[4 + i]) == r[4 + n + i]
                        for i in range(n)):
            continue
        todo.append(p)
    return todo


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


# ----------------------------------------------------------------------------- stage 3, 4
def commit_frames(engine: Engine, plan: DrivePlan, rows: list[dict]) -> int:
    """Upsert frame rows in one transaction; re-derived frames lose pending auto boxes and, where
    a human worked, get flagged for a second look."""
    if not rows:
        return 0
    moved = [plan.existing[r["index"]]["id"] for r in rows if r["index"] in plan.existing
             and (plan.derivation_changed or plan.existing[r["index"]]["radar_t"] != r["radar_t"])]

    def write(session: Session) -> int:
        n = upsert_frames(session, plan.drive_id, rows)
        for fid in moved:
            replace_pending_auto_boxes(session, fid, [])
        if moved:
            flag_geometry_changed(session, plan.drive_id, moved)
        return n

    return run_write(engine, write)


def finish_drive(engine: Engine, plan: DrivePlan, built: int, errors: list[str]) -> dict:
    """Mark the drive built (or failed when frames could not be built) and return its report."""
    state = "built" if not errors else "failed"
    msg = None if not errors else f"{len(errors)} batch(es) failed: {errors[0]}"

    def write(session: Session) -> int:
        d = upsert_drive(session, plan.name, build_state=state, build_error=msg)
        m = dict(d.meta or {})
        m["frames_built_last_run"] = built
        d.meta = m
        return d.id

    run_write(engine, write)
    rep = dict(plan.summary)
    rep.update({"state": state, "frames_built": built, "frames_unchanged": len(plan.pairs) - len(plan.todo),
                "frames": len(plan.pairs), "offset_s": plan.offset_s, "notes": plan.notes[:20]})
    if msg:
        rep["error"] = msg
    return rep


def build_drive(path: str | Path, engine: Engine, data_root: str | Path, options: BuildOptions = BuildOptions(),
                batch: int = 4, progress: Callable[[int], None] | None = None,
                log: Callable[[str], None] | None = None) -> dict:
    """All stages of one drive in this process (the serial path of `radarlabel build`)."""
    plan = plan_drive(path, engine, data_root, options, log)
    if progress:
        progress(-len(plan.todo))   # announce the amount of work
    built, errors = 0, []
    for i in range(0, len(plan.todo), batch):
        chunk = plan.todo[i:i + batch]
        try:
            built += commit_frames(engine, plan, build_frames(plan, chunk))
        except Exception as exc:  # noqa: BLE001 - a failed batch is reported, the rest goes on
            errors.append(f"frames {chunk[0].index}..{chunk[-1].index}: {type(exc).__name__}: {exc}")
        if progress:
            progress(len(chunk))
    return finish_drive(engine, plan, built, errors)


__all__ = ["BuildOptions", "DrivePlan", "plan_drive", "build_frames", "frame_arrays", "commit_frames",
           "finish_drive", "build_drive", "drive_name_of", "window_edge_note", "pair_tolerance", "DERIVED_VERSION"]
