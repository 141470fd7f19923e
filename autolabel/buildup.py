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
from typing import Any, Callable

import numpy as np

from autolabel.calibration import CalibrationConfig, calibrate, manual_transform, nominal_mounts
from autolabel.inputs import DriveInputs, open_inputs
from autolabel.pairing import Pair, downsample_step, pair_frames, repacked_times
from autolabel.repack import RawSweep, ScanGeometry, cut_and_reference, repack_pair, scan_geometry
from autolabel.sync import CONFIDENT, SyncConfig, sync_drive
from geometry.frames import apply, invert
from radar.grid import BEVGrid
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

DERIVED_VERSION = 1   # bump when the content of the derived arrays changes
ESTIMATOR_VERSION = 1  # bump when calibration or sync change their results


@dataclass(frozen=True)
class BuildOptions:
    rate_hz: float = 2.0              # kept frames per second (paper: 10 Hz pairs -> 2 Hz)
    resolution_m: float = 0.25        # BEV grid of img-fft / img-music
    sweep_margin_m: float = 10.0      # sweep points kept this far around the BEV area (radar frame)
    max_pair_dt_s: float = 0.012      # radar frame must lie this close to the sweep's reference time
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


def _range_doppler_s(meta: dict) -> float:
    r = meta.get("radar", {})
    try:
        return float(r["carrier_hz"]) / float(r["chirp_slope_hz_per_s"])
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return 0.0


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
def plan_drive(path: str | Path, engine, data_root: str | Path, options: BuildOptions = BuildOptions(),
               log: Callable[[str], None] | None = None) -> DrivePlan:
    """Validate, calibrate, sync and pair a drive; upsert its row; list the frames to build.

    Raises ValueError / FileNotFoundError with a one-line message when the drive cannot be built
    (then nothing of it is written, except a 'failed' state on a drive row that already existed
    or whose calibration failed, so a manual calibration can be stored for it).
    """
    from sqlalchemy import select

    from db.engine import run_write, session_scope
    from db.ingest import upsert_drive
    from db.models import Drive, Frame

    path = Path(path).resolve()
    say = log or (lambda m: None)
    from store.drive import validate_drive

    problems = validate_drive(path)
    inputs = open_inputs(path, problems)   # raises for an unreadable drive as a whole
    name = drive_name_of(path)
    meta = inputs.meta
    step = downsample_step(float(meta.get("lidar", {}).get("rate_hz", 10.0)), options.rate_hz)
    with session_scope(engine) as s:
        row = s.scalar(select(Drive).where(Drive.name == name))
        existing_state = None
        if row is not None:
            if row.source_path and Path(row.source_path).resolve() != path:
                raise ValueError(f"drive name {name!r} is already used by {row.source_path}; "
                                 "rename the drive folder or remove the other drive first")
            existing_state = {"calibration": row.effective_calibration if row.override_calib_x is not None else None,
                              "offset": row.override_clock_offset_s, "meta": dict(row.meta or {}),
                              "estimate_offset": row.clock_offset_s, "estimate_conf": row.clock_offset_confidence,
                              "estimate_calib": row.calib_x is not None}
            drive_id_known = row.id
        else:
            drive_id_known = None
    notes = []
    for p in problems:
        if not p.fatal:
            notes.append(str(p))
    # Estimates of an earlier build of the same recording with the same settings are reused
    # (calibration and sync are deterministic; a re-run only has to check the frames).
    old = existing_state["meta"] if existing_state else {}
    reuse = bool(old) and old.get("fingerprint") == _fingerprint(path) and old.get("estimators") == options.estimators()

    def fail(msg: str, keep_row: bool) -> None:
        if keep_row or drive_id_known is not None:
            run_write(engine, upsert_drive, name, rig_id=inputs.rig_id, source_path=str(path),
                      build_state="failed", build_error=msg)
        raise ValueError(f"{name}: {msg}")

    # -- spatial calibration
    calib_fields: dict[str, Any] = {}
    manual = existing_state["calibration"] if existing_state else None
    if manual is not None:
        T = manual_transform(*manual, meta)
        calib_info = {"source": "manual", "x": manual[0], "y": manual[1], "yaw": manual[2]}
        say(f"{name}: manual calibration x={manual[0]:.3f} y={manual[1]:.3f} yaw={math.degrees(manual[2]):.3f} deg")
    elif reuse and existing_state["estimate_calib"] and old.get("calibration", {}).get("source") == "estimate" \
            and old.get("T_radar_lidar_estimate"):
        T = np.asarray(old["T_radar_lidar_estimate"], dtype=np.float64)
        calib_info = dict(old["calibration"])
        say(f"{name}: calibration reused from the last build")
    else:
        if inputs.calibration.fatal:
            fail(f"calibration sequence unusable ({inputs.calibration.fatal[0]}); "
                 "store a calibration with `radarlabel drive set-calibration`", True)
        try:
            res = calibrate(inputs.calibration, meta, options.calibration)
        except ValueError as exc:
            fail(str(exc), True)
        T = res.T_radar_lidar
        calib_info = {"source": "estimate", **res.to_dict()}
        calib_fields = {"calib_x": res.pose.x, "calib_y": res.pose.y, "calib_yaw": res.pose.yaw,
                        "calib_residuals": res.to_dict(), "calib_n_reflectors": res.n_inliers}
        say(f"{name}: calibration from {res.n_inliers} reflectors, rms {res.rms_m * 100:.1f} cm")

    # -- scan geometry, re-packing cut and reference direction
    sweeps = inputs.drive.usable_sweeps()
    if len(sweeps) < 2:
        fail("fewer than two usable LiDAR sweeps", False)
    first = inputs.drive.read_sweep(sweeps[0])
    n_cols = meta.get("lidar", {}).get("columns_per_sweep")
    try:
        geometry = scan_geometry(first.points, first.column, int(n_cols) if n_cols else None)
        cut, ref, clearance = cut_and_reference(geometry, invert(T), BEVGrid(options.resolution_m))
    except ValueError as exc:
        fail(str(exc), False)
    period = 1.0 / float(meta.get("lidar", {}).get("rate_hz", 10.0))
    ref_times = repacked_times(inputs.drive.t_start(), geometry, cut, ref, period)

    # -- clock offset
    manual_off = existing_state["offset"] if existing_state else None
    sync_fields: dict[str, Any] = {}
    if manual_off is not None:
        offset = float(manual_off)
        sync_info = {"source": "manual", "offset_s": offset}
        say(f"{name}: manual clock offset {offset * 1e3:+.2f} ms")
    elif reuse and existing_state["estimate_offset"] is not None and old.get("sync", {}).get("source") == "estimate" \
            and old.get("sync", {}).get("T_key") == _T_key(T):
        offset = float(existing_state["estimate_offset"])
        sync_info = dict(old["sync"])
        if not sync_info.get("confident", True):
            notes.append(f"clock offset not confident (confidence {sync_info.get('confidence', 0):.2f} < {CONFIDENT}): "
                         "check it, or set one with `radarlabel drive set-offset`")
        say(f"{name}: clock offset reused from the last build")
    else:
        raw = _SweepCache(inputs)

        def sweep_points(j: int) -> tuple[np.ndarray, np.ndarray]:
            r = repack_pair(raw(j), raw(j + 1), geometry, cut, ref, (j, j + 1))
            return apply(T, r.points[:, :3].astype(np.float64)), r.t

        t_er, _ = nominal_mounts(meta)
        res_s = sync_drive(sorted(ref_times), sweep_points, inputs.drive.radar_t, inputs.drive.read_radar,
                           -float(t_er[2, 3]), options.sync, _range_doppler_s(meta), inputs.drive.radar_usable,
                           BEVGrid(options.resolution_m))
        offset = res_s.offset_s
        sync_info = {"source": "estimate", "T_key": _T_key(T), **res_s.to_dict()}
        sync_fields = {"clock_offset_s": offset, "clock_offset_confidence": res_s.confidence}
        say(f"{name}: clock offset {offset * 1e3:+.2f} ms, confidence {res_s.confidence:.2f}"
            f"{'' if res_s.confident else ' (NOT confident)'}")
        if not res_s.confident:
            notes.append(f"clock offset not confident (confidence {res_s.confidence:.2f} < {CONFIDENT}): "
                         "check it, or set one with `radarlabel drive set-offset`")

    # -- pairing
    pairs, pair_notes = pair_frames(ref_times, inputs.drive.radar_t, inputs.drive.radar_usable, offset, step,
                                    options.max_pair_dt_s)
    notes.extend(pair_notes)
    if not pairs:
        fail("no frame could be paired (" + "; ".join(pair_notes[:3]) + ")", False)

    data_dir = prepare_drive_dir(Path(data_root), name, str(path))
    derivation = _derivation_key(T, cut, ref, options)
    old_meta = existing_state["meta"] if existing_state else {}
    derivation_changed = bool(old_meta) and old_meta.get("derivation") != derivation
    meta_out = {"data_root": str(Path(data_root).resolve()), "derivation": derivation,
                "options": options.derivation(), "fingerprint": _fingerprint(path), "step": step,
                "build_options": {"rate_hz": options.rate_hz, "resolution_m": options.resolution_m,
                                  "sweep_margin_m": options.sweep_margin_m, "sync_window_s": options.sync.window_s},
                "scan": geometry.as_dict(), "cut_azimuth": cut, "ref_azimuth": ref, "cut_clearance": clearance,
                "T_radar_lidar": np.asarray(T).tolist(), "calibration": calib_info, "sync": sync_info,
                "estimators": options.estimators(),
                "T_radar_lidar_estimate": (np.asarray(T).tolist() if calib_info.get("source") == "estimate"
                                           else old.get("T_radar_lidar_estimate")),
                "frames_planned": len(pairs), "notes": notes[:50]}

    def upsert(session):
        d = upsert_drive(session, name, rig_id=inputs.rig_id, source_path=str(path), data_dir=str(data_dir),
                         build_state="building", build_error=None, meta=meta_out, **calib_fields, **sync_fields)
        rows = session.execute(select(Frame.id, Frame.index, Frame.radar_t, Frame.lidar_t,
                                      *[getattr(Frame, f"{k}_path") for k in ("data_fft", "data_music", "img_fft",
                                                                              "img_music", "sweep")],
                                      *[getattr(Frame, f"{k}_sha256") for k in ("data_fft", "data_music", "img_fft",
                                                                                "img_music", "sweep")])
                               .where(Frame.drive_id == d.id)).all()
        return d.id, rows

    drive_id, rows = run_write(engine, upsert)
    kinds = ("data_fft", "data_music", "img_fft", "img_music", "sweep")
    existing = {}
    stored = {}
    for r in rows:
        existing[int(r[1])] = {"id": int(r[0]), "radar_t": r[2]}
        stored[int(r[1])] = r
    todo = []
    for p in pairs:
        r = stored.get(p.index)
        if r is not None and not derivation_changed and r[2] == p.radar_t and r[3] == p.lidar_t \
                and all(r[4 + i] and r[9 + i] and sha256_file_or_none(Path(data_dir) / r[4 + i]) == r[9 + i]
                        for i in range(len(kinds))):
            continue
        todo.append(p)
    summary = {"drive": name, "path": str(path), "drive_id": drive_id, "frames_planned": len(pairs),
               "frames_to_build": len(todo), "calibration": calib_info, "sync": sync_info,
               "problems": len(problems), "derivation_changed": derivation_changed}
    return DrivePlan(name, str(path), str(data_dir), drive_id, problems, np.asarray(T), geometry, cut, ref, offset,
                     derivation, derivation_changed, pairs, todo, existing, notes, summary, options)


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
                 raw: Callable[[int], RawSweep] | None = None) -> dict[str, np.ndarray]:
    """The five arrays of one kept pair (not written): four radar formats, the sweep."""
    from radar.formats import compute_all

    inputs = inputs or _inputs_for(plan)
    raw = raw or (lambda j: RawSweep.from_recorded(inputs.drive.read_sweep(j)))
    images = compute_all(inputs.drive.read_radar(pair.radar_index), plan.options.resolution_m)
    out = {k: radar_array(k, images[FORMAT_OF_KIND[k]].image) for k in RADAR_KINDS}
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
def commit_frames(engine, plan: DrivePlan, rows: list[dict]) -> int:
    """Upsert frame rows in one transaction; re-derived frames lose pending auto boxes and, where
    a human worked, get flagged for a second look."""
    from db.engine import run_write
    from db.ingest import flag_geometry_changed, replace_pending_auto_boxes, upsert_frames

    if not rows:
        return 0
    moved = [plan.existing[r["index"]]["id"] for r in rows if r["index"] in plan.existing
             and (plan.derivation_changed or plan.existing[r["index"]]["radar_t"] != r["radar_t"])]

    def write(session):
        n = upsert_frames(session, plan.drive_id, rows)
        for fid in moved:
            replace_pending_auto_boxes(session, fid, [])
        if moved:
            flag_geometry_changed(session, plan.drive_id, moved)
        return n

    return run_write(engine, write)


def finish_drive(engine, plan: DrivePlan, built: int, errors: list[str]) -> dict:
    """Mark the drive built (or failed when frames could not be built) and return its report."""
    from db.engine import run_write
    from db.ingest import upsert_drive

    state = "built" if not errors else "failed"
    msg = None if not errors else f"{len(errors)} batch(es) failed: {errors[0]}"

    def write(session):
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


def build_drive(path: str | Path, engine, data_root: str | Path, options: BuildOptions = BuildOptions(),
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
           "finish_drive", "build_drive", "drive_name_of", "DERIVED_VERSION"]
