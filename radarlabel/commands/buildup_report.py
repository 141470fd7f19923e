"""`radarlabel buildup-report`: calibration, sync and re-packing accuracy against simulator truth.

Oracle code (it reads sim truth, which the pipeline never does): for drives built from
simulated recordings only.
"""
from __future__ import annotations

import typer

from radarlabel.app import app

DB_HELP = "SQLAlchemy URL (sqlite:///x.db, postgresql://...) or a path to a SQLite file."


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def markdown_table(report: dict) -> str:
    """The per-drive table docs/RESULTS.md shows."""
    lines = ["| drive | scene | seed | calib. translation (cm) | calib. yaw (deg) | sync error (ms) | sync confidence "
             "| seam events | mean abs length error before (m) | after (m) | after, own scan <= 8 ms (m, events) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in report["drives"]:
        tr = r.get("calib_translation_m")
        lines.append(f"| {r['drive']} | {r['scene']} | {r.get('seed')} | {_fmt(None if tr is None else tr * 100, '.2f')} "
                     f"| {_fmt(r.get('calib_yaw_deg'), '+.3f')} | {_fmt(r.get('sync_error_ms'), '+.2f')} "
                     f"| {_fmt(r.get('sync_confidence'), '.2f')} | {r.get('seam_events', 0)} "
                     f"| {_fmt(r.get('seam_abs_error_before_m'), '.2f')} | {_fmt(r.get('seam_abs_error_after_m'), '.2f')} "
                     f"| {_fmt(r.get('seam_abs_error_after_short_scan_m'), '.2f')} ({r.get('seam_events_short_scan', 0)}) |")
    return "\n".join(lines)


@app.command("buildup-report")
def buildup_report_cmd(db_url: str = typer.Option(..., "--db", help=DB_HELP),
                       min_speed: float = typer.Option(10.0, "--min-speed", help="Relative speed (m/s) above which "
                                                       "a vehicle at the old seam counts as a fast mover."),
                       markdown: bool = typer.Option(False, "--markdown", help="Print the per-drive table as "
                                                     "Markdown."),
                       as_json: bool = typer.Option(False, "--json", help="Print one JSON object.")) -> None:
    """Per drive and per scene type: calibration error (translation, yaw), clock-sync error and
    confidence, and the length error of fast movers at the old LiDAR seam before and after
    re-packing, all against the simulator's truth."""
    from autolabel.buildup_eval import buildup_report
    from db.engine import open_db
    from radarlabel.output import emit_json

    engine = open_db(db_url)
    try:
        rep = buildup_report(engine, min_speed=min_speed)
    finally:
        engine.dispose()
    if as_json:
        emit_json(rep)
        return
    if not rep["drives"]:
        raise ValueError("no built drive with simulator truth in this database")
    if markdown:
        typer.echo(markdown_table(rep))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title="buildup accuracy against truth, per drive")
    cols = ("drive", "scene", "calib cm", "yaw deg", "sync ms", "conf", "seam n", "len err before m", "after m")
    for c in cols:
        t.add_column(c, justify="left" if c in ("drive", "scene") else "right")
    for r in rep["drives"]:
        tr = r.get("calib_translation_m")
        t.add_row(r["drive"], str(r["scene"]), _fmt(None if tr is None else tr * 100, ".2f"),
                  _fmt(r.get("calib_yaw_deg"), "+.3f"), _fmt(r.get("sync_error_ms"), "+.2f"),
                  _fmt(r.get("sync_confidence"), ".2f"), str(r.get("seam_events", 0)),
                  _fmt(r.get("seam_abs_error_before_m"), ".2f"), _fmt(r.get("seam_abs_error_after_m"), ".2f"))
    console = Console()
    console.print(t)
    st = Table(title="per scene type (worst drive for calibration and sync; seam errors over all events)")
    for c in ("scene", "drives", "calib cm", "yaw deg", "sync ms", "seam n", "before m", "after m", "after short m"):
        st.add_column(c, justify="left" if c == "scene" else "right")
    for sc, g in sorted(rep["scenes"].items(), key=lambda kv: str(kv[0])):
        tr = g.get("max_calib_translation_m")
        st.add_row(str(sc), str(g["drives"]), _fmt(None if tr is None else tr * 100, ".2f"),
                   _fmt(g.get("max_calib_yaw_deg"), ".3f"), _fmt(g.get("max_abs_sync_error_ms"), ".2f"),
                   str(g["seam_events"]), _fmt(g.get("seam_abs_error_before_m"), ".2f"),
                   _fmt(g.get("seam_abs_error_after_m"), ".2f"), _fmt(g.get("seam_abs_error_after_short_scan_m"), ".2f"))
    console.print(st)


@app.command("buildup-overlay")
def buildup_overlay_cmd(drive: str = typer.Argument(..., help="Drive name (radarlabel drive list)."),
                        db_url: str = typer.Option(..., "--db", help=DB_HELP),
                        out: str = typer.Option(..., "--out", help="PNG to write."),
                        frame: int = typer.Option(None, "--frame", help="Frame index (default: the first)."),
                        sweep: int = typer.Option(None, "--sweep", help="Re-packed sweep index instead of a frame."),
                        zoom: str = typer.Option(None, "--zoom", help="x0,x1,y0,y1 window in metres (radar frame)."),
                        truth: bool = typer.Option(True, "--truth/--no-truth", help="Outline the simulator's truth "
                                                   "boxes (simulated drives only)."),
                        as_json: bool = typer.Option(False, "--json", help="Print one JSON object.")) -> None:
    """PNG of LiDAR over the radar BEV image (img-music) for one frame: before (raw sweep, nominal
    mount, no sync) and after (re-packed sweep, reflector calibration, estimated clock offset)."""
    from db.engine import open_db
    from radarlabel.output import emit_json
    from radarlabel.overlay_figures import buildup_overlay

    z = None
    if zoom:
        try:
            z = tuple(float(v) for v in zoom.split(","))
        except ValueError:
            z = ()
        if len(z) != 4:
            raise ValueError(f"--zoom needs four numbers x0,x1,y0,y1, got {zoom!r}")
    engine = open_db(db_url)
    try:
        rep = buildup_overlay(engine, drive, out, frame=frame, sweep=sweep, truth=truth, zoom=z)
    finally:
        engine.dispose()
    if as_json:
        emit_json(rep)
    else:
        typer.echo(f"wrote {rep['out']}")
