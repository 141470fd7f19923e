"""Schema: migrations equal the models, an upgrade keeps every label, the audit log is append-only,
and the trigger-kept counters agree with a recount after every kind of write."""
from __future__ import annotations

import datetime as dt

import db_fixtures
import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from db_fixtures import add_drive, auto_box
from sqlalchemy import MetaData, select, text
from sqlalchemy.exc import DBAPIError

from db import queries as q
from db.engine import head_revision, make_engine, open_db, run_write, session_scope, upgrade
from db.models import AuditLog, Base
from db.runs import labelled_frames, mark_labelled

# The fixtures of tests/db_fixtures.py this module uses (by parameter name): the engine on each backend.
pg_schema_template = db_fixtures.pg_schema_template
db_url = db_fixtures.db_url
engine = db_fixtures.engine


def test_migrations_build_exactly_the_models(engine):
    with engine.connect() as conn:
        diffs = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata)
    assert diffs == []


def _uniform(rows: list[dict]) -> list[dict]:
    """Give every row the same keys (executemany needs that); missing values are NULL."""
    keys = {k for r in rows for k in r}
    return [{k: r.get(k) for k in keys} for r in rows]


def _snapshot(conn, meta: MetaData, tables) -> dict[str, list[dict]]:
    out = {}
    for name in tables:
        t = meta.tables[name]
        pk = list(t.primary_key.columns)
        out[name] = [dict(r._mapping) for r in conn.execute(select(t).order_by(*pk))]
    return out


def test_upgrade_of_a_db_with_labels_loses_nothing(db_url):
    engine = make_engine(db_url)
    assert upgrade(engine, "0001") == (None, "0001")
    t0 = dt.datetime(2024, 5, 1, 12, 0, 0)
    with engine.begin() as conn:
        meta = MetaData()
        meta.reflect(bind=conn)
        T = meta.tables
        conn.execute(T["annotators"].insert(), [{"id": 1, "name": "alice", "created_at": t0},
                                                {"id": 2, "name": "bob", "created_at": t0}])
        conn.execute(T["drives"].insert(), [{"id": 1, "name": "highway-01", "rig_id": "rig-A", "source_path": "/rec/1",
                                             "data_dir": "/data", "calib_x": 0.8, "calib_y": -0.4, "calib_yaw": 0.01,
                                             "calib_residuals": {"rms_m": 0.03, "per_reflector": [0.02, 0.04]},
                                             "calib_n_reflectors": 6, "clock_offset_s": 0.021,
                                             "clock_offset_confidence": 0.93, "override_clock_offset_s": 0.02,
                                             "build_state": "built", "created_at": t0, "updated_at": t0}])
        conn.execute(T["model_runs"].insert(), [{"id": 1, "name": "run-a", "kind": "radar_detector", "created_at": t0,
                                                 "config": {"lr": 5e-4}, "metrics": {"ap30": 0.7}}])
        frames = [{"id": i, "drive_id": 1, "frame_index": i, "radar_t": 10.0 + 0.5 * i, "lidar_t": 10.02 + 0.5 * i,
                   "img_music_path": f"f{i}.npy", "img_music_sha256": "ab" * 32, "verification": v, "scene": sc,
                   "in_subset": sub, "subset_order": so, "split": "train", "version": ver, "created_at": t0,
                   "updated_at": t0, "verified_by_id": 1 if v == "verified" else None}
                  for i, v, sc, sub, so, ver in [(1, "verified", "highway", True, 1, 3),
                                                 (2, "in_progress", None, True, 2, 1),
                                                 (3, "unverified", None, False, None, 1),
                                                 (4, "flagged", "local", True, 3, 2)]]
        conn.execute(T["frames"].insert(), frames)
        box = dict(cx=10.0, cy=1.0, length=4.5, width=1.8, yaw=0.1, created_at=t0, updated_at=t0, version=1)
        conn.execute(T["boxes"].insert(), _uniform([
            dict(box, id=1, frame_id=1, source="auto", review="accepted", score=0.9, auc=0.8, updated_by_id=1,
                 version=2,
                 provenance={"detectors": ["a", "b"], "fused": 0.9}),
            dict(box, id=2, frame_id=1, source="auto", review="edited", deleted_at=t0, deleted_reason="superseded",
                 updated_by_id=1, version=2),
            dict(box, id=3, frame_id=1, source="human", review="edited", corrects_box_id=2, cx=10.4, created_by_id=1,
                 version=1),
            dict(box, id=4, frame_id=1, source="human", review="added", created_by_id=1, cx=20.0),
            dict(box, id=5, frame_id=1, source="human", review="added", created_by_id=1, deleted_at=t0,
                 deleted_reason="deleted"),
            dict(box, id=6, frame_id=2, source="auto", review="pending"),
            dict(box, id=7, frame_id=2, source="auto", review="rejected", updated_by_id=2),
            dict(box, id=8, frame_id=3, source="prediction", review=None, model_run_id=1, score=0.6, var_x=0.1,
                 cov_xy=0.01, var_y=0.2, sigma_length=0.3, sigma_width=0.2, sigma_yaw=0.05, sigma_x_o=0.1,
                 sigma_y_o=0.1, sigma_w_o=0.2, sigma_h_o=0.2, sigma_cos=0.1, sigma_sin=0.1),
        ]))
        conn.execute(T["audit_log"].insert(), [
            {"id": 1, "action_id": "a" * 32, "at": t0, "annotator_id": 1, "action": "accept_box", "frame_id": 1,
             "box_id": 1, "before": {"boxes": [{"id": 1, "review": "pending"}]},
             "after": {"boxes": [{"id": 1, "review": "accepted"}]}},
            {"id": 2, "action_id": "b" * 32, "at": t0, "annotator_id": 2, "action": "reject_box", "frame_id": 2,
             "box_id": 7, "before": None, "after": {"boxes": [{"id": 7, "review": "rejected"}]}},
        ])
        conn.execute(T["truth_boxes"].insert(), [{"id": 1, "frame_id": 1, "object_id": 7, "cx": 10.1, "cy": 1.1,
                                                  "length": 4.4, "width": 1.8, "yaw": 0.1, "radar_visible": True,
                                                  "lidar_points": 250, "in_grid": True}])
        old_tables = [n for n in T if n != "alembic_version"]
        before = _snapshot(conn, meta, old_tables)
    assert len(before["boxes"]) == 8 and len(before["audit_log"]) == 2

    assert upgrade(engine) == ("0001", head_revision())

    with engine.connect() as conn:
        after = _snapshot(conn, meta, old_tables)  # the 0001 columns, read back after the upgrade
        new_meta = MetaData()
        new_meta.reflect(bind=conn)
        assert "gold_reviews" in new_meta.tables and "lidar_points" in new_meta.tables["boxes"].c
        assert conn.execute(text("SELECT count(*) FROM autolabel_frames")).scalar() == 0   # 0005: new and empty
        assert conn.execute(text("SELECT count(*) FROM boxes WHERE lidar_points IS NOT NULL")).scalar() == 0
    assert after == before, "the upgrade changed or lost rows"
    engine.dispose()

    engine = open_db(db_url)  # now accepted as current
    with session_scope(engine) as s:
        assert q.progress_summary(s) == q.progress_summary(s, exact=True)
        summary = q.progress_summary(s)
        assert summary["boxes"] == {"auto": 3, "human": 2, "prediction": 1}
        assert summary["review"] == {"pending": 1, "accepted": 1, "rejected": 1, "edited": 1, "added": 1}
        final = {f.id: [b.id for b in bs] for f, bs in q.training_set(s, "verified", split="train")}
        assert final == {1: [1, 3, 4]}
    # New revision's table works, and the triggers survived the upgrade.
    gold = run_write(engine, q.assign_gold_review, 1, gold_annotator="bob")
    assert gold.original_annotator_id == 1
    run_write(engine, mark_labelled, 2, 1, "ab" * 32, 3)      # 0005's marks work on the upgraded rows
    run_write(engine, mark_labelled, 2, 1, "cd" * 32, 1)      # a rerun refreshes, never duplicates
    with session_scope(engine) as s:
        assert labelled_frames(s, 1) == {2: "cd" * 32}
    with pytest.raises(DBAPIError, match="append-only"):
        with engine.begin() as conn:
            conn.execute(text("DELETE FROM audit_log"))
    engine.dispose()


def test_audit_log_is_append_only(engine):
    [fid] = add_drive(engine, "d", 1, 2)
    with session_scope(engine) as s:
        box = q.frame_with_boxes(s, fid).boxes[0]
    run_write(engine, q.accept_box, box.id, annotator="alice", expected_version=box.version)
    with session_scope(engine) as s:
        [row] = s.scalars(select(AuditLog)).all()
        assert (row.action, row.box_id, row.frame_id) == ("accept_box", box.id, fid)
        assert row.before["boxes"][0]["review"] == "pending" and row.after["boxes"][0]["review"] == "accepted"
    for sql in ("UPDATE audit_log SET action = 'forged'", "DELETE FROM audit_log"):
        with pytest.raises(DBAPIError, match="append-only"):
            with engine.begin() as conn:
                conn.execute(text(sql))
    with pytest.raises(DBAPIError, match="append-only"):  # through the ORM as well
        with session_scope(engine, write=True) as s:
            s.scalars(select(AuditLog)).one().action = "forged"
    with pytest.raises(DBAPIError, match="append-only"):
        with session_scope(engine, write=True) as s:
            s.delete(s.scalars(select(AuditLog)).one())
    with session_scope(engine) as s:
        assert [r.action for r in s.scalars(select(AuditLog))] == ["accept_box"]


def test_counters_agree_with_a_recount_after_every_write(engine):
    def check():
        with session_scope(engine) as s:
            fast, exact = q.progress_summary(s), q.progress_summary(s, exact=True)
        assert fast == exact
        return fast

    ids = add_drive(engine, "a", 6, 3)
    add_drive(engine, "b", 3, 2, split="val")   # a second drive, other split: counted too
    assert check()["boxes"]["auto"] == 24
    run_write(engine, q.add_to_subset, ids[:4])
    with session_scope(engine) as s:
        boxes = q.frame_with_boxes(s, ids[0]).boxes
    run_write(engine, q.accept_box, boxes[0].id, annotator="a1", expected_version=1)
    run_write(engine, q.reject_box, boxes[1].id, annotator="a1", expected_version=1)
    edited = run_write(engine, q.edit_box, boxes[2].id, annotator="a1", expected_version=1, cx=11.0)
    added = run_write(engine, q.add_box, ids[0], annotator="a1", cx=30.0, cy=-5.0, length=4.2, width=1.9, yaw=0.3)
    check()
    run_write(engine, q.delete_box, added.id, annotator="a1", expected_version=added.version)
    run_write(engine, q.delete_box, edited.id, annotator="a1", expected_version=edited.version)
    run_write(engine, q.mark_frame, ids[0], "verified", annotator="a1")
    run_write(engine, q.set_scene, ids[:3], "highway", annotator="a1")
    run_write(engine, q.mark_frame, ids[1], "flagged", annotator="a1", note="radar image blank")
    summary = check()
    assert summary["verification"]["verified"] == 1 and summary["verification"]["flagged"] == 1
    assert summary["scenes"]["highway"] == 3
    run_write(engine, q.replace_pending_auto_boxes, ids[2], [auto_box()])
    run_id = run_write(engine, lambda s: q.upsert_model_run(s, "m1").id)
    run_write(engine, q.replace_predictions, run_id, ids[3], [dict(auto_box(), var_x=0.1, cov_xy=0.0, var_y=0.1)])
    check()
    with session_scope(engine) as s:
        drive_b = q.get_drive(s, "b").id
    run_write(engine, q.delete_drive, drive_b)
    summary = check()
    assert summary["drives"] == 1 and summary["frames"] == 6
    assert summary["boxes"]["prediction"] == 1
