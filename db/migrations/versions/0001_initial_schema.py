"""Initial schema: drives, frames, boxes, audit log, annotators, model runs, truth, counters.

Revision ID: 0001
Revises:
Create Date: 2026-05-20

Everything is written out here (no import of db.models) so this revision stays what it was when
later revisions change the models. Triggers:
- audit_log is append-only: UPDATE and DELETE abort (SQLite RAISE(ABORT), PostgreSQL a trigger
  function that raises; TRUNCATE too on PostgreSQL).
- stats_box_counts / stats_frame_counts are kept up to date on every INSERT/UPDATE/DELETE of
  boxes / frames, so the progress summary reads a few rows instead of scanning 500k boxes.
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

SOURCES = ("auto", "human", "prediction")
REVIEW_STATES = ("pending", "accepted", "rejected", "edited", "added")
VERIFICATION_STATES = ("unverified", "in_progress", "verified", "skipped", "flagged")
SCENES = ("highway", "local", "crossing", "parking-lot", "other")
SPLITS = ("train", "val", "test")
BUILD_STATES = ("pending", "building", "built", "failed")
DELETE_REASONS = ("deleted", "superseded", "replaced")
MODEL_KINDS = ("radar_detector", "lidar_detector", "autolabel", "other")
ARRAY_KINDS = ("data_fft", "img_fft", "data_music", "img_music", "sweep")


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


def _json():
    return sa.JSON().with_variant(postgresql.JSONB(), "postgresql")


def upgrade() -> None:
    # size: a migration is frozen history; the first schema is one list of create_table calls and
    # is never restructured after release (later changes are new revisions).
    op.create_table(
        "annotators",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("created_at", sa.DateTime, nullable=False),
        sa.UniqueConstraint("name", name="uq_annotators_name"),
    )
    op.create_table(
        "drives",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("rig_id", sa.String(100)),
        sa.Column("source_path", sa.Text),
        sa.Column("data_dir", sa.Text),
        sa.Column("calib_x", sa.Double),
        sa.Column("calib_y", sa.Double),
        sa.Column("calib_yaw", sa.Double),
        sa.Column("calib_residuals", _json()),
        sa.Column("calib_n_reflectors", sa.Integer),
        sa.Column("clock_offset_s", sa.Double),
        sa.Column("clock_offset_confidence", sa.Double),
        sa.Column("override_clock_offset_s", sa.Double),
        sa.Column("override_calib_x", sa.Double),
        sa.Column("override_calib_y", sa.Double),
        sa.Column("override_calib_yaw", sa.Double),
        sa.Column("override_note", sa.Text),
        sa.Column("build_state", sa.String(16), nullable=False, server_default="pending"),
        sa.Column("build_error", sa.Text),
        sa.Column("meta", _json()),
        sa.Column("created_at", sa.DateTime, nullable=False),
        sa.Column("updated_at", sa.DateTime, nullable=False),
        sa.UniqueConstraint("name", name="uq_drives_name"),
        sa.CheckConstraint(_in("build_state", BUILD_STATES), name="ck_drives_build_state"),
    )
    op.create_table(
        "model_runs",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("created_at", sa.DateTime, nullable=False),
        sa.Column("config", _json()),
        sa.Column("checkpoint_path", sa.Text),
        sa.Column("checkpoint_sha256", sa.String(64)),
        sa.Column("data_format", sa.String(16)),
        sa.Column("metrics", _json()),
        sa.Column("notes", sa.Text),
        sa.UniqueConstraint("name", name="uq_model_runs_name"),
        sa.CheckConstraint(_in("kind", MODEL_KINDS), name="ck_model_runs_kind"),
    )
    array_cols = []
    for kind in ARRAY_KINDS:
        array_cols += [sa.Column(f"{kind}_path", sa.Text), sa.Column(f"{kind}_sha256", sa.String(64))]
    op.create_table(
        "frames",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("drive_id", sa.Integer, sa.ForeignKey("drives.id", ondelete="CASCADE",
                                                       name="fk_frames_drive_id_drives"), nullable=False),
        sa.Column("frame_index", sa.Integer, nullable=False),
        sa.Column("radar_t", sa.Double, nullable=False),
        sa.Column("lidar_t", sa.Double),
        *array_cols,
        sa.Column("sweep_n_points", sa.Integer),
        sa.Column("scene", sa.String(16)),
        sa.Column("verification", sa.String(16), nullable=False, server_default="unverified"),
        sa.Column("verification_note", sa.Text),
        sa.Column("verified_by_id", sa.Integer, sa.ForeignKey("annotators.id",
                                                             name="fk_frames_verified_by_id_annotators")),
        sa.Column("verified_at", sa.DateTime),
        sa.Column("in_subset", sa.Boolean, nullable=False, server_default=sa.false()),
        sa.Column("subset_order", sa.Integer),
        sa.Column("subset_priority", sa.Double),
        sa.Column("split", sa.String(8)),
        sa.Column("geometry_changed", sa.Boolean, nullable=False, server_default=sa.false()),
        sa.Column("lease_annotator_id", sa.Integer, sa.ForeignKey("annotators.id",
                                                                 name="fk_frames_lease_annotator_id_annotators")),
        sa.Column("lease_expires_at", sa.DateTime),
        sa.Column("version", sa.Integer, nullable=False, server_default="1"),
        sa.Column("created_at", sa.DateTime, nullable=False),
        sa.Column("updated_at", sa.DateTime, nullable=False),
        sa.UniqueConstraint("drive_id", "frame_index", name="uq_frames_drive_id_frame_index"),
        sa.CheckConstraint(f"scene IS NULL OR {_in('scene', SCENES)}", name="ck_frames_scene"),
        sa.CheckConstraint(_in("verification", VERIFICATION_STATES), name="ck_frames_verification"),
        sa.CheckConstraint(f"split IS NULL OR {_in('split', SPLITS)}", name="ck_frames_split"),
    )
    op.create_index("ix_frames_queue", "frames", ["in_subset", "verification", "subset_order"])
    op.create_index("ix_frames_recheck", "frames", ["geometry_changed", "subset_order"])
    op.create_index("ix_frames_split", "frames", ["split", "id"])
    op.create_index("uq_frames_subset_order", "frames", ["subset_order"], unique=True)
    op.create_index("ix_frames_lease", "frames", ["lease_annotator_id"])
    op.create_index("ix_frames_verified_by", "frames", ["verified_by_id", "verified_at"])

    op.create_table(
        "boxes",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("frame_id", sa.Integer, sa.ForeignKey("frames.id", ondelete="CASCADE",
                                                       name="fk_boxes_frame_id_frames"), nullable=False),
        sa.Column("source", sa.String(16), nullable=False),
        sa.Column("model_run_id", sa.Integer, sa.ForeignKey("model_runs.id",
                                                           name="fk_boxes_model_run_id_model_runs")),
        *[sa.Column(c, sa.Double, nullable=False) for c in ("cx", "cy", "length", "width", "yaw")],
        *[sa.Column(c, sa.Double) for c in ("z", "height", "score", "auc")],
        sa.Column("provenance", _json()),
        *[sa.Column(c, sa.Double) for c in ("var_x", "cov_xy", "var_y", "sigma_length", "sigma_width",
                                            "sigma_yaw", "sigma_x_o", "sigma_y_o", "sigma_w_o", "sigma_h_o",
                                            "sigma_cos", "sigma_sin")],
        sa.Column("review", sa.String(16)),
        sa.Column("corrects_box_id", sa.Integer, sa.ForeignKey("boxes.id", ondelete="SET NULL",
                                                              name="fk_boxes_corrects_box_id_boxes")),
        sa.Column("created_by_id", sa.Integer, sa.ForeignKey("annotators.id",
                                                            name="fk_boxes_created_by_id_annotators")),
        sa.Column("updated_by_id", sa.Integer, sa.ForeignKey("annotators.id",
                                                            name="fk_boxes_updated_by_id_annotators")),
        sa.Column("created_at", sa.DateTime, nullable=False),
        sa.Column("updated_at", sa.DateTime, nullable=False),
        sa.Column("deleted_at", sa.DateTime),
        sa.Column("deleted_reason", sa.String(16)),
        sa.Column("version", sa.Integer, nullable=False, server_default="1"),
        sa.CheckConstraint(_in("source", SOURCES), name="ck_boxes_source"),
        sa.CheckConstraint(f"review IS NULL OR {_in('review', REVIEW_STATES)}", name="ck_boxes_review"),
        sa.CheckConstraint("(source = 'prediction') = (review IS NULL)", name="ck_boxes_review_iff_label"),
        sa.CheckConstraint(f"deleted_reason IS NULL OR {_in('deleted_reason', DELETE_REASONS)}",
                           name="ck_boxes_deleted_reason"),
        sa.CheckConstraint("(deleted_at IS NULL) = (deleted_reason IS NULL)", name="ck_boxes_deleted_pair"),
        sa.CheckConstraint("length > 0 AND width > 0", name="ck_boxes_positive_size"),
    )
    op.create_index("ix_boxes_frame_review", "boxes", ["frame_id", "review"])
    op.create_index("ix_boxes_source_review", "boxes", ["source", "review"])
    op.create_index("ix_boxes_run_frame", "boxes", ["model_run_id", "frame_id"])
    op.create_index("ix_boxes_corrects", "boxes", ["corrects_box_id"])

    op.create_table(
        "audit_log",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("action_id", sa.String(32), nullable=False),
        sa.Column("at", sa.DateTime, nullable=False),
        sa.Column("annotator_id", sa.Integer, sa.ForeignKey("annotators.id",
                                                           name="fk_audit_log_annotator_id_annotators"),
                  nullable=False),
        sa.Column("action", sa.String(32), nullable=False),
        sa.Column("frame_id", sa.Integer),
        sa.Column("box_id", sa.Integer),
        sa.Column("before", _json()),
        sa.Column("after", _json()),
    )
    op.create_index("ix_audit_log_frame", "audit_log", ["frame_id", "id"])
    op.create_index("ix_audit_log_box", "audit_log", ["box_id"])
    op.create_index("ix_audit_log_at", "audit_log", ["at"])

    op.create_table(
        "truth_boxes",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("frame_id", sa.Integer, sa.ForeignKey("frames.id", ondelete="CASCADE",
                                                       name="fk_truth_boxes_frame_id_frames"), nullable=False),
        sa.Column("object_id", sa.Integer, nullable=False),
        sa.Column("category", sa.String(32)),
        *[sa.Column(c, sa.Double, nullable=False) for c in ("cx", "cy", "length", "width", "yaw")],
        sa.Column("z", sa.Double),
        sa.Column("height", sa.Double),
        sa.Column("radar_visible", sa.Boolean, nullable=False),
        sa.Column("lidar_points", sa.Integer, nullable=False),
        sa.Column("in_grid", sa.Boolean, nullable=False),
        sa.UniqueConstraint("frame_id", "object_id", name="uq_truth_boxes_frame_id_object_id"),
    )

    box_counts = op.create_table(
        "stats_box_counts",
        sa.Column("source", sa.String(16), nullable=False),
        sa.Column("review", sa.String(16), nullable=False),
        sa.Column("n", sa.BigInteger, nullable=False, server_default="0"),
        sa.PrimaryKeyConstraint("source", "review", name="pk_stats_box_counts"),
    )
    frame_counts = op.create_table(
        "stats_frame_counts",
        sa.Column("in_subset", sa.Boolean, nullable=False),
        sa.Column("verification", sa.String(16), nullable=False),
        sa.Column("scene", sa.String(16), nullable=False),
        sa.Column("n", sa.BigInteger, nullable=False, server_default="0"),
        sa.PrimaryKeyConstraint("in_subset", "verification", "scene", name="pk_stats_frame_counts"),
    )
    op.bulk_insert(box_counts, [{"source": s, "review": r, "n": 0}
                                for s in SOURCES for r in (("",) if s == "prediction" else REVIEW_STATES)])
    op.bulk_insert(frame_counts, [{"in_subset": b, "verification": v, "scene": sc, "n": 0}
                                  for b in (False, True) for v in VERIFICATION_STATES for sc in ("",) + SCENES])

    dialect = op.get_bind().dialect.name
    if dialect == "sqlite":
        for stmt in _SQLITE_TRIGGERS:
            op.execute(stmt)
    elif dialect == "postgresql":
        for stmt in _PG_TRIGGERS:
            op.execute(stmt)
    else:
        raise NotImplementedError(f"radarlabel migrations support SQLite and PostgreSQL, not {dialect}")


def downgrade() -> None:
    dialect = op.get_bind().dialect.name
    if dialect == "postgresql":
        for name in ("radarlabel_audit_append_only", "radarlabel_count_frames", "radarlabel_count_boxes"):
            op.execute(f"DROP FUNCTION IF EXISTS {name}() CASCADE")
    for table in ("stats_frame_counts", "stats_box_counts", "truth_boxes", "audit_log", "boxes", "frames",
                  "model_runs", "drives", "annotators"):
        op.drop_table(table)


# ----------------------------------------------------------------------------- trigger DDL
_FRAME_KEY_NEW = ("in_subset = NEW.in_subset AND verification = NEW.verification "
                  "AND scene = coalesce(NEW.scene, '')")
_FRAME_KEY_OLD = _FRAME_KEY_NEW.replace("NEW.", "OLD.")
_BOX_KEY_NEW = "source = NEW.source AND review = coalesce(NEW.review, '')"
_BOX_KEY_OLD = _BOX_KEY_NEW.replace("NEW.", "OLD.")

_SQLITE_TRIGGERS = [
    """CREATE TRIGGER trg_audit_log_no_update BEFORE UPDATE ON audit_log
       BEGIN SELECT RAISE(ABORT, 'audit_log is append-only: UPDATE refused'); END""",
    """CREATE TRIGGER trg_audit_log_no_delete BEFORE DELETE ON audit_log
       BEGIN SELECT RAISE(ABORT, 'audit_log is append-only: DELETE refused'); END""",
    f"""CREATE TRIGGER trg_frames_count_insert AFTER INSERT ON frames
       BEGIN UPDATE stats_frame_counts SET n = n + 1 WHERE {_FRAME_KEY_NEW}; END""",
    f"""CREATE TRIGGER trg_frames_count_delete AFTER DELETE ON frames
       BEGIN UPDATE stats_frame_counts SET n = n - 1 WHERE {_FRAME_KEY_OLD}; END""",
    f"""CREATE TRIGGER trg_frames_count_update AFTER UPDATE OF in_subset, verification, scene ON frames
       WHEN OLD.in_subset IS NOT NEW.in_subset OR OLD.verification IS NOT NEW.verification
            OR OLD.scene IS NOT NEW.scene
       BEGIN
         UPDATE stats_frame_counts SET n = n - 1 WHERE {_FRAME_KEY_OLD};
         UPDATE stats_frame_counts SET n = n + 1 WHERE {_FRAME_KEY_NEW};
       END""",
    f"""CREATE TRIGGER trg_boxes_count_insert AFTER INSERT ON boxes WHEN NEW.deleted_at IS NULL
       BEGIN UPDATE stats_box_counts SET n = n + 1 WHERE {_BOX_KEY_NEW}; END""",
    f"""CREATE TRIGGER trg_boxes_count_delete AFTER DELETE ON boxes WHEN OLD.deleted_at IS NULL
       BEGIN UPDATE stats_box_counts SET n = n - 1 WHERE {_BOX_KEY_OLD}; END""",
    f"""CREATE TRIGGER trg_boxes_count_update AFTER UPDATE OF source, review, deleted_at ON boxes
       WHEN OLD.source IS NOT NEW.source OR OLD.review IS NOT NEW.review
            OR (OLD.deleted_at IS NULL) <> (NEW.deleted_at IS NULL)
       BEGIN
         UPDATE stats_box_counts SET n = n - 1 WHERE OLD.deleted_at IS NULL AND {_BOX_KEY_OLD};
         UPDATE stats_box_counts SET n = n + 1 WHERE NEW.deleted_at IS NULL AND {_BOX_KEY_NEW};
       END""",
]

_PG_TRIGGERS = [
    """CREATE FUNCTION radarlabel_audit_append_only() RETURNS trigger LANGUAGE plpgsql AS $$
       BEGIN RAISE EXCEPTION 'audit_log is append-only: % refused', TG_OP; END $$""",
    """CREATE TRIGGER trg_audit_log_append_only BEFORE UPDATE OR DELETE ON audit_log
       FOR EACH ROW EXECUTE FUNCTION radarlabel_audit_append_only()""",
    """CREATE TRIGGER trg_audit_log_no_truncate BEFORE TRUNCATE ON audit_log
       FOR EACH STATEMENT EXECUTE FUNCTION radarlabel_audit_append_only()""",
    f"""CREATE FUNCTION radarlabel_count_frames() RETURNS trigger LANGUAGE plpgsql AS $$
       BEGIN
         IF TG_OP = 'UPDATE' AND OLD.in_subset IS NOT DISTINCT FROM NEW.in_subset
            AND OLD.verification IS NOT DISTINCT FROM NEW.verification
            AND OLD.scene IS NOT DISTINCT FROM NEW.scene THEN
           RETURN NULL;
         END IF;
         IF TG_OP IN ('UPDATE', 'DELETE') THEN
           UPDATE stats_frame_counts SET n = n - 1 WHERE {_FRAME_KEY_OLD};
         END IF;
         IF TG_OP IN ('UPDATE', 'INSERT') THEN
           UPDATE stats_frame_counts SET n = n + 1 WHERE {_FRAME_KEY_NEW};
         END IF;
         RETURN NULL;
       END $$""",
    """CREATE TRIGGER trg_frames_count AFTER INSERT OR DELETE OR UPDATE OF in_subset, verification, scene
       ON frames FOR EACH ROW EXECUTE FUNCTION radarlabel_count_frames()""",
    f"""CREATE FUNCTION radarlabel_count_boxes() RETURNS trigger LANGUAGE plpgsql AS $$
       BEGIN
         IF TG_OP = 'UPDATE' AND OLD.source IS NOT DISTINCT FROM NEW.source
            AND OLD.review IS NOT DISTINCT FROM NEW.review
            AND (OLD.deleted_at IS NULL) = (NEW.deleted_at IS NULL) THEN
           RETURN NULL;
         END IF;
         IF TG_OP IN ('UPDATE', 'DELETE') AND OLD.deleted_at IS NULL THEN
           UPDATE stats_box_counts SET n = n - 1 WHERE {_BOX_KEY_OLD};
         END IF;
         IF TG_OP IN ('UPDATE', 'INSERT') AND NEW.deleted_at IS NULL THEN
           UPDATE stats_box_counts SET n = n + 1 WHERE {_BOX_KEY_NEW};
         END IF;
         RETURN NULL;
       END $$""",
    """CREATE TRIGGER trg_boxes_count AFTER INSERT OR DELETE OR UPDATE OF source, review, deleted_at
       ON boxes FOR EACH ROW EXECUTE FUNCTION radarlabel_count_boxes()""",
]
