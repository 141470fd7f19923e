"""Choosing the verification subset (`radarlabel sample`): stratified over drives and time,
avoiding adjacent frames, optionally doubtful frames first, and never reshuffling finished work.

- Quotas: each drive gets `fraction` of its frames (largest-remainder rounding), minus what it
  already has in the subset.
- Time: a drive's frames, in index order, are cut into as many equal bins as its quota and one
  frame is drawn from each bin, so the subset covers the whole drive.
- Adjacency: a frame next to one already in the subset (index +-1) is drawn only when its bin
  has nothing else; above a fraction of 1/2 that cannot be avoided, and the report says how many
  adjacent pairs there are (a warning, never a failure).
- Doubt: the auto-labeller keeps a box when its label score reaches pipeline.min_score and its
  radar response (AUC) reaches radar_filter.auc_threshold (autolabel/run.py). A box is doubtful
  when it only just passed that cut: its label score lies less than SCORE_MARGIN (0.1) above
  min_score, or its AUC less than AUC_MARGIN (0.005) above auc_threshold; or when only one of
  the two LiDAR detectors found it (box provenance). The cuts are those of the auto-label run
  that wrote the box (its model_runs row's stored config), or autolabel/config.yaml where the
  box has no such run or the run's config lacks them. On the demo drive the margins make about
  6 % of the kept boxes doubtful by score and 4 % by AUC. A frame's doubt score (number of
  reasons among its live auto boxes, plus (1 - lowest label score) / 2 as a tie-break) is stored
  as subset_priority; with doubtful_first the new frames are queued most doubtful first, else in
  a seeded random order (so a partly verified subset is itself a random sample). Doubt orders
  the queue; which frames are drawn does not depend on it.
- Re-runs: frames already in the subset keep their place (db add_to_subset); a re-run with the
  same fraction adds nothing, a larger one appends.

The draw is seeded per drive (seed, drive id), so it does not depend on other drives.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from autolabel.config import AutolabelConfig, load_autolabel_config
from db import queries as q
from db.engine import id_filters, run_write, session_scope
from db.models import Box, Drive, Frame, ModelRun

SCORE_MARGIN = 0.1     # label score within this above pipeline.min_score: doubtful
AUC_MARGIN = 0.005     # AUC within this above radar_filter.auc_threshold: doubtful


@dataclass
class SampleReport:
    fraction: float
    frames: int
    target: int
    before: int
    added: int
    after: int
    adjacent_pairs: int
    relaxed: int                      # draws that had to take a frame next to a subset frame
    doubtful_added: int
    per_drive: dict[str, dict[str, int]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _quotas(sizes: dict[int, int], have: dict[int, int], fraction: float, need: int) -> dict[int, int]:
    """New frames per drive: fraction of each drive minus what it has, rounded by largest
    remainder so they sum to `need` (capped by what each drive has left)."""
    want = {d: max(0.0, fraction * n - have.get(d, 0)) for d, n in sizes.items()}
    room = {d: sizes[d] - have.get(d, 0) for d in sizes}
    base = {d: min(room[d], int(math.floor(w))) for d, w in want.items()}
    left = need - sum(base.values())
    order = sorted(sizes, key=lambda d: (-(want[d] - math.floor(want[d])), d))
    while left > 0:
        progressed = False
        for d in order:
            if left <= 0:
                break
            if base[d] < room[d]:
                base[d] += 1
                left -= 1
                progressed = True
        if not progressed:
            break
    return base


def _draw(indices: np.ndarray, in_subset: np.ndarray, quota: int, rng: np.random.Generator) -> tuple[list[int], int]:
    """Positions (into the drive's index-sorted frames) of `quota` new frames, one per time bin,
    avoiding neighbours of subset frames where the bin allows. Returns (positions, relaxed).
    Plain Python lists inside: a bin holds a few frames, where numpy's per-call cost dominates."""
    n = len(indices)
    idx: list[int] = indices.tolist()
    taken = set(indices[in_subset].tolist())
    chosen: list[int] = []
    relaxed = 0
    free: list[bool] = (~in_subset).tolist()
    edges: list[int] = np.floor(np.arange(quota + 1) * n / max(quota, 1)).astype(int).tolist()
    carry = 0
    for k in range(quota):
        cand = [p for p in range(edges[k], edges[k + 1]) if free[p]]
        want = 1 + carry
        carry = 0
        for _ in range(want):
            if not cand:
                carry += 1
                break
            ok = [p for p in cand if idx[p] - 1 not in taken and idx[p] + 1 not in taken]
            if ok:
                p = ok[int(rng.integers(len(ok)))]
            else:
                p = cand[int(rng.integers(len(cand)))]
                relaxed += 1
            chosen.append(p)
            taken.add(idx[p])
            free[p] = False
            cand.remove(p)
    if carry:  # bins that ran out of frames: take any frame left, non-adjacent first
        rest = np.flatnonzero(np.array(free, dtype=bool))
        rng.shuffle(rest)
        for p in sorted(rest.tolist(), key=lambda p: (idx[p] - 1 in taken or idx[p] + 1 in taken)):
            if carry == 0:
                break
            if idx[p] - 1 in taken or idx[p] + 1 in taken:
                relaxed += 1
            chosen.append(int(p))
            taken.add(idx[p])
            carry -= 1
    return chosen, relaxed


@dataclass(frozen=True)
class Cuts:
    """The auto-labeller's false-positive filter: a box is kept when its label score >= min_score
    and its AUC >= auc_threshold (autolabel/run.py)."""

    min_score: float
    auc_threshold: float

    @classmethod
    def of_config(cls, cfg: AutolabelConfig) -> Cuts:
        return cls(float(cfg.pipeline.min_score), float(cfg.radar_filter.auc_threshold))


def _stored(config: Any, section: str, key: str) -> float | None:
    """One number of a run's stored config (AutolabelConfig.to_dict()), None where it has none."""
    part = config.get(section) if isinstance(config, dict) else None
    v = part.get(key) if isinstance(part, dict) else None
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def run_cuts(session: Session, run_ids: Iterable[int | None]) -> dict[int | None, Cuts]:
    """The cuts per auto-label run id (None: boxes without a run), from each run's stored config,
    falling back to autolabel/config.yaml (read only when a run lacks them)."""
    keys = set(run_ids)
    ids = sorted(int(i) for i in keys if i is not None)
    stored = dict(session.execute(select(ModelRun.id, ModelRun.config)
                                  .where(ModelRun.id.in_(ids), ModelRun.kind == "autolabel")).all()) if ids else {}
    default: Cuts | None = None
    out: dict[int | None, Cuts] = {}
    for i in keys:
        config = stored.get(i) if i is not None else None
        score, auc = _stored(config, "pipeline", "min_score"), _stored(config, "radar_filter", "auc_threshold")
        if score is None or auc is None:
            default = default or Cuts.of_config(load_autolabel_config())
            score = default.min_score if score is None else score
            auc = default.auc_threshold if auc is None else auc
        out[i] = Cuts(score, auc)
    return out


def _disagree(prov: Any) -> bool:
    """True when the box's provenance shows one LiDAR detector found it and another did not."""
    if not isinstance(prov, dict):
        return False
    variants = prov.get("variants")
    if isinstance(variants, dict) and len(variants) >= 2:
        counts = [int(v or 0) for v in variants.values()]
        return min(counts) == 0 and max(counts) > 0
    return False


def doubt_scores(session: Session, frame_ids: Iterable[int], *, score_margin: float = SCORE_MARGIN,
                 auc_margin: float = AUC_MARGIN) -> dict[int, float]:
    """Doubt per frame from its live auto boxes: +1 when a box's label score is below its run's
    min_score + score_margin, +1 when a box's AUC is below its run's auc_threshold + auc_margin,
    +1 when the LiDAR detectors disagree on a box, plus (1 - lowest label score) / 2 as a
    tie-break. 0 for a frame without auto boxes."""
    ids = list(frame_ids)
    conn = session.connection()   # Core rows: a draw reads the boxes of ~25,000 frames
    cuts: dict[int | None, Cuts] = {}
    acc: dict[int, list[Any]] = {}   # frame id -> [lowest score, near score cut, near AUC cut, disagree]
    for where in id_filters(conn, Box.frame_id, ids):
        # One row per frame, run and provenance: the cuts are per run, so "some box is near its
        # run's cut" is "the run's lowest value is"; boxes without provenance collapse to one row.
        groups = conn.execute(select(Box.frame_id, Box.model_run_id, Box.provenance, func.min(Box.score),
                                     func.min(Box.auc))
                              .where(where, Box.source == "auto", Box.deleted_at.is_(None))
                              .group_by(Box.frame_id, Box.model_run_id, Box.provenance)).all()
        missing = {g[1] for g in groups} - cuts.keys()
        if missing:
            cuts.update(run_cuts(session, missing))
        for fid, run_id, prov, score, auc in groups:
            c = cuts[run_id]
            a = acc.setdefault(fid, [None, False, False, False])
            if score is not None:
                a[0] = score if a[0] is None else min(a[0], score)
                a[1] = a[1] or score < c.min_score + score_margin
            a[2] = a[2] or (auc is not None and auc < c.auc_threshold + auc_margin)
            a[3] = a[3] or _disagree(prov)
    out = {i: 0.0 for i in ids}
    for fid, (lo, *reasons) in acc.items():
        lo = 1.0 if lo is None else lo
        out[fid] = float(sum(reasons)) + 0.5 * (1.0 - min(max(lo, 0.0), 1.0))
    return out


def subset_size_and_adjacent_pairs(session: Session) -> tuple[int, int]:
    """(frames in the subset, pairs of them that are neighbours in their drive: index differs by
    1), in one query."""
    prev = func.lag(Frame.index).over(partition_by=Frame.drive_id, order_by=Frame.index)
    gaps = select((Frame.index - prev).label("gap")).where(Frame.in_subset.is_(True)).subquery()
    n, adj = session.execute(select(func.count(), func.count().filter(gaps.c.gap == 1)).select_from(gaps)).one()
    return int(n), int(adj)


def sample_subset(engine: Engine, fraction: float, *, seed: int = 0, doubtful_first: bool = False,
                  score_margin: float = SCORE_MARGIN, auc_margin: float = AUC_MARGIN) -> SampleReport:
    """Grow the verification subset to `fraction` of all frames (see the module doc)."""
    try:
        fraction = float(fraction)
    except (TypeError, ValueError):
        raise ValueError(f"--fraction must be a number in (0, 1], got {fraction!r}") from None
    if not (0.0 < fraction <= 1.0) or not math.isfinite(fraction):
        raise ValueError(f"--fraction must be in (0, 1], got {fraction}")
    warnings: list[str] = []
    with session_scope(engine) as s:
        sizes = dict(s.execute(select(Frame.drive_id, func.count()).group_by(Frame.drive_id)).all())
        have = dict(s.execute(select(Frame.drive_id, func.count()).where(Frame.in_subset.is_(True))
                              .group_by(Frame.drive_id)).all())
        names = dict(s.execute(select(Drive.id, Drive.name)).all())
    total = int(sum(sizes.values()))
    before = int(sum(have.values()))
    if total == 0:
        raise ValueError("the database holds no frames; run `radarlabel build` first")
    target = int(round(fraction * total))
    need = target - before
    if need <= 0:
        if need < 0:
            warnings.append(f"the subset already holds {before} frames ({100.0 * before / total:.1f} %), more than "
                            f"{100 * fraction:.1f} %; a re-run never removes frames")
        with session_scope(engine) as s:
            _n, adj = subset_size_and_adjacent_pairs(s)
        return SampleReport(fraction, total, target, before, 0, before, adj, 0, 0, {}, warnings)
    if fraction > 0.5:
        warnings.append(f"a fraction of {fraction:.2f} cannot avoid adjacent frames (more than every other frame); "
                        "adjacent frames are allowed where needed")
    quotas = _quotas(sizes, have, fraction, need)
    new_ids: list[int] = []
    relaxed = 0
    per_drive: dict[str, dict[str, int]] = {}
    with session_scope(engine) as s:
        for drive_id in sorted(sizes):
            quota = quotas.get(drive_id, 0)
            per_drive[names.get(drive_id, str(drive_id))] = {"frames": int(sizes[drive_id]),
                                                             "before": int(have.get(drive_id, 0)), "added": quota}
            if quota <= 0:
                continue
            rows = s.connection().execute(select(Frame.id, Frame.index, Frame.in_subset)   # Core rows, not ORM
                                          .where(Frame.drive_id == drive_id).order_by(Frame.index)).all()
            ids = np.array([r[0] for r in rows], dtype=np.int64)
            idx = np.array([r[1] for r in rows], dtype=np.int64)
            ins = np.array([bool(r[2]) for r in rows], dtype=bool)
            rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(drive_id)])
            pos, rel = _draw(idx, ins, quota, rng)
            relaxed += rel
            new_ids.extend(int(ids[p]) for p in pos)
        doubt = doubt_scores(s, new_ids, score_margin=score_margin, auc_margin=auc_margin)
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5EED])
    key = rng.random(len(new_ids))
    if doubtful_first:
        order = sorted(range(len(new_ids)), key=lambda i: (-doubt[new_ids[i]], key[i]))
    else:
        order = sorted(range(len(new_ids)), key=lambda i: key[i])
    ordered = [new_ids[i] for i in order]
    added = run_write(engine, q.add_to_subset, ordered, [doubt[i] for i in ordered])
    if relaxed and fraction <= 0.5:
        warnings.append(f"{relaxed} frame(s) had to be taken next to a subset frame (their time bins had no other)")
    with session_scope(engine) as s:
        after, adj = subset_size_and_adjacent_pairs(s)
    return SampleReport(fraction, total, target, before, int(added), after, adj, relaxed,
                        sum(1 for i in new_ids if doubt[i] >= 1.0), per_drive, warnings)
