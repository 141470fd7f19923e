"""Test-run setup: the throwaway PostgreSQL cluster (tests/pg_server.py), and which tests share
a pytest-xdist worker.

The DB and label-tool tests run on SQLite and on PostgreSQL. Unless RADARLABEL_TEST_PG_URL names a
server (used as is) or RADARLABEL_TEST_PG=0 opts out, a cluster is started on 127.0.0.1 the first
time a test needs it, its URL is exported as RADARLABEL_TEST_PG_URL, and it is stopped and deleted
when pytest exits. Missing PostgreSQL binaries stop the run here with a message; they are never a
silent skip.

Under `make test` (pytest-xdist, `--dist loadgroup`) every test file is one group, so its module
fixtures are built once, on one worker. The files that drive Chromium form a single group: two
software-rendered browsers at once on a small machine starve each other past the tests' page
timeouts, so they run one after another while the other workers take the rest.
"""
from __future__ import annotations

import os

import pg_server
import pytest

from db.engine import describe


def pytest_configure(config: pytest.Config) -> None:
    if os.environ.get(pg_server.PG_ENV) or pg_server.opted_out():
        return
    try:
        pg_server.find_bindir()
    except pg_server.PgUnavailable as exc:
        raise pytest.UsageError(str(exc)) from None


def pytest_report_header(config: pytest.Config) -> str:
    if os.environ.get(pg_server.PG_ENV):
        return f"postgresql: {describe(os.environ[pg_server.PG_ENV])} (from {pg_server.PG_ENV})"
    if pg_server.opted_out():
        return f"postgresql: off ({pg_server.OPT_OUT_ENV}=0): DB tests run on SQLite only"
    return f"postgresql: throwaway cluster from {pg_server.find_bindir()}, started on first use"


def pytest_unconfigure(config: pytest.Config) -> None:
    pg_server.stop()


BROWSER_MARKERS = ("sync_playwright", "capture_screenshot")   # files that start a Chromium of their own


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    chromium = {item.path for item in items if "browser" in getattr(item, "fixturenames", ())}
    for path in {item.path for item in items} - chromium:
        if any(m in path.read_text(encoding="utf-8") for m in BROWSER_MARKERS):
            chromium.add(path)
    for item in items:
        item.add_marker(pytest.mark.xdist_group("chromium" if item.path in chromium else item.path.name))
