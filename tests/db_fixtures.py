"""Fixtures for the db test files: a fresh real database per test, on SQLite and, when
RADARLABEL_TEST_PG_URL names a PostgreSQL server, on PostgreSQL too (a new database per test).

Import with `from db_fixtures import *` (pytest puts tests/ on sys.path).
"""
from __future__ import annotations

import os
import uuid
from typing import Any

import pytest
from sqlalchemy import create_engine
from sqlalchemy.engine import make_url

from db import queries as q
from db.engine import normalize_url, open_db, run_write

PG_ENV = "RADARLABEL_TEST_PG_URL"
BACKENDS = ["sqlite"] + (["postgresql"] if os.environ.get(PG_ENV) else [])

__all__ = ["BACKENDS", "db_url", "engine", "add_drive", "auto_box", "PG_ENV"]


@pytest.fixture(params=BACKENDS)
def db_url(request, tmp_path) -> Any:
    """The URL of a new, empty database (a bare SQLite path, or a fresh PostgreSQL database)."""
    if request.param == "sqlite":
        yield str(tmp_path / "radarlabel.db")
        return
    base = normalize_url(os.environ[PG_ENV])
    name = f"rl_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
    try:
        yield make_url(base).set(database=name).render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.dispose()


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
