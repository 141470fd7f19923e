"""The database side of `radarlabel view`: one model run's frames as `FrameView`s (docs/rerun.md).

Frames. The frames a run covers are the ones `radarlabel eval` scores (detector.evaluate: the
split and frame ids in predict's `metrics.coverage`, up to its largest frame id; for a run
without coverage, the frames it has predictions on), in frame-id order. They are numbered
0, 1, 2, ... in that order: these positions are what `--frames` selects ("0:40", "12,15,20",
"30:" ...) and what the recording's `frame` timeline shows. A frame the run covers but has no
prediction on is drawn with no predictions: the model saw it and found nothing.

What each frame holds:
- the radar image: the frame's img-music BEV array, read and sha256-checked by
  store.frame_files (the label tool's reader), on the grid its axes define;
- the LiDAR: the re-packed sweep (radar frame), read the same way; none when the frame has none;
- the predictions of the run with their uncertainty in DESIGN.md's form (var_x, cov_xy, var_y,
  sigma_length, sigma_width, sigma_yaw, as detector.predict stored them); a prediction stored
  without uncertainty gets none drawn;
- the reference, chosen once for the whole recording (`truth`):
  - "labels": the final labels of verified frames (db.queries.training_set: accepted, edited
    and added boxes); frames that are not verified are drawn unscored;
  - "sim": the simulator's truth table (db.eval_truth.iter_truth), as `eval --truth` scores it:
    radar-visible vehicles centred in the BEV grid are truth, every other vehicle is an ignore
    box; frames of drives without any truth rows are drawn unscored;
  - "auto" (the default): "labels" when any selected frame is verified, else "sim" when any
    selected frame's drive has truth rows, else none (every frame unscored).
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
from sqlalchemy import select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from db.engine import normalize_url, session_scope, sqlite_path
from db.eval_truth import iter_truth, truth_and_ignore
from db.models import Drive, Frame, TruthBox
from db.queries import training_set
from db.runs import covered_frames, get_run, run_predictions
from detector.dataset import resolve_data_dir
from detector.evaluate import frame_scene_lookup
from detector.rerun_view import SETTINGS_ENTITY, FrameView, read_entity_rows
from radar.grid import BEVGrid
from store.frame_files import FrameFiles, load_image, load_sweep

__all__ = ["TRUTH_MODES", "ViewFrame", "ViewPlan", "parse_frame_spec", "plan_view", "iter_frame_views",
           "grid_of_image", "safe_name", "default_out_path", "read_settings"]

TRUTH_MODES = ("auto", "labels", "sim")
REFERENCE_NAMES = {"labels": "verified labels", "sim": "simulator truth", "none": "none"}
IMAGE_FORMAT = "img-music"
_UNC = slice(6, 12)   # db.runs.PREDICTION_COLUMNS: cx..score, then the six uncertainty columns


@dataclass(frozen=True)
class ViewFrame:
    """One selected frame: its position among the run's frames and its DB identity."""

    position: int
    frame_id: int
    drive_id: int
    radar_t: float
    verification: str
    scene: str | None
    scored: bool          # has a reference (verified labels or simulator truth)


@dataclass
class ViewPlan:
    """What a recording of one run will hold, decided before any array is read."""

    run_id: int
    run_name: str
    run_kind: str
    data_format: str | None
    n_covered: int                 # frames the run covers
    frames: list[ViewFrame]        # the selected ones, in position order
    reference: str                 # "labels", "sim" or "none"
    reason: str = ""               # why this reference: asked for, or what `auto` found

    @property
    def reference_name(self) -> str:
        return REFERENCE_NAMES[self.reference]

    @property
    def n_scored(self) -> int:
        return sum(f.scored for f in self.frames)


# ----------------------------------------------------------------------------- --frames

_ITEM = re.compile(r"^(\d*)(?::(\d*)(?::(\d*))?)?$")


def parse_frame_spec(spec: str | None, n: int) -> list[int]:
    """Positions 0..n-1 selected by `spec`: comma-separated items, each a position `K` or a
    Python-style slice `A:B` / `A:B:STEP` (end exclusive, either side may be left out, ends past
    n are cut to n). None or "" or ":" selects all. Positions come back sorted, each once.

    Raises ValueError for a malformed item, a single position out of range (naming the valid
    range) or a selection that holds no frame.
    """
    if spec is None or not spec.strip():
        spec = ":"
    picked: set[int] = set()
    for raw in spec.split(","):
        item = raw.strip()
        m = _ITEM.match(item)
        if not item or m is None:
            raise ValueError(f"--frames {spec!r}: {item!r} is not a frame position K or a range A:B or "
                             "A:B:STEP of non-negative integers (positions count the run's frames from 0)")
        a, b, step = m.group(1), m.group(2), m.group(3)
        if ":" not in item:
            k = int(a)
            if k >= n:
                raise ValueError(f"--frames {spec!r}: position {k} is out of range; the run covers {n} frames "
                                 f"(positions 0..{n - 1})" if n else f"--frames {spec!r}: the run covers no frame")
            picked.add(k)
            continue
        st = int(step) if step else 1
        if st == 0:
            raise ValueError(f"--frames {spec!r}: the step of {item!r} must be at least 1")
        picked.update(range(int(a) if a else 0, min(int(b), n) if b else n, st))
    if not picked:
        raise ValueError(f"--frames {spec!r} selects no frame; the run covers {n} frames (positions 0..{n - 1})"
                         if n else f"--frames {spec!r} selects no frame; the run covers no frame")
    return sorted(picked)


# ----------------------------------------------------------------------------- plan


def _drives_with_truth(session: Session, drive_ids: Sequence[int]) -> set[int]:
    if not drive_ids:
        return set()
    q = (select(Frame.drive_id).join(TruthBox, TruthBox.frame_id == Frame.id)
         .where(Frame.drive_id.in_(list(drive_ids))).distinct())
    return set(session.scalars(q))


def plan_view(session: Session, run: str | int | None = None, frames: str | None = None,
              truth: str = "auto") -> ViewPlan:
    """Choose the run (None: the newest radar_detector run; else a name or id), the frames and
    the reference (module docstring). Raises ValueError naming the problem."""
    if truth not in TRUTH_MODES:
        raise ValueError(f"--truth must be one of {', '.join(TRUTH_MODES)}, got {truth!r}")
    mrun = get_run(session, run)
    covered = covered_frames(session, mrun, None)
    if not covered:
        raise ValueError(f"model run {mrun.name} covers no frame (no prediction and no coverage in the DB)")
    positions = parse_frame_spec(frames, len(covered))
    rows = [(p, covered[p]) for p in positions]
    verified = any(r.verification == "verified" for _, r in rows)
    truth_drives = _drives_with_truth(session, sorted({r.drive_id for _, r in rows}))
    if truth == "labels" and not verified:
        raise ValueError(f"none of the {len(rows)} selected frames of model run {mrun.name} is verified: "
                         "no labels to score against (verify frames, or use --truth sim / auto)")
    if truth == "sim" and not truth_drives:
        raise ValueError(f"no simulator truth for the drives of the {len(rows)} selected frames "
                         "(truth_boxes is empty for them); use --truth labels / auto")
    reference = truth if truth != "auto" else ("labels" if verified else "sim" if truth_drives else "none")
    reason = _reason(truth, rows, truth_drives)
    out = []
    for p, r in rows:
        scored = (r.verification == "verified") if reference == "labels" else \
            (r.drive_id in truth_drives) if reference == "sim" else False
        out.append(ViewFrame(position=p, frame_id=int(r.id), drive_id=int(r.drive_id), radar_t=float(r.radar_t),
                             verification=r.verification, scene=r.scene, scored=scored))
    return ViewPlan(run_id=int(mrun.id), run_name=mrun.name, run_kind=mrun.kind, data_format=mrun.data_format,
                    n_covered=len(covered), frames=out, reference=reference, reason=reason)


def _reason(truth: str, rows: Sequence[tuple[int, Any]], truth_drives: set[int]) -> str:
    """Why plan_view chose its reference, in words for the terminal."""
    if truth != "auto":
        return f"--truth {truth}"
    n = len(rows)
    n_verified = sum(r.verification == "verified" for _, r in rows)
    if n_verified:
        hint = "; --truth sim scores them against the simulator's truth instead" if truth_drives else ""
        rest = ", and the other frames are unscored" if n_verified < n else ""
        return (f"--truth auto: {n_verified} of the {n} selected frames are verified, so their labels are the "
                f"reference{rest}{hint}")
    n_truth = sum(r.drive_id in truth_drives for _, r in rows)
    if n_truth:
        return f"--truth auto: none of the {n} selected frames is verified, and {n_truth} have simulator truth"
    return f"--truth auto: none of the {n} selected frames is verified or has simulator truth"


def read_settings(path: Path) -> dict[str, Any] | None:
    """The settings `radarlabel view` stored in a recording (its report: run, positions, reference,
    iou, counts), or None for a recording without them or one rerun cannot read."""
    try:
        rows = read_entity_rows(path, SETTINGS_ENTITY)
        raw = rows[-1]["settings_json"][0] if rows else None
        settings = json.loads(raw) if raw else None
    except Exception:  # noqa: BLE001 - an unreadable or foreign file simply has no settings
        return None
    return settings if isinstance(settings, dict) else None


# ----------------------------------------------------------------------------- arrays


def grid_of_image(x_m: np.ndarray | None, y_m: np.ndarray | None, what: str) -> BEVGrid:
    """The BEVGrid whose pixel centres are the image axes x_m (rows) and y_m (columns)."""
    if x_m is None or y_m is None:   # a polar image has no BEV axes
        raise ValueError(f"{what}: the image has no BEV axes to define a grid")
    x_m, y_m = np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64)
    if len(x_m) < 2 or len(y_m) < 2:
        raise ValueError(f"{what}: image axes too short to define a grid")
    res = float(x_m[0] - x_m[1])
    try:
        grid = BEVGrid(res, float(x_m[0] + 0.5 * res), float(y_m[0] + 0.5 * res))
    except ValueError as exc:
        raise ValueError(f"{what}: its axes define no BEV grid ({exc})") from None
    if grid.shape != (len(x_m), len(y_m)) or not (np.allclose(grid.x_m, x_m, atol=1e-6 * max(res, 1))
                                                   and np.allclose(grid.y_m, y_m, atol=1e-6 * max(res, 1))):
        raise ValueError(f"{what}: its axes are not a regular BEV grid (forward-up rows, left-first columns)")
    return grid


def _final_labels(session: Session, frames: Sequence[ViewFrame]) -> dict[int, np.ndarray]:
    """Final label boxes of the selected verified frames, via db.queries.training_set per drive."""
    want: dict[int, set[int]] = {}
    for f in frames:
        if f.verification == "verified":
            want.setdefault(f.drive_id, set()).add(f.frame_id)
    out = {}
    for drive_id, ids in want.items():
        for frame, boxes in training_set(session, labels="verified", split=None, drive_id=drive_id):
            if frame.id in ids:
                out[frame.id] = np.array([b.params for b in boxes], dtype=np.float64).reshape(-1, 5)
    return out


def _truth(session: Session, frame_ids: Sequence[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """(truth, ignore) boxes per frame, split as `eval --truth` does."""
    return {fid: truth_and_ignore(rows) for fid, rows in iter_truth(session, list(frame_ids))}


def iter_frame_views(engine: Engine, plan: ViewPlan, db_url: str | None = None,
                     batch_size: int = 16) -> Iterator[FrameView]:
    """The plan's frames as FrameViews, read in batches (memory: one batch of arrays).

    db_url locates relative data folders (detector.dataset.resolve_data_dir). A missing,
    unreadable or corrupt array file raises store.frame_files.FrameDataError (a
    RuntimeError) naming the file.
    """
    url = normalize_url(db_url) if db_url else None
    with session_scope(engine) as s:
        drives = {d.id: (d.name, d.data_dir, d.meta) for d in s.scalars(select(Drive))}
        labels = _final_labels(s, plan.frames) if plan.reference == "labels" else {}
        scene_of = frame_scene_lookup(s) if plan.reference == "sim" else None
    for start in range(0, len(plan.frames), batch_size):
        chunk = plan.frames[start:start + batch_size]
        ids = [f.frame_id for f in chunk]
        with session_scope(engine) as s:
            rows = {f.id: f for f in s.scalars(select(Frame).where(Frame.id.in_(ids)))}
            preds = run_predictions(s, plan.run_id, ids)
            truth = _truth(s, ids) if plan.reference == "sim" else {}
            s.expunge_all()
        for vf in chunk:
            row = rows.get(vf.frame_id)
            if row is None:
                raise ValueError(f"frame {vf.frame_id} was removed from the database while the recording was written")
            name, data_dir, meta = drives[row.drive_id]
            root = resolve_data_dir(data_dir, url)
            files = FrameFiles.from_rows(row, root, drive_meta=meta)
            image, grid = None, BEVGrid()
            if files.paths.get(IMAGE_FORMAT) is not None:
                img = load_image(files, IMAGE_FORMAT)
                grid = grid_of_image(img.x_m, img.y_m, f"frame {row.id}: {files.paths[IMAGE_FORMAT]}")
                image = np.asarray(img.image, dtype=np.float32)
            lidar = load_sweep(files) if files.paths.get("sweep") is not None else None
            p = preds.get(row.id, np.zeros((0, 18)))
            unc = p[:, _UNC].copy()
            # A row is "with uncertainty" only when all six are stored; else all NaN (none drawn).
            unc[~np.isfinite(unc).all(axis=1)] = math.nan
            gt, ignore = None, None
            if vf.scored and plan.reference == "labels":
                gt = labels.get(row.id, np.zeros((0, 5)))
            elif vf.scored and plan.reference == "sim":
                gt, ignore = truth.get(row.id, (np.zeros((0, 5)), np.zeros((0, 5))))
            scene = row.scene or (scene_of(row.drive_id, row.radar_t) if scene_of else None)
            desc = (f"drive {name}, frame index {row.index} (id {row.id}), {row.verification}"
                    + ("" if image is not None else f"; no {IMAGE_FORMAT} image")
                    + ("" if lidar is not None else "; no LiDAR sweep"))
            yield FrameView(index=vf.position, sensor_time=float(row.radar_t), radar_image_db=image, grid=grid,
                            lidar_xyz=lidar, gt_boxes=gt, gt_is_truth=plan.reference == "sim", preds=p[:, :6],
                            pred_unc=unc, scene=scene, ignore_boxes=ignore, description=desc)


def safe_name(name: str) -> str:
    """A file-name-safe form of a run name (letters, digits, '.', '_', '-')."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "run"


def default_out_path(db_url: str, run_name: str) -> Path:
    """view-RUN.rrd next to a SQLite DB file, else in the working directory."""
    db_file = sqlite_path(normalize_url(db_url))
    folder = db_file.parent if db_file is not None else Path.cwd()
    return (folder / f"view-{safe_name(run_name)}.rrd").resolve()
