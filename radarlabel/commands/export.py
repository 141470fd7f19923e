"""`radarlabel export`: write the verified labels (docs/export.md)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from radarlabel.app import app
from radarlabel.database import with_engine
from radarlabel.lazy import lazy_import
from radarlabel.new_outputs import new_outputs
from radarlabel.options import DB_OPTION, JSON_OPTION, ExportFormat

review_export = lazy_import("review.export")
output = lazy_import("radarlabel.output")


@app.command("export")
def export(db_url: str = DB_OPTION,
           fmt: ExportFormat = typer.Option(..., "--format", help="json: one JSON line per verified frame; "
                                            "kitti-bev: KITTI-style label files per frame (docs/export.md)."),
           out: Path = typer.Option(..., "--out", help="Folder to write (created if missing)."),
           drive: Optional[str] = typer.Option(None, "--drive", help="Only this drive (name)."),
           as_json: bool = JSON_OPTION) -> None:
    """Export the labels of verified frames: their final boxes (accepted, corrected, added)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    with new_outputs(out):   # a failed export leaves no new (empty or half-written) folder
        manifest = with_engine(db_url, lambda engine: review_export.export_labels(engine, fmt.value, out,
                                                                                  drive=drive))
    if as_json:
        output.emit_json({**manifest, "out": str(out)})
        return
    typer.echo(f"exported {manifest['frames']} verified frames with {manifest['boxes']} boxes as {fmt.value} to {out}")
