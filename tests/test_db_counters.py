"""The trigger-kept counters (stats_frame_counts, stats_box_counts) equal a recount after any mix
of operations, on SQLite (row triggers) and PostgreSQL (statement-level triggers, migration
0004): a property test over random sequences of the label tool's single-row writes, the
pipeline's bulk writes, and raw multi-row UPDATE / DELETE statements whose rows partly change a
counted column and partly do not (the case a statement-level trigger must net out)."""
from __future__ import annotations

import db_fixtures
import pytest
from db_fixtures import add_drive, auto_box
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from sqlalchemy import text

from db import queries as q
from db.engine import open_db, run_write, session_scope
from db.errors import ConflictError, HumanLabelsExistError, InvalidEditError
from db.models import SCENES

pg_schema_template = db_fixtures.pg_schema_template

N_FRAMES = 4
BOXES = 3
STATES = ("verified", "skipped", "flagged")

frame_pick = st.integers(0, N_FRAMES - 1)
frame_set = st.sets(frame_pick, min_size=1, max_size=N_FRAMES)
OPS = st.one_of(
    st.tuples(st.just("subset"), frame_set),
    st.tuples(st.just("mark"), frame_pick, st.sampled_from(STATES)),
    st.tuples(st.just("scene"), frame_set, st.sampled_from((None, *SCENES))),
    st.tuples(st.just("box"), frame_pick, st.integers(0, BOXES - 1), st.sampled_from(("accept", "reject", "delete",
                                                                                        "edit"))),
    st.tuples(st.just("add"), frame_pick),
    st.tuples(st.just("reauto"), frame_pick, st.integers(0, 3)),
    st.tuples(st.just("predict"), frame_pick, st.integers(0, 2)),
    st.tuples(st.just("sql_frames"), frame_set, st.sampled_from(("unverified", "verified", "flagged"))),
    st.tuples(st.just("sql_boxes"), frame_set, st.sampled_from(("soft_delete", "undelete", "review", "delete"))),
)


def _frame_sql(ids: list[int], state: str) -> str:
    # Every frame of the table is updated; only those in `ids` change state, the others keep theirs.
    return (f"UPDATE frames SET verification = CASE WHEN id IN ({','.join(map(str, ids))}) THEN '{state}' "
            "ELSE verification END, version = version + 1")


def _box_sql(ids: list[int], kind: str) -> str:
    where = f"frame_id IN ({','.join(map(str, ids))})"
    return {"soft_delete": "UPDATE boxes SET deleted_at = CURRENT_TIMESTAMP, deleted_reason = 'deleted' "
                           f"WHERE {where} AND source = 'auto' AND deleted_at IS NULL",
            "undelete": "UPDATE boxes SET deleted_at = NULL, deleted_reason = NULL "
                        f"WHERE {where} AND source = 'auto' AND deleted_at IS NOT NULL",
            "review": f"UPDATE boxes SET review = 'accepted', cx = cx + 0.1 WHERE {where} AND source = 'auto'",
            "delete": f"DELETE FROM boxes WHERE {where} AND source = 'prediction'"}[kind]


def _apply(engine, fids: list[int], run_id: int, op: tuple) -> None:
    try:
        _write(engine, fids, run_id, op)
    except (InvalidEditError, ConflictError, HumanLabelsExistError):
        pass   # refused (e.g. verifying a frame with pending boxes): nothing is written


def _write(engine, fids: list[int], run_id: int, op: tuple) -> None:
    kind = op[0]
    if kind == "subset":
        run_write(engine, q.add_to_subset, [fids[i] for i in sorted(op[1])])
    elif kind == "mark":
        run_write(engine, q.mark_frame, fids[op[1]], op[2], annotator="p", note="odd")
    elif kind == "scene":
        run_write(engine, q.set_scene, [fids[i] for i in sorted(op[1])], op[2], annotator="p")
    elif kind in ("box", "add"):
        with session_scope(engine) as s:
            live = [b for b in q.frame_with_boxes(s, fids[op[1]]).boxes if b.source != "prediction"]
        if kind == "add":
            run_write(engine, q.add_box, fids[op[1]], annotator="p", cx=20.0, cy=2.0, length=4.4, width=1.8, yaw=0.2)
        elif op[2] < len(live):
            b = live[op[2]]
            fn = {"accept": q.accept_box, "reject": q.reject_box, "delete": q.delete_box, "edit": q.edit_box}[op[3]]
            extra = {"cx": b.cx + 0.5} if op[3] == "edit" else {}
            run_write(engine, fn, b.id, annotator="p", expected_version=b.version, **extra)
    elif kind == "reauto":
        run_write(engine, q.replace_pending_auto_boxes, fids[op[1]], [auto_box(cx=6.0 + k) for k in range(op[2])])
    elif kind == "predict":
        run_write(engine, q.replace_predictions, run_id, fids[op[1]],
                  [dict(auto_box(cx=8.0 + k), var_x=0.1, cov_xy=0.0, var_y=0.1) for k in range(op[2])])
    else:
        sql = _frame_sql(sorted(fids[i] for i in op[1]), op[2]) if kind == "sql_frames" else \
            _box_sql(sorted(fids[i] for i in op[1]), op[2])
        with engine.begin() as conn:
            conn.execute(text(sql))


@pytest.fixture(params=db_fixtures.BACKENDS)
def new_db(request, tmp_path):
    """A factory of fresh databases at head on one backend (hypothesis runs many examples per test)."""
    made: list[str] = []

    def make() -> str:
        if request.param == "sqlite":
            made.append(str(tmp_path / f"db-{len(made)}.sqlite"))
        else:
            made.append(db_fixtures.pg_create_database(request.getfixturevalue("pg_schema_template")))
        return made[-1]

    yield make
    if request.param == "postgresql":
        for url in made:
            db_fixtures.pg_drop_database(url)


@example(ops=[("sql_boxes", {0, 1}, "soft_delete"), ("sql_boxes", {1, 2}, "undelete"), ("sql_boxes", {0}, "review"),
              ("predict", 1, 2), ("sql_boxes", {1}, "delete"), ("box", 2, 0, "delete"), ("sql_boxes", {2}, "undelete")])
@example(ops=[("subset", {0, 2}), ("sql_frames", {1, 2}, "verified"), ("scene", {0, 1}, "highway"),
              ("sql_frames", {0, 1, 2, 3}, "verified"), ("mark", 3, "flagged"), ("scene", {1}, None)])
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ops=st.lists(OPS, min_size=1, max_size=10))
def test_counters_equal_a_recount_after_any_mix_of_operations(new_db, ops):
    engine = open_db(new_db(), create=True)
    try:
        fids = add_drive(engine, "d", N_FRAMES, BOXES)
        run_id = run_write(engine, lambda s: q.upsert_model_run(s, "m").id)
        for op in ops:
            _apply(engine, fids, run_id, op)
            with session_scope(engine) as s:
                fast, exact = q.progress_summary(s), q.progress_summary(s, exact=True)
            assert fast == exact, f"after {op}"
    finally:
        engine.dispose()
