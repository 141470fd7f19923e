"""The label tool's settings and what a review session needs from the server it belongs to."""
from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Callable, Protocol

from sqlalchemy.engine import Engine

VEHICLE_LENGTH_M = 4.5   # a new box: the fitter's vehicle prior (autolabel GeometricDetectorConfig)
VEHICLE_WIDTH_M = 1.85
NEIGHBOUR_RADIUS_M = 20.0
OVERLAP_IOU = 0.1        # "copy previous frame" skips boxes that overlap one already here by more
MARK_STATES = ("verified", "skipped", "flagged")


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


class SessionHost(Protocol):
    """What a ReviewSession uses of the server-wide Controller (labeltool.controller), named here
    so that the session modules need not import the controller that creates them."""

    engine: Engine
    config: ControllerConfig
    clock: Callable[[], datetime]
    data_base_dir: Path | None

    def invalidate_progress(self) -> None: ...
