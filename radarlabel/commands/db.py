"""`radarlabel status` and `radarlabel db upgrade|current`: the database's counts and schema revision."""
from __future__ import annotations

import typer

from radarlabel.app import app

db_app = typer.Typer(help="Database schema: upgrade to the newest revision, show the current one.",
                     no_args_is_help=True)
app.add_typer(db_app, name="db")

DB_HELP = "SQLAlchemy URL (sqlite:///x.db, postgresql://...) or a path to a SQLite file."


@app.command("status")
def status(db_url: str = typer.Option(..., "--db", help=DB_HELP),
           as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
           exact: bool = typer.Option(False, "--exact", help="Recount the tables (slow) instead of reading "
                                      "the trigger-kept counters.")) -> None:
    """Counts: drives, frames, boxes by source and review state, verification progress, scenes."""
    from db.engine import open_db, session_scope
    from db.queries import progress_summary
    from radarlabel.output import emit_json

    engine = open_db(db_url)
    try:
        with session_scope(engine) as session:
            summary = progress_summary(session, exact=exact)
    finally:
        engine.dispose()
    if as_json:
        emit_json(summary)
        return
    _print_summary(summary)


def _print_summary(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    v = s["verification"]
    subset = v["subset"]
    pct = f" ({100.0 * v['subset_verified'] / subset:.1f} %)" if subset else ""
    console.print(f"[bold]{s['drives']}[/] drives, [bold]{s['frames']}[/] frames; "
                  f"subset {subset} frames, {v['subset_verified']} of them verified{pct}")
    boxes = Table(title="live boxes", show_header=True)
    for col in ("source", "n"):
        boxes.add_column(col, justify="right" if col == "n" else "left")
    for k, n in s["boxes"].items():
        boxes.add_row(k, str(n))
    review = Table(title="review state (auto + human)")
    review.add_column("state")
    review.add_column("n", justify="right")
    for k, n in s["review"].items():
        review.add_row(k, str(n))
    frames = Table(title="frames")
    frames.add_column("state")
    frames.add_column("n", justify="right")
    for k in ("subset", "in_progress", "verified", "skipped", "flagged"):
        frames.add_row(k, str(v[k]))
    scenes = Table(title="scenes (tagged frames)")
    scenes.add_column("scene")
    scenes.add_column("n", justify="right")
    scenes.add_column("share", justify="right")
    total = sum(s["scenes"].values())
    for k, n in s["scenes"].items():
        scenes.add_row(k, str(n), f"{100.0 * n / total:.1f} %" if total else "-")
    for t in (boxes, review, frames, scenes):
        console.print(t)


@db_app.command("upgrade")
def upgrade_cmd(db_url: str = typer.Option(..., "--db", help=DB_HELP),
                backup: bool = typer.Option(True, "--backup/--no-backup",
                                            help="Copy a SQLite file before migrating it."),
                as_json: bool = typer.Option(False, "--json", help="Print one JSON object.")) -> None:
    """Run the schema migrations up to the newest revision (creates the schema in a new DB).

    Labels are kept: each migration runs in one transaction, and a SQLite file that holds data is
    first copied to DB.bak-REVISION (unless --no-backup).
    """
    from db.engine import (
        describe,
        head_revision,
        known_revisions,
        make_engine,
        normalize_url,
        schema_state,
        sqlite_path,
        upgrade,
    )
    from db.errors import NotARadarlabelDBError, SchemaVersionError
    from radarlabel.output import emit_json, log

    url = normalize_url(db_url)
    path = sqlite_path(url)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
    engine = make_engine(url)
    try:
        state = schema_state(engine)
        head = head_revision()
        if state == "foreign":
            raise NotARadarlabelDBError(f"database {describe(engine)} holds tables but no radarlabel schema "
                                        "revision; refusing to migrate it")
        if state not in ("empty", head) and state not in known_revisions():
            raise SchemaVersionError(f"database {describe(engine)} has schema revision {state}, newer than this "
                                     f"code's {head}; update radarlabel instead")
        backup_path = None
        if backup and path is not None and state not in ("empty", head):
            backup_path = _sqlite_backup(path, state)
            log(f"db upgrade: copied {path} to {backup_path}")
        before, after = upgrade(engine, "head")
    finally:
        engine.dispose()
    result = {"db": describe(url), "before": before, "after": after, "head": head,
              "changed": before != after, "backup": str(backup_path) if backup_path else None}
    if as_json:
        emit_json(result)
    elif before == after:
        print(f"{result['db']}: already at revision {after} (newest)")
    else:
        print(f"{result['db']}: upgraded {before or 'empty'} -> {after}")


def _sqlite_backup(path, revision: str):  # noqa: ANN001, ANN202 - Path in, Path out
    """A consistent copy of a live SQLite file (WAL included) via SQLite's backup API."""
    import os
    import sqlite3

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


@db_app.command("current")
def current_cmd(db_url: str = typer.Option(..., "--db", help=DB_HELP),
                as_json: bool = typer.Option(False, "--json", help="Print one JSON object.")) -> None:
    """Show the DB's schema revision and whether it is the newest this code knows."""
    from db.engine import (
        describe,
        head_revision,
        known_revisions,
        make_engine,
        normalize_url,
        schema_state,
        sqlite_path,
    )
    from radarlabel.output import emit_json

    url = normalize_url(db_url)
    path = sqlite_path(url)
    if path is not None and not path.exists():
        raise FileNotFoundError(f"no database file at {path}")
    engine = make_engine(url)
    try:
        state = schema_state(engine)
    finally:
        engine.dispose()
    head = head_revision()
    if state == head:
        verdict = "up to date"
    elif state == "empty":
        verdict = "empty (no schema yet)"
    elif state == "foreign":
        verdict = "not a radarlabel database"
    elif state in known_revisions():
        verdict = "older than this code: run `radarlabel db upgrade`"
    else:
        verdict = "newer than this code: update radarlabel"
    current = state if state not in ("empty", "foreign") else None
    if as_json:
        emit_json({"db": describe(url), "current": current, "head": head, "up_to_date": state == head,
                   "state": verdict})
    else:
        print(f"{describe(url)}: revision {current or '-'} (newest {head}): {verdict}")
