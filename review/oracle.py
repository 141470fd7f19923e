"""An oracle reviewer: corrects auto labels to the simulator's truth, as a person would in the label tool.

`radarlabel oracle-review --db URL` works through the verification subset (frames with
in_subset, in subset order) and, per frame not yet verified, takes the frame's lease and acts
only through the db.actions primitives the label tool calls, one transaction per action:

1. targets = the frame's truth vehicles that are radar-visible and centred in the BEV grid (the
   same truth `radarlabel eval --truth` scores against, db.eval_truth);
2. live auto boxes are matched one-to-one to targets (Hungarian assignment on rotated IoU; a
   pair is allowed when IoU >= 0.1 or the centres are within 2 m, as a person would drag a box
   rather than redraw it);
3. a matched box with IoU >= accept_iou (0.95) is accepted (accept_box), otherwise edited to the
   truth box (edit_box); unmatched auto boxes are rejected (reject_box); unmatched targets are
   drawn (add_box);
4. an untagged frame gets its scene from the simulator's scene segments (set_scene);
5. the frame is marked verified (mark_frame) and its lease released.

So every correction is in the audit log under the annotator's name exactly as a person's would
be. No subset yet: one is drawn with the label tool's sampler (review.sampling.sample_subset,
stratified over drives and time) at `fraction`. Only oracle and evaluation code read the truth;
this is one.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np
from scipy.optimize import linear_sum_assignment
from sqlalchemy import func, select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from db import actions
from db.engine import open_db, run_write, session_scope
from db.errors import LeaseHeldError
from db.eval_truth import truth_and_ignore, truth_for_frame
from db.models import Box, Frame, TruthBox
from detector.evaluate import frame_scene_lookup
from geometry.boxes import rotated_iou
from review.sampling import sample_subset
from store.progress import Progress

__all__ = ["OracleReport", "oracle_review", "ensure_subset", "plan_frame"]

MIN_IOU = 0.1
MAX_CENTRE_DIST = 2.0
LEASE_TTL_S = 600.0

SceneOf = Callable[[int, float], "str | None"]


@dataclass
class OracleReport:
    annotator: str
    subset_frames: int = 0
    subset_sampled: int = 0
    sampler: str = ""
    reviewed: int = 0
    skipped_verified: int = 0
    skipped_leased: int = 0
    accepted: int = 0
    edited: int = 0
    rejected: int = 0
    added: int = 0
    scenes_set: int = 0
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def ensure_subset(engine: Engine, fraction: float, seed: int = 0) -> tuple[int, str]:
    """Grow the subset to `fraction` of the frames if it is smaller; returns (added, how)."""
    rep = sample_subset(engine, fraction, seed=seed)
    return int(rep.added), "review.sampling.sample_subset"


def plan_frame(auto: np.ndarray, targets: np.ndarray, accept_iou: float = 0.95) -> dict[str, list]:
    """Which auto box gets which verdict: {'accept': [i], 'edit': [(i, j)], 'reject': [i], 'add': [j]}."""
    plan: dict[str, list] = {"accept": [], "edit": [], "reject": [], "add": []}
    na, nt = len(auto), len(targets)
    if na and nt:
        iou = rotated_iou(auto, targets)
        dist = np.hypot(auto[:, None, 0] - targets[None, :, 0], auto[:, None, 1] - targets[None, :, 1])
        allowed = (iou >= MIN_IOU) | (dist <= MAX_CENTRE_DIST)
        gain = np.where(allowed, 1.0 + iou - 0.01 * dist, 0.0)
        rows, cols = linear_sum_assignment(-gain)
        pairs = [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if allowed[i, j]]
    else:
        iou = np.zeros((na, nt))
        pairs = []
    used_a, used_t = {i for i, _ in pairs}, {j for _, j in pairs}
    for i, j in pairs:
        (plan["accept"].append(i) if iou[i, j] >= accept_iou else plan["edit"].append((i, j)))
    plan["reject"] = [i for i in range(na) if i not in used_a]
    plan["add"] = [j for j in range(nt) if j not in used_t]
    return plan


def _subset_size(engine: Engine) -> int:
    """Frames in the subset; ValueError when the DB has no simulator truth to review against."""
    with session_scope(engine) as s:
        if s.scalar(select(TruthBox.id).limit(1)) is None:
            raise ValueError("the database holds no simulator truth: the oracle reviewer needs it "
                             "(a real drive needs a person in the label tool)")
        return int(s.scalar(select(func.count()).select_from(Frame).where(Frame.in_subset.is_(True))) or 0)


def _subset_todo(engine: Engine, set_scenes: bool) -> tuple[list[Any], SceneOf | None]:
    """The subset's frames (id, verification, drive id, radar time, scene) in subset order, and the
    scene lookup (None when scenes are not set)."""
    with session_scope(engine) as s:
        todo = list(s.execute(select(Frame.id, Frame.verification, Frame.drive_id, Frame.radar_t, Frame.scene)
                              .where(Frame.in_subset.is_(True)).order_by(Frame.subset_order)))
        scene_of = frame_scene_lookup(s) if set_scenes else None
    return todo, scene_of


def _auto_rows(s: Session, fid: int) -> list[Any]:
    """The frame's live auto boxes still open to review: (id, version, cx, cy, length, width, yaw)."""
    return list(s.execute(select(Box.id, Box.version, Box.cx, Box.cy, Box.length, Box.width, Box.yaw)
                          .where(Box.frame_id == fid, Box.source == "auto", Box.deleted_at.is_(None),
                                 Box.review.in_(("pending", "accepted")))
                          .order_by(Box.id)))


def _frame_boxes(engine: Engine, fid: int, annotator: str) -> tuple[np.ndarray, list[Any], np.ndarray]:
    """(targets (N, 5), auto rows, auto boxes (M, 5)) of one frame; a frame someone already
    corrected starts from its auto labels again (its human boxes are reverted first)."""
    with session_scope(engine) as s:
        truth = truth_for_frame(s, fid)
        auto_rows = _auto_rows(s, fid)
        human_rows = list(s.execute(select(Box.id, Box.version).where(
            Box.frame_id == fid, Box.source == "human", Box.deleted_at.is_(None))))
    targets = truth_and_ignore(truth)[0]
    if human_rows:
        for hid, ver in human_rows:
            run_write(engine, actions.revert_box, hid, annotator=annotator, expected_version=ver)
        with session_scope(engine) as s:
            auto_rows = _auto_rows(s, fid)
    auto = np.array([r[2:] for r in auto_rows], dtype=np.float64).reshape(-1, 5)
    return targets, auto_rows, auto


def _apply_plan(engine: Engine, fid: int, plan: dict[str, list], auto_rows: list[Any], targets: np.ndarray,
                annotator: str, rep: OracleReport) -> None:
    """The plan's verdicts as label-tool actions, one transaction each: accept, edit, reject, add."""
    for i in plan["accept"]:
        run_write(engine, actions.accept_box, auto_rows[i][0], annotator=annotator, expected_version=auto_rows[i][1])
        rep.accepted += 1
    for i, j in plan["edit"]:
        t = targets[j]
        run_write(engine, actions.edit_box, auto_rows[i][0], annotator=annotator, expected_version=auto_rows[i][1],
                  cx=float(t[0]), cy=float(t[1]), length=float(t[2]), width=float(t[3]), yaw=float(t[4]))
        rep.edited += 1
    for i in plan["reject"]:
        run_write(engine, actions.reject_box, auto_rows[i][0], annotator=annotator, expected_version=auto_rows[i][1])
        rep.rejected += 1
    for j in plan["add"]:
        t = targets[j]
        run_write(engine, actions.add_box, fid, annotator=annotator, cx=float(t[0]), cy=float(t[1]),
                  length=float(t[2]), width=float(t[3]), yaw=float(t[4]))
        rep.added += 1


def _review_frame(engine: Engine, row: Any, annotator: str, accept_iou: float, scene_of: SceneOf | None,
                  rep: OracleReport) -> None:
    """Steps 1-5 of the module docstring for one leased frame."""
    fid, _verification, drive_id, radar_t, scene = row
    targets, auto_rows, auto = _frame_boxes(engine, fid, annotator)
    _apply_plan(engine, fid, plan_frame(auto, targets, accept_iou), auto_rows, targets, annotator, rep)
    if scene is None and scene_of is not None:
        sc = scene_of(drive_id, radar_t)
        if sc is not None:
            run_write(engine, actions.set_scene, [fid], sc, annotator=annotator)
            rep.scenes_set += 1
    run_write(engine, actions.mark_frame, fid, "verified", annotator=annotator)
    rep.reviewed += 1


def _review_subset(engine: Engine, todo: list[Any], scene_of: SceneOf | None, rep: OracleReport, *,
                   accept_iou: float, limit: int | None, progress: bool) -> None:
    """Each unverified subset frame under its lease, up to `limit` reviewed; a frame another
    reviewer holds is skipped."""
    annotator = rep.annotator
    bar = Progress("oracle-review", "frame", len(todo) if limit is None else min(limit, len(todo)),
                   enabled=progress)
    for row in todo:
        if limit is not None and rep.reviewed >= limit:
            break
        fid, verification = row[0], row[1]
        if verification == "verified":
            rep.skipped_verified += 1
            continue
        try:
            run_write(engine, actions.acquire_lease, fid, annotator=annotator, ttl_s=LEASE_TTL_S)
        except LeaseHeldError:
            rep.skipped_leased += 1
            continue
        try:
            _review_frame(engine, row, annotator, accept_iou, scene_of, rep)
        finally:
            run_write(engine, actions.release_lease, fid, annotator=annotator)
        bar.update(1)
    bar.close()


def oracle_review(db: str, *, annotator: str = "oracle", fraction: float | None = None, seed: int = 0,
                  accept_iou: float = 0.95, limit: int | None = None, set_scenes: bool = True,
                  progress: bool = True) -> OracleReport:
    """Review the subset as the oracle (module docstring); returns what it did."""
    if fraction is not None and not (0.0 < float(fraction) <= 1.0):
        raise ValueError(f"--fraction must be in (0, 1], got {fraction}")
    rep = OracleReport(annotator=annotator)
    engine = open_db(db)
    try:
        n_subset = _subset_size(engine)
        if n_subset == 0 or fraction is not None:
            rep.subset_sampled, rep.sampler = ensure_subset(engine, 0.25 if fraction is None else float(fraction),
                                                            seed)
        todo, scene_of = _subset_todo(engine, set_scenes)
        rep.subset_frames = len(todo)
        _review_subset(engine, todo, scene_of, rep, accept_iou=accept_iou, limit=limit, progress=progress)
    finally:
        engine.dispose()
    if rep.reviewed == 0 and rep.skipped_verified == rep.subset_frames and rep.subset_frames:
        rep.warnings.append("every subset frame was already verified; nothing to do")
    return rep
