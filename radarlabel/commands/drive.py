"""`radarlabel drive list|set-offset|set-calibration|remove`: manage built drives."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import typer

from radarlabel.app import app

drive_app = typer.Typer(help="Built drives: list them, store a manual clock offset or calibration (then "
                        "re-derive the frames), remove them.", no_args_is_help=True)
app.add_typer(drive_app, name="drive")

DB_HELP = "SQLAlchemy URL (sqlite:///x.db, postgresql://...) or a path to a SQLite file."


def _engine(db_url: str):
    from db.engine import open_db

    return open_db(db_url)


def _report(rep: dict, as_json: bool, what: str) -> None:
    from radarlabel.output import emit_json

    if as_json:
        emit_json(rep)
        return
    typer.echo(f"{rep['drive']}: {what}; {rep.get('frames', 0)} frames ({rep.get('frames_built', 0)} re-derived, "
               f"{rep.get('frames_unchanged', 0)} unchanged), {rep.get('frames_flagged', 0)} flagged for a second look")
    if rep.get("state") != "built":
        raise typer.Exit(1)


@drive_app.command("list")
def list_cmd(db_url: str = typer.Option(..., "--db", help=DB_HELP),
             as_json: bool = typer.Option(False, "--json", help="Print one JSON object.")) -> None:
    """Every drive with its state, frames, calibration and clock offset (manual ones marked)."""
    from autolabel.drives import list_drives
    from radarlabel.output import emit_json

    engine = _engine(db_url)
    try:
        drives = list_drives(engine)
    finally:
        engine.dispose()
    if as_json:
        emit_json({"drives": drives})
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{len(drives)} drive(s)")
    for col in ("drive", "state", "frames", "human", "calibration x, y, yaw", "rms", "offset", "conf"):
        t.add_column(col, justify="right" if col in ("frames", "human", "rms", "offset", "conf") else "left")
    for d in drives:
        c = d["calibration"]
        cal = "-" if c is None else f"{c['x']:.3f}, {c['y']:.3f}, {c['yaw_deg']:.2f} deg" + (" (manual)" if c["manual"] else "")
        rms = "-" if c is None or c["rms_m"] is None else f"{c['rms_m'] * 100:.1f} cm"
        off = "-" if d["clock_offset_s"] is None else f"{d['clock_offset_s'] * 1e3:+.2f} ms" + \
            (" (manual)" if d["clock_offset_manual"] else "")
        conf = "-" if d["clock_offset_confidence"] is None else f"{d['clock_offset_confidence']:.2f}" + \
            ("" if d["clock_offset_confident"] else " LOW")
        t.add_row(d["drive"], d["state"] + (f": {d['error']}" if d["error"] else ""), str(d["frames"]),
                  str(d["human_labels"]), cal, rms, off, conf)
    Console().print(t)


@drive_app.command("set-offset")
def set_offset_cmd(drive: str = typer.Argument(..., help="Drive name (radarlabel drive list)."),
                   db_url: str = typer.Option(..., "--db", help=DB_HELP),
                   offset_ms: Optional[float] = typer.Option(None, "--offset-ms", help="Manual clock offset in ms: "
                                                             "t_radar = t_lidar + offset."),
                   clear: bool = typer.Option(False, "--clear", help="Remove the manual offset (the estimate "
                                              "applies again)."),
                   note: Optional[str] = typer.Option(None, "--note", help="Why (kept with the drive)."),
                   as_json: bool = typer.Option(False, "--json", help="Print one JSON object.")) -> None:
    """Store a manual radar/LiDAR clock offset (it wins over the estimate) and re-derive the frames."""
    from autolabel.drives import set_offset
    from radarlabel.output import log

    if (offset_ms is None) == (not clear):
        raise ValueError("give either --offset-ms X or --clear")
    if offset_ms is not None and not math.isfinite(offset_ms):
        raise ValueError(f"--offset-ms must be a finite number, got {offset_ms}")
    engine = _engine(db_url)
    try:
        rep = set_offset(engine, drive, None if clear else offset_ms / 1000.0, note, log=log)
    finally:
        engine.dispose()
    _report(rep, as_json, "manual offset cleared" if clear else f"manual offset {offset_ms:+.3f} ms stored")


@drive_app.command("set-calibration")
def set_calibration_cmd(drive: str = typer.Argument(..., help="Drive name (radarlabel drive list)."),
                        db_url: str = typer.Option(..., "--db", help=DB_HELP),
                        x: Optional[float] = typer.Option(None, "--x", help="LiDAR origin x in the radar frame, m."),
                        y: Optional[float] = typer.Option(None, "--y", help="LiDAR origin y in the radar frame, m."),
                        yaw_deg: Optional[float] = typer.Option(None, "--yaw-deg", help="LiDAR yaw in the radar "
                                                                "frame, degrees."),
                        clear: bool = typer.Option(False, "--clear", help="Remove the manual calibration."),
                        note: Optional[str] = typer.Option(None, "--note", help="Why (kept with the drive)."),
                        as_json: bool = typer.Option(False, "--json", help="Print one JSON object.")) -> None:
    """Store a manual ground-plane calibration T_radar_lidar (x, y, yaw; height, roll and pitch stay
    the documented mount's) that wins over the reflector estimate, and re-derive the frames."""
    from autolabel.drives import set_calibration
    from radarlabel.output import log

    given = [v is not None for v in (x, y, yaw_deg)]
    if clear == any(given) or (not clear and not all(given)):
        raise ValueError("give all of --x, --y and --yaw-deg, or --clear")
    engine = _engine(db_url)
    try:
        rep = set_calibration(engine, drive, None if clear else (x, y, math.radians(yaw_deg)), note, log=log)
    finally:
        engine.dispose()
    _report(rep, as_json, "manual calibration cleared" if clear else
            f"manual calibration x={x:.3f} m y={y:.3f} m yaw={yaw_deg:.3f} deg stored")


@drive_app.command("remove")
def remove_cmd(drive: str = typer.Argument(..., help="Drive name (radarlabel drive list)."),
               db_url: str = typer.Option(..., "--db", help=DB_HELP),
               force: bool = typer.Option(False, "--force", help="Remove even though human labels exist; "
                                          "needs --export."),
               export: Optional[Path] = typer.Option(None, "--export", help="With --force: first write the "
                                                     "drive's human work to DIR/<drive>-human-work.jsonl."),
               as_json: bool = typer.Option(False, "--json", help="Print one JSON object.")) -> None:
    """Remove a drive: its frames, boxes, truth and its data folder. Refused while it holds human
    labels, unless --force --export DIR, which writes that work to a file first."""
    from autolabel.drives import remove_drive
    from db.engine import session_scope
    from db.ingest import count_human_labels
    from db.queries import get_drive
    from radarlabel.output import emit_json
    from review.export import export_human_work

    engine = _engine(db_url)
    try:
        exported = None
        with session_scope(engine) as s:
            n_human = count_human_labels(s, get_drive(s, drive).id)
        if n_human and force:
            if export is None:
                raise ValueError(f"drive {drive} holds {n_human} human labels; --force needs --export DIR, "
                                 "which writes them to a file first (nothing is removed)")
            exported = export_human_work(engine, export, drive)
        rep = remove_drive(engine, drive, force=force)
        rep["exported"] = exported
    finally:
        engine.dispose()
    if as_json:
        emit_json(rep)
    else:
        typer.echo(f"{drive}: removed {rep['frames_removed']} frames"
                   + (f" and {rep['human_labels_removed']} human labels" if rep["human_labels_removed"] else "")
                   + (f"; deleted {rep['data_dir']}" if rep["data_removed"] else "")
                   + (f"; human work kept in {rep['exported']['path']}" if rep["exported"] else ""))
