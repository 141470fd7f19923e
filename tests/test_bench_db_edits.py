"""bench_db's single-box write part (benchmarks/db_edits.py) on a small DB: the actions do what they
say, the counters stay equal to the recount through the PostgreSQL trigger switches (down to 0003
and back up to head, with writes under both kinds), and PostgreSQL is left at head."""
from __future__ import annotations

import db_fixtures
from db_fixtures import add_drive

from benchmarks import db_edits
from db.engine import check_revision, current_revision, head_revision

# The fixtures of tests/db_fixtures.py this module uses (by parameter name): the engine on each backend.
pg_schema_template = db_fixtures.pg_schema_template
db_url = db_fixtures.db_url
engine = db_fixtures.engine


def test_edits_bench_keeps_counts_and_leaves_head(engine):
    add_drive(engine, "d1", 12, 5)
    backend = engine.dialect.name
    slots = db_edits.measure({backend: engine}, rounds=2, calls=2, seed=3)
    levels = ("statement", "row") if backend == "postgresql" else ("row",)
    assert set(slots) == {(backend, lv, a) for lv in levels for a in db_edits.ACTIONS}
    assert all(len(v) == 2 and min(v) > 0 for v in slots.values())   # one slot per trigger kind and round
    assert current_revision(engine) == head_revision() and check_revision(engine)
    if backend == "postgresql":
        assert db_edits.counter_trigger_level(engine) == "statement"
    rows = db_edits.rows(slots, [backend])
    assert len(rows) == len(db_edits.ACTIONS) and all(r["unit"] == "ms" for r in rows)
    assert all((r["baseline"] is not None) == (backend == "postgresql") for r in rows)
    assert ("round's two slots" in db_edits.note(slots, 2, [backend])) == (backend == "postgresql")
