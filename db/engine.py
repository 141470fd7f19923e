"""Engines, sessions, busy-retry and schema-version checks for the radarlabel database.

A bare path means a SQLite file; any SQLAlchemy URL is accepted, and `postgresql://` is mapped to
the psycopg 3 driver. SQLite runs in WAL mode (readers never block the one writer) with foreign
keys on and a busy timeout. Write transactions on SQLite start with BEGIN IMMEDIATE so they take
the write lock up front: a writer then waits (busy timeout) instead of failing half-way through,
and two writers can never interleave. `run_write` adds retries with exponential backoff on top and
ends with a `DatabaseBusyError` that names the DB.
"""
from __future__ import annotations

import contextlib
import os
import random
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, TypeVar, cast

from sqlalchemy import ColumnElement, Integer, String, any_, create_engine, event, inspect, literal
from sqlalchemy import cast as sql_cast
from sqlalchemy.dialects.postgresql import ARRAY
from sqlalchemy.engine import Connection, CursorResult, Engine, Result, make_url
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import QueryableAttribute, Session, sessionmaker
from sqlalchemy.types import TypeEngine

from db.errors import DatabaseBusyError, DBError, NotARadarlabelDBError, SchemaVersionError

T = TypeVar("T")

DEFAULT_BUSY_TIMEOUT_S = 2.0
MIGRATIONS_DIR = Path(__file__).resolve().with_name("migrations")
_BEGIN_OPTION = "radarlabel_sqlite_begin"


# --------------------------------------------------------------------------- URLs and engines
def normalize_url(url_or_path: str | os.PathLike[str]) -> str:
    """A SQLAlchemy URL for `url_or_path`: bare paths become absolute sqlite:/// URLs and
    postgresql:// / postgres:// select the psycopg 3 driver."""
    s = os.fspath(url_or_path).strip()
    if not s:
        raise ValueError("empty database URL")
    if "://" not in s:
        return f"sqlite:///{Path(s).expanduser().resolve()}"
    scheme, rest = s.split("://", 1)
    if scheme in ("postgresql", "postgres"):
        return "postgresql+psycopg://" + rest
    return s


def describe(engine_or_url: Engine | str) -> str:
    """The DB's URL with any password hidden, for messages."""
    url = engine_or_url.url if isinstance(engine_or_url, Engine) else make_url(normalize_url(engine_or_url))
    return url.render_as_string(hide_password=True)


def is_sqlite(engine: Engine) -> bool:
    return engine.dialect.name == "sqlite"


def driver_connection(conn: Connection) -> Any:
    """The DB-API connection under a SQLAlchemy one, for the PRAGMAs that must run outside a
    transaction."""
    dbapi = conn.connection.driver_connection
    if dbapi is None:
        raise DBError("the database connection is closed")
    return dbapi


def rowcount(result: Result[Any]) -> int:
    """The rows an UPDATE or DELETE matched (Session.execute is typed as returning a Result; for
    DML it is a CursorResult, which counts them)."""
    return cast(CursorResult[Any], result).rowcount


SQLITE_IN_CHUNK = 900   # ids per IN list on SQLite (older builds allow 999 bound parameters)


def id_filters(bind: Engine | Connection, column: ColumnElement[int] | QueryableAttribute[int],
               ids: Iterable[int]) -> list[ColumnElement[bool]]:
    """WHERE clauses that together select the rows whose `column` is one of `ids` (run one query
    per clause): on PostgreSQL a single `column = ANY(:array)`, one bound parameter however many
    ids (a 25,000-id draw is one query, not 29 IN lists to render and parse); on SQLite IN lists
    of SQLITE_IN_CHUNK ids. No clause for no ids."""
    ids = [int(i) for i in ids]
    if not ids:
        return []
    if bind.dialect.name == "postgresql":
        return [column == any_(pg_array(ids, Integer()))]
    return [column.in_(ids[i:i + SQLITE_IN_CHUNK]) for i in range(0, len(ids), SQLITE_IN_CHUNK)]


def pg_array(values: Iterable[int | float | None], item_type: TypeEngine[Any]) -> ColumnElement[Any]:
    """A PostgreSQL array of ints or floats as one bound parameter, sent as the array's text form
    ('{1,2,NULL}') and cast: psycopg's list adapter quotes and regex-checks every element, which
    for the arrays of a 25,000-frame draw costs more than the query. str() of a float is its
    shortest round-trip form, so PostgreSQL reads back the same double."""
    vals = list(values)
    text = ",".join(map(str, vals)) if None not in vals else ",".join("NULL" if v is None else str(v) for v in vals)
    return sql_cast(literal("{" + text + "}", String()), ARRAY(item_type))


def sqlite_path(url: str) -> Path | None:
    """The file of a file-backed SQLite URL, else None (in-memory or another backend)."""
    u = make_url(url)
    if u.get_backend_name() != "sqlite" or not u.database or u.database == ":memory:":
        return None
    if u.database.startswith("file:"):
        return None
    return Path(u.database)


def make_engine(url_or_path: str | os.PathLike[str], *, busy_timeout_s: float = DEFAULT_BUSY_TIMEOUT_S,
                echo: bool = False, **kwargs: Any) -> Engine:
    """An Engine for a URL or bare SQLite path. It does not create or check the schema (open_db does)."""
    url = normalize_url(url_or_path)
    backend = make_url(url).get_backend_name()
    if backend == "sqlite":
        connect_args = {"timeout": float(busy_timeout_s), "check_same_thread": False}
        connect_args.update(kwargs.pop("connect_args", {}))
        engine = create_engine(url, echo=echo, connect_args=connect_args, **kwargs)
        _install_sqlite_events(engine, busy_timeout_s)
        return engine
    kwargs.setdefault("pool_pre_ping", True)
    return create_engine(url, echo=echo, **kwargs)


def _install_sqlite_events(engine: Engine, busy_timeout_s: float) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):  # noqa: ANN001 - DBAPI objects
        # Take transaction control away from pysqlite (it would not BEGIN before SELECTs and
        # cannot do BEGIN IMMEDIATE); the "begin" hook below issues BEGIN itself.
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        try:
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_s * 1000)}")
            # FULL: every commit is fsynced; a human's acknowledged action survives power loss.
            cur.execute("PRAGMA synchronous=FULL")
        finally:
            cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn):  # noqa: ANN001
        mode = conn.get_execution_options().get(_BEGIN_OPTION, "DEFERRED")
        conn.exec_driver_sql(f"BEGIN {mode}")


_WRITE_ENGINES: "weakref.WeakKeyDictionary[Engine, Engine]" = weakref.WeakKeyDictionary()


def write_bind(engine: Engine) -> Engine:
    """The engine to bind write sessions to: on SQLite its transactions start with BEGIN IMMEDIATE."""
    if not is_sqlite(engine):
        return engine
    bound = _WRITE_ENGINES.get(engine)
    if bound is None:
        bound = engine.execution_options(**{_BEGIN_OPTION: "IMMEDIATE"})
        _WRITE_ENGINES[engine] = bound
    return bound


# --------------------------------------------------------------------------- sessions
def make_session_factory(engine: Engine, *, write: bool = False) -> sessionmaker[Session]:
    """A sessionmaker whose objects stay readable after commit (expire_on_commit=False)."""
    return sessionmaker(bind=write_bind(engine) if write else engine, expire_on_commit=False)


@contextlib.contextmanager
def session_scope(engine: Engine, *, write: bool = False) -> Iterator[Session]:
    """One transaction: commit on success, roll back on any exception.

    write=True takes the SQLite write lock at BEGIN (BEGIN IMMEDIATE), which is what every write
    path should use; plain reads leave it False so they never wait for a writer.
    """
    session = Session(write_bind(engine) if write else engine, expire_on_commit=False)
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


# --------------------------------------------------------------------------- busy retry
_PG_RETRY_SQLSTATES = {"40001", "40P01", "55P03"}  # serialization failure, deadlock, lock not available
_SQLITE_BUSY_TEXT = ("database is locked", "database is busy", "database table is locked")


def is_busy_error(exc: BaseException) -> bool:
    """True for errors that a retry can cure: SQLite busy/locked, PostgreSQL serialization/deadlock."""
    if not isinstance(exc, DBAPIError):
        return False
    orig = exc.orig
    sqlstate = getattr(orig, "sqlstate", None) or getattr(orig, "pgcode", None)
    if sqlstate in _PG_RETRY_SQLSTATES:
        return True
    text = str(orig).lower()
    return any(t in text for t in _SQLITE_BUSY_TEXT)


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how long to retry a busy DB: delays base, 2*base, 4*base ... capped at max."""

    attempts: int = 5
    base_delay_s: float = 0.1
    max_delay_s: float = 2.0
    jitter: float = 0.25  # each delay is stretched by up to this fraction, so retriers spread out


DEFAULT_RETRY = RetryPolicy()


def retry_on_busy(fn: Callable[[], T], *, what: str = "database", policy: RetryPolicy = DEFAULT_RETRY,
                  on_retry: Callable[[int, float, BaseException], None] | None = None) -> T:
    """Call fn() and retry it with exponential backoff while the DB is busy/locked.

    fn must be a whole transaction (it is run again from the start). Other errors pass through at
    once. After the last attempt a DatabaseBusyError names `what` and how long it tried.
    """
    t0 = time.monotonic()
    for attempt in range(1, policy.attempts + 1):
        try:
            return fn()
        except DBAPIError as exc:
            if not is_busy_error(exc):
                raise
            if attempt == policy.attempts:
                raise DatabaseBusyError(
                    f"{what} stayed busy/locked through {policy.attempts} attempts over "
                    f"{time.monotonic() - t0:.1f} s ({str(exc.orig).splitlines()[0]}); another process "
                    "holds a write lock - retry later or stop the other writer") from exc
            delay = min(policy.max_delay_s, policy.base_delay_s * 2 ** (attempt - 1))
            delay *= 1.0 + policy.jitter * random.random()
            if on_retry is not None:
                on_retry(attempt, delay, exc)
            time.sleep(delay)
    raise AssertionError("unreachable")  # pragma: no cover


def run_write(engine: Engine, fn: Callable[..., T], *args: Any, policy: RetryPolicy = DEFAULT_RETRY,
              on_retry: Callable[[int, float, BaseException], None] | None = None, **kwargs: Any) -> T:
    """Run fn(session, *args, **kwargs) as one write transaction, retried while the DB is busy.

    This is how callers should invoke the write primitives of db.queries, e.g.
    `run_write(engine, accept_box, box_id, annotator="ann", expected_version=3)`.
    """
    def attempt() -> T:
        with session_scope(engine, write=True) as session:
            return fn(session, *args, **kwargs)

    return retry_on_busy(attempt, what=f"database {describe(engine)}", policy=policy, on_retry=on_retry)


# --------------------------------------------------------------------------- migrations
# alembic is imported inside these functions: only opening, checking and upgrading a schema need it,
# and every other use of db (the label tool's queries, the workers) starts faster without it.
def alembic_config() -> Any:  # an alembic.config.Config (imported lazily: alembic is only for migrations)
    """An Alembic Config pointing at db/migrations inside the installed package (no alembic.ini)."""
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("path_separator", "os")
    return cfg


def head_revision() -> str:
    """The newest schema revision this code knows."""
    from alembic.script import ScriptDirectory

    heads = ScriptDirectory.from_config(alembic_config()).get_heads()
    if len(heads) != 1:
        raise DBError(f"migrations have {len(heads)} heads ({heads}); expected exactly one")
    return heads[0]


def known_revisions() -> list[str]:
    """Every revision from base to head, oldest first."""
    from alembic.script import ScriptDirectory

    script = ScriptDirectory.from_config(alembic_config())
    return [s.revision for s in reversed(list(script.walk_revisions("base", "heads")))]


def current_revision(engine: Engine) -> str | None:
    """The DB's schema revision, or None when it carries none (new or not ours)."""
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def upgrade(engine: Engine, revision: str = "head") -> tuple[str | None, str | None]:
    """Run migrations up to `revision` in one transaction; returns (revision before, after).

    On SQLite, foreign keys are switched off for the duration (batch mode rebuilds tables) and
    checked afterwards; a violation rolls the whole upgrade back.
    """
    from alembic import command

    before = current_revision(engine)
    cfg = alembic_config()
    with engine.connect() as conn:
        sqlite = is_sqlite(engine)
        if sqlite:  # must happen outside a transaction to take effect
            driver_connection(conn).execute("PRAGMA foreign_keys=OFF")
        try:
            with conn.begin():
                cfg.attributes["connection"] = conn
                command.upgrade(cfg, revision)
                if sqlite:
                    bad = conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                    if bad:
                        raise DBError(f"migration to {revision} would break {len(bad)} foreign keys "
                                      f"(first: {tuple(bad[0])}); nothing was changed")
        finally:
            if sqlite:
                driver_connection(conn).execute("PRAGMA foreign_keys=ON")
    return before, current_revision(engine)


def schema_state(engine: Engine) -> str:
    """'empty' (no tables), 'foreign' (tables but no revision), or the revision id."""
    rev = current_revision(engine)
    if rev is not None:
        return rev
    tables = inspect(engine).get_table_names()
    return "empty" if not tables else "foreign"


def check_revision(engine: Engine) -> str:
    """Raise unless the DB is at this code's head revision; returns it."""
    head = head_revision()
    state = schema_state(engine)
    name = describe(engine)
    if state == head:
        return head
    if state == "empty":
        raise NotARadarlabelDBError(f"database {name} is empty: it holds no radarlabel schema "
                                    "(run `radarlabel db upgrade --db ...` to create one)")
    if state == "foreign":
        raise NotARadarlabelDBError(f"database {name} holds tables but no radarlabel schema revision; "
                                    "it is not a radarlabel database")
    if state in known_revisions():
        raise SchemaVersionError(f"database {name} has schema revision {state}, older than this code's "
                                 f"{head}; run `radarlabel db upgrade --db {name}` first (labels are kept)")
    raise SchemaVersionError(f"database {name} has schema revision {state}, which this code does not know "
                             f"(its newest is {head}): it was written by a newer radarlabel; update radarlabel")


def open_db(url_or_path: str | os.PathLike[str], create: bool = False, *,
            busy_timeout_s: float = DEFAULT_BUSY_TIMEOUT_S, **engine_kwargs: Any) -> Engine:
    """An Engine on a radarlabel DB whose schema is at head.

    create=True makes a new DB (a missing SQLite file or an empty database) and migrates it to
    head. An existing DB at an older revision is refused until `radarlabel db upgrade` ran; one at
    an unknown (newer) revision is refused too. A missing SQLite file with create=False raises
    FileNotFoundError.
    """
    url = normalize_url(url_or_path)
    path = sqlite_path(url)
    if path is not None and not path.exists():
        if not create:
            raise FileNotFoundError(f"no radarlabel database at {path} (create it with `radarlabel build` "
                                    "or `radarlabel db upgrade --db PATH`)")
        path.parent.mkdir(parents=True, exist_ok=True)
    engine = make_engine(url, busy_timeout_s=busy_timeout_s, **engine_kwargs)
    try:
        if create and schema_state(engine) == "empty":
            upgrade(engine, "head")
        check_revision(engine)
    except BaseException:
        engine.dispose()
        raise
    return engine
