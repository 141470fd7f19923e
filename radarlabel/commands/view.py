"""`radarlabel view`: a rerun recording of a model run's predictions, with their uncertainty,
against the labels or the simulator's truth (docs/rerun.md)."""
from __future__ import annotations

import shlex
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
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
         iou: Optional[float] = typer.Option(None, "--iou", help="IoU at which a prediction matching a reference "
                                             "box is a TP. Default: 0.5.", show_default=False),
         truth: Truth = typer.Option(Truth.auto, "--truth", help="Reference: labels = final labels of verified "
                                     "frames; sim = the simulator's truth; auto = labels if any selected frame "
                                     "is verified, else simulator truth if there is any, else none."),
         overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out recording. Without "
                                        "it an existing one is never replaced: --serve serves it as it is (when "
                                        "no option given differs from it), and without --serve view stops."),
         serve: bool = typer.Option(False, "--serve", help="Then serve the recording in rerun's web viewer on "
                                    "127.0.0.1 (no internet needed) until Ctrl-C."),
         web_port: int = typer.Option(9090, "--web-port", help="With --serve: the web viewer's port."),
         grpc_port: int = typer.Option(9876, "--grpc-port", help="With --serve: the recording server's port."),
         as_json: bool = typer.Option(False, "--json", help="Print one JSON object (with --serve: once the "
                                      "viewer is up, with its url).")) -> None:
    """Write a rerun recording of one model run: radar image, LiDAR, predictions coloured TP / FP / FN
    against the reference, their 1- and 2-sigma ellipses, yaw wedges and size outlines, per-frame counts."""
    _check_options(iou, out, serve, web_port, grpc_port)
    with opened_db(db_url) as engine:
        with db_engine.session_scope(engine) as s:
            plan = view_data.plan_view(s, run, frames, truth.value)
    path = out.resolve() if out is not None else view_data.default_out_path(db_url, plan.run_name)
    old = view_data.read_settings(path) if path.exists() else None
    if path.exists() and not overwrite:
        report, summary = _existing(path, old, plan, db_url, {"--run": run is not None, "--frames": frames is not None,
                                                             "--truth": truth != Truth.auto, "--iou": iou is not None},
                                    iou, serve)
    else:
        if old is not None and old.get("reference") != plan.reference:
            output.log(f"reference changes: {path} was scored against {old.get('reference_name')} "
                       f"({old.get('reason', '?')}); the new recording is scored against {plan.reference_name}")
        written = _write(db_url, plan, frames, truth, path, 0.5 if iou is None else iou)
        report, summary = _report(written, db_url)
    if not serve:
        if as_json:
            output.emit_json(report)
        else:
            typer.echo(summary)
            typer.echo(f"open it with: {report['open']['native']}")
            typer.echo(f"or in a browser on this machine: {report['open']['web']}")
        return
    output.log(summary)
    _serve(path, report, web_port, grpc_port, as_json)


def _check_options(iou: float | None, out: Path | None, serve: bool, web_port: int, grpc_port: int) -> None:
    if iou is not None and not 0.0 < iou <= 1.0:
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


def _describe(old: dict | None) -> str:
    """A recording's settings in a few words."""
    if old is None:
        return "a recording without radarlabel view's settings in it"
    return (f"model run {old['run']['name']}, {old['frames']} frames, scored against {old['reference_name']} "
            f"at IoU {old['iou']:g}, written {old.get('written_at', '?')}")


def _existing(path: Path, old: dict | None, plan: Any, db_url: str, given: dict[str, bool], iou: float | None,
              serve: bool) -> tuple[dict, str]:
    """An existing recording without --overwrite: the report to serve it as it is, or a ValueError
    saying why not. Options given that differ from the file stop the command; options left at
    their defaults that would now differ (a newer run, `auto` finding verified frames) are notes."""
    what = _describe(old)
    if not serve:
        raise ValueError(f"{path} exists ({what}); view never replaces a recording without --overwrite: pass "
                         "--overwrite to write it again, --serve to serve it as it is, or --out another file")
    flags = [k for k, v in given.items() if v]
    if old is None:
        if flags:
            raise ValueError(f"{path} exists ({what}), so {', '.join(flags)} cannot be checked against it; pass "
                             "--overwrite to write it again or --out another file")
        return {"out": str(path), "bytes": path.stat().st_size, "served_as_is": True,
                "open": _open_commands(path, db_url, None, None, None, None)}, f"serving {path} as it is ({what})"
    checks = [("--run", plan.run_id != old["run"]["id"], f"model run {plan.run_name}, the file holds "
               f"{old['run']['name']}"),
              ("--frames", [f.position for f in plan.frames] != old["positions"], f"{len(plan.frames)} frames "
               f"selected, the file holds {old['frames']}"),
              ("--truth", plan.reference != old["reference"], f"the reference would now be {plan.reference_name} "
               f"({plan.reason}); the file is scored against {old['reference_name']} ({old.get('reason', '?')})"),
              ("--iou", iou is not None and iou != old["iou"], f"IoU {iou}, the file used {old['iou']:g}")]
    diffs = [f"{flag}: {text}" for flag, differs, text in checks if differs and given[flag]]
    if diffs:
        raise ValueError(f"{path} exists ({what}) and this request differs from it: {'; '.join(diffs)}. Pass "
                         "--overwrite to replace it, or --out another file")
    for flag, differs, text in checks:
        if differs and not given[flag]:
            output.log(f"note: {text}; the file is served as it is (--overwrite writes it again)")
    report = {**old, "out": str(path), "bytes": path.stat().st_size, "served_as_is": True,
              "open": _open_commands(path, db_url, old["run"]["name"], old.get("frames_spec"), old["reference"],
                                     old["iou"])}
    return report, f"serving {path} as it is ({what}; --overwrite writes it again)"


@dataclass
class _Written:
    """What `_write` recorded: the settings stored in the file (with the counts), the file, the time it took."""
    settings: dict
    path: Path
    seconds: float


def _write(db_url: str, plan: Any, frames: str | None, truth: Truth, path: Path, iou: float) -> _Written:
    """Write the recording, with progress on stderr; its settings go into the file too."""
    t0 = time.monotonic()
    settings: dict[str, Any] = {
        "run": {"id": plan.run_id, "name": plan.run_name, "kind": plan.run_kind, "data_format": plan.data_format,
                "frames_covered": plan.n_covered},
        "frames": len(plan.frames), "frames_spec": frames, "positions": [f.position for f in plan.frames],
        "frame_ids": [f.frame_id for f in plan.frames], "truth": truth.value, "reference": plan.reference,
        "reference_name": plan.reference_name, "reason": plan.reason, "scored_frames": plan.n_scored, "iou": iou,
        "tp": 0, "fp": 0, "fn": 0, "ignored": 0, "predictions": 0,
        "written_at": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}
    bar = progress.Progress("view", "frame", len(plan.frames))
    ok = False

    def count(summary: Any) -> None:  # a FrameSummary
        settings["predictions"] += summary.n_preds
        for k in ("tp", "fp", "fn", "ignored"):
            settings[k] += getattr(summary, k) or 0
        bar.update(1)

    with opened_db(db_url) as engine:
        try:
            path = rerun_view.write_recording(view_data.iter_frame_views(engine, plan, db_url), path,
                                              iou_threshold=iou, on_frame=count, settings=settings,
                                              application_id=f"radarlabel view {plan.run_name}")
            ok = True
        finally:
            bar.close(final_line=ok)
    return _Written(settings, path, time.monotonic() - t0)


def _open_commands(path: Path, db_url: str, run: str | None, frames: str | None, reference: str | None,
                   iou: float | None) -> dict[str, str]:
    """How to open a recording: the native viewer, and the `view --serve` line that serves this very
    file again (the reference pinned, so it reproduces the file after --overwrite too)."""
    cmd = ["radarlabel", "view", "--db", db_url] + (["--run", run] if run else []) + \
        (["--frames", frames] if frames else []) + \
        (["--truth", reference] if reference in ("labels", "sim") else []) + \
        (["--iou", f"{iou:g}"] if iou is not None and iou != 0.5 else []) + ["--out", str(path), "--serve"]
    return {"native": f"{_rerun_command()} {shlex.quote(str(path))}",
            "web": " ".join(shlex.quote(a) for a in cmd)}


def _report(w: _Written, db_url: str) -> tuple[dict, str]:
    """The JSON report and the one-line summary of a written recording."""
    st, path = w.settings, w.path
    size = path.stat().st_size
    report = {**st, "out": str(path), "bytes": size, "seconds": w.seconds, "served_as_is": False,
              "open": _open_commands(path, db_url, st["run"]["name"], st["frames_spec"], st["reference"], st["iou"])}
    scored = (f"{st['scored_frames']} scored against {st['reference_name']}: TP {st['tp']}, FP {st['fp']}, "
              f"FN {st['fn']} at IoU {st['iou']:g}" if st["scored_frames"] else "no reference to score against")
    summary = (f"wrote {path}: {st['frames']} of the {st['run']['frames_covered']} frames of model run "
               f"{st['run']['name']}, {st['predictions']} predictions, {scored}; {size / 2**20:.1f} MiB in "
               f"{w.seconds:.1f} s; reference: {st['reference_name']} ({st['reason']})")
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
