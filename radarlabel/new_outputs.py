"""A command that fails leaves no new database, folder or file behind (docs/cli.md, "A failed command
leaves nothing new").

A command names the paths it may create (its `--db` SQLite file, `--data`, `--out`, a drive folder);
`new_outputs` notes which of them, and which of their parent folders, do not exist yet. When the
command fails (an exception, or a non-zero typer.Exit), only those new paths are removed, so a
database or folder that existed before, with the labels in it, is never touched. Outputs whose
partial result is worth keeping (the drives a build did build, train's checkpoints for --resume)
are named with keep_filled=True: they are removed only while they hold nothing.
"""
from __future__ import annotations

import shutil
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import typer

from radarlabel.lazy import lazy_import

db_engine = lazy_import("db.engine")

SQLITE_SIDE_FILES = ("-wal", "-shm", "-journal")
# Rows a new DB holds before anything is stored: its revision and the trigger-kept zero counters
# (db/migrations/versions/0001_initial_schema.py).
SCHEMA_ONLY_TABLES = {"alembic_version", "stats_box_counts", "stats_frame_counts"}


def sqlite_file(db_url: str) -> Path | None:
    """The SQLite file behind a --db value, None for PostgreSQL or in-memory (nothing on disk)."""
    return db_engine.sqlite_path(db_engine.normalize_url(db_url))


def db_paths(db_url: str) -> list[Path]:
    """A --db's SQLite file with the side files SQLite keeps beside it (WAL, shared memory, journal)."""
    p = sqlite_file(db_url)
    return [] if p is None else [p, *(p.with_name(p.name + s) for s in SQLITE_SIDE_FILES)]


def _highest_missing(path: Path) -> Path | None:
    """The topmost folder (or the path itself) that creating path would make; None if path exists."""
    p = path.absolute()
    if p.exists() or p.is_symlink():
        return None
    while not p.parent.exists() and p.parent != p:
        p = p.parent
    return p


def _sqlite_holds_rows(path: Path) -> bool:
    """True when a SQLite file holds a row beyond its schema; also when it cannot be read (keep it)."""
    try:
        con = sqlite3.connect(f"{path.absolute().as_uri()}?mode=ro", uri=True)
    except sqlite3.Error:
        return True
    try:
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        return any(con.execute(f'SELECT 1 FROM "{t}" LIMIT 1').fetchone() is not None
                   for t in tables if t not in SCHEMA_ONLY_TABLES and not t.startswith("sqlite_"))
    except sqlite3.Error:
        return True
    finally:
        con.close()


def holds_something(path: Path) -> bool:
    """Whether a path holds anything worth keeping: a file with bytes (a SQLite file: a row) under it."""
    if path.is_symlink():
        return True
    if path.is_file():
        if path.stat().st_size == 0:
            return False
        with open(path, "rb") as f:
            is_sqlite = f.read(16) == b"SQLite format 3\x00"
        return _sqlite_holds_rows(path) if is_sqlite else True
    if path.is_dir():
        return any(holds_something(c) for c in path.iterdir())
    return False


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink(missing_ok=True)


def _side_of(path: Path, new_paths: set[Path]) -> Path | None:
    """The SQLite file a side file (x.db-wal, x.db-shm, x.db-journal) belongs to, if path is one."""
    for s in SQLITE_SIDE_FILES:
        if path.name.endswith(s):
            base = path.with_name(path.name[: -len(s)])
            if base in new_paths or base.exists():
                return base
    return None


def _remove_new(new: list[tuple[Path, Path]], keep_filled: bool) -> None:
    """Remove each new path (or only the empty ones), then the new parent folders left empty. A
    SQLite side file goes with its database: removed with a new one, never beside one that stays."""
    new_paths = {p for p, _ in new}
    owners = {p: _side_of(p, new_paths) or p for p in new_paths}
    filled = {o for o in owners.values() if keep_filled and o.exists() and holds_something(o)}
    for path, _top in new:   # decided above, before a database loses its WAL file
        if owners[path] in new_paths and owners[path] not in filled:
            _remove(path)
    for path, top in new:
        p = path.parent
        while top != path and p.is_dir() and not any(p.iterdir()):
            p.rmdir()
            if p == top:
                break
            p = p.parent


def _remove_quietly(new: list[tuple[Path, Path]], keep_filled: bool) -> None:
    """_remove_new, best effort: a path that cannot be removed must not hide the command's own error."""
    try:
        _remove_new(new, keep_filled)
    except OSError:
        pass


def _failed(exc: BaseException) -> bool:
    if isinstance(exc, (typer.Exit, SystemExit)):
        code = exc.exit_code if isinstance(exc, typer.Exit) else exc.code
        return code not in (0, None)
    return True


@contextmanager
def new_outputs(*paths: Path | str | None, keep_filled: bool = False) -> Iterator[None]:
    """Run a command's body; if it fails, remove those of paths (and their parent folders) that did
    not exist when it began: all of each, or with keep_filled only those that still hold nothing.
    None entries (an output the command will not write) are skipped."""
    new: list[tuple[Path, Path]] = []
    for p in paths:
        if p is None:
            continue
        top = _highest_missing(Path(p))
        if top is not None:
            new.append((Path(p).absolute(), top))
    try:
        yield
    except BaseException as exc:
        if _failed(exc):
            _remove_quietly(new, keep_filled)
        raise
