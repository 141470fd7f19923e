"""Gold re-reviews (QC), LiDAR point count per box, audit index per annotator and time.

Revision ID: 0002
Revises: 0001
Create Date: 2026-05-20

- gold_reviews: a verified frame served again, blind, to a different annotator, with the result.
- boxes.lidar_points: how many LiDAR points a box holds (shown in the label tool).
- ix_audit_log_annotator_at: frames per hour per annotator without a scan of the log.
Adding a nullable column keeps every row; on SQLite batch mode does it in place (no table rebuild),
so the counter triggers on boxes stay.
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "gold_reviews",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("frame_id", sa.Integer, sa.ForeignKey("frames.id", ondelete="CASCADE",
                                                       name="fk_gold_reviews_frame_id_frames"), nullable=False),
        sa.Column("original_annotator_id", sa.Integer,
                  sa.ForeignKey("annotators.id", name="fk_gold_reviews_original_annotator_id_annotators")),
        sa.Column("gold_annotator_id", sa.Integer,
                  sa.ForeignKey("annotators.id", name="fk_gold_reviews_gold_annotator_id_annotators"),
                  nullable=False),
        sa.Column("state", sa.String(16), nullable=False, server_default="assigned"),
        sa.Column("result", sa.JSON().with_variant(postgresql.JSONB(), "postgresql")),
        sa.Column("created_at", sa.DateTime, nullable=False),
        sa.Column("completed_at", sa.DateTime),
        sa.UniqueConstraint("frame_id", "gold_annotator_id", name="uq_gold_reviews_frame_id_gold_annotator_id"),
        sa.CheckConstraint("state IN ('assigned', 'done')", name="ck_gold_reviews_state"),
    )
    op.create_index("ix_gold_reviews_gold_state", "gold_reviews", ["gold_annotator_id", "state"])
    with op.batch_alter_table("boxes") as batch:
        batch.add_column(sa.Column("lidar_points", sa.Integer))
    op.create_index("ix_audit_log_annotator_at", "audit_log", ["annotator_id", "at"])


def downgrade() -> None:
    op.drop_index("ix_audit_log_annotator_at", table_name="audit_log")
    with op.batch_alter_table("boxes") as batch:
        batch.drop_column("lidar_points")
    op.drop_index("ix_gold_reviews_gold_state", table_name="gold_reviews")
    op.drop_table("gold_reviews")
