"""Test-run setup: the throwaway PostgreSQL cluster (tests/pg_server.py).

The DB and label-tool tests run on SQLite and on PostgreSQL. Unless RADARLABEL_TEST_PG_URL names a
server (used as is) or RADARLABEL_TEST_PG=0 opts out, a cluster is started on 127.0.0.1 the first
time a test needs it, its URL is exported as RADARLABEL_TEST_PG_URL, and it is stopped and deleted
when pytest exits. Missing PostgreSQL binaries stop the run here with a message; they are never a
silent skip.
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
