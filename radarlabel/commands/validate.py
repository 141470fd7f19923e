"""`radarlabel validate`: check a drive folder against the documented format, listing every problem."""
from __future__ import annotations

from pathlib import Path

import typer

from radarlabel.app import app
from radarlabel.lazy import lazy_import
from radarlabel.options import JSON_OPTION

store_drive = lazy_import("store.drive")
output = lazy_import("radarlabel.output")


@app.command("validate")
def validate(drive: Path = typer.Argument(..., help="Drive folder (docs/drive-format.md)."),
             as_json: bool = JSON_OPTION) -> None:
    """List every problem of a recording (missing, corrupt or truncated files, inconsistent shapes,
    non-monotonic timestamps, LiDAR gaps) without building anything. Exit code 1 if there is any."""
    problems = store_drive.validate_drive(drive)
    if as_json:
        output.emit_json({"drive": str(drive), "ok": not problems, "problems": [p.as_dict() for p in problems]})
    else:
        for p in problems:
            typer.echo(str(p))
        typer.echo(f"{drive}: {'ok' if not problems else f'{len(problems)} problem(s)'}",
                   err=bool(problems))
    if problems:
        raise typer.Exit(1)
