"""Provenance of labels adopted from model predictions.

Revision ID: 0003
Revises: 0002
Create Date: 2026-06-02

- boxes.derived_from_box_id: a human box made from a prediction in the label tool ("Adopt as
  label") points at that prediction (ON DELETE SET NULL: a later `predict` of the same run may
  replace the prediction rows; the box keeps model_run_id and a copy of the prediction in its
  provenance). It is not corrects_box_id: a correction supersedes an auto box and counts in the
  auto-label correction statistics, while an adopted prediction stays as it was.
- ix_boxes_derived_from: "was this prediction adopted already" without a scan.

A nullable column keeps every row. On SQLite a foreign key can only be added by rebuilding the
table (batch mode), and a rebuild drops the table's triggers (the box counters), so the
triggers on boxes are read from sqlite_master first and created again after the rebuild.
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

FK_NAME = "fk_boxes_derived_from_box_id_boxes"


def _sqlite_triggers(table: str) -> list[str]:
    return [row[0] for row in op.get_bind().exec_driver_sql(
        "SELECT sql FROM sqlite_master WHERE type = 'trigger' AND tbl_name = ? ORDER BY name", (table,))]


def upgrade() -> None:
    if op.get_bind().dialect.name == "sqlite":
        triggers = _sqlite_triggers("boxes")
        with op.batch_alter_table("boxes") as batch:
            batch.add_column(sa.Column("derived_from_box_id", sa.Integer))
            batch.create_foreign_key(FK_NAME, "boxes", ["derived_from_box_id"], ["id"], ondelete="SET NULL")
        for sql in triggers:
            op.execute(sql)
    else:
        op.add_column("boxes", sa.Column("derived_from_box_id", sa.Integer))
        op.create_foreign_key(FK_NAME, "boxes", "boxes", ["derived_from_box_id"], ["id"], ondelete="SET NULL")
    op.create_index("ix_boxes_derived_from", "boxes", ["derived_from_box_id"])


def downgrade() -> None:
    op.drop_index("ix_boxes_derived_from", table_name="boxes")
    if op.get_bind().dialect.name == "sqlite":
        triggers = _sqlite_triggers("boxes")
        with op.batch_alter_table("boxes") as batch:
            batch.drop_constraint(FK_NAME, type_="foreignkey")
            batch.drop_column("derived_from_box_id")
        for sql in triggers:
            op.execute(sql)
    else:
        op.drop_constraint(FK_NAME, "boxes", type_="foreignkey")
        op.drop_column("boxes", "derived_from_box_id")
