"""PostgreSQL: keep the counters with statement-level triggers, so a bulk change is one update.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-20

Migration 0001's row triggers on PostgreSQL update the same few stats_* rows once per changed
frame or box. Inside one transaction each of those updates leaves a dead row version that the
next one must step over, so a bulk UPDATE of N frames (the subset draw: 25,636 of them) costs
O(N^2) and took 45 s against SQLite's 4 s.

Here each table gets three statement-level triggers with transition tables (PostgreSQL allows
a transition table only on a single-event trigger, and an UPDATE one without a column list),
and one function per table that turns the statement's old and new rows into one net delta per
counter key: +1 for each new row, -1 for each old row, summed per key. An UPDATE that changes
no counted column nets to zero for every key and touches no counter row at all, which is what
the label tool's many lease and geometry updates do. The UPDATE trigger therefore needs no join
of old to new rows on id: rows that did not move cancel in the sum.

SQLite has no statement-level triggers; its row triggers from 0001 stay. Counts are unchanged
by the upgrade (the triggers change, not the rows).
"""
from __future__ import annotations

import importlib

from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None

_FRAME_DELTA = """
  SELECT in_subset, verification, coalesce(scene, '') AS scene, sum(k) AS k FROM (
    {parts}
  ) AS moved GROUP BY 1, 2, 3 HAVING sum(k) <> 0"""
_FRAME_NEW = "SELECT in_subset, verification, scene, 1 AS k FROM new_rows"
_FRAME_OLD = "SELECT in_subset, verification, scene, -1 AS k FROM old_rows"
_FRAME_APPLY = """UPDATE stats_frame_counts AS c SET n = c.n + d.k FROM ({delta}) AS d
           WHERE c.in_subset = d.in_subset AND c.verification = d.verification AND c.scene = d.scene;"""

_BOX_DELTA = """
  SELECT source, coalesce(review, '') AS review, sum(k) AS k FROM (
    {parts}
  ) AS moved GROUP BY 1, 2 HAVING sum(k) <> 0"""
_BOX_NEW = "SELECT source, review, 1 AS k FROM new_rows WHERE deleted_at IS NULL"
_BOX_OLD = "SELECT source, review, -1 AS k FROM old_rows WHERE deleted_at IS NULL"
_BOX_APPLY = """UPDATE stats_box_counts AS c SET n = c.n + d.k FROM ({delta}) AS d
           WHERE c.source = d.source AND c.review = d.review;"""


def _function(name: str, apply: str, delta: str, new: str, old: str) -> str:
    both = f"{new}\n    UNION ALL {old}"
    return f"""CREATE FUNCTION {name}() RETURNS trigger LANGUAGE plpgsql AS $$
       BEGIN
         IF TG_OP = 'INSERT' THEN
           {apply.format(delta=delta.format(parts=new))}
         ELSIF TG_OP = 'DELETE' THEN
           {apply.format(delta=delta.format(parts=old))}
         ELSE
           {apply.format(delta=delta.format(parts=both))}
         END IF;
         RETURN NULL;
       END $$"""


def _triggers(table: str, function: str) -> list[str]:
    return [
        f"""CREATE TRIGGER trg_{table}_count_insert AFTER INSERT ON {table}
            REFERENCING NEW TABLE AS new_rows FOR EACH STATEMENT EXECUTE FUNCTION {function}()""",
        f"""CREATE TRIGGER trg_{table}_count_delete AFTER DELETE ON {table}
            REFERENCING OLD TABLE AS old_rows FOR EACH STATEMENT EXECUTE FUNCTION {function}()""",
        f"""CREATE TRIGGER trg_{table}_count_update AFTER UPDATE ON {table}
            REFERENCING OLD TABLE AS old_rows NEW TABLE AS new_rows FOR EACH STATEMENT EXECUTE FUNCTION {function}()""",
    ]


_STATEMENT_LEVEL = [
    _function("radarlabel_count_frames_stmt", _FRAME_APPLY, _FRAME_DELTA, _FRAME_NEW, _FRAME_OLD),
    *_triggers("frames", "radarlabel_count_frames_stmt"),
    _function("radarlabel_count_boxes_stmt", _BOX_APPLY, _BOX_DELTA, _BOX_NEW, _BOX_OLD),
    *_triggers("boxes", "radarlabel_count_boxes_stmt"),
]



def _row_level() -> list[str]:
    """0001's row-level counter functions and triggers (its last four statements), for the downgrade."""
    initial = importlib.import_module("db.migrations.versions.0001_initial_schema")
    stmts = [s for s in initial._PG_TRIGGERS if "count_" in s]
    assert len(stmts) == 4, "0001's counter trigger DDL is not what 0004 expects"
    return stmts


def upgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        return
    op.execute("DROP TRIGGER trg_frames_count ON frames")
    op.execute("DROP TRIGGER trg_boxes_count ON boxes")
    op.execute("DROP FUNCTION radarlabel_count_frames()")
    op.execute("DROP FUNCTION radarlabel_count_boxes()")
    for stmt in _STATEMENT_LEVEL:
        op.execute(stmt)


def downgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        return
    for table in ("frames", "boxes"):
        for event in ("insert", "delete", "update"):
            op.execute(f"DROP TRIGGER trg_{table}_count_{event} ON {table}")
    op.execute("DROP FUNCTION radarlabel_count_frames_stmt()")
    op.execute("DROP FUNCTION radarlabel_count_boxes_stmt()")
    for stmt in _row_level():
        op.execute(stmt)
