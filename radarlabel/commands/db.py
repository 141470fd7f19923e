"""`radarlabel status` and `radarlabel db upgrade|current`: the database's counts and schema revision."""
from __future__ import annotations

import os
import sqlite3
from pathlib import Path

import typer

from radarlabel.app import app
from radarlabel.database import in_session
from radarlabel.lazy import lazy_import
from radarlabel.options import DB_OPTION, JSON_OPTION
from radarlabel.tables import print_tables, table

db_engine = lazy_import("db.engine")
db_errors = lazy_import("db.errors")
queries = lazy_import("db.queries")
output = lazy_import("radarlabel.output")
rich_console = lazy_import("rich.console")

db_app = typer.Typer(help="Database schema: upgrade to the newest revision, show the current one.",
                     no_args_is_help=True)
app.add_typer(db_app, name="db")


@app.command("status")
def status(db_url: str = DB_OPTION,
           as_json: bool = JSON_OPTION,
           exact: bool = typer.Option(False, "--exact", help="Recount the tables (slow) instead of reading "
                                      "the trigger-kept counters.")) -> None:
    """Counts: drives, frames, boxes by source and review state, verification progress, scenes."""
    summary = in_session(db_url, lambda session: queries.progress_summary(session, exact=exact))
    if as_json:
        output.emit_json(summary)
        return
    _print_summary(summary)


def _print_summary(s: dict) -> None:
    v = s["verification"]
    subset = v["subset"]
    pct = f" ({100.0 * v['subset_verified'] / subset:.1f} %)" if subset else ""
    rich_console.Console().print(f"[bold]{s['drives']}[/] drives, [bold]{s['frames']}[/] frames; "
                                 f"subset {subset} frames, {v['subset_verified']} of them verified{pct}")
    total = sum(s["scenes"].values())
    print_tables(
        table("live boxes", ("source", "n"), [(k, str(n)) for k, n in s["boxes"].items()], left=("source",)),
        table("review state (auto + human)", ("state", "n"), [(k, str(n)) for k, n in s["review"].items()],
              left=("state",)),
        table("frames", ("state", "n"),
              [(k, str(v[k])) for k in ("subset", "in_progress", "verified", "skipped", "flagged")], left=("state",)),
        table("scenes (tagged frames)", ("scene", "n", "share"),
              [(k, str(n), f"{100.0 * n / total:.1f} %" if total else "-") for k, n in s["scenes"].items()],
              left=("scene",)))


@db_app.command("upgrade")
def upgrade_cmd(db_url: str = DB_OPTION,
                backup: bool = typer.Option(True, "--backup/--no-backup",
                                            help="Copy a SQLite file before migrating it."),
                as_json: bool = JSON_OPTION) -> None:
    """Run the schema migrations up to the newest revision (creates the schema in a new DB).

    Labels are kept: each migration runs in one transaction, and a SQLite file that holds data is
    first copied to DB.bak-REVISION (unless --no-backup).
    """
    url = db_engine.normalize_url(db_url)
    path = db_engine.sqlite_path(url)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
    engine = db_engine.make_engine(url)
    try:
        state = db_engine.schema_state(engine)
        head = db_engine.head_revision()
        _check_migratable(engine, state, head)
        backup_path = None
        if backup and path is not None and state not in ("empty", head):
            backup_path = _sqlite_backup(path, state)
            output.log(f"db upgrade: copied {path} to {backup_path}")
        before, after = db_engine.upgrade(engine, "head")
    finally:
        engine.dispose()
    result = {"db": db_engine.describe(url), "before": before, "after": after, "head": head,
              "changed": before != after, "backup": str(backup_path) if backup_path else None}
    if as_json:
        output.emit_json(result)
    elif before == after:
        print(f"{result['db']}: already at revision {after} (newest)")
    else:
        print(f"{result['db']}: upgraded {before or 'empty'} -> {after}")


def _check_migratable(engine: object, state: str, head: str) -> None:
    """Refuse a DB of someone else's schema, or one newer than this code."""
    if state == "foreign":
        raise db_errors.NotARadarlabelDBError(f"database {db_engine.describe(engine)} holds tables but no "
                                              "radarlabel schema revision; refusing to migrate it")
    if state not in ("empty", head) and state not in db_engine.known_revisions():
        raise db_errors.SchemaVersionError(f"database {db_engine.describe(engine)} has schema revision {state}, "
                                           f"newer than this code's {head}; update radarlabel instead")


def _sqlite_backup(path: Path, revision: str) -> Path:
    """A consistent copy of a live SQLite file (WAL included) via SQLite's backup API."""
    dst = path.with_name(f"{path.name}.bak-{revision}")
    tmp = dst.with_name(dst.name + ".tmp")
    src = sqlite3.connect(str(path))
    try:
        out = sqlite3.connect(str(tmp))
        try:
            src.backup(out)
        finally:
            out.close()
    finally:
        src.close()
    os.replace(tmp, dst)
    return dst


def _verdict(state: str, head: str) -> str:
    """What the schema state means for the user."""
    if state == head:
        return "up to date"
    if state == "empty":
        return "empty (no schema yet)"
    if state == "foreign":
        return "not a radarlabel database"
    if state in db_engine.known_revisions():
        return "older than this code: run `radarlabel db upgrade`"
    return "newer than this code: update radarlabel"


@db_app.command("current")
def current_cmd(db_url: str = DB_OPTION, as_json: bool = JSON_OPTION) -> None:
    """Show the DB's schema revision and whether it is the newest this code knows."""
    url = db_engine.normalize_url(db_url)
    path = db_engine.sqlite_path(url)
    if path is not None and not path.exists():
        raise FileNotFoundError(f"no database file at {path}")
    engine = db_engine.make_engine(url)
    try:
        state = db_engine.schema_state(engine)
    finally:
        engine.dispose()
    head = db_engine.head_revision()
    verdict = _verdict(state, head)
    current = state if state not in ("empty", "foreign") else None
    if as_json:
        output.emit_json({"db": db_engine.describe(url), "current": current, "head": head,
                          "up_to_date": state == head, "state": verdict})
    else:
        print(f"{db_engine.describe(url)}: revision {current or '-'} (newest {head}): {verdict}")
