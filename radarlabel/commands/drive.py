"""`radarlabel drive list|set-offset|set-calibration|remove`: manage built drives."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import typer

from radarlabel.app import app
from radarlabel.database import opened_db, with_engine
from radarlabel.lazy import lazy_import
from radarlabel.options import DB_OPTION, JSON_OPTION
from radarlabel.tables import print_tables, table

drives_mod = lazy_import("autolabel.drives")
db_engine = lazy_import("db.engine")
ingest = lazy_import("db.ingest")
queries = lazy_import("db.queries")
review_export = lazy_import("review.export")
output = lazy_import("radarlabel.output")

drive_app = typer.Typer(help="Built drives: list them, store a manual clock offset or calibration (then "
                        "re-derive the frames), remove them.", no_args_is_help=True)
app.add_typer(drive_app, name="drive")


def _report(rep: dict, as_json: bool, what: str) -> None:
    if as_json:
        output.emit_json(rep)
        return
    typer.echo(f"{rep['drive']}: {what}; {rep.get('frames', 0)} frames ({rep.get('frames_built', 0)} re-derived, "
               f"{rep.get('frames_unchanged', 0)} unchanged), {rep.get('frames_flagged', 0)} flagged for a second look")
    if rep.get("state") != "built":
        raise typer.Exit(1)


@drive_app.command("list")
def list_cmd(db_url: str = DB_OPTION,
             as_json: bool = JSON_OPTION) -> None:
    """Every drive with its state, frames, calibration and clock offset (manual ones marked)."""
    drives = with_engine(db_url, drives_mod.list_drives)
    if as_json:
        output.emit_json({"drives": drives})
        return
    print_tables(table(f"{len(drives)} drive(s)",
                       ("drive", "state", "frames", "human", "calibration x, y, yaw", "rms", "offset", "conf"),
                       [_drive_row(d) for d in drives], left=("drive", "state", "calibration x, y, yaw")))


def _drive_row(d: dict) -> tuple[str, ...]:
    """One row of `drive list`."""
    c = d["calibration"]
    cal = "-" if c is None else (f"{c['x']:.3f}, {c['y']:.3f}, {c['yaw_deg']:.2f} deg"
                                 + (" (manual)" if c["manual"] else ""))
    rms = "-" if c is None or c["rms_m"] is None else f"{c['rms_m'] * 100:.1f} cm"
    off = "-" if d["clock_offset_s"] is None else f"{d['clock_offset_s'] * 1e3:+.2f} ms" + \
        (" (manual)" if d["clock_offset_manual"] else "")
    conf = "-" if d["clock_offset_confidence"] is None else f"{d['clock_offset_confidence']:.2f}" + \
        ("" if d["clock_offset_confident"] else " LOW")
    return (d["drive"], d["state"] + (f": {d['error']}" if d["error"] else ""), str(d["frames"]),
            str(d["human_labels"]), cal, rms, off, conf)


@drive_app.command("set-offset")
def set_offset_cmd(drive: str = typer.Argument(..., help="Drive name (radarlabel drive list)."),
                   db_url: str = DB_OPTION,
                   offset_ms: Optional[float] = typer.Option(None, "--offset-ms", help="Manual clock offset in ms: "
                                                             "t_radar = t_lidar + offset."),
                   clear: bool = typer.Option(False, "--clear", help="Remove the manual offset (the estimate "
                                              "applies again)."),
                   note: Optional[str] = typer.Option(None, "--note", help="Why (kept with the drive)."),
                   as_json: bool = JSON_OPTION) -> None:
    """Store a manual radar/LiDAR clock offset (it wins over the estimate) and re-derive the frames."""
    if (offset_ms is None) == (not clear):
        raise ValueError("give either --offset-ms X or --clear")
    if offset_ms is not None and not math.isfinite(offset_ms):
        raise ValueError(f"--offset-ms must be a finite number, got {offset_ms}")
    offset_s = None if clear or offset_ms is None else offset_ms / 1000.0
    rep = with_engine(db_url, lambda engine: drives_mod.set_offset(engine, drive, offset_s, note, log=output.log))
    _report(rep, as_json, "manual offset cleared" if clear else f"manual offset {offset_ms:+.3f} ms stored")


@drive_app.command("set-calibration")
def set_calibration_cmd(drive: str = typer.Argument(..., help="Drive name (radarlabel drive list)."),
                        db_url: str = DB_OPTION,
                        x: Optional[float] = typer.Option(None, "--x", help="LiDAR origin x in the radar frame, m."),
                        y: Optional[float] = typer.Option(None, "--y", help="LiDAR origin y in the radar frame, m."),
                        yaw_deg: Optional[float] = typer.Option(None, "--yaw-deg", help="LiDAR yaw in the radar "
                                                                "frame, degrees."),
                        clear: bool = typer.Option(False, "--clear", help="Remove the manual calibration."),
                        note: Optional[str] = typer.Option(None, "--note", help="Why (kept with the drive)."),
                        as_json: bool = JSON_OPTION) -> None:
    """Store a manual ground-plane calibration T_radar_lidar (x, y, yaw; height, roll and pitch stay
    the documented mount's) that wins over the reflector estimate, and re-derive the frames."""
    given = [v is not None for v in (x, y, yaw_deg)]
    if clear == any(given) or (not clear and not all(given)):
        raise ValueError("give all of --x, --y and --yaw-deg, or --clear")
    pose = None if clear or x is None or y is None or yaw_deg is None else (x, y, math.radians(yaw_deg))
    rep = with_engine(db_url, lambda engine: drives_mod.set_calibration(engine, drive, pose, note, log=output.log))
    _report(rep, as_json, "manual calibration cleared" if clear else
            f"manual calibration x={x:.3f} m y={y:.3f} m yaw={yaw_deg:.3f} deg stored")


@drive_app.command("remove")
def remove_cmd(drive: str = typer.Argument(..., help="Drive name (radarlabel drive list)."),
               db_url: str = DB_OPTION,
               force: bool = typer.Option(False, "--force", help="Remove even though human labels exist; "
                                          "needs --export."),
               export: Optional[Path] = typer.Option(None, "--export", help="With --force: first write the "
                                                     "drive's human work to DIR/<drive>-human-work.jsonl."),
               as_json: bool = JSON_OPTION) -> None:
    """Remove a drive: its frames, boxes, truth and its data folder. Refused while it holds human
    labels, unless --force --export DIR, which writes that work to a file first."""
    with opened_db(db_url) as engine:
        exported = None
        with db_engine.session_scope(engine) as s:
            n_human = ingest.count_human_labels(s, queries.get_drive(s, drive).id)
        if n_human and force:
            if export is None:
                raise ValueError(f"drive {drive} holds {n_human} human labels; --force needs --export DIR, "
                                 "which writes them to a file first (nothing is removed)")
            exported = review_export.export_human_work(engine, export, drive)
        rep = drives_mod.remove_drive(engine, drive, force=force)
        rep["exported"] = exported
    if as_json:
        output.emit_json(rep)
    else:
        typer.echo(f"{drive}: removed {rep['frames_removed']} frames"
                   + (f" and {rep['human_labels_removed']} human labels" if rep["human_labels_removed"] else "")
                   + (f"; deleted {rep['data_dir']}" if rep["data_removed"] else "")
                   + (f"; human work kept in {rep['exported']['path']}" if rep["exported"] else ""))
