"""The label tool's logic, independent of viser: one ReviewSession per browser.

A session holds what one client sees: its annotator name, the open frame, the selected box and
an undo / redo history that lives within the frame. Every action is one DB transaction at the
moment it happens (db.actions through db.engine.run_write): there is no save button, and the
transaction also renews the session's lease on the frame, so the lease check and the write are
atomic. A refused action (someone else's newer row version, a lease held by another annotator,
an invalid value) comes back as a Result with ok=False and a message that says why; the frame
is then re-read so the client sees the current state. Nothing raises to the caller except
programming errors.

Undo and redo are DB actions too: each history entry knows the row versions its last run left,
so undoing a change someone else has since overwritten is refused like any stale edit.

The predictions layer: a session shows one model run's predictions of the open frame
(PredictionView, never labels: they cannot be selected as boxes or reviewed), matched to the
frame's current labels with detector.metrics.match_frame (prediction_layer: TP / FP / FN). A
selected prediction can be adopted as a label (db.actions.adopt_prediction), undone like an
added box. Controller.review_queue ranks frames by disagreement (review.queries.review_queue).

Gold frames (quality control): a share of verified frames is served again, blind, to a different
annotator. The gold annotator sees the frame's auto boxes as auto-labelling left them and works
on a private copy (the verified labels are final and are not touched); "Mark verified" stores
the gold boxes and the agreement with the original labels (matched IoU, missed and extra boxes)
in one transaction (db.actions.record_gold_result).
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from sqlalchemy import select
from sqlalchemy.engine import Engine

from db import queries as q
from db.engine import run_write, session_scope, sqlite_path
from db.errors import ConflictError, DatabaseBusyError, InvalidEditError, LeaseHeldError, RecordNotFoundError
from db.models import SCENES, Box, Drive, Frame, GoldReview, utcnow
from db.validation import finite, validate_human_box
from geometry.angles import wrap_half_pi
from review import queries as lq
from store.frame_files import FrameDataError, FrameFiles, load_sweep

VEHICLE_LENGTH_M = 4.5   # a new box: the fitter's vehicle prior (autolabel GeometricDetectorConfig)
VEHICLE_WIDTH_M = 1.85
NEIGHBOUR_RADIUS_M = 20.0
OVERLAP_IOU = 0.1        # "copy previous frame" skips boxes that overlap one already here by more
MARK_STATES = ("verified", "skipped", "flagged")


# ----------------------------------------------------------------------------- plain views

def _item_at(items: Sequence[Any], x: float, y: float, margin_m: float) -> Any | None:
    """The item (anything with .params = cx, cy, length, width, yaw) whose box, grown by margin_m
    on every side, holds the ground point (x, y); the nearest centre when several do."""
    from geometry.boxes import points_in_boxes

    if not items:
        return None
    arr = np.array([b.params for b in items], dtype=np.float64)
    arr[:, 2] += 2 * margin_m
    arr[:, 3] += 2 * margin_m
    hit = np.flatnonzero(points_in_boxes(np.array([[x, y]]), arr)[0])
    if not len(hit):
        return None
    d = np.hypot(arr[hit, 0] - x, arr[hit, 1] - y)
    return items[int(hit[int(np.argmin(d))])]

@dataclass(frozen=True)
class BoxView:
    """A box as the client sees it (a detached copy of the row)."""

    id: int
    source: str
    review: str | None
    cx: float
    cy: float
    length: float
    width: float
    yaw: float
    z: float | None = None
    height: float | None = None
    score: float | None = None
    auc: float | None = None
    lidar_points: int | None = None
    provenance: Any = None
    corrects_box_id: int | None = None
    version: int = 1
    derived_from_box_id: int | None = None   # adopted from this prediction
    model_run_id: int | None = None

    @classmethod
    def of(cls, b: Box) -> "BoxView":
        return cls(b.id, b.source, b.review, b.cx, b.cy, b.length, b.width, b.yaw, b.z, b.height, b.score,
                   b.auc, b.lidar_points, b.provenance, b.corrects_box_id, b.version, b.derived_from_box_id,
                   b.model_run_id)

    @property
    def params(self) -> tuple[float, float, float, float, float]:
        return (self.cx, self.cy, self.length, self.width, self.yaw)

    @property
    def range_m(self) -> float:
        return math.hypot(self.cx, self.cy)

    @property
    def azimuth(self) -> float:
        return math.atan2(self.cy, self.cx)

    @property
    def is_label(self) -> bool:
        """Counts as a label now (not rejected)."""
        return self.review != "rejected"


@dataclass(frozen=True)
class PredictionView:
    """A model prediction of the open frame (detached), with its stored uncertainty (DESIGN.md:
    position covariance var_x, cov_xy, var_y in m^2; sigma_length, sigma_width in m; sigma_yaw in
    rad; None where the run has no variance head)."""

    id: int
    model_run_id: int
    cx: float
    cy: float
    length: float
    width: float
    yaw: float
    score: float | None
    var_x: float | None = None
    cov_xy: float | None = None
    var_y: float | None = None
    sigma_length: float | None = None
    sigma_width: float | None = None
    sigma_yaw: float | None = None

    @classmethod
    def of(cls, b: Box) -> "PredictionView":
        return cls(b.id, b.model_run_id, b.cx, b.cy, b.length, b.width, b.yaw, b.score, b.var_x, b.cov_xy,
                   b.var_y, b.sigma_length, b.sigma_width, b.sigma_yaw)

    @property
    def params(self) -> tuple[float, float, float, float, float]:
        return (self.cx, self.cy, self.length, self.width, self.yaw)

    @property
    def covariance(self) -> np.ndarray | None:
        """The (2, 2) position covariance, or None when the run stored none."""
        if self.var_x is None or self.var_y is None:
            return None
        from geometry.uncertainty_shapes import covariance_matrix

        return covariance_matrix(self.var_x, self.cov_xy or 0.0, self.var_y)


@dataclass(frozen=True)
class PredictionItem:
    """One prediction of the layer and how it fares against the frame's current labels."""

    pred: PredictionView
    status: str                     # "TP" | "FP"
    label_id: int | None = None     # the matched label (TP)
    iou: float = 0.0
    adopted_as: int | None = None   # a live human box adopted from this prediction


@dataclass(frozen=True)
class PredictionLayer:
    """The predictions layer of the open frame: TP/FP per prediction, FN labels, at iou_threshold
    (detector.metrics.match_frame, greedy in descending score)."""

    run_id: int | None
    items: tuple[PredictionItem, ...] = ()
    fn_labels: tuple[BoxView, ...] = ()
    iou_threshold: float = 0.5
    note: str = ""                  # why the layer is empty, if it is

    @property
    def counts(self) -> dict[str, int]:
        return {"TP": sum(i.status == "TP" for i in self.items), "FP": sum(i.status == "FP" for i in self.items),
                "FN": len(self.fn_labels)}

    def item(self, pid: int | None) -> PredictionItem | None:
        return next((i for i in self.items if i.pred.id == pid), None) if pid is not None else None


@dataclass(frozen=True)
class FrameView:
    id: int
    drive_id: int
    drive_name: str
    index: int
    radar_t: float
    scene: str | None
    verification: str
    note: str | None
    version: int
    in_subset: bool
    subset_order: int | None
    files: FrameFiles
    lidar_xy: tuple[float, float]          # the LiDAR's position in the radar frame (calibration)


@dataclass(frozen=True)
class Result:
    """What an action did. ok=False: refused, nothing changed (message says why)."""

    ok: bool
    message: str = ""
    level: str = "info"          # info | warning | error
    frame_changed: bool = False  # another frame is open now (redraw everything)


@dataclass
class GoldState:
    review_id: int
    original_annotator: str | None
    boxes: dict[int, BoxView]
    orig: dict[int, BoxView]
    deleted: set[int] = field(default_factory=set)
    next_id: int = -1


@dataclass(frozen=True)
class ControllerConfig:
    lease_ttl_s: float = 600.0
    gold_share: float = 0.05        # share of an annotator's verified count re-reviewed as gold frames
    gold_iou: float = 0.5           # IoU at which a gold box matches an original one
    default_yaw: float = -math.pi / 4  # a new box with no neighbours: the ego's forward axis for the
                                       # front-left corner radar (mount yaw +45 deg)
    advance_after_finish: bool = True  # verified / skipped / flagged -> open the next unverified frame
    subset_navigation: bool = True     # next / previous frame walk the subset (else the drive)
    prediction_iou: float = 0.5        # IoU at which a prediction matches a label (TP / FP / FN)
    queue_limit: int = 50              # entries of the review queue
    queue_max_age_s: float = 30.0      # the review queue is recomputed after this long (or on refresh)


class Controller:
    """Shared by every session of one server: the engine, the config, progress caching."""

    def __init__(self, engine: Engine, config: ControllerConfig | None = None, *,
                 clock: Callable[[], datetime] = utcnow, data_base_dir: str | Path | None = None) -> None:
        self.engine = engine
        self.config = config or ControllerConfig()
        self.clock = clock
        if data_base_dir is None:
            p = sqlite_path(str(engine.url))
            data_base_dir = p.parent if p is not None else None
        self.data_base_dir = Path(data_base_dir) if data_base_dir is not None else None
        self._progress_cache: dict[str, tuple[float, dict]] = {}
        self._queue_cache: dict[tuple[int, str], tuple[float, list]] = {}
        self._lock = threading.Lock()

    def session(self, annotator: str) -> "ReviewSession":
        return ReviewSession(self, annotator)

    def progress(self, annotator: str, *, max_age_s: float = 5.0) -> dict[str, Any]:
        """The progress panel's figures (cached for max_age_s; corrections and agreement scan)."""
        now = time.monotonic()
        with self._lock:
            hit = self._progress_cache.get(annotator)
            if hit is not None and now - hit[0] < max_age_s:
                return hit[1]
        with session_scope(self.engine) as s:
            summary = q.progress_summary(s)
            out = {"summary": summary,
                   "target": summary["verification"]["subset"],
                   "subset_verified": summary["verification"]["subset_verified"],
                   "scenes": lq.verified_scene_distribution(s),
                   "rate": lq.annotator_rate(s, annotator, now=self.clock()),
                   "corrections": lq.correction_stats(s),
                   "agreement": lq.agreement_report(s)}
        with self._lock:
            self._progress_cache[annotator] = (now, out)
        return out

    def invalidate_progress(self) -> None:
        with self._lock:
            self._progress_cache.clear()

    # ------------------------------------------------------------------ predictions
    def prediction_runs(self) -> list[tuple[int, str]]:
        """(id, name) of the radar-detector runs that hold predictions, newest first."""
        with session_scope(self.engine) as s:
            return [(r.id, r.name) for r in lq.prediction_runs(s)]

    def review_queue(self, run_id: int, order: str = "disagreement", *, max_age_s: float | None = None
                     ) -> list[dict[str, Any]]:
        """The review queue of a run (review.queries.review_queue), cached for max_age_s
        (default config.queue_max_age_s): the disagreement scan reads every covered frame."""
        age = self.config.queue_max_age_s if max_age_s is None else max_age_s
        key = (int(run_id), order)
        now = time.monotonic()
        with self._lock:
            hit = self._queue_cache.get(key)
            if hit is not None and now - hit[0] < age:
                return hit[1]
        with session_scope(self.engine) as s:
            out = lq.review_queue(s, run_id, order, limit=self.config.queue_limit,
                                  iou_threshold=self.config.prediction_iou)
        with self._lock:
            self._queue_cache[key] = (now, out)
        return out


# ----------------------------------------------------------------------------- DB / scratch ops
class _DBOps:
    """The db.actions primitives bound to one transaction, returning detached views."""

    def __init__(self, session, annotator: str, frame_id: int, now: datetime) -> None:  # noqa: ANN001
        self.s, self.who, self.frame_id, self.now = session, annotator, frame_id, now

    def _kw(self, v: int) -> dict[str, Any]:
        return {"annotator": self.who, "expected_version": v, "now": self.now}

    def accept(self, bid: int, v: int) -> BoxView:
        return BoxView.of(q.accept_box(self.s, bid, **self._kw(v)))

    def reject(self, bid: int, v: int) -> BoxView:
        return BoxView.of(q.reject_box(self.s, bid, **self._kw(v)))

    def delete(self, bid: int, v: int) -> BoxView:
        return BoxView.of(q.delete_box(self.s, bid, **self._kw(v)))

    def revert(self, bid: int, v: int) -> BoxView:
        return BoxView.of(q.revert_box(self.s, bid, **self._kw(v)))

    def restore(self, bid: int, v: int) -> BoxView:
        return BoxView.of(q.restore_box(self.s, bid, **self._kw(v)))

    def edit(self, bid: int, v: int, **vals: float) -> BoxView:
        return BoxView.of(q.edit_box(self.s, bid, **self._kw(v), **vals))

    def add(self, **vals: float) -> BoxView:
        return BoxView.of(q.add_box(self.s, self.frame_id, annotator=self.who, now=self.now, **vals))

    def adopt(self, prediction_id: int) -> BoxView:
        return BoxView.of(q.adopt_prediction(self.s, prediction_id, annotator=self.who, frame_id=self.frame_id,
                                             now=self.now))

    def accept_all(self, versions: dict[int, int]) -> list[BoxView]:
        return [BoxView.of(b) for b in q.accept_all(self.s, self.frame_id, annotator=self.who,
                                                    expected_versions=versions, now=self.now)]

    def set_review(self, bid: int, state: str, v: int) -> BoxView:
        fn = {"pending": self.revert, "accepted": self.accept, "rejected": self.reject}[state]
        return fn(bid, v)

    def mark(self, state: str, note: str | None, v: int | None) -> int:
        state = "unverified" if state == "in_progress" else state
        return q.mark_frame(self.s, self.frame_id, state, annotator=self.who, note=note, expected_version=v,
                            now=self.now).version

    def set_scene(self, frame_ids: Sequence[int], scene: str | None, versions: dict[int, int] | None) -> dict[int, int]:
        q.set_scene(self.s, frame_ids, scene, annotator=self.who, expected_versions=versions, now=self.now)
        return {f.id: f.version for f in self.s.scalars(select(Frame).where(Frame.id.in_(list(frame_ids))))}


class _ScratchOps:
    """The same verdicts on a gold review's private copy of the boxes (no DB writes)."""

    def __init__(self, gold: GoldState) -> None:
        self.g = gold

    def _live(self, bid: int) -> BoxView:
        b = self.g.boxes.get(bid)
        if b is None or bid in self.g.deleted:
            raise InvalidEditError(f"box {bid} is not a live box of this gold review")
        return b

    def _put(self, b: BoxView) -> BoxView:
        b = replace(b, version=b.version + 1)
        self.g.boxes[b.id] = b
        return b

    def accept(self, bid: int, v: int) -> BoxView:
        b = self._live(bid)
        return b if b.review in ("accepted", "edited", "added") else self._put(replace(b, review="accepted"))

    def reject(self, bid: int, v: int) -> BoxView:
        b = self._live(bid)
        if b.source == "human":
            self.g.deleted.add(bid)
            return b
        return self._put(replace(b, review="rejected"))

    delete = reject

    def edit(self, bid: int, v: int, **vals: float) -> BoxView:
        b = self._live(bid)
        cur = {"cx": b.cx, "cy": b.cy, "length": b.length, "width": b.width, "yaw": b.yaw, "z": b.z,
               "height": b.height}
        cur.update(vals)
        ok = validate_human_box(**cur)
        return self._put(replace(b, review="edited" if b.source == "auto" else b.review, **ok))

    def add(self, **vals: float) -> BoxView:
        ok = validate_human_box(**vals)
        bid = self.g.next_id
        self.g.next_id -= 1
        b = BoxView(bid, "human", "added", **ok)
        self.g.boxes[bid] = b
        return b

    def accept_all(self, versions: dict[int, int]) -> list[BoxView]:
        out = []
        for bid, b in list(self.g.boxes.items()):
            if bid not in self.g.deleted and b.review == "pending":
                out.append(self._put(replace(b, review="accepted")))
        return out


# ----------------------------------------------------------------------------- undo history
class _Entry:
    """One undoable action: undo(ops) / redo(ops) run inside one transaction and return the box
    id to select afterwards. Row versions the last run left are kept in self.ver."""

    label = "action"

    def undo(self, ops: _DBOps) -> int | None:  # pragma: no cover - interface
        raise NotImplementedError

    def redo(self, ops: _DBOps) -> int | None:  # pragma: no cover - interface
        raise NotImplementedError


class _Review(_Entry):
    def __init__(self, label: str, box: BoxView, before: str, after: str) -> None:
        self.label, self.bid, self.before, self.after, self.v = label, box.id, before, after, box.version

    def undo(self, ops: _DBOps) -> int | None:
        self.v = ops.set_review(self.bid, self.before, self.v).version
        return self.bid

    def redo(self, ops: _DBOps) -> int | None:
        self.v = ops.set_review(self.bid, self.after, self.v).version
        return self.bid


class _HumanEdit(_Entry):
    def __init__(self, label: str, box: BoxView, before: dict, after: dict) -> None:
        self.label, self.bid, self.before, self.after, self.v = label, box.id, before, after, box.version

    def undo(self, ops: _DBOps) -> int | None:
        self.v = ops.edit(self.bid, self.v, **self.before).version
        return self.bid

    def redo(self, ops: _DBOps) -> int | None:
        self.v = ops.edit(self.bid, self.v, **self.after).version
        return self.bid


class _AutoEdit(_Entry):
    """An edit of an auto box: the auto box is superseded by a new human correction."""

    def __init__(self, label: str, auto: BoxView, human: BoxView, after: dict) -> None:
        self.label, self.aid, self.before_review = label, auto.id, auto.review
        self.hid, self.hv, self.after, self.av = human.id, human.version, after, None

    def undo(self, ops: _DBOps) -> int | None:
        auto = ops.revert(self.hid, self.hv)
        if self.before_review != "pending":
            auto = ops.set_review(self.aid, self.before_review, auto.version)
        self.av = auto.version
        return self.aid

    def redo(self, ops: _DBOps) -> int | None:
        h = ops.edit(self.aid, self.av, **self.after)
        self.hid, self.hv = h.id, h.version
        return self.hid


class _Added(_Entry):
    def __init__(self, label: str, box: BoxView) -> None:
        self.label, self.bid, self.v = label, box.id, box.version

    def undo(self, ops: _DBOps) -> int | None:
        self.v = ops.delete(self.bid, self.v).version
        return None

    def redo(self, ops: _DBOps) -> int | None:
        self.v = ops.restore(self.bid, self.v).version
        return self.bid


class _DeletedHuman(_Entry):
    def __init__(self, label: str, box: BoxView) -> None:
        self.label, self.bid, self.v = label, box.id, box.version

    def undo(self, ops: _DBOps) -> int | None:
        self.v = ops.restore(self.bid, self.v).version
        return self.bid

    def redo(self, ops: _DBOps) -> int | None:
        self.v = ops.delete(self.bid, self.v).version
        return None


class _Multi(_Entry):
    def __init__(self, label: str, parts: list[_Entry]) -> None:
        self.label, self.parts = label, parts

    def undo(self, ops: _DBOps) -> int | None:
        for p in reversed(self.parts):
            p.undo(ops)
        return None

    def redo(self, ops: _DBOps) -> int | None:
        for p in self.parts:
            p.redo(ops)
        return None


class _Mark(_Entry):
    def __init__(self, label: str, before: tuple[str, str | None], after: tuple[str, str | None], v: int) -> None:
        self.label, self.before, self.after, self.v = label, before, after, v

    def undo(self, ops: _DBOps) -> int | None:
        self.v = ops.mark(self.before[0], self.before[1], self.v)
        return None

    def redo(self, ops: _DBOps) -> int | None:
        self.v = ops.mark(self.after[0], self.after[1], self.v)
        return None


class _Scene(_Entry):
    def __init__(self, label: str, before: dict[int, str | None], after: str | None, versions: dict[int, int]) -> None:
        self.label, self.before, self.after, self.ver = label, before, after, versions

    def undo(self, ops: _DBOps) -> int | None:
        groups: dict[str | None, list[int]] = {}
        for fid, sc in self.before.items():
            groups.setdefault(sc, []).append(fid)
        for sc, ids in groups.items():
            self.ver.update(ops.set_scene(ids, sc, {i: self.ver[i] for i in ids}))
        return None

    def redo(self, ops: _DBOps) -> int | None:
        ids = list(self.before)
        self.ver.update(ops.set_scene(ids, self.after, {i: self.ver[i] for i in ids}))
        return None


class _Snapshot(_Entry):
    """Gold reviews undo by restoring the private copy as it was."""

    def __init__(self, label: str, before: tuple, after: tuple | None = None) -> None:
        self.label, self.before, self.after = label, before, after


def _vals(b: BoxView) -> dict[str, float]:
    return {"cx": b.cx, "cy": b.cy, "length": b.length, "width": b.width, "yaw": b.yaw}


# ----------------------------------------------------------------------------- the session
class ReviewSession:
    """One client's review state and actions. Thread-safe: viser runs callbacks on a pool."""

    def __init__(self, controller: Controller, annotator: str) -> None:
        self.c = controller
        self.annotator = self._clean_name(annotator)
        self.frame: FrameView | None = None
        self.boxes: list[BoxView] = []
        self.selected: int | None = None
        self.undo_stack: list[_Entry] = []
        self.redo_stack: list[_Entry] = []
        self.gold: GoldState | None = None
        self.lease_note: str | None = None     # why this client's frame is read-only, if it is
        self.saved_actions = 0                  # actions committed by this session (acknowledged)
        self.last_result = Result(True, "")
        self.lock = threading.RLock()
        self._ground_cache: tuple[int, Any] | None = None
        self._skipped_gold: set[int] = set()    # gold reviews skipped in this session (served later)
        # the predictions layer: a model run's predictions on the open frame (never labels)
        self.run_id: int | None = None          # None: the newest radar-detector run, on first use
        self.show_predictions = False
        self.predictions: list[PredictionView] = []
        self.selected_prediction: int | None = None

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _clean_name(name: str) -> str:
        from db.validation import annotator_name

        return annotator_name(name)

    def box(self, bid: int | None) -> BoxView | None:
        return next((b for b in self.boxes if b.id == bid), None) if bid is not None else None

    @property
    def selected_box(self) -> BoxView | None:
        return self.box(self.selected)

    @property
    def read_only(self) -> bool:
        return self.lease_note is not None and self.gold is None

    def _done(self, r: Result) -> Result:
        self.last_result = r
        return r

    def _refuse(self, exc: BaseException) -> Result:
        if isinstance(exc, LeaseHeldError):
            msg = f"Refused: {exc}"
        elif isinstance(exc, ConflictError):
            msg = f"Refused, someone else changed it first: {exc}"
        elif isinstance(exc, InvalidEditError):
            msg = f"Invalid: {exc}"
        elif isinstance(exc, DatabaseBusyError):
            msg = f"Not saved, the database is busy: {exc}"
        else:
            msg = f"Not saved: {exc}"
        level = "warning" if isinstance(exc, InvalidEditError) else "error"
        try:
            self._reload()
        except Exception:  # noqa: BLE001 - keep the refusal message even if the re-read fails
            pass
        return self._done(Result(False, msg, level))

    def _txn(self, fn: Callable[[_DBOps], Any]) -> Any:
        """Run fn(ops) as one write transaction that also renews this session's lease."""
        frame = self.frame
        assert frame is not None
        now = self.c.clock()

        def work(s):  # noqa: ANN001, ANN202
            q.acquire_lease(s, frame.id, annotator=self.annotator, ttl_s=self.c.config.lease_ttl_s, now=now)
            return fn(_DBOps(s, self.annotator, frame.id, now))

        out = run_write(self.c.engine, work)
        self.lease_note = None
        return out

    def _act(self, label: str, fn: Callable[[Any], tuple[_Entry | None, int | None, str]]) -> Result:
        """Run an action: fn(ops) -> (undo entry, box to select, message). DB mode: one
        transaction; gold mode: on the private copy, with a snapshot for undo."""
        with self.lock:
            if self.frame is None:
                return self._done(Result(False, "no frame is open", "warning"))
            if self.gold is not None:
                before = self._gold_snapshot()
                try:
                    _entry, sel, msg = fn(_ScratchOps(self.gold))
                except (InvalidEditError, ValueError) as exc:
                    self._gold_restore(before)
                    return self._done(Result(False, f"Invalid: {exc}", "warning"))
                if msg is None:  # nothing changed
                    return self._done(Result(True, "nothing to do"))
                self.undo_stack.append(_Snapshot(label, before))
                self.redo_stack.clear()
                self._gold_boxes()
                self.selected = sel if self.box(sel) is not None else None
                return self._done(Result(True, msg))
            try:
                entry, sel, msg = self._txn(fn)
            except (ConflictError, InvalidEditError, RecordNotFoundError, DatabaseBusyError) as exc:
                return self._refuse(exc)
            if msg is None:  # nothing changed (the lease was renewed)
                return self._done(Result(True, "nothing to do"))
            self.saved_actions += 1
            if entry is not None:
                self.undo_stack.append(entry)
                self.redo_stack.clear()
            self.c.invalidate_progress()
            self._reload()
            self.selected = sel if self.box(sel) is not None else None
            return self._done(Result(True, msg or label))

    # ------------------------------------------------------------------ reading
    def _frame_view(self, s, frame: Frame) -> FrameView:  # noqa: ANN001
        drive = s.get(Drive, frame.drive_id)
        calib = drive.effective_calibration if drive is not None else None
        files = FrameFiles.from_rows(frame, drive.data_dir if drive is not None else None, self.c.data_base_dir,
                                     drive.meta if drive is not None else None)
        return FrameView(frame.id, frame.drive_id, drive.name if drive else str(frame.drive_id), frame.index,
                         frame.radar_t, frame.scene, frame.verification, frame.verification_note, frame.version,
                         bool(frame.in_subset), frame.subset_order, files,
                         (float(calib[0]), float(calib[1])) if calib else (0.0, 0.0))

    def _reload(self) -> None:
        if self.frame is None:
            return
        if self.gold is not None:
            with session_scope(self.c.engine) as s:
                self.frame = self._frame_view(s, q.get_frame(s, self.frame.id))
            self._gold_boxes()
            return
        with session_scope(self.c.engine) as s:
            fb = q.frame_with_boxes(s, self.frame.id)
            self.frame = self._frame_view(s, fb.frame)
            self.boxes = [BoxView.of(b) for b in fb.boxes]
            self._read_predictions(s)
        if self.box(self.selected) is None:
            self.selected = None

    def reload(self) -> Result:
        """Re-read the open frame (another window or person may have changed it)."""
        with self.lock:
            self._reload()
            return self._done(Result(True, "frame reloaded"))

    # ------------------------------------------------------------------ opening frames
    def open_frame(self, frame_id: int, *, gold_review_id: int | None = None, message: str = "") -> Result:
        """Open a frame: release the lease on the previous one and take this one's, in one
        transaction. A frame leased to someone else opens read-only."""
        with self.lock:
            old = self.frame
            now = self.c.clock()
            lease_note = None

            def swap(s):  # noqa: ANN001, ANN202
                if old is not None and old.id != frame_id:
                    q.release_lease(s, old.id, annotator=self.annotator)
                if gold_review_id is not None:
                    return None
                try:
                    q.acquire_lease(s, frame_id, annotator=self.annotator, ttl_s=self.c.config.lease_ttl_s, now=now)
                except LeaseHeldError as exc:
                    return str(exc)
                return None

            try:
                lease_note = run_write(self.c.engine, swap)
                with session_scope(self.c.engine) as s:
                    fb = q.frame_with_boxes(s, frame_id)
                    view = self._frame_view(s, fb.frame)
                    boxes = [BoxView.of(b) for b in fb.boxes]
                    gold = None
                    if gold_review_id is not None:
                        gold = self._gold_state(s, gold_review_id, frame_id)
                    preds = self._query_predictions(s, frame_id) if gold is None else []
            except (RecordNotFoundError, DatabaseBusyError) as exc:
                return self._done(Result(False, f"cannot open frame {frame_id}: {exc}", "error"))
            self.frame, self.boxes, self.gold = view, boxes, gold
            self.predictions, self.selected_prediction = preds, None
            self.lease_note = lease_note
            self.selected = None
            self.undo_stack.clear()
            self.redo_stack.clear()
            self._ground_cache = None
            if gold is not None:
                self._gold_boxes()
            msg = message or f"frame {view.index} of {view.drive_name}"
            if lease_note:
                msg = f"{msg} (read-only: {lease_note})"
            return self._done(Result(True, msg, "warning" if lease_note else "info", frame_changed=True))

    def open_first(self) -> Result:
        """The first unverified subset frame with pending boxes (or the next best)."""
        r = self.next_unverified(from_start=True)
        if r.ok:
            return r
        with session_scope(self.c.engine) as s:
            fid = s.scalar(select(Frame.id).order_by(Frame.in_subset.desc(), Frame.subset_order, Frame.id).limit(1))
        if fid is None:
            return self._done(Result(False, "the database holds no frames; run `radarlabel build` first", "warning"))
        return self.open_frame(fid, message=f"{r.message}; showing the first frame")

    def step_frame(self, step: int) -> Result:
        """Next (+1) or previous (-1) frame: in the subset when the open frame is in it and subset
        navigation is on, else in the drive."""
        with self.lock:
            if self.frame is None:
                return self.open_first()
            subset = self.c.config.subset_navigation and self.frame.in_subset
            with session_scope(self.c.engine) as s:
                f = (q.next_frame if step > 0 else q.prev_frame)(s, self.frame.id, subset_only=subset)
                fid = f.id if f is not None else None
            if fid is None:
                return self._done(Result(False, "no " + ("next" if step > 0 else "previous") + " frame"
                                         + (" in the subset" if subset else ""), "warning"))
            return self.open_frame(fid)

    def next_unverified(self, *, from_start: bool = False) -> Result:
        """The next subset frame that needs a person (frames with pending boxes first), or a gold
        frame when this annotator is due one."""
        with self.lock:
            now = self.c.clock()
            with session_scope(self.c.engine) as s:
                pending = lq.pending_gold_review(s, self.annotator, exclude=self._skipped_gold)
                gold_id = pending.id if pending is not None else None
                gold_frame = pending.frame_id if pending is not None else None
                due = gold_id is None and lq.gold_due(s, self.annotator, self.c.config.gold_share)
                cand = lq.gold_candidate(s, self.annotator) if due else None
                after = None if from_start or self.frame is None else self.frame.id
                f = q.next_unverified_frame(s, after_frame_id=after, annotator=self.annotator, now=now)
                if f is None and after is not None:
                    f = q.next_unverified_frame(s, annotator=self.annotator, now=now)
                fid = f.id if f is not None else None
            if gold_id is None and cand is not None:
                try:
                    gold_id = run_write(self.c.engine, lambda s: q.assign_gold_review(
                        s, cand, gold_annotator=self.annotator).id)
                    gold_frame = cand
                except (InvalidEditError, ConflictError, DatabaseBusyError):
                    gold_id = None
            if gold_id is not None:
                return self.open_frame(gold_frame, gold_review_id=gold_id,
                                       message="gold frame: review it blind; your boxes are compared with "
                                               "the verified labels")
            if fid is None:
                return self._done(Result(False, "no unverified frame left in the subset", "info"))
            if self.frame is not None and fid == self.frame.id and self.gold is None:
                return self._done(Result(False, "this is the only unverified frame left", "info"))
            return self.open_frame(self._claim_from(fid, now))

    def _claim_from(self, fid: int, now, tries: int = 8) -> int:  # noqa: ANN001
        """Take the lease of `fid`, or of the next unverified frames when another reviewer took
        it between the query and now (reviewers working in step race for the same frame); the
        frame to open. Its lease is taken again, in the same transaction as the old one's release,
        by open_frame; when every try loses, `fid` opens read-only as before."""
        first = fid
        for _ in range(tries):
            try:
                run_write(self.c.engine, lambda s, f=fid: q.acquire_lease(
                    s, f, annotator=self.annotator, ttl_s=self.c.config.lease_ttl_s, now=now))
                return fid
            except LeaseHeldError:
                with session_scope(self.c.engine) as s:
                    f = q.next_unverified_frame(s, after_frame_id=fid, annotator=self.annotator, now=now)
                    nxt = f.id if f is not None else None
                if nxt is None or nxt in (fid, first) or (self.frame is not None and nxt == self.frame.id):
                    return first
                fid = nxt
            except DatabaseBusyError:
                return fid
        return first

    def close(self) -> None:
        """Give up this session's lease (a browser closed)."""
        with self.lock:
            if self.frame is not None and self.gold is None:
                fid = self.frame.id
                try:
                    run_write(self.c.engine, lambda s: q.release_lease(s, fid, annotator=self.annotator))
                except Exception:  # noqa: BLE001 - the lease expires on its own
                    pass

    def set_annotator(self, name: str) -> Result:
        """Switch this client's annotator name (created in the DB on its first action)."""
        with self.lock:
            try:
                new = self._clean_name(name)
            except InvalidEditError as exc:
                return self._done(Result(False, f"Invalid: {exc}", "warning"))
            if new == self.annotator:
                return self._done(Result(True, f"annotator {new}"))
            self.close()
            self.annotator = new
            if self.frame is None:
                return self._done(Result(True, f"annotator {new}"))
            return self.open_frame(self.frame.id, message=f"annotator {new}")

    # ------------------------------------------------------------------ selection
    def select(self, bid: int | None) -> Result:
        with self.lock:
            if bid is not None and self.box(bid) is None:
                return self._done(Result(False, f"box {bid} is not in this frame", "warning"))
            self.selected = bid
            if bid is not None:
                self.selected_prediction = None
            return self._done(Result(True, "" if bid is None else f"box {bid} selected"))

    def select_step(self, step: int) -> Result:
        """Select the next / previous box, pending ones first, then by range."""
        with self.lock:
            if not self.boxes:
                return self._done(Result(False, "no boxes in this frame", "info"))
            order = sorted(self.boxes, key=lambda b: (b.review != "pending", b.range_m, b.id))
            ids = [b.id for b in order]
            if self.selected not in ids:
                i = 0 if step > 0 else len(ids) - 1
            else:
                i = (ids.index(self.selected) + step) % len(ids)
            return self.select(ids[i])

    def select_first_pending(self) -> Result:
        """Select the nearest pending box (none left: keep the selection)."""
        with self.lock:
            pending = sorted((b for b in self.boxes if b.review == "pending"), key=lambda b: (b.range_m, b.id))
            if not pending:
                return Result(True, "")
            self.selected = pending[0].id
            return Result(True, "")

    def box_at(self, x: float, y: float, margin_m: float = 0.5) -> BoxView | None:
        """The box under a ground point (grown by margin_m), nearest centre first."""
        return _item_at(self.boxes, x, y, margin_m)

    def click(self, x: float, y: float, add: bool = False) -> Result:
        """A click on the ground at (x, y): select the box there; with add, a new box when there
        is none; else clear the selection."""
        with self.lock:
            b = self.box_at(x, y)
            if b is not None:
                return self.select(b.id)
            if not add and self.show_predictions:
                p = self.prediction_at(x, y)
                if p is not None:
                    return self.select_prediction(p.id)
            if add:
                return self.add_box(x, y)
            self.selected_prediction = None
            return self.select(None)

    # ------------------------------------------------------------------ verdicts
    def _need_selected(self) -> BoxView | Result:
        b = self.selected_box
        if b is None:
            return self._done(Result(False, "select a box first (click it, or J / K)", "info"))
        return b

    def accept(self) -> Result:
        b = self._need_selected()
        if isinstance(b, Result):
            return b

        def fn(ops):  # noqa: ANN001, ANN202
            if b.source == "human" or b.review == "accepted":
                return None, b.id, None
            nb = ops.accept(b.id, b.version)
            return _Review("accept", nb, b.review, "accepted"), b.id, f"accepted box {b.id}"

        r = self._act("accept", fn)
        if r.ok and r.message in ("", "accept", "nothing to do"):
            r = self._done(Result(True, f"box {b.id} is already a label"))
        return r

    def reject(self) -> Result:
        b = self._need_selected()
        if isinstance(b, Result):
            return b
        return self._remove(b, "reject")

    def delete(self) -> Result:
        b = self._need_selected()
        if isinstance(b, Result):
            return b
        return self._remove(b, "delete")

    def _remove(self, b: BoxView, verb: str) -> Result:
        def fn(ops):  # noqa: ANN001, ANN202
            if b.source == "auto":
                if b.review == "rejected":
                    return None, b.id, None
                nb = ops.reject(b.id, b.version) if verb == "reject" else ops.delete(b.id, b.version)
                return _Review(verb, nb, b.review, "rejected"), b.id, f"rejected box {b.id}"
            nb = ops.delete(b.id, b.version)
            return _DeletedHuman(verb, nb), None, f"deleted box {b.id}"

        return self._act(verb, fn)

    def accept_all(self) -> Result:
        with self.lock:
            seen = {b.id: b.version for b in self.boxes}
            before = {b.id: b for b in self.boxes}

            def fn(ops):  # noqa: ANN001, ANN202
                done = ops.accept_all(seen)
                if not done:
                    return None, self.selected, None
                parts = [_Review("accept", nb, before[nb.id].review if nb.id in before else "pending", "accepted")
                         for nb in done]
                return _Multi("accept all", parts), self.selected, f"accepted {len(done)} box(es)"

            r = self._act("accept all", fn)
            if r.ok and r.message in ("accept all", "nothing to do"):
                r = self._done(Result(True, "no pending boxes left to accept"))
            return r

    # ------------------------------------------------------------------ edits
    def edit(self, **vals: float) -> Result:
        """Set some of cx, cy, length, width, yaw (radians) of the selected box."""
        b = self._need_selected()
        if isinstance(b, Result):
            return b
        return self._edit(b, vals, "edit")

    def _edit(self, b: BoxView, vals: dict[str, float], label: str) -> Result:
        bad = set(vals) - {"cx", "cy", "length", "width", "yaw"}
        if bad:
            return self._done(Result(False, f"cannot edit {', '.join(sorted(bad))}", "warning"))
        try:
            merged = _vals(b)
            merged.update({k: finite(k, v) for k, v in vals.items()})   # any type: refused with the field named
            validate_human_box(**merged)
        except (InvalidEditError, TypeError, ValueError) as exc:
            return self._done(Result(False, f"Invalid: {exc}", "warning"))
        if all(abs(merged[k] - getattr(b, k)) < 1e-9 for k in merged):
            return self._done(Result(True, "no change"))

        def fn(ops):  # noqa: ANN001, ANN202
            nb = ops.edit(b.id, b.version, **merged)
            after = _vals(nb)
            if isinstance(ops, _ScratchOps) or b.source == "human":
                entry = _HumanEdit(label, nb, _vals(b), after)
            else:
                entry = _AutoEdit(label, b, nb, after)
            return entry, nb.id, f"{label}: box {nb.id} now {nb.length:.2f} x {nb.width:.2f} m, " \
                                 f"yaw {math.degrees(nb.yaw):.1f} deg"

        return self._act(label, fn)

    def rotate90(self) -> Result:
        """Turn the selected box by 90 deg about its centre: its length now lies where its width
        was (the numbers stay canonical, so this shows as length and width swapping axes)."""
        b = self._need_selected()
        if isinstance(b, Result):
            return b
        return self._edit(b, {"yaw": wrap_half_pi(b.yaw + math.pi / 2)}, "rotate 90")

    def move_to(self, cx: float, cy: float, yaw: float) -> Result:
        """A drag of the transform controls ended here."""
        b = self._need_selected()
        if isinstance(b, Result):
            return b
        return self._edit(b, {"cx": cx, "cy": cy, "yaw": wrap_half_pi(yaw)}, "move")

    def add_box(self, x: float, y: float) -> Result:
        """A vehicle-sized box at (x, y), oriented like the boxes around it."""
        with self.lock:
            labels = [b for b in self.boxes if b.is_label]
            if labels:
                arr = np.array([b.params for b in labels])
                d = np.hypot(arr[:, 0] - x, arr[:, 1] - y)
                near = d < NEIGHBOUR_RADIUS_M
                from review.fit import pi_periodic_mean

                yaw = (pi_periodic_mean(arr[near, 4], 1.0 / (1.0 + d[near])) if near.any()
                       else pi_periodic_mean(arr[:, 4]))
            else:
                yaw = self.c.config.default_yaw
            vals = {"cx": float(x), "cy": float(y), "length": VEHICLE_LENGTH_M, "width": VEHICLE_WIDTH_M,
                    "yaw": wrap_half_pi(yaw)}

            def fn(ops):  # noqa: ANN001, ANN202
                nb = ops.add(**vals)
                return _Added("add", nb), nb.id, f"added box {nb.id} at ({x:.1f}, {y:.1f}) m"

            return self._act("add", fn)

    def copy_previous(self) -> Result:
        """Copy the labels of the drive's previous frame as added boxes, skipping any that overlap
        a box already here."""
        from geometry.boxes import rotated_iou

        with self.lock:
            if self.frame is None:
                return self._done(Result(False, "no frame is open", "warning"))
            with session_scope(self.c.engine) as s:
                prev = q.frame_by_index(s, self.frame.drive_id, self.frame.index - 1)
                if prev is None:
                    return self._done(Result(False, "this is the first frame of its drive", "info"))
                src = [BoxView.of(b) for b in lq.current_labels(s, prev.id)]
                prev_index = prev.index
            here = np.array([b.params for b in self.boxes if b.is_label]).reshape(-1, 5)
            take = []
            for b in src:
                if len(here) and rotated_iou(np.array([b.params]), here).max() > OVERLAP_IOU:
                    continue
                take.append(b)
            if not take:
                return self._done(Result(True, f"frame {prev_index} has no box that is not here already"))

            def fn(ops):  # noqa: ANN001, ANN202
                parts = []
                for b in take:
                    nb = ops.add(**_vals(b), z=b.z, height=b.height)
                    parts.append(_Added("copy", nb))
                return (_Multi("copy previous frame", parts), None,
                        f"copied {len(take)} box(es) from frame {prev_index}; skipped {len(src) - len(take)}")

            return self._act("copy previous frame", fn)

    def ground(self, points: np.ndarray):  # noqa: ANN201 - review.fit.GroundModel
        """The fitter's ground model of the open frame's sweep (cached per frame)."""
        from review.fit import ground_model

        fid = self.frame.id if self.frame else -1
        if self._ground_cache is None or self._ground_cache[0] != fid:
            self._ground_cache = (fid, ground_model(points))
        return self._ground_cache[1]

    def fit_to_lidar(self, points: np.ndarray | None = None) -> Result:
        """Re-fit the selected box to the LiDAR points around it (the auto-labeller's fitter)."""
        from review.fit import FitError, fit_box

        b = self._need_selected()
        if isinstance(b, Result):
            return b
        try:
            if points is None:
                points = load_sweep(self.frame.files)
            new = fit_box(points, b.params, self.ground(points), self.frame.lidar_xy)
        except (FitError, FrameDataError) as exc:
            return self._done(Result(False, f"fit to LiDAR: {exc}", "warning"))
        except ImportError as exc:  # pragma: no cover - the fitter module is part of the project
            return self._done(Result(False, f"fit to LiDAR: fitter unavailable ({exc})", "error"))
        return self._edit(b, dict(zip(("cx", "cy", "length", "width", "yaw"), map(float, new))), "fit to LiDAR")

    # ------------------------------------------------------------------ undo / redo
    def undo(self) -> Result:
        return self._history(self.undo_stack, self.redo_stack, "undo")

    def redo(self) -> Result:
        return self._history(self.redo_stack, self.undo_stack, "redo")

    def _history(self, src: list[_Entry], dst: list[_Entry], verb: str) -> Result:
        with self.lock:
            if not src:
                return self._done(Result(False, f"nothing to {verb} in this frame", "info"))
            entry = src[-1]
            if isinstance(entry, _Snapshot):
                now = self._gold_snapshot()
                self._gold_restore(entry.before)
                src.pop()
                dst.append(_Snapshot(entry.label, now))
                self._gold_boxes()
                return self._done(Result(True, f"{verb}: {entry.label}"))
            try:
                sel = self._txn(lambda ops: (entry.undo if verb == "undo" else entry.redo)(ops))
            except (ConflictError, InvalidEditError, RecordNotFoundError, DatabaseBusyError) as exc:
                src.pop()  # it can never apply again
                return self._refuse(exc)
            src.pop()
            dst.append(entry)
            self.saved_actions += 1
            self.c.invalidate_progress()
            self._reload()
            self.selected = sel if self.box(sel) is not None else None
            return self._done(Result(True, f"{verb}: {entry.label}"))

    # ------------------------------------------------------------------ finishing a frame
    def mark(self, state: str, note: str | None = None) -> Result:
        """verified / skipped / flagged (needs a note); then the next unverified frame when
        advance_after_finish is on."""
        if state not in MARK_STATES:
            return self._done(Result(False, f"unknown frame state {state!r}", "warning"))
        with self.lock:
            if self.frame is None:
                return self._done(Result(False, "no frame is open", "warning"))
            if self.gold is not None:
                return self._finish_gold(state, note)
            f = self.frame
            before = (f.verification, f.note)

            def fn(ops):  # noqa: ANN001, ANN202
                v = ops.mark(state, note, f.version)
                return _Mark(f"mark {state}", before, (state, note), v), self.selected, \
                    f"frame {f.index} of {f.drive_name} marked {state}"

            r = self._act(f"mark {state}", fn)
            if r.ok and self.c.config.advance_after_finish:
                nxt = self.next_unverified()
                return self._done(Result(True, f"{r.message}; {nxt.message}", nxt.level if not nxt.ok else "info",
                                         frame_changed=nxt.frame_changed))
            return r

    def set_scene(self, scene: str | None, n_next: int = 0) -> Result:
        """Tag this frame (and the next n_next frames of its drive) with a scene."""
        if scene is not None and scene not in SCENES:
            return self._done(Result(False, f"scene {scene!r} is not one of {', '.join(SCENES)}", "warning"))
        with self.lock:
            if self.frame is None:
                return self._done(Result(False, "no frame is open", "warning"))
            if self.gold is not None:
                return self._done(Result(False, "scene tags are not part of a gold review", "info"))
            try:
                n_next = int(n_next)
            except (TypeError, ValueError, OverflowError):   # OverflowError: int(inf)
                return self._done(Result(False, f"N must be a whole number, got {n_next!r}", "warning"))
            if not 0 <= n_next <= 10_000:
                return self._done(Result(False, f"N = {n_next} is outside 0..10000", "warning"))
            f = self.frame
            with session_scope(self.c.engine) as s:
                frames = [q.get_frame(s, f.id)] + q.next_frames_of_drive(s, f.id, n_next)
                before = {x.id: x.scene for x in frames}
                versions = {x.id: x.version for x in frames}
            versions[f.id] = f.version

            def fn(ops):  # noqa: ANN001, ANN202
                ver = ops.set_scene(list(before), scene, versions)
                extra = f" and the next {len(before) - 1} frame(s)" if len(before) > 1 else ""
                return _Scene(f"scene {scene}", before, scene, ver), self.selected, f"scene {scene}{extra}"

            return self._act("scene", fn)

    # ------------------------------------------------------------------ gold
    def _gold_state(self, s, review_id: int, frame_id: int) -> GoldState:  # noqa: ANN001
        from db.models import Annotator

        review = s.get(GoldReview, review_id)
        orig_name = s.scalar(select(Annotator.name).where(Annotator.id == review.original_annotator_id)) \
            if review is not None and review.original_annotator_id is not None else None
        boxes = {}
        for b in lq.original_auto_boxes(s, frame_id):
            v = replace(BoxView.of(b), review="pending", corrects_box_id=None, version=1)
            boxes[v.id] = v
        return GoldState(review_id, orig_name, dict(boxes), dict(boxes))

    def _gold_snapshot(self) -> tuple:
        g = self.gold
        return (dict(g.boxes), set(g.deleted), g.next_id)

    def _gold_restore(self, snap: tuple) -> None:
        self.gold.boxes, self.gold.deleted, self.gold.next_id = dict(snap[0]), set(snap[1]), snap[2]

    def _gold_boxes(self) -> None:
        g = self.gold
        self.boxes = [b for bid, b in sorted(g.boxes.items(), key=lambda kv: abs(kv[0])) if bid not in g.deleted]
        if self.box(self.selected) is None:
            self.selected = None

    def _finish_gold(self, state: str, note: str | None) -> Result:
        from detector.metrics import match_frame

        g = self.gold
        if state == "skipped":
            self._skipped_gold.add(g.review_id)
            r = self.next_unverified_after_gold()
            return self._done(Result(True, f"gold review left for later; {r.message}", frame_changed=r.frame_changed))
        if state == "flagged":
            return self._done(Result(False, "a gold review ends with Mark verified (or skip it)", "info"))
        pending = [b.id for b in self.boxes if b.review == "pending"]
        if pending:
            return self._done(Result(False, f"{len(pending)} box(es) still pending; accept or reject them first",
                                     "warning"))
        gold_boxes = [b for b in self.boxes if b.review in ("accepted", "edited", "added")]
        fid = self.frame.id
        with session_scope(self.c.engine) as s:
            orig = [BoxView.of(b) for b in lq.final_labels(s, fid)]
        gt = np.array([b.params for b in orig]).reshape(-1, 5)
        pred = np.array([(*b.params, 1.0) for b in gold_boxes]).reshape(-1, 6)
        m = match_frame(gt, pred, self.c.config.gold_iou)
        matched = int(m.tp.sum())
        result = {"iou_threshold": self.c.config.gold_iou, "n_original": len(orig), "n_gold": len(gold_boxes),
                  "matched": matched, "missed": int(m.fn_mask.sum()), "extra": int(m.fp.sum()),
                  "iou_sum": float(m.iou[m.tp].sum()),
                  "mean_iou": float(m.iou[m.tp].mean()) if matched else None,
                  "original_annotator": g.original_annotator,
                  "boxes": [dict(_vals(b), review=b.review, auto_box_id=b.id if b.id > 0 else None)
                            for b in gold_boxes]}
        try:
            run_write(self.c.engine, lambda s: q.record_gold_result(s, g.review_id, annotator=self.annotator,
                                                                     result=result, now=self.c.clock()))
        except (InvalidEditError, RecordNotFoundError, DatabaseBusyError, ConflictError) as exc:
            return self._done(Result(False, f"gold result not saved: {exc}", "error"))
        self.saved_actions += 1
        self.c.invalidate_progress()
        mean = f", mean IoU {result['mean_iou']:.2f}" if matched else ""
        msg = (f"gold review saved: {matched} of {len(orig)} boxes matched{mean}, {result['missed']} missed, "
               f"{result['extra']} extra")
        r = self.next_unverified_after_gold()
        return self._done(Result(True, f"{msg}; {r.message}", frame_changed=r.frame_changed))

    def next_unverified_after_gold(self) -> Result:
        self.gold = None
        return self.next_unverified()

    # ------------------------------------------------------------------ predictions layer
    def _query_predictions(self, s, frame_id: int) -> list[PredictionView]:  # noqa: ANN001
        if self.run_id is None:   # the default: the newest radar-detector run that has predictions
            runs = lq.prediction_runs(s)
            self.run_id = runs[0].id if runs else None
        if self.run_id is None:
            return []
        return [PredictionView.of(b) for b in lq.frame_predictions(s, frame_id, self.run_id)]

    def _read_predictions(self, s) -> None:  # noqa: ANN001
        self.predictions = self._query_predictions(s, self.frame.id) if self.gold is None else []
        if self.prediction(self.selected_prediction) is None:
            self.selected_prediction = None

    def prediction(self, pid: int | None) -> PredictionView | None:
        return next((p for p in self.predictions if p.id == pid), None) if pid is not None else None

    @property
    def selected_prediction_view(self) -> PredictionView | None:
        return self.prediction(self.selected_prediction)

    def set_run(self, run_id: int) -> Result:
        """Show the predictions of another model run (radar_detector runs with predictions)."""
        with self.lock:
            try:
                run_id = int(run_id)
            except (TypeError, ValueError):
                return self._done(Result(False, f"model run must be a number, got {run_id!r}", "warning"))
            with session_scope(self.c.engine) as s:
                from db.models import ModelRun

                run = s.get(ModelRun, run_id)
                if run is None:
                    return self._done(Result(False, f"no model run with id {run_id}", "warning"))
                name = run.name
                self.run_id = run_id
                if self.frame is not None:
                    self._read_predictions(s)
            self.selected_prediction = None
            return self._done(Result(True, f"predictions of run {name}: {len(self.predictions)} on this frame"))

    def set_show_predictions(self, show: bool) -> Result:
        with self.lock:
            self.show_predictions = bool(show)
            if not self.show_predictions:
                self.selected_prediction = None
            if self.show_predictions and self.run_id is None:
                return self._done(Result(True, "no model run with predictions in this database"))
            return self._done(Result(True, ""))

    def prediction_layer(self) -> PredictionLayer:
        """TP / FP of each prediction and the FN labels, against the frame's current labels (its
        non-rejected auto and human boxes, as shown), with detector.metrics.match_frame."""
        from detector.metrics import match_frame

        thr = self.c.config.prediction_iou
        if self.gold is not None:
            return PredictionLayer(self.run_id, iou_threshold=thr,
                                   note="predictions are hidden during a blind gold review")
        if self.run_id is None:
            return PredictionLayer(None, iou_threshold=thr, note="no model run with predictions in this database")
        labels = [b for b in self.boxes if b.is_label]
        adopted = {b.derived_from_box_id: b.id for b in labels if b.derived_from_box_id is not None}
        gt = np.array([b.params for b in labels], dtype=np.float64).reshape(-1, 5)
        pr = np.array([(*p.params, p.score if p.score is not None else 0.0) for p in self.predictions],
                      dtype=np.float64).reshape(-1, 6)
        m = match_frame(gt, pr, thr)
        items = []
        for i, p in enumerate(self.predictions):
            tp = bool(m.tp[i])
            items.append(PredictionItem(p, "TP" if tp else "FP", labels[int(m.matched_gt[i])].id if tp else None,
                                        float(m.iou[i]), adopted.get(p.id)))
        fn = tuple(b for b, miss in zip(labels, m.fn_mask) if miss)
        return PredictionLayer(self.run_id, tuple(items), fn, thr)

    def prediction_at(self, x: float, y: float, margin_m: float = 0.5) -> PredictionView | None:
        """The prediction under a ground point (grown by margin_m), nearest centre first."""
        return _item_at(self.predictions, x, y, margin_m)

    def select_prediction(self, pid: int | None) -> Result:
        """Select a prediction (for its numbers and for Adopt); clears the label selection, so the
        label hotkeys never act on it by accident."""
        with self.lock:
            if pid is None:
                self.selected_prediction = None
                return self._done(Result(True, ""))
            p = self.prediction(pid)
            if p is None:
                return self._done(Result(False, f"prediction {pid} is not one of this frame's predictions of the "
                                         "chosen run", "warning"))
            self.selected_prediction = p.id
            self.selected = None
            score = f", score {p.score:.2f}" if p.score is not None else ""
            return self._done(Result(True, f"prediction {p.id} selected{score}"))

    def select_prediction_step(self, step: int) -> Result:
        """Select the next / previous prediction, highest score first (the layer is shown)."""
        with self.lock:
            self.show_predictions = True
            if not self.predictions:
                why = "no model run with predictions" if self.run_id is None else "no predictions on this frame"
                return self._done(Result(False, why, "info"))
            order = sorted(self.predictions, key=lambda p: (-(p.score or 0.0), p.id))
            ids = [p.id for p in order]
            if self.selected_prediction not in ids:
                i = 0 if step > 0 else len(ids) - 1
            else:
                i = (ids.index(self.selected_prediction) + step) % len(ids)
            return self.select_prediction(ids[i])

    def adopt_prediction(self) -> Result:
        """Turn the selected prediction into a human box on this frame (db.actions.adopt_prediction:
        audited, provenance kept); undo deletes it, redo restores it. The new box is selected."""
        with self.lock:
            if self.frame is None:
                return self._done(Result(False, "no frame is open", "warning"))
            if self.gold is not None:
                return self._done(Result(False, "predictions are not part of a blind gold review", "info"))
            p = self.selected_prediction_view
            if p is None:
                return self._done(Result(False, "select a prediction first (show the predictions layer, then click "
                                         "one or press B)", "info"))
            item = self.prediction_layer().item(p.id)
            if item is not None and item.adopted_as is not None:
                return self._done(Result(False, f"prediction {p.id} was already adopted as box {item.adopted_as}",
                                         "warning"))

            def fn(ops):  # noqa: ANN001, ANN202
                nb = ops.adopt(p.id)
                return _Added("adopt prediction", nb), nb.id, \
                    f"adopted prediction {p.id} as box {nb.id} ({nb.length:.2f} x {nb.width:.2f} m)"

            r = self._act("adopt prediction", fn)
            if r.ok:
                self.selected_prediction = None
            return r

    # ------------------------------------------------------------------ for the view
    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for b in self.boxes:
            out[b.review or "?"] = out.get(b.review or "?", 0) + 1
        return out
