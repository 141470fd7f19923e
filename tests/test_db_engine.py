"""Engine, URLs, schema-version checks and busy retry, on real databases."""
from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path

import db_fixtures
import pytest
from db_fixtures import add_drive
from sqlalchemy import text
from sqlalchemy.exc import IntegrityError

from db import queries as q
from db.engine import (
    RetryPolicy,
    current_revision,
    head_revision,
    make_engine,
    normalize_url,
    open_db,
    run_write,
    session_scope,
    upgrade,
)
from db.errors import DatabaseBusyError, NotARadarlabelDBError, SchemaVersionError
from db.models import Box

# The fixtures of tests/db_fixtures.py this module uses (by parameter name): the engine on each backend.
pg_schema_template = db_fixtures.pg_schema_template
db_url = db_fixtures.db_url
engine = db_fixtures.engine


def test_normalize_url(tmp_path):
    p = tmp_path / "sub" / "x.db"
    assert normalize_url(str(p)) == f"sqlite:///{p.resolve()}"
    assert normalize_url("postgresql://u:pw@host:5/db") == "postgresql+psycopg://u:pw@host:5/db"
    assert normalize_url("postgres://host/db") == "postgresql+psycopg://host/db"
    assert normalize_url("sqlite:///rel.db") == "sqlite:///rel.db"
    with pytest.raises(ValueError, match="empty"):
        normalize_url("  ")


def test_sqlite_file_is_wal_with_foreign_keys(tmp_path):
    path = tmp_path / "w.db"
    engine = open_db(path, create=True)
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 2000
    engine.dispose()
    # WAL is a property of the file: a plain sqlite3 connection sees it too.
    raw = sqlite3.connect(path)
    assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    raw.close()


def test_new_db_has_schema_at_head_and_enforces_foreign_keys(engine):
    assert current_revision(engine) == head_revision()
    with pytest.raises(IntegrityError):
        with session_scope(engine, write=True) as s:
            s.add(Box(frame_id=123456, source="auto", review="pending", cx=1, cy=1, length=4, width=2, yaw=0))
    add_drive(engine, "d", 1, 0)
    with pytest.raises(IntegrityError):  # CHECK: a label must carry a review state
        with session_scope(engine, write=True) as s:
            fid = next(iter(q.iter_frames(s))).id
            s.add(Box(frame_id=fid, source="auto", review=None, cx=1, cy=1, length=4, width=2, yaw=0))


def test_open_db_refuses_missing_file_and_foreign_db(tmp_path):
    with pytest.raises(FileNotFoundError, match="no radarlabel database"):
        open_db(tmp_path / "missing.db")
    assert not (tmp_path / "missing.db").exists()
    foreign = tmp_path / "foreign.db"
    con = sqlite3.connect(foreign)
    con.execute("CREATE TABLE t (x INTEGER)")
    con.commit()
    con.close()
    with pytest.raises(NotARadarlabelDBError, match="not a radarlabel database|no radarlabel schema"):
        open_db(foreign, create=True)


def test_open_db_refuses_older_and_newer_schema(db_url):
    engine = make_engine(db_url)
    upgrade(engine, "0001")
    with pytest.raises(SchemaVersionError, match=r"older than this code.*radarlabel db upgrade"):
        open_db(db_url)
    with pytest.raises(SchemaVersionError, match="older"):
        open_db(db_url, create=True)  # create never upgrades an existing DB behind the user's back
    before, after = upgrade(engine)
    assert (before, after) == ("0001", head_revision())
    open_db(db_url).dispose()
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '9999'"))
    with pytest.raises(SchemaVersionError, match="newer radarlabel"):
        open_db(db_url)
    engine.dispose()


def _hold_write_lock(engine, db_url):
    """Start a transaction on a second connection that holds the write lock; returns (release, conn)."""
    if engine.dialect.name == "sqlite":
        con = sqlite3.connect(Path(db_url), isolation_level=None, check_same_thread=False)
        con.execute("BEGIN IMMEDIATE")
        con.execute("INSERT INTO annotators (name, created_at) VALUES ('locker', '2020-01-01 00:00:00')")
        return con.rollback, con
    other = make_engine(db_url)
    conn = other.connect()
    conn.exec_driver_sql("BEGIN")
    conn.exec_driver_sql("LOCK TABLE annotators IN ACCESS EXCLUSIVE MODE")

    def release():
        conn.rollback()
        conn.close()
        other.dispose()
    return release, conn


def _write_annotator(session, name):
    if session.get_bind().dialect.name == "postgresql":  # make a held lock fail fast instead of waiting
        session.execute(text("SET LOCAL lock_timeout = '50ms'"))
    return q.get_or_create_annotator(session, name).id


def test_busy_db_is_retried_then_reported(db_url):
    engine = open_db(db_url, create=True, busy_timeout_s=0.05)
    policy = RetryPolicy(attempts=8, base_delay_s=0.05, max_delay_s=0.2)
    release, _ = _hold_write_lock(engine, db_url)
    retries: list[int] = []
    timer = threading.Timer(0.3, release)
    timer.start()
    t0 = time.monotonic()
    ann_id = run_write(engine, _write_annotator, "alice", policy=policy,
                       on_retry=lambda attempt, delay, exc: retries.append(attempt))
    timer.join()
    assert ann_id is not None and retries, "the write should have waited for the lock and retried"
    assert time.monotonic() - t0 >= 0.25
    with session_scope(engine) as s:
        assert q.find_annotator_id(s, "alice") == ann_id
        assert q.find_annotator_id(s, "locker") is None  # the other transaction rolled back

    release, _ = _hold_write_lock(engine, db_url)
    try:
        with pytest.raises(DatabaseBusyError) as err:
            run_write(engine, _write_annotator, "bob", policy=RetryPolicy(attempts=3, base_delay_s=0.02))
        msg = str(err.value)
        assert "3 attempts" in msg and "busy/locked" in msg
        assert ("radarlabel.db" in msg) or ("rl_test_" in msg)  # names the DB
    finally:
        release()
    with session_scope(engine) as s:
        assert q.find_annotator_id(s, "bob") is None
    engine.dispose()
