"""`radarlabel export`: write the verified labels (docs/export.md)."""
from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from radarlabel.app import app

DB_HELP = "SQLAlchemy URL (sqlite:///x.db, postgresql://...) or a path to a SQLite file."


class ExportFormat(str, Enum):
    json = "json"
    kitti_bev = "kitti-bev"


@app.command("export")
def export(db_url: str = typer.Option(..., "--db", help=DB_HELP),
           fmt: ExportFormat = typer.Option(..., "--format", help="json: one JSON line per verified frame; "
                                            "kitti-bev: KITTI-style label files per frame (docs/export.md)."),
           out: Path = typer.Option(..., "--out", help="Folder to write (created if missing)."),
           drive: Optional[str] = typer.Option(None, "--drive", help="Only this drive (name)."),
           as_json: bool = typer.Option(False, "--json", help="Print one JSON object.")) -> None:
    """Export the labels of verified frames: their final boxes (accepted, corrected, added)."""
    from db.engine import open_db
    from radarlabel.output import emit_json
    from review.export import export_labels

    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    engine = open_db(db_url)
    try:
        manifest = export_labels(engine, fmt.value, out, drive=drive)
    finally:
        engine.dispose()
    if as_json:
        emit_json({**manifest, "out": str(out)})
        return
    typer.echo(f"exported {manifest['frames']} verified frames with {manifest['boxes']} boxes as {fmt.value} to {out}")
