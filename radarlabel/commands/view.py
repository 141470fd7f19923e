"""`radarlabel view`: a rerun recording of a model run's predictions, with their uncertainty,
against the labels or the simulator's truth (docs/rerun.md)."""
from __future__ import annotations

import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import typer

from radarlabel.app import app
from radarlabel.database import opened_db
from radarlabel.lazy import lazy_import
from radarlabel.options import DB_OPTION, Truth
from radarlabel.stopping import stop_on_signals

progress = lazy_import("store.progress")
db_engine = lazy_import("db.engine")
rerun_serve = lazy_import("detector.rerun_serve")
rerun_view = lazy_import("detector.rerun_view")
view_data = lazy_import("detector.view_data")
output = lazy_import("radarlabel.output")


def _rerun_command() -> str:
    """The pinned rerun viewer: the venv's `rerun` script, else the binary in the rerun-sdk wheel."""
    venv = Path(sys.executable).with_name("rerun")
    if venv.is_file():
        return str(venv)
    return str(rerun_serve.rerun_binary())


@app.command("view")
def view(db_url: str = DB_OPTION,
         run: Optional[str] = typer.Option(None, "--run", help="Model run name or id. Default: the newest "
                                           "radar_detector run."),
         frames: Optional[str] = typer.Option(None, "--frames", help="Which of the run's frames, by position "
                                              "0..N-1 in frame-id order: '0:40', '12,15,20', '100:', '0:200:5' "
                                              "(end exclusive). Default: all."),
         out: Optional[Path] = typer.Option(None, "--out", help="Recording to write (.rrd). Default: "
                                            "view-RUN.rrd next to a SQLite DB, else in the working folder."),
         iou: float = typer.Option(0.5, "--iou", help="IoU at which a prediction matching a reference box is a TP."),
         truth: Truth = typer.Option(Truth.auto, "--truth", help="Reference: labels = final labels of verified "
                                     "frames; sim = the simulator's truth; auto = labels if any selected frame "
                                     "is verified, else simulator truth if there is any, else none."),
         serve: bool = typer.Option(False, "--serve", help="Then serve the recording in rerun's web viewer on "
                                    "127.0.0.1 (no internet needed) until Ctrl-C."),
         web_port: int = typer.Option(9090, "--web-port", help="With --serve: the web viewer's port."),
         grpc_port: int = typer.Option(9876, "--grpc-port", help="With --serve: the recording server's port."),
         as_json: bool = typer.Option(False, "--json", help="Print one JSON object (with --serve: once the "
                                      "viewer is up, with its url).")) -> None:
    """Write a rerun recording of one model run: radar image, LiDAR, predictions coloured TP / FP / FN
    against the reference, their 1- and 2-sigma ellipses, yaw wedges and size outlines, per-frame counts."""
    _check_options(iou, out, serve, web_port, grpc_port)
    written = _write(db_url, run, frames, truth, out, iou)
    report, summary = _report(written, db_url, frames, truth, iou)
    if not serve:
        if as_json:
            output.emit_json(report)
        else:
            typer.echo(summary)
            typer.echo(f"open it with: {report['open']['native']}")
            typer.echo(f"or in a browser on this machine: {report['open']['web']}")
        return
    output.log(summary)
    _serve(written.path, report, web_port, grpc_port, as_json)


def _check_options(iou: float, out: Path | None, serve: bool, web_port: int, grpc_port: int) -> None:
    if not 0.0 < iou <= 1.0:
        raise ValueError(f"--iou must be in (0, 1], got {iou}")
    if out is not None and out.suffix != ".rrd":
        raise ValueError(f"--out must be a .rrd file, got {out}")
    if out is not None and out.is_dir():
        raise ValueError(f"--out {out} is a folder; give a file name ending in .rrd")
    if serve:
        rerun_serve.check_port(web_port, "--web-port")
        rerun_serve.check_port(grpc_port, "--grpc-port")
        if web_port == grpc_port:
            raise ValueError(f"--web-port and --grpc-port must differ (both {web_port})")


@dataclass
class _Written:
    """What `_write` recorded: the plan, the file, the TP/FP/FN totals and the time it took."""
    plan: Any
    path: Path
    seconds: float
    totals: dict[str, int] = field(default_factory=lambda: {"tp": 0, "fp": 0, "fn": 0, "ignored": 0,
                                                            "predictions": 0})


def _write(db_url: str, run: str | None, frames: str | None, truth: Truth, out: Path | None,
           iou: float) -> _Written:
    """Plan the view and write the recording, with a progress bar on stderr."""
    t0 = time.monotonic()
    with opened_db(db_url) as engine:
        with db_engine.session_scope(engine) as s:
            plan = view_data.plan_view(s, run, frames, truth.value)
        path = (out.resolve() if out is not None else view_data.default_out_path(db_url, plan.run_name))
        written = _Written(plan, path, 0.0)
        totals = written.totals
        bar = progress.Progress("view", "frame", len(plan.frames))

        def count(summary: Any) -> None:  # a FrameSummary
            totals["predictions"] += summary.n_preds
            for k in ("tp", "fp", "fn", "ignored"):
                totals[k] += getattr(summary, k) or 0
            bar.update(1)

        try:
            written.path = rerun_view.write_recording(view_data.iter_frame_views(engine, plan, db_url), path,
                                                      iou_threshold=iou, on_frame=count,
                                                      application_id=f"radarlabel view {plan.run_name}")
        finally:
            bar.close()
    written.seconds = time.monotonic() - t0
    return written


def _report(w: _Written, db_url: str, frames: str | None, truth: Truth, iou: float) -> tuple[dict, str]:
    """The JSON report and the one-line summary of a written recording."""
    plan, path, totals = w.plan, w.path, w.totals
    size = path.stat().st_size
    serve_cmd = ["radarlabel", "view", "--db", db_url, "--run", plan.run_name] + \
        (["--frames", frames] if frames else []) + (["--truth", truth.value] if truth != Truth.auto else []) + \
        (["--iou", f"{iou:g}"] if iou != 0.5 else []) + ["--out", str(path), "--serve"]
    report = {"out": str(path), "bytes": size, "seconds": w.seconds,
              "run": {"id": plan.run_id, "name": plan.run_name, "kind": plan.run_kind,
                      "data_format": plan.data_format, "frames_covered": plan.n_covered},
              "frames": len(plan.frames), "positions": [f.position for f in plan.frames],
              "frame_ids": [f.frame_id for f in plan.frames],
              "reference": plan.reference, "scored_frames": plan.n_scored, "iou": iou, **totals,
              "open": {"native": f"{_rerun_command()} {shlex.quote(str(path))}",
                       "web": " ".join(shlex.quote(a) for a in serve_cmd)}}
    scored = (f"{plan.n_scored} scored against {plan.reference_name}: TP {totals['tp']}, FP {totals['fp']}, "
              f"FN {totals['fn']} at IoU {iou:g}" if plan.n_scored else "no reference to score against")
    summary = (f"wrote {path}: {len(plan.frames)} of the {plan.n_covered} frames of model run {plan.run_name}, "
               f"{totals['predictions']} predictions, {scored}; {size / 2**20:.1f} MiB in {w.seconds:.1f} s")
    return report, summary


def _serve(path: Path, report: dict, web_port: int, grpc_port: int, as_json: bool) -> None:
    """Serve the recording in rerun's web viewer until Ctrl-C, or until the viewer server dies."""
    with stop_on_signals() as stop, rerun_serve.start_viewer(path, web_port=web_port, grpc_port=grpc_port) as server:
        if as_json:
            output.emit_json({**report, "url": server.url})
        else:
            typer.echo(f"web viewer: {server.url}  (serving {path} on 127.0.0.1 only; Ctrl-C stops)")
            sys.stdout.flush()
        while not stop.wait(0.5):
            if server.process.poll() is not None and not stop.is_set():
                raise RuntimeError(f"the rerun viewer server exited with code {server.process.returncode}")
        output.log("stopping the web viewer ...")
