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
stratified over drives and time) at `fraction`; without the label tool, every round(1/fraction)-th
frame of each drive. Only oracle and evaluation code read the truth; this is one.
"""
from __future__ import annotations

import sys
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from sqlalchemy import func, select

__all__ = ["OracleReport", "oracle_review", "ensure_subset", "plan_frame"]

MIN_IOU = 0.1
MAX_CENTRE_DIST = 2.0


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


def ensure_subset(engine, fraction: float, seed: int = 0) -> tuple[int, str]:
    """Grow the subset to `fraction` of the frames if it is smaller; returns (added, how)."""
    from db.engine import run_write, session_scope
    from db.ingest import add_to_subset
    from db.models import Frame

    try:
        from review.sampling import sample_subset
    except ImportError:
        sample_subset = None
    if sample_subset is not None:
        rep = sample_subset(engine, fraction, seed=seed)
        return int(rep.added), "review.sampling.sample_subset"
    step = max(1, int(round(1.0 / fraction)))
    with session_scope(engine) as s:
        rows = s.execute(select(Frame.id, Frame.drive_id, Frame.index, Frame.in_subset)
                         .order_by(Frame.drive_id, Frame.index)).all()
    ids, last_drive, k = [], None, 0
    for fid, did, _idx, ins in rows:
        k = 0 if did != last_drive else k + 1
        last_drive = did
        if k % step == 0 and not ins:
            ids.append(fid)
    return int(run_write(engine, add_to_subset, ids)), f"every {step}th frame of each drive"


def plan_frame(auto: np.ndarray, targets: np.ndarray, accept_iou: float = 0.95) -> dict[str, list]:
    """Which auto box gets which verdict: {'accept': [i], 'edit': [(i, j)], 'reject': [i], 'add': [j]}."""
    from scipy.optimize import linear_sum_assignment

    from geometry.boxes import rotated_iou

    plan: dict[str, list] = {"accept": [], "edit": [], "reject": [], "add": []}
    na, nt = len(auto), len(targets)
    if na and nt:
        iou = rotated_iou(auto, targets)
        dist = np.hypot(auto[:, None, 0] - targets[None, :, 0], auto[:, None, 1] - targets[None, :, 1])
        allowed = (iou >= MIN_IOU) | (dist <= MAX_CENTRE_DIST)
        gain = np.where(allowed, 1.0 + iou - 0.01 * dist, 0.0)
        rows, cols = linear_sum_assignment(-gain)
        pairs = [(int(i), int(j)) for i, j in zip(rows, cols) if allowed[i, j]]
    else:
        iou = np.zeros((na, nt))
        pairs = []
    used_a, used_t = {i for i, _ in pairs}, {j for _, j in pairs}
    for i, j in pairs:
        (plan["accept"].append(i) if iou[i, j] >= accept_iou else plan["edit"].append((i, j)))
    plan["reject"] = [i for i in range(na) if i not in used_a]
    plan["add"] = [j for j in range(nt) if j not in used_t]
    return plan


def oracle_review(db: str, *, annotator: str = "oracle", fraction: float | None = None, seed: int = 0,
                  accept_iou: float = 0.95, limit: int | None = None, set_scenes: bool = True,
                  progress: bool = True) -> OracleReport:
    """Review the subset as the oracle (module docstring); returns what it did."""
    from tqdm import tqdm

    from db import actions
    from db.engine import open_db, run_write, session_scope
    from db.errors import LeaseHeldError
    from db.eval_truth import truth_and_ignore, truth_for_frame
    from db.models import Box, Frame, TruthBox
    from detector.evaluate import frame_scene_lookup

    if fraction is not None and not (0.0 < float(fraction) <= 1.0):
        raise ValueError(f"--fraction must be in (0, 1], got {fraction}")
    rep = OracleReport(annotator=annotator)
    engine = open_db(db)
    try:
        with session_scope(engine) as s:
            if s.scalar(select(TruthBox.id).limit(1)) is None:
                raise ValueError("the database holds no simulator truth: the oracle reviewer needs it "
                                 "(a real drive needs a person in the label tool)")
            n_subset = int(s.scalar(select(func.count()).select_from(Frame).where(Frame.in_subset.is_(True))) or 0)
        if n_subset == 0 or fraction is not None:
            added, how = ensure_subset(engine, 0.25 if fraction is None else float(fraction), seed)
            rep.subset_sampled, rep.sampler = added, how
        with session_scope(engine) as s:
            todo = list(s.execute(select(Frame.id, Frame.verification, Frame.drive_id, Frame.radar_t, Frame.scene)
                                  .where(Frame.in_subset.is_(True)).order_by(Frame.subset_order)))
            scene_of = frame_scene_lookup(s) if set_scenes else None
        rep.subset_frames = len(todo)
        bar = tqdm(total=len(todo) if limit is None else min(limit, len(todo)), desc="oracle-review",
                   file=sys.stderr, unit="frame", disable=not progress)
        for fid, verification, drive_id, radar_t, scene in todo:
            if limit is not None and rep.reviewed >= limit:
                break
            if verification == "verified":
                rep.skipped_verified += 1
                continue
            try:
                run_write(engine, actions.acquire_lease, fid, annotator=annotator, ttl_s=600.0)
            except LeaseHeldError:
                rep.skipped_leased += 1
                continue
            try:
                with session_scope(engine) as s:
                    truth = truth_for_frame(s, fid)
                    auto_rows = list(s.execute(select(Box.id, Box.version, Box.cx, Box.cy, Box.length, Box.width,
                                                      Box.yaw).where(Box.frame_id == fid, Box.source == "auto",
                                                                     Box.deleted_at.is_(None),
                                                                     Box.review.in_(("pending", "accepted")))
                                              .order_by(Box.id)))
                    human_rows = list(s.execute(select(Box.id, Box.version).where(
                        Box.frame_id == fid, Box.source == "human", Box.deleted_at.is_(None))))
                targets = truth_and_ignore(truth)[0]
                auto = np.array([r[2:] for r in auto_rows], dtype=np.float64).reshape(-1, 5)
                if human_rows:  # someone already corrected this frame: start from the auto labels again
                    for hid, ver in human_rows:
                        run_write(engine, actions.revert_box, hid, annotator=annotator, expected_version=ver)
                    with session_scope(engine) as s:
                        auto_rows = list(s.execute(select(Box.id, Box.version, Box.cx, Box.cy, Box.length,
                                                          Box.width, Box.yaw).where(
                            Box.frame_id == fid, Box.source == "auto", Box.deleted_at.is_(None),
                            Box.review.in_(("pending", "accepted"))).order_by(Box.id)))
                    auto = np.array([r[2:] for r in auto_rows], dtype=np.float64).reshape(-1, 5)
                plan = plan_frame(auto, targets, accept_iou)
                for i in plan["accept"]:
                    run_write(engine, actions.accept_box, auto_rows[i][0], annotator=annotator,
                              expected_version=auto_rows[i][1])
                    rep.accepted += 1
                for i, j in plan["edit"]:
                    t = targets[j]
                    run_write(engine, actions.edit_box, auto_rows[i][0], annotator=annotator,
                              expected_version=auto_rows[i][1], cx=float(t[0]), cy=float(t[1]),
                              length=float(t[2]), width=float(t[3]), yaw=float(t[4]))
                    rep.edited += 1
                for i in plan["reject"]:
                    run_write(engine, actions.reject_box, auto_rows[i][0], annotator=annotator,
                              expected_version=auto_rows[i][1])
                    rep.rejected += 1
                for j in plan["add"]:
                    t = targets[j]
                    run_write(engine, actions.add_box, fid, annotator=annotator, cx=float(t[0]), cy=float(t[1]),
                              length=float(t[2]), width=float(t[3]), yaw=float(t[4]))
                    rep.added += 1
                if scene is None and scene_of is not None:
                    sc = scene_of(drive_id, radar_t)
                    if sc is not None:
                        run_write(engine, actions.set_scene, [fid], sc, annotator=annotator)
                        rep.scenes_set += 1
                run_write(engine, actions.mark_frame, fid, "verified", annotator=annotator)
                rep.reviewed += 1
            finally:
                run_write(engine, actions.release_lease, fid, annotator=annotator)
            bar.update(1)
        bar.close()
    finally:
        engine.dispose()
    if rep.reviewed == 0 and rep.skipped_verified == rep.subset_frames and rep.subset_frames:
        rep.warnings.append("every subset frame was already verified; nothing to do")
    return rep
