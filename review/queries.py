"""Reads the label tool needs beyond db.queries: progress figures, correction statistics of the
auto labels, annotator throughput, gold-frame selection and agreement, and the predictions
layer's reads (model runs with predictions, a frame's predictions, the review queue).

Built on db's models; nothing here writes. Each function is bounded: counts come from the
trigger-kept counters or from indexed aggregates, and the per-row loops (correction pairs, gold
results) stream with yield_per.
"""
from __future__ import annotations

import heapq
import math
from datetime import datetime, timedelta
from typing import Any, Iterable, Iterator

import numpy as np
from sqlalchemy import and_, exists, func, select
from sqlalchemy.orm import Session, aliased

from db import queries as q
from db.models import SCENES, Annotator, AuditLog, Box, Drive, Frame, GoldReview, ModelRun, utcnow
from db.runs import covered_frames
from detector.metrics import match_frame
from geometry.angles import wrap_half_pi

ACTIVE_GAP_S = 300.0  # a pause longer than this between two actions is a break, not work
MIN_ACTIVE_S = 60.0   # below a minute of work a rate means nothing


def verified_scene_distribution(session: Session) -> dict[str, Any]:
    """Scenes of verified frames in the form of the paper's Table 2: counts and shares per scene,
    plus how many verified frames carry no tag yet. Read from the counters (no scan)."""
    counts = {s: 0 for s in SCENES}
    untagged = 0
    for row in q.frame_state_counts(session):
        if row["verification"] != "verified":
            continue
        if row["scene"]:
            counts[row["scene"]] += row["n"]
        else:
            untagged += row["n"]
    tagged = sum(counts.values())
    shares = {s: (counts[s] / tagged if tagged else None) for s in SCENES}
    return {"counts": counts, "shares": shares, "tagged": tagged, "untagged": untagged}


def correction_stats(session: Session) -> dict[str, Any]:
    """How much people change the auto labels.

    - shares, from the counters: rejected = rejected / reviewed auto boxes, corrected = edited /
      reviewed auto boxes (reviewed = accepted + rejected + corrected), added = added / final
      labels (accepted + corrected + added);
    - mean position change (m) and mean yaw change (deg, pi-periodic) over every live human
      correction and the auto box it replaced (boxes.corrects_box_id).
    """
    summary = q.progress_summary(session)
    r = summary["review"]
    reviewed = r["accepted"] + r["rejected"] + r["edited"]
    final = r["accepted"] + r["edited"] + r["added"]
    auto = aliased(Box)
    rows = session.execute(
        select(Box.cx, Box.cy, Box.yaw, auto.cx, auto.cy, auto.yaw)
        .join(auto, auto.id == Box.corrects_box_id)
        .where(Box.source == "human", Box.deleted_at.is_(None), Box.corrects_box_id.is_not(None))
        .execution_options(yield_per=5000))
    n = 0
    sum_pos = sum_yaw = 0.0
    for hx, hy, hyaw, ax, ay, ayaw in rows:
        n += 1
        sum_pos += math.hypot(hx - ax, hy - ay)
        sum_yaw += abs(float(wrap_half_pi(hyaw - ayaw)))
    return {
        "reviewed_auto": reviewed, "accepted": r["accepted"], "rejected": r["rejected"], "corrected": r["edited"],
        "added": r["added"], "pending": r["pending"],
        "share_rejected": r["rejected"] / reviewed if reviewed else None,
        "share_corrected": r["edited"] / reviewed if reviewed else None,
        "share_added": r["added"] / final if final else None,
        "n_corrections": n,
        "mean_position_change_m": sum_pos / n if n else None,
        "mean_yaw_change_deg": math.degrees(sum_yaw / n) if n else None,
    }


def annotator_rate(session: Session, annotator: str, *, window_h: float = 24.0,
                   now: datetime | None = None) -> dict[str, Any]:
    """Frames this annotator verified in the last window_h hours, per hour of active work.

    Active time is the sum of the gaps between the annotator's consecutive actions (audit log),
    each capped at ACTIVE_GAP_S, so a lunch break does not dilute the rate; below MIN_ACTIVE_S
    of work the rate is None.
    """
    now = now or utcnow()
    since = now - timedelta(hours=window_h)
    me = q.find_annotator_id(session, annotator)
    if me is None:
        return {"annotator": annotator, "verified": 0, "active_h": 0.0, "frames_per_hour": None,
                "verified_total": 0}
    verified = session.scalar(select(func.count()).select_from(Frame).where(
        Frame.verified_by_id == me, Frame.verification == "verified", Frame.verified_at >= since)) or 0
    total = session.scalar(select(func.count()).select_from(Frame).where(
        Frame.verified_by_id == me, Frame.verification == "verified")) or 0
    active = 0.0
    prev = None
    for (at,) in session.execute(select(AuditLog.at).where(AuditLog.annotator_id == me, AuditLog.at >= since)
                                 .order_by(AuditLog.at).execution_options(yield_per=5000)):
        if prev is not None:
            active += min((at - prev).total_seconds(), ACTIVE_GAP_S)
        prev = at
    hours = active / 3600.0
    return {"annotator": annotator, "verified": int(verified), "verified_total": int(total), "active_h": hours,
            "frames_per_hour": verified / hours if active >= MIN_ACTIVE_S and verified else None}


def pending_gold_review(session: Session, annotator: str, exclude: Iterable[int] = ()) -> GoldReview | None:
    """A gold review assigned to this annotator and not finished (served first), except the
    ones in `exclude` (skipped for now)."""
    me = q.find_annotator_id(session, annotator)
    if me is None:
        return None
    stmt = select(GoldReview).where(GoldReview.gold_annotator_id == me, GoldReview.state == "assigned")
    skip = list(exclude)
    if skip:
        stmt = stmt.where(GoldReview.id.not_in(skip))
    return session.scalars(stmt.order_by(GoldReview.id).limit(1)).first()


def gold_due(session: Session, annotator: str, share: float) -> bool:
    """True when this annotator has re-reviewed fewer than `share` x (frames they verified) gold
    frames: the next frame they ask for is then a gold frame."""
    if share <= 0:
        return False
    me = q.find_annotator_id(session, annotator)
    if me is None:
        return False
    verified = session.scalar(select(func.count()).select_from(Frame).where(
        Frame.verified_by_id == me, Frame.verification == "verified")) or 0
    gold = session.scalar(select(func.count()).select_from(GoldReview).where(
        GoldReview.gold_annotator_id == me)) or 0
    return gold < math.floor(share * verified)


def gold_candidate(session: Session, annotator: str) -> int | None:
    """A verified frame another annotator verified and nobody re-reviewed yet, else one this
    annotator has not re-reviewed; the earliest verified first (stable, so it is reproducible)."""
    me = q.find_annotator_id(session, annotator)
    base = select(Frame.id).where(Frame.verification == "verified", Frame.verified_by_id.is_not(None))
    if me is not None:
        base = base.where(Frame.verified_by_id != me)
    never = base.where(~exists().where(GoldReview.frame_id == Frame.id))
    fid = session.scalar(never.order_by(Frame.verified_at, Frame.id).limit(1))
    if fid is not None or me is None:
        return fid
    not_mine = base.where(~exists().where(and_(GoldReview.frame_id == Frame.id, GoldReview.gold_annotator_id == me)))
    return session.scalar(not_mine.order_by(Frame.verified_at, Frame.id).limit(1))


def original_auto_boxes(session: Session, frame_id: int) -> list[Box]:
    """The frame's auto boxes as auto-labelling left them (including ones a person later
    corrected, which are kept superseded with their numbers); for the blind gold view."""
    return list(session.scalars(select(Box).where(
        Box.frame_id == frame_id, Box.source == "auto",
        (Box.deleted_at.is_(None)) | (Box.deleted_reason == "superseded")).order_by(Box.id)))


def final_labels(session: Session, frame_id: int) -> list[Box]:
    """The frame's final labels: live boxes accepted, corrected or added."""
    return list(session.scalars(select(Box).where(
        Box.frame_id == frame_id, Box.deleted_at.is_(None), Box.source.in_(("auto", "human")),
        Box.review.in_(q.FINAL_REVIEW)).order_by(Box.id)))


def current_labels(session: Session, frame_id: int) -> list[Box]:
    """What the frame's labels are now: final ones, plus pending auto boxes on a frame not yet
    verified (what "copy the previous frame" copies)."""
    return list(session.scalars(select(Box).where(
        Box.frame_id == frame_id, Box.deleted_at.is_(None), Box.source.in_(("auto", "human")),
        Box.review.in_(q.CURRENT_REVIEW)).order_by(Box.id)))


def agreement_report(session: Session) -> dict[str, Any]:
    """Agreement from finished gold reviews, per annotator whose frames were re-reviewed
    ('original') and per gold annotator: frames, mean IoU of matched boxes, missed and extra
    boxes (missed = in the original labels but not in the gold ones; extra = the reverse)."""
    names: dict[int | None, str] = dict(session.execute(select(Annotator.id, Annotator.name)).all())

    def blank() -> dict[str, Any]:
        return {"frames": 0, "matched": 0, "missed": 0, "extra": 0, "iou_sum": 0.0}

    per_orig: dict[str, dict[str, Any]] = {}
    per_gold: dict[str, dict[str, Any]] = {}
    rows = session.execute(select(GoldReview.original_annotator_id, GoldReview.gold_annotator_id, GoldReview.result)
                           .where(GoldReview.state == "done").execution_options(yield_per=2000))
    for orig, gold, result in rows:
        if not result:
            continue
        for table, who in ((per_orig, names.get(orig, str(orig))), (per_gold, names.get(gold, str(gold)))):
            d = table.setdefault(who, blank())
            d["frames"] += 1
            d["matched"] += int(result.get("matched", 0))
            d["missed"] += int(result.get("missed", 0))
            d["extra"] += int(result.get("extra", 0))
            d["iou_sum"] += float(result.get("iou_sum", 0.0))

    def finish(table: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        out = {}
        for who, d in sorted(table.items()):
            m = d.pop("iou_sum")
            d["mean_iou"] = m / d["matched"] if d["matched"] else None
            out[who] = d
        return out

    return {"original": finish(per_orig), "gold": finish(per_gold)}


# ----------------------------------------------------------------------------- predictions
QUEUE_ORDERS = ("disagreement", "sigma")
QUEUE_CHUNK = 500   # covered frames per pair of box queries in the disagreement scan
MATCH_GROUP = 64    # frames matched in one detector.metrics.match_frame call


def prediction_runs(session: Session, kind: str = "radar_detector") -> list[ModelRun]:
    """Model runs of `kind` that hold at least one prediction, newest first (the predictions
    layer's run choice; its default is the first). One indexed probe per run."""
    has = exists().where(Box.model_run_id == ModelRun.id, Box.source == "prediction")
    return list(session.scalars(select(ModelRun).where(ModelRun.kind == kind, has)
                                .order_by(ModelRun.created_at.desc(), ModelRun.id.desc())))


def frame_predictions(session: Session, frame_id: int, run_id: int) -> list[Box]:
    """One run's live predictions on one frame, by id (ix_boxes_run_frame)."""
    return list(session.scalars(select(Box).where(
        Box.model_run_id == run_id, Box.frame_id == frame_id, Box.source == "prediction",
        Box.deleted_at.is_(None)).order_by(Box.id)))


def _current_label_filter():
    """Live boxes that are not rejected: the labels the label tool shows and counts (CURRENT_REVIEW;
    a verified frame has no pending box left, so this is its final labels). No source term: only
    auto and human boxes have a review (ck_boxes_review_iff_label), and a source term would lead
    SQLite to ix_boxes_source_review, a scan of every label, instead of ix_boxes_frame_review."""
    return (Box.deleted_at.is_(None), Box.review.in_(q.CURRENT_REVIEW))


def frame_disagreements(frames: list[tuple[Any, Any, Any]], iou_threshold: float = 0.5
                        ) -> list[tuple[int, int, int]]:
    """(tp, fp, fn) of each (key, labels (N, 5), predictions (M, 6) with scores) at iou_threshold,
    by detector.metrics.match_frame.

    Up to MATCH_GROUP frames go through one match_frame call (one call per frame costs about a
    millisecond of numpy overhead, most of a 100k-frame scan): each frame's boxes are moved along
    x to a place of their own, far enough that no box of one frame touches a box of another.
    Their IoU is then 0, below any threshold, so the greedy matching (predictions in descending
    score, ties in input order, each taking its best unmatched label) matches every frame exactly
    as a call of its own would; tests/test_labeltool_predictions.py checks that.
    """
    out: list[tuple[int, int, int]] = []
    for start in range(0, len(frames), MATCH_GROUP):
        group = [(np.asarray(g, np.float64).reshape(-1, 5), np.asarray(p, np.float64).reshape(-1, 6))
                 for _k, g, p in frames[start:start + MATCH_GROUP]]
        both = [(g, p) for g, p in group if len(g) and len(p)]
        counted: Iterator[tuple[int, int, int]] = iter(())
        if both:
            allb = np.concatenate([np.r_[g[:, :5], p[:, :5]] for g, p in both])
            reach = np.abs(allb[:, :2]).max() + np.hypot(allb[:, 2], allb[:, 3]).max()
            step = 2.0 * reach + 10.0
            gt, pr, owner_g, owner_p = [], [], [], []
            for k, (g, p) in enumerate(both):
                g, p = g.copy(), p.copy()
                g[:, 0] += k * step
                p[:, 0] += k * step
                gt.append(g)
                pr.append(p)
                owner_g.append(np.full(len(g), k))
                owner_p.append(np.full(len(p), k))
            m = match_frame(np.concatenate(gt), np.concatenate(pr), iou_threshold)
            og, op = np.concatenate(owner_g), np.concatenate(owner_p)
            tp = np.bincount(op[m.tp], minlength=len(both))
            fp = np.bincount(op[m.fp], minlength=len(both))
            fn = np.bincount(og[m.fn_mask], minlength=len(both))
            counted = iter(zip(tp.tolist(), fp.tolist(), fn.tolist(), strict=True))
        for g, p in group:
            out.append(next(counted) if len(g) and len(p) else (0, len(p), len(g)))
    return out


def review_queue(session: Session, run_id: int, order: str = "disagreement", *, limit: int = 50,
                 iou_threshold: float = 0.5) -> list[dict[str, Any]]:
    """Frames where a model run and the labels disagree most, worst first, at most `limit`.

    order "disagreement": FP + FN per frame, the run's predictions matched to the frame's current
    labels at iou_threshold with detector.metrics.match_frame (the predictions layer's matching;
    frame_disagreements),
    over the frames the run covers (detector.evaluate's coverage: a frame with no detection still
    counts its labels as misses). Streamed in chunks of QUEUE_CHUNK frames, two indexed queries
    per chunk, keeping only the top `limit`; frames without disagreement are left out.
    order "sigma": the frames whose predictions have the largest mean position variance
    ((var_x + var_y) / 2), one GROUP BY in SQL; sigma is its square root (an RMS sigma, metres).
    Ties: the lower frame id first. Each entry: frame_id, drive, index, verification, n_pred,
    n_labels, tp, fp, fn, sigma (None where not computed).
    """
    if order not in QUEUE_ORDERS:
        raise ValueError(f"review queue order {order!r} is not one of {', '.join(QUEUE_ORDERS)}")
    limit = int(limit)
    if not 1 <= limit <= 10_000:
        raise ValueError(f"review queue limit must be in 1..10000, got {limit}")
    run = session.get(ModelRun, run_id)
    if run is None:
        raise ValueError(f"no model run with id {run_id}")
    entries: list[dict[str, Any]] = []
    if order == "sigma":
        mean_var = func.avg((Box.var_x + Box.var_y) / 2.0)
        rows = session.execute(
            select(Box.frame_id, mean_var, func.count()).where(
                Box.model_run_id == run_id, Box.source == "prediction", Box.deleted_at.is_(None),
                Box.var_x.is_not(None), Box.var_y.is_not(None))
            .group_by(Box.frame_id).order_by(mean_var.desc(), Box.frame_id).limit(limit)).all()
        entries = [{"frame_id": fid, "n_pred": int(n), "sigma": math.sqrt(max(float(v), 0.0)),
                    "tp": None, "fp": None, "fn": None, "n_labels": None} for fid, v, n in rows]
    else:
        heap: list[tuple[int, int, dict[str, Any]]] = []   # (bad, -frame_id): the smallest is dropped first
        ids = [r[0] for r in covered_frames(session, run, None)]
        box_cols = (Box.frame_id, Box.cx, Box.cy, Box.length, Box.width, Box.yaw)
        for start in range(0, len(ids), QUEUE_CHUNK):
            chunk = ids[start:start + QUEUE_CHUNK]
            preds: dict[int, list] = {}
            for fid, *vals in session.execute(select(*box_cols, Box.score).where(
                    Box.model_run_id == run_id, Box.source == "prediction", Box.deleted_at.is_(None),
                    Box.frame_id.in_(chunk)).order_by(Box.frame_id, Box.id)):
                preds.setdefault(fid, []).append([float(v) if v is not None else 0.0 for v in vals])
            labels: dict[int, list] = {}
            for fid, *geom in session.execute(select(*box_cols).where(
                    *_current_label_filter(), Box.frame_id.in_(chunk)).order_by(Box.frame_id, Box.id)):
                labels.setdefault(fid, []).append([float(v) for v in geom])
            todo = [(fid, labels.get(fid, ()), preds.get(fid, ())) for fid in chunk if fid in preds or fid in labels]
            for (fid, g, p), (tp, fp, fn) in zip(todo, frame_disagreements(todo, iou_threshold), strict=True):
                bad = fp + fn
                if bad == 0:
                    continue
                key = (bad, -fid)
                if len(heap) < limit or key > heap[0][:2]:
                    e = {"frame_id": fid, "n_pred": len(p), "n_labels": len(g), "tp": tp, "fp": fp, "fn": fn,
                         "sigma": None}
                    (heapq.heappush if len(heap) < limit else heapq.heapreplace)(heap, (*key, e))
        entries = [e for *_k, e in sorted(heap, key=lambda t: (-t[0], -t[1]))]
    if entries:
        info = {fid: (name, idx, ver) for fid, name, idx, ver in session.execute(
            select(Frame.id, Drive.name, Frame.index, Frame.verification).join(Drive, Drive.id == Frame.drive_id)
            .where(Frame.id.in_([e["frame_id"] for e in entries])))}
        for e in entries:
            name, idx, ver = info[e["frame_id"]]
            e.update(drive=name, index=int(idx), verification=ver)
    return entries
