"""`radarlabel buildup-report`: calibration, sync and re-packing accuracy against simulator truth.

Oracle code (it reads sim truth, which the pipeline never does): for drives built from
simulated recordings only.
"""
from __future__ import annotations

from typing import Any

import typer

from radarlabel.app import app
from radarlabel.database import with_engine
from radarlabel.lazy import lazy_import
from radarlabel.options import DB_OPTION, JSON_OPTION
from radarlabel.tables import print_tables, table

buildup_eval = lazy_import("autolabel.buildup_eval")
output = lazy_import("radarlabel.output")
overlay_figures = lazy_import("radarlabel.overlay_figures")


def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def _cm(metres: float | None) -> str:
    return _fmt(None if metres is None else metres * 100, ".2f")


def markdown_table(report: dict) -> str:
    """The per-drive table docs/RESULTS.md shows."""
    lines = ["| drive | scene | seed | calib. translation (cm) | calib. yaw (deg) | sync error (ms) | sync confidence "
             "| seam events | mean abs length error before (m) | after (m) | after, own scan <= 8 ms (m, events) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in report["drives"]:
        lines.append(f"| {r['drive']} | {r['scene']} | {r.get('seed')} | {_cm(r.get('calib_translation_m'))} "
                     f"| {_fmt(r.get('calib_yaw_deg'), '+.3f')} | {_fmt(r.get('sync_error_ms'), '+.2f')} "
                     f"| {_fmt(r.get('sync_confidence'), '.2f')} | {r.get('seam_events', 0)} "
                     f"| {_fmt(r.get('seam_abs_error_before_m'), '.2f')} "
                     f"| {_fmt(r.get('seam_abs_error_after_m'), '.2f')} "
                     f"| {_fmt(r.get('seam_abs_error_after_short_scan_m'), '.2f')} "
                     f"({r.get('seam_events_short_scan', 0)}) |")
    return "\n".join(lines)


@app.command("buildup-report")
def buildup_report_cmd(db_url: str = DB_OPTION,
                       min_speed: float = typer.Option(10.0, "--min-speed", help="Relative speed (m/s) above which "
                                                       "a vehicle at the old seam counts as a fast mover."),
                       markdown: bool = typer.Option(False, "--markdown", help="Print the per-drive table as "
                                                     "Markdown."),
                       as_json: bool = JSON_OPTION) -> None:
    """Per drive and per scene type: calibration error (translation, yaw), clock-sync error and
    confidence, and the length error of fast movers at the old LiDAR seam before and after
    re-packing, all against the simulator's truth."""
    rep = with_engine(db_url, lambda engine: buildup_eval.buildup_report(engine, min_speed=min_speed))
    if as_json:
        output.emit_json(rep)
        return
    if not rep["drives"]:
        raise ValueError("no built drive with simulator truth in this database")
    if markdown:
        typer.echo(markdown_table(rep))
        return
    print_tables(_drive_table(rep), _scene_table(rep))


def _drive_table(rep: dict) -> Any:
    rows = [(r["drive"], str(r["scene"]), _cm(r.get("calib_translation_m")),
             _fmt(r.get("calib_yaw_deg"), "+.3f"), _fmt(r.get("sync_error_ms"), "+.2f"),
             _fmt(r.get("sync_confidence"), ".2f"), str(r.get("seam_events", 0)),
             _fmt(r.get("seam_abs_error_before_m"), ".2f"), _fmt(r.get("seam_abs_error_after_m"), ".2f"))
            for r in rep["drives"]]
    return table("buildup accuracy against truth, per drive",
                 ("drive", "scene", "calib cm", "yaw deg", "sync ms", "conf", "seam n", "len err before m", "after m"),
                 rows, left=("drive", "scene"))


def _scene_table(rep: dict) -> Any:
    rows = [(str(sc), str(g["drives"]), _cm(g.get("max_calib_translation_m")),
             _fmt(g.get("max_calib_yaw_deg"), ".3f"), _fmt(g.get("max_abs_sync_error_ms"), ".2f"),
             str(g["seam_events"]), _fmt(g.get("seam_abs_error_before_m"), ".2f"),
             _fmt(g.get("seam_abs_error_after_m"), ".2f"), _fmt(g.get("seam_abs_error_after_short_scan_m"), ".2f"))
            for sc, g in sorted(rep["scenes"].items(), key=lambda kv: str(kv[0]))]
    return table("per scene type (worst drive for calibration and sync; seam errors over all events)",
                 ("scene", "drives", "calib cm", "yaw deg", "sync ms", "seam n", "before m", "after m",
                  "after short m"), rows, left=("scene",))


@app.command("buildup-overlay")
def buildup_overlay_cmd(drive: str = typer.Argument(..., help="Drive name (radarlabel drive list)."),
                        db_url: str = DB_OPTION,
                        out: str = typer.Option(..., "--out", help="PNG to write."),
                        frame: int = typer.Option(None, "--frame", help="Frame index (default: the first)."),
                        sweep: int = typer.Option(None, "--sweep", help="Re-packed sweep index instead of a frame."),
                        zoom: str = typer.Option(None, "--zoom", help="x0,x1,y0,y1 window in metres (radar frame)."),
                        truth: bool = typer.Option(True, "--truth/--no-truth", help="Outline the simulator's truth "
                                                   "boxes (simulated drives only)."),
                        as_json: bool = JSON_OPTION) -> None:
    """PNG of LiDAR over the radar BEV image (img-music) for one frame: before (raw sweep, nominal
    mount, no sync) and after (re-packed sweep, reflector calibration, estimated clock offset)."""
    z = None
    if zoom:
        try:
            z = tuple(float(v) for v in zoom.split(","))
        except ValueError:
            z = ()
        if len(z) != 4:
            raise ValueError(f"--zoom needs four numbers x0,x1,y0,y1, got {zoom!r}")
    rep = with_engine(db_url, lambda engine: overlay_figures.buildup_overlay(engine, drive, out, frame=frame,
                                                                             sweep=sweep, truth=truth, zoom=z))
    if as_json:
        output.emit_json(rep)
    else:
        typer.echo(f"wrote {rep['out']}")
