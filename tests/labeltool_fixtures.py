"""Fixtures for the label-tool tests: a small review project (labeltool.synthetic) built once per
session and backend and copied per test, so every test gets its own real database: a SQLite file,
and a PostgreSQL database cloned from a template (CREATE DATABASE ... TEMPLATE) on the test
cluster (tests/pg_server.py; RADARLABEL_TEST_PG=0 leaves it out).

Import with `from labeltool_fixtures import *` (pytest puts tests/ on sys.path).
"""
from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime, timedelta, timezone

import pytest
from db_fixtures import BACKENDS, pg_create_database, pg_drop_database
from sqlalchemy.engine import make_url
from wsclient import HeadlessClient

from db.engine import open_db
from detector.rerun_serve import free_port
from labeltool.app import LabelApp
from labeltool.controller import Controller, ControllerConfig
from labeltool.synthetic import write_fixture

__all__ = ["project_template", "project", "engine_of", "Clock", "make_controller", "app_and_client"]


@pytest.fixture(scope="session", params=BACKENDS)
def project_template(request, tmp_path_factory):
    """2 drives x 8 frames, 3 pending auto boxes each, every frame in the subset; on each backend."""
    root = tmp_path_factory.mktemp(f"labeltool-project-{request.param}")
    db = root / "review.db" if request.param == "sqlite" else pg_create_database(prefix="rl_labeltool_template")
    fx = write_fixture(db, root / "data", n_drives=2, n_frames=8, boxes_per_frame=3, n_points=3000, seed=3)
    yield fx
    if request.param != "sqlite":
        pg_drop_database(fx.db_url)


@pytest.fixture
def project(project_template, tmp_path):
    """A private copy of the template DB (the arrays are shared and read-only): a SQLite path, or
    the URL of a PostgreSQL clone."""
    if "://" not in project_template.db_url:
        db = tmp_path / "review.db"
        shutil.copy(project_template.db_url, db)
        yield db
        return
    url = pg_create_database(make_url(project_template.db_url).database)
    try:
        yield url
    finally:
        pg_drop_database(url)


class Clock:
    """A settable UTC clock for leases and throughput."""

    def __init__(self) -> None:
        self.t = datetime(2026, 1, 5, 9, 0, tzinfo=timezone.utc)

    def __call__(self) -> datetime:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t = self.t + timedelta(seconds=seconds)


def engine_of(db):
    return open_db(db)


def make_controller(db, clock=None, **cfg) -> Controller:
    cfg.setdefault("gold_share", 0.0)
    return Controller(open_db(db), ControllerConfig(**cfg), clock=clock or Clock())


@contextmanager
def app_and_client(tmp_path, **fixture) -> Iterator[tuple[LabelApp, HeadlessClient]]:
    """A label-tool server in this process on a small synthetic project (write_fixture's keywords)
    and a headless viser client that has seen the first frame; both are stopped afterwards."""
    fx = write_fixture(tmp_path / "r.db", tmp_path / "data", n_frames=3, n_points=800, **fixture)
    engine = open_db(fx.db_url)
    port = free_port()
    app = LabelApp(engine, port=port, annotator="ws")
    try:
        client = HeadlessClient(f"http://127.0.0.1:{port}/")
        client.wait_for_text("saved actions: 0", after=0.0, timeout=20)
        yield app, client
        client.close()
    finally:
        app.stop()
        engine.dispose()
