"""How a command opens its `--db`: one engine for the command, disposed when it ends, so that no
command leaves a SQLite file or a PostgreSQL connection open behind it."""
from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, TypeVar

from radarlabel.lazy import lazy_import

if TYPE_CHECKING:
    from sqlalchemy.engine import Engine
    from sqlalchemy.orm import Session

db_engine = lazy_import("db.engine")

T = TypeVar("T")


@contextmanager
def opened_db(db_url: str) -> Iterator[Engine]:
    """The command's engine (db.engine.open_db: schema checked), disposed on the way out."""
    engine = db_engine.open_db(db_url)
    try:
        yield engine
    finally:
        engine.dispose()


def with_engine(db_url: str, fn: Callable[[Engine], T]) -> T:
    """fn(engine) on the command's DB."""
    with opened_db(db_url) as engine:
        return fn(engine)


def in_session(db_url: str, fn: Callable[[Session], T]) -> T:
    """fn(session) in one read session on the command's DB."""
    with opened_db(db_url) as engine, db_engine.session_scope(engine) as session:
        return fn(session)
