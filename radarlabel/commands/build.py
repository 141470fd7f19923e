"""`radarlabel build`: drive folders -> calibrated, re-packed, synced 2 Hz frames in the DB."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, List, Optional

import typer

from radarlabel.app import app
from radarlabel.database import in_session
from radarlabel.lazy import lazy_import
from radarlabel.new_outputs import db_paths, new_outputs
from radarlabel.options import CLUSTER_OPTION, DB_OPTION, JSON_OPTION, WORKERS_OPTION

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

buildup = lazy_import("autolabel.buildup")
runner = lazy_import("autolabel.runner")
cluster_spec = lazy_import("cluster.spec")
sync = lazy_import("autolabel.sync")
db_engine = lazy_import("db.engine")
models = lazy_import("db.models")
sqlalchemy = lazy_import("sqlalchemy")
output = lazy_import("radarlabel.output")

MAX_SYNC_WINDOW_S = 60.0   # scoring cost and memory grow with the window (autolabel/sync.py)


def recorded_data_root(db_url: str) -> str | None:
    """The data folder an earlier build recorded in the DB (drives.meta['data_root'])."""
    p = db_engine.sqlite_path(db_engine.normalize_url(db_url))
    if p is not None and not p.exists():
        return None
    return in_session(db_url, _newest_data_root)


def _newest_data_root(s: Session) -> str | None:
    Drive = models.Drive
    for meta in s.scalars(sqlalchemy.select(Drive.meta).order_by(Drive.id.desc())):
        if isinstance(meta, dict) and meta.get("data_root"):
            return str(meta["data_root"])
    return None


@app.command("build")
def build(drives: List[Path] = typer.Argument(..., help="Drive folders (docs/drive-format.md)."),
          db_url: str = DB_OPTION,
          data: Optional[Path] = typer.Option(None, "--data", help="Data folder for the arrays (default: the one "
                                              "this DB recorded at its last build)."),
          cluster: Optional[str] = CLUSTER_OPTION,
          workers: Optional[int] = WORKERS_OPTION,
          rate_hz: float = typer.Option(2.0, "--rate-hz", help="Kept frames per second (paper: 2 Hz)."),
          resolution: float = typer.Option(0.25, "--resolution", help="BEV grid resolution of img-fft/img-music "
                                           "in metres per pixel."),
          sync_window_s: float = typer.Option(0.15, "--sync-window-s", help="Clock-offset search window, +- seconds "
                                              "(default 0.15; widen it for clocks set by hand, e.g. a DCA1000 "
                                              "capture's approximate --start-time; up to 60)."),
          truth: bool = typer.Option(True, "--truth/--no-truth", help="Import simulator truth of simulated drives "
                                     "into the truth table (evaluation only; never used to build)."),
          as_json: bool = JSON_OPTION) -> None:
    """Build drives into the DB: reflector calibration, LiDAR re-packing, automatic clock sync,
    pairing and 2 Hz downsampling, the four radar formats and the sweep in the radar frame per
    frame (docs/buildup.md). Idempotent and resumable; damaged frames are skipped and reported;
    a drive that cannot be built is reported and the others go on. Exit code 1 if any failed.
    A clock offset found at the edge of the --sync-window-s window is reported (widen the window)."""
    if data is None:
        root = recorded_data_root(db_url)
        if root is None:
            raise ValueError("--data is required: this DB has no data folder recorded yet")
        data = Path(root)
    if not (0 < sync_window_s <= MAX_SYNC_WINDOW_S):
        raise ValueError(f"--sync-window-s must be in (0, {MAX_SYNC_WINDOW_S:g}], got {sync_window_s}")
    options = buildup.BuildOptions(rate_hz=rate_hz, resolution_m=resolution,
                                   sync=sync.SyncConfig(window_s=sync_window_s))
    spec = cluster_spec.cluster_from_options(cluster, workers)
    with new_outputs(*db_paths(db_url), data, keep_filled=True):   # all failed: no empty DB or data folder
        report = runner.run_build([str(d) for d in drives], db_url, data, options, cluster=spec,
                                  import_truth=truth, progress=True, log=output.log)
        for r in report["drives"]:   # an offset at the window's edge is said even under --json (on stderr)
            note = buildup.window_edge_note(r.get("sync") or {})
            if note:
                output.log(f"{r['drive']}: {note}")
        if as_json:
            output.emit_json(report)
        else:
            typer.echo(f"{report['built']} drive(s) built, {report['failed']} failed; {report['frames']} "
                       f"frames ({report['frames_built']} written) in {report['wall_s']:.1f} s; data in "
                       f"{report['data']}")
        if report["failed"]:
            raise typer.Exit(1)
