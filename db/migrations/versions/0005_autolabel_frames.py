"""Which frames each auto-labelling run has committed, so a killed run resumes.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-20

- autolabel_frames: one row per (frame, model run) written in the same transaction as the frame's
  auto boxes, with a checksum of the inputs (the sweep's and the radar image's sha256). A rerun of
  `radarlabel autolabel` with the same configuration and checkpoint skips those frames, on one
  machine or on a Dask cluster alike. A new table: no existing row changes, and the counter
  triggers are not touched.
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "autolabel_frames",
        sa.Column("frame_id", sa.Integer, sa.ForeignKey("frames.id", ondelete="CASCADE",
                                                       name="fk_autolabel_frames_frame_id_frames"), nullable=False),
        sa.Column("model_run_id", sa.Integer,
                  sa.ForeignKey("model_runs.id", ondelete="CASCADE",
                                name="fk_autolabel_frames_model_run_id_model_runs"), nullable=False),
        sa.Column("inputs_sha256", sa.String(64), nullable=False),
        sa.Column("boxes", sa.Integer, nullable=False),
        sa.Column("labelled_at", sa.DateTime, nullable=False),
        sa.PrimaryKeyConstraint("frame_id", "model_run_id", name="pk_autolabel_frames"),
    )


def downgrade() -> None:
    op.drop_table("autolabel_frames")
