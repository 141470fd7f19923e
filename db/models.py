"""The radarlabel schema as SQLAlchemy 2 ORM classes (the state at the head migration).

Large arrays never live in rows: frames hold paths (relative to the drive's data folder) and
sha256 checksums of the four radar formats and the re-packed sweep. States are short strings
guarded by CHECK constraints (no native enum types, so migrations stay portable).

The migrations in db/migrations/versions are the source of truth for the schema on disk; this
module must describe the same thing (tests/test_db_schema.py compares them).
"""
from __future__ import annotations

from datetime import datetime, timezone
from typing import Any, cast

import sqlalchemy as sa
from sqlalchemy import (
    Boolean,
    CheckConstraint,
    Double,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.dialects import postgresql
from sqlalchemy.orm import DeclarativeBase, Mapped, WriteOnlyMapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

# ---------------------------------------------------------------------------- vocabularies
SOURCES = ("auto", "human", "prediction")
REVIEW_STATES = ("pending", "accepted", "rejected", "edited", "added")
VERIFICATION_STATES = ("unverified", "in_progress", "verified", "skipped", "flagged")
SCENES = ("highway", "local", "crossing", "parking-lot", "other")
SPLITS = ("train", "val", "test")
BUILD_STATES = ("pending", "building", "built", "failed")
DELETE_REASONS = ("deleted", "superseded", "replaced")
MODEL_KINDS = ("radar_detector", "lidar_detector", "autolabel", "other")
GOLD_STATES = ("assigned", "done")
# The four radar formats of the paper (Sec. 3.2) and the re-packed LiDAR sweep in the radar frame.
ARRAY_KINDS = ("data_fft", "img_fft", "data_music", "img_music", "sweep")

NAMING = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class UTCDateTime(TypeDecorator):
    """Timezone-aware UTC datetimes, stored as naive UTC so SQLite and PostgreSQL agree."""

    impl = sa.DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to the DB; pass a timezone-aware (UTC) datetime")
        return value.astimezone(timezone.utc).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        return None if value is None else value.replace(tzinfo=timezone.utc)


JSONType = sa.JSON(none_as_null=True).with_variant(postgresql.JSONB(none_as_null=True), "postgresql")


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)


def table(model: type[Base]) -> sa.Table:
    """A mapped class's Core table, typed as the Table it is (SQLAlchemy types `__table__` as a
    FromClause, which has no insert() / update())."""
    return cast(sa.Table, model.__table__)


# ---------------------------------------------------------------------------- tables
class Annotator(Base):
    """A person who reviews; created on first use of a name."""

    __tablename__ = "annotators"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Drive(Base):
    """One recording: where it came from, its calibration, its clock offset and manual overrides."""

    __tablename__ = "drives"
    __table_args__ = (CheckConstraint(_in("build_state", BUILD_STATES), name="build_state"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    rig_id: Mapped[str | None] = mapped_column(String(100))
    source_path: Mapped[str | None] = mapped_column(Text)
    data_dir: Mapped[str | None] = mapped_column(Text)  # arrays of this drive live below it
    # Radar<->LiDAR calibration in the ground plane (LiDAR -> radar), from the reflectors.
    calib_x: Mapped[float | None] = mapped_column(Double)
    calib_y: Mapped[float | None] = mapped_column(Double)
    calib_yaw: Mapped[float | None] = mapped_column(Double)
    calib_residuals: Mapped[Any | None] = mapped_column(JSONType)
    calib_n_reflectors: Mapped[int | None] = mapped_column(Integer)
    # Radar clock = LiDAR clock + offset, with a confidence in [0, 1].
    clock_offset_s: Mapped[float | None] = mapped_column(Double)
    clock_offset_confidence: Mapped[float | None] = mapped_column(Double)
    # Manual overrides win over the estimates above.
    override_clock_offset_s: Mapped[float | None] = mapped_column(Double)
    override_calib_x: Mapped[float | None] = mapped_column(Double)
    override_calib_y: Mapped[float | None] = mapped_column(Double)
    override_calib_yaw: Mapped[float | None] = mapped_column(Double)
    override_note: Mapped[str | None] = mapped_column(Text)
    build_state: Mapped[str] = mapped_column(String(16), default="pending", server_default="pending")
    build_error: Mapped[str | None] = mapped_column(Text)
    meta: Mapped[Any | None] = mapped_column(JSONType)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)

    frames: WriteOnlyMapped["Frame"] = relationship(back_populates="drive", passive_deletes=True)

    @property
    def effective_clock_offset_s(self) -> float | None:
        """The manual offset when set, else the estimate."""
        return self.override_clock_offset_s if self.override_clock_offset_s is not None else self.clock_offset_s

    @property
    def effective_calibration(self) -> tuple[float, float, float] | None:
        """(x, y, yaw): the manual calibration when set, else the estimate, else None."""
        if self.override_calib_x is not None:
            return (self.override_calib_x, self.override_calib_y, self.override_calib_yaw)  # type: ignore[return-value]
        if self.calib_x is not None:
            return (self.calib_x, self.calib_y, self.calib_yaw)  # type: ignore[return-value]
        return None


class Frame(Base):
    """One kept radar/LiDAR pair: timestamps, array references, scene, verification, lease."""

    __tablename__ = "frames"
    __table_args__ = (
        UniqueConstraint("drive_id", "frame_index"),
        CheckConstraint(f"scene IS NULL OR {_in('scene', SCENES)}", name="scene"),
        CheckConstraint(_in("verification", VERIFICATION_STATES), name="verification"),
        CheckConstraint(f"split IS NULL OR {_in('split', SPLITS)}", name="split"),
        Index("ix_frames_queue", "in_subset", "verification", "subset_order"),
        Index("ix_frames_recheck", "geometry_changed", "subset_order"),
        Index("ix_frames_split", "split", "id"),
        Index("uq_frames_subset_order", "subset_order", unique=True),
        Index("ix_frames_lease", "lease_annotator_id"),
        Index("ix_frames_verified_by", "verified_by_id", "verified_at"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    drive_id: Mapped[int] = mapped_column(ForeignKey("drives.id", ondelete="CASCADE"))
    index: Mapped[int] = mapped_column("frame_index", Integer)
    radar_t: Mapped[float] = mapped_column(Double)          # s, radar clock
    lidar_t: Mapped[float | None] = mapped_column(Double)   # s, LiDAR clock (before offset)
    data_fft_path: Mapped[str | None] = mapped_column(Text)
    data_fft_sha256: Mapped[str | None] = mapped_column(String(64))
    img_fft_path: Mapped[str | None] = mapped_column(Text)
    img_fft_sha256: Mapped[str | None] = mapped_column(String(64))
    data_music_path: Mapped[str | None] = mapped_column(Text)
    data_music_sha256: Mapped[str | None] = mapped_column(String(64))
    img_music_path: Mapped[str | None] = mapped_column(Text)
    img_music_sha256: Mapped[str | None] = mapped_column(String(64))
    sweep_path: Mapped[str | None] = mapped_column(Text)
    sweep_sha256: Mapped[str | None] = mapped_column(String(64))
    sweep_n_points: Mapped[int | None] = mapped_column(Integer)
    scene: Mapped[str | None] = mapped_column(String(16))
    verification: Mapped[str] = mapped_column(String(16), default="unverified", server_default="unverified")
    verification_note: Mapped[str | None] = mapped_column(Text)
    verified_by_id: Mapped[int | None] = mapped_column(ForeignKey("annotators.id"))
    verified_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    in_subset: Mapped[bool] = mapped_column(Boolean, default=False, server_default=sa.false())
    subset_order: Mapped[int | None] = mapped_column(Integer)
    subset_priority: Mapped[float | None] = mapped_column(Double)
    split: Mapped[str | None] = mapped_column(String(8))
    geometry_changed: Mapped[bool] = mapped_column(Boolean, default=False, server_default=sa.false())
    lease_annotator_id: Mapped[int | None] = mapped_column(ForeignKey("annotators.id"))
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    version: Mapped[int] = mapped_column(Integer, default=1, server_default="1")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)

    drive: Mapped[Drive] = relationship(back_populates="frames")
    __mapper_args__ = {"version_id_col": version}

    def array_path(self, kind: str) -> str | None:
        """The stored relative path of one array kind (see ARRAY_KINDS)."""
        if kind not in ARRAY_KINDS:
            raise ValueError(f"unknown array kind {kind!r}; expected one of {', '.join(ARRAY_KINDS)}")
        return getattr(self, f"{kind}_path")

    def array_sha256(self, kind: str) -> str | None:
        if kind not in ARRAY_KINDS:
            raise ValueError(f"unknown array kind {kind!r}; expected one of {', '.join(ARRAY_KINDS)}")
        return getattr(self, f"{kind}_sha256")


class ModelRun(Base):
    """A detector run (radar network or LiDAR detector): config, checkpoint and metrics."""

    __tablename__ = "model_runs"
    __table_args__ = (CheckConstraint(_in("kind", MODEL_KINDS), name="kind"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    kind: Mapped[str] = mapped_column(String(32), default="radar_detector")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    config: Mapped[Any | None] = mapped_column(JSONType)
    checkpoint_path: Mapped[str | None] = mapped_column(Text)
    checkpoint_sha256: Mapped[str | None] = mapped_column(String(64))
    data_format: Mapped[str | None] = mapped_column(String(16))
    metrics: Mapped[Any | None] = mapped_column(JSONType)
    notes: Mapped[str | None] = mapped_column(Text)


class Box(Base):
    """An oriented BEV box in the radar frame: an auto label, a human label or a prediction.

    Live = deleted_at IS NULL. Boxes a human touched are never physically deleted: a delete sets
    deleted_at with reason 'deleted'; an auto box a human corrected is kept (reason 'superseded',
    review 'edited') and the correction is a human box whose corrects_box_id points at it. A
    prediction adopted as a label becomes a human box (review 'added') whose derived_from_box_id
    points at the prediction and whose model_run_id names the prediction's run.
    """

    __tablename__ = "boxes"
    __table_args__ = (
        CheckConstraint(_in("source", SOURCES), name="source"),
        CheckConstraint(f"review IS NULL OR {_in('review', REVIEW_STATES)}", name="review"),
        CheckConstraint("(source = 'prediction') = (review IS NULL)", name="review_iff_label"),
        CheckConstraint(f"deleted_reason IS NULL OR {_in('deleted_reason', DELETE_REASONS)}",
                        name="deleted_reason"),
        CheckConstraint("(deleted_at IS NULL) = (deleted_reason IS NULL)", name="deleted_pair"),
        CheckConstraint("length > 0 AND width > 0", name="positive_size"),
        Index("ix_boxes_frame_review", "frame_id", "review"),
        Index("ix_boxes_source_review", "source", "review"),
        Index("ix_boxes_run_frame", "model_run_id", "frame_id"),
        Index("ix_boxes_corrects", "corrects_box_id"),
        Index("ix_boxes_derived_from", "derived_from_box_id"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    frame_id: Mapped[int] = mapped_column(ForeignKey("frames.id", ondelete="CASCADE"))
    source: Mapped[str] = mapped_column(String(16))
    model_run_id: Mapped[int | None] = mapped_column(ForeignKey("model_runs.id"))
    cx: Mapped[float] = mapped_column(Double)
    cy: Mapped[float] = mapped_column(Double)
    length: Mapped[float] = mapped_column(Double)
    width: Mapped[float] = mapped_column(Double)
    yaw: Mapped[float] = mapped_column(Double)
    z: Mapped[float | None] = mapped_column(Double)
    height: Mapped[float | None] = mapped_column(Double)
    score: Mapped[float | None] = mapped_column(Double)
    auc: Mapped[float | None] = mapped_column(Double)          # radar response (paper Sec. 3.3)
    provenance: Mapped[Any | None] = mapped_column(JSONType)   # detectors that found it, fused score
    lidar_points: Mapped[int | None] = mapped_column(Integer)  # LiDAR points inside (revision 0002)
    # Uncertainty of predictions (DESIGN.md): position covariance, size/yaw sigmas, raw sigmas.
    var_x: Mapped[float | None] = mapped_column(Double)
    cov_xy: Mapped[float | None] = mapped_column(Double)
    var_y: Mapped[float | None] = mapped_column(Double)
    sigma_length: Mapped[float | None] = mapped_column(Double)
    sigma_width: Mapped[float | None] = mapped_column(Double)
    sigma_yaw: Mapped[float | None] = mapped_column(Double)
    sigma_x_o: Mapped[float | None] = mapped_column(Double)
    sigma_y_o: Mapped[float | None] = mapped_column(Double)
    sigma_w_o: Mapped[float | None] = mapped_column(Double)
    sigma_h_o: Mapped[float | None] = mapped_column(Double)
    sigma_cos: Mapped[float | None] = mapped_column(Double)
    sigma_sin: Mapped[float | None] = mapped_column(Double)
    review: Mapped[str | None] = mapped_column(String(16))
    corrects_box_id: Mapped[int | None] = mapped_column(ForeignKey("boxes.id", ondelete="SET NULL"))
    # A human box adopted from a model prediction points at it (revision 0003); model_run_id then
    # names the run. Not a correction: the prediction is not superseded and stays as it was.
    derived_from_box_id: Mapped[int | None] = mapped_column(ForeignKey("boxes.id", ondelete="SET NULL"))
    created_by_id: Mapped[int | None] = mapped_column(ForeignKey("annotators.id"))
    updated_by_id: Mapped[int | None] = mapped_column(ForeignKey("annotators.id"))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)
    deleted_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    deleted_reason: Mapped[str | None] = mapped_column(String(16))
    version: Mapped[int] = mapped_column(Integer, default=1, server_default="1")

    frame: Mapped[Frame] = relationship()
    __mapper_args__ = {"version_id_col": version}

    @property
    def live(self) -> bool:
        return self.deleted_at is None

    @property
    def params(self) -> tuple[float, float, float, float, float]:
        """(cx, cy, length, width, yaw) in the radar frame, DESIGN.md's box format."""
        return (self.cx, self.cy, self.length, self.width, self.yaw)


class AuditLog(Base):
    """Append-only record of every human action; UPDATE and DELETE are refused by triggers.

    frame_id and box_id are plain ids without foreign keys so the log outlives the rows.
    One row per action and frame; rows of one multi-frame action share action_id.
    """

    __tablename__ = "audit_log"
    __table_args__ = (
        Index("ix_audit_log_frame", "frame_id", "id"),
        Index("ix_audit_log_box", "box_id"),
        Index("ix_audit_log_at", "at"),
        Index("ix_audit_log_annotator_at", "annotator_id", "at"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    action_id: Mapped[str] = mapped_column(String(32))
    at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id"))
    action: Mapped[str] = mapped_column(String(32))
    frame_id: Mapped[int | None] = mapped_column(Integer)
    box_id: Mapped[int | None] = mapped_column(Integer)
    before: Mapped[Any | None] = mapped_column(JSONType)
    after: Mapped[Any | None] = mapped_column(JSONType)


class TruthBox(Base):
    """Simulator truth. Only evaluation and oracle code read it (db/eval_truth.py); never a label."""

    __tablename__ = "truth_boxes"
    __table_args__ = (UniqueConstraint("frame_id", "object_id"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    frame_id: Mapped[int] = mapped_column(ForeignKey("frames.id", ondelete="CASCADE"))
    object_id: Mapped[int] = mapped_column(Integer)
    category: Mapped[str | None] = mapped_column(String(32))
    cx: Mapped[float] = mapped_column(Double)
    cy: Mapped[float] = mapped_column(Double)
    length: Mapped[float] = mapped_column(Double)
    width: Mapped[float] = mapped_column(Double)
    yaw: Mapped[float] = mapped_column(Double)
    z: Mapped[float | None] = mapped_column(Double)
    height: Mapped[float | None] = mapped_column(Double)
    radar_visible: Mapped[bool] = mapped_column(Boolean)
    lidar_points: Mapped[int] = mapped_column(Integer, default=0)
    in_grid: Mapped[bool] = mapped_column(Boolean)


class GoldReview(Base):
    """A verified frame served again, blind, to a different annotator (revision 0002)."""

    __tablename__ = "gold_reviews"
    __table_args__ = (
        CheckConstraint(_in("state", GOLD_STATES), name="state"),
        UniqueConstraint("frame_id", "gold_annotator_id"),
        Index("ix_gold_reviews_gold_state", "gold_annotator_id", "state"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    frame_id: Mapped[int] = mapped_column(ForeignKey("frames.id", ondelete="CASCADE"))
    original_annotator_id: Mapped[int | None] = mapped_column(ForeignKey("annotators.id"))
    gold_annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id"))
    state: Mapped[str] = mapped_column(String(16), default="assigned", server_default="assigned")
    result: Mapped[Any | None] = mapped_column(JSONType)  # the gold boxes and agreement figures
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    completed_at: Mapped[datetime | None] = mapped_column(UTCDateTime)


class AutolabelFrame(Base):
    """A frame auto-labelled by a model run, with the checksums of the inputs it was labelled from
    (revision 0005). `radarlabel autolabel` skips a frame whose row matches its current inputs, so a
    run killed half-way resumes without recomputing what it committed; a rebuilt frame (new
    checksums) is labelled again."""

    __tablename__ = "autolabel_frames"
    frame_id: Mapped[int] = mapped_column(ForeignKey("frames.id", ondelete="CASCADE"), primary_key=True)
    model_run_id: Mapped[int] = mapped_column(ForeignKey("model_runs.id", ondelete="CASCADE"), primary_key=True)
    inputs_sha256: Mapped[str] = mapped_column(String(64))
    boxes: Mapped[int] = mapped_column(Integer)          # auto boxes the run wrote on the frame
    labelled_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class BoxCount(Base):
    """Live-box counters per (source, review) kept by triggers, so the progress summary is O(1).

    review '' stands for NULL (predictions). Rows for every combination are seeded by migration.
    """

    __tablename__ = "stats_box_counts"
    source: Mapped[str] = mapped_column(String(16), primary_key=True)
    review: Mapped[str] = mapped_column(String(16), primary_key=True)
    n: Mapped[int] = mapped_column(sa.BigInteger, default=0, server_default="0")


class FrameCount(Base):
    """Frame counters per (in_subset, verification, scene) kept by triggers; scene '' = untagged."""

    __tablename__ = "stats_frame_counts"
    in_subset: Mapped[bool] = mapped_column(Boolean, primary_key=True)
    verification: Mapped[str] = mapped_column(String(16), primary_key=True)
    scene: Mapped[str] = mapped_column(String(16), primary_key=True)
    n: Mapped[int] = mapped_column(sa.BigInteger, default=0, server_default="0")
