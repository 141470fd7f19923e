"""Fixtures for the db test files: a fresh real database per test, on SQLite and on PostgreSQL
(a new database per test on the throwaway cluster that tests/pg_server.py starts, or on the server
RADARLABEL_TEST_PG_URL names; RADARLABEL_TEST_PG=0 leaves PostgreSQL out).

Import with `from db_fixtures import *` (pytest puts tests/ on sys.path).
"""
from __future__ import annotations

import time
import uuid
from typing import Any

import pg_server
import pytest
from sqlalchemy import create_engine
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError

from db import queries as q
from db.engine import normalize_url, open_db, run_write

PG_ENV = pg_server.PG_ENV
BACKENDS = ["sqlite"] + (["postgresql"] if pg_server.enabled() else [])

__all__ = ["BACKENDS", "db_url", "engine", "add_drive", "auto_box", "PG_ENV", "pg_create_database",
           "pg_drop_database", "pg_schema_template"]


# --------------------------------------------------------------------------- PostgreSQL databases
def _admin():
    return create_engine(normalize_url(pg_server.url()), isolation_level="AUTOCOMMIT")


def pg_create_database(template: str | None = None, prefix: str = "rl_test") -> str:
    """A new database on the test server (a copy of `template` when given); returns its URL."""
    name = f"{prefix}_{uuid.uuid4().hex[:12]}"
    sql = f'CREATE DATABASE "{name}"' + (f' TEMPLATE "{template}"' if template else "")
    admin = _admin()
    try:
        for attempt in range(20):
            try:
                with admin.connect() as conn:
                    conn.exec_driver_sql(sql)
                break
            except OperationalError as exc:  # the template is briefly in use (autovacuum on a foreign server)
                if getattr(exc.orig, "sqlstate", None) != "55006" or attempt == 19:
                    raise
                time.sleep(0.05)
    finally:
        admin.dispose()
    return make_url(normalize_url(pg_server.url())).set(database=name).render_as_string(hide_password=False)


def pg_drop_database(url: str) -> None:
    name = make_url(url).database
    admin = _admin()
    try:
        with admin.connect() as conn:
            conn.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
    finally:
        admin.dispose()


@pytest.fixture(scope="session")
def pg_schema_template() -> Any:
    """The name of a PostgreSQL database migrated to head once per run; per-test databases are cloned
    from it (CREATE DATABASE ... TEMPLATE copies files: tens of ms instead of the migrations)."""
    url = pg_create_database(prefix="rl_schema_template")
    open_db(url, create=True).dispose()
    yield make_url(url).database
    pg_drop_database(url)


@pytest.fixture(params=BACKENDS)
def db_url(request, tmp_path) -> Any:
    """The URL of a new database: a bare SQLite path, or a fresh PostgreSQL database. It is empty,
    except on PostgreSQL when the test also uses `engine`: then it is a clone of a database already
    migrated to head (what open_db(create=True) would make of it anyway)."""
    if request.param == "sqlite":
        yield str(tmp_path / "radarlabel.db")
        return
    template = request.getfixturevalue("pg_schema_template") if "engine" in request.fixturenames else None
    url = pg_create_database(template)
    try:
        yield url
    finally:
        pg_drop_database(url)


@pytest.fixture
def engine(db_url):
    eng = open_db(db_url, create=True)
    yield eng
    eng.dispose()


def auto_box(cx: float = 10.0, cy: float = 0.0, length: float = 4.5, width: float = 1.8, yaw: float = 0.0,
             **extra: Any) -> dict[str, Any]:
    return dict(cx=cx, cy=cy, length=length, width=width, yaw=yaw, score=0.9, auc=0.7, **extra)


def add_drive(engine, name: str, n_frames: int, boxes_per_frame: int = 0, *, split: str | None = None) -> list[int]:
    """A drive with n_frames frames, each with boxes_per_frame pending auto boxes; returns frame ids."""
    def build(session):
        drive = q.upsert_drive(session, name, rig_id="rig-A", source_path=f"/rec/{name}", data_dir=f"/data/{name}")
        q.upsert_frames(session, drive.id, [
            {"index": i, "radar_t": 100.0 + 0.5 * i, "lidar_t": 100.004 + 0.5 * i,
             "img_music_path": f"{name}/{i:06d}_img_music.npy", "img_music_sha256": f"{i:064x}"}
            for i in range(n_frames)])
        ids = [f.id for f in q.iter_frames(session, drive_id=drive.id)]
        for fid in ids:
            if boxes_per_frame:
                q.replace_pending_auto_boxes(session, fid, [auto_box(cx=5.0 + 3 * k, cy=float(k))
                                                            for k in range(boxes_per_frame)])
        if split is not None:
            q.set_split(session, ids, split)
        return ids

    return run_write(engine, build)
