"""What a label-tool client sees: detached copies of boxes, predictions and the open frame, and the
Result every action returns. Plain data, no DB session and no viser, so the panels, the scene and
the tests can read them after the transaction that made them has closed."""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Sequence, TypeVar

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from db.models import Box, Drive, Frame
from geometry.boxes import points_in_boxes
from geometry.uncertainty_shapes import covariance_matrix
from radar.grid import BEVGrid
from radar.params import AZIMUTH_FOV
from store.frame_files import FrameFiles

BOX_FIELDS = ("cx", "cy", "length", "width", "yaw")
UNTAGGED = "untagged"     # how a frame with no scene tag reads (the Scene dropdown offers it too)
RADAR_VIEW = BEVGrid()   # the area the radar images cover (its extent; the resolution does not matter)
_FRAME_ID = re.compile(r"\bframe (\d+)\b")


def frame_name(index: int, drive_name: str) -> str:
    """How a person reads a frame everywhere (panel, messages): its place in its drive."""
    return f"frame {index} of {drive_name}"


def scene_label(scene: str | None) -> str:
    """A frame's scene tag as a person reads it: the tag, or "untagged"."""
    return scene or UNTAGGED


def name_frames(s: Session, text: str) -> str:
    """text with each "frame <database id>" (how db messages name frames) written as frame_name,
    so a message and the panel never name one frame two ways."""
    ids = {int(m) for m in _FRAME_ID.findall(text)}
    if not ids:
        return text
    names = {f.id: frame_name(f.index, name) for f, name in
             s.execute(select(Frame, Drive.name).join(Drive, Drive.id == Frame.drive_id).where(Frame.id.in_(ids)))}
    return _FRAME_ID.sub(lambda m: names.get(int(m.group(1)), f"frame (database id {m.group(1)})"), text)


class HasParams(Protocol):
    @property
    def params(self) -> tuple[float, float, float, float, float]: ...


ItemT = TypeVar("ItemT", bound=HasParams)


def item_at(items: Sequence[ItemT], x: float, y: float, margin_m: float) -> ItemT | None:
    """The item (anything with .params = cx, cy, length, width, yaw) whose box, grown by margin_m
    on every side, holds the ground point (x, y); the nearest centre when several do."""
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


def step_id(ids: Sequence[int], current: int | None, step: int) -> int:
    """The id `step` places after `current` in `ids`, wrapping around; the first (step > 0) or the
    last when current is not one of them. ids must not be empty."""
    if current is None or current not in ids:
        return ids[0] if step > 0 else ids[-1]
    return ids[(list(ids).index(current) + step) % len(ids)]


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
    def of(cls, b: Box) -> BoxView:
        return cls(b.id, b.source, b.review, b.cx, b.cy, b.length, b.width, b.yaw, b.z, b.height, b.score,
                   b.auc, b.lidar_points, b.provenance, b.corrects_box_id, b.version, b.derived_from_box_id,
                   b.model_run_id)

    @property
    def params(self) -> tuple[float, float, float, float, float]:
        return (self.cx, self.cy, self.length, self.width, self.yaw)

    @property
    def values(self) -> dict[str, float]:
        """cx, cy, length, width, yaw by name (what an edit sets)."""
        return dict(zip(BOX_FIELDS, self.params, strict=True))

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

    @property
    def in_view(self) -> bool:
        """Its centre lies in the radar's field of view: inside the BEV grid's area and the
        radar's azimuth field of view (a box behind the sensor is no place to start reviewing)."""
        inside = bool(RADAR_VIEW.contains(np.array(self.cx), np.array(self.cy)))
        return inside and AZIMUTH_FOV[0] <= self.azimuth <= AZIMUTH_FOV[1]


def review_order(boxes: Sequence[BoxView]) -> list[BoxView]:
    """The order a reviewer walks a frame's boxes (J / K, and the first one selected): pending
    before reviewed, inside the radar's field of view before outside, then nearest first."""
    return sorted(boxes, key=lambda b: (b.review != "pending", not b.in_view, b.range_m, b.id))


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
    def of(cls, b: Box) -> PredictionView:
        assert b.model_run_id is not None, "a prediction belongs to a model run"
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

    @property
    def name(self) -> str:
        return frame_name(self.index, self.drive_name)

    @classmethod
    def read(cls, s: Session, frame: Frame, data_base_dir: Path | None) -> FrameView:
        """The view of a frame row, its files resolved against its drive's data folder."""
        drive = s.get(Drive, frame.drive_id)
        calib = drive.effective_calibration if drive is not None else None
        files = FrameFiles.from_rows(frame, drive.data_dir if drive is not None else None, data_base_dir,
                                     drive.meta if drive is not None else None)
        return cls(frame.id, frame.drive_id, drive.name if drive else str(frame.drive_id), frame.index,
                   frame.radar_t, frame.scene, frame.verification, frame.verification_note, frame.version,
                   bool(frame.in_subset), frame.subset_order, files,
                   (float(calib[0]), float(calib[1])) if calib else (0.0, 0.0))


@dataclass(frozen=True)
class Result:
    """What an action did. ok=False: refused, nothing changed (message says why). changed: the
    action stored something (or changed a gold review's private copy); an ok Result with
    changed=False stored nothing (a selection, a frame switch, or nothing to do), which callers
    test instead of the message text."""

    ok: bool
    message: str = ""
    level: str = "info"          # info | warning | error
    frame_changed: bool = False  # another frame is open now (redraw everything)
    changed: bool = False
