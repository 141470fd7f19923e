"""`radarlabel autolabel`, `autolabel-report`, `autolabel-threshold`: LiDAR auto-labelling of built
frames, its quality against truth, and the choice of the radar-response threshold (docs/autolabel.md)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from radarlabel.app import app
from radarlabel.lazy import lazy_import
from radarlabel.options import CLUSTER_OPTION, DB_HELP, DB_OPTION, JSON_OPTION, WORKERS_OPTION

label_runner = lazy_import("autolabel.label_runner")
cluster_spec = lazy_import("cluster.spec")
quality = lazy_import("autolabel.quality")
output = lazy_import("radarlabel.output")

CONFIG_HELP = "Auto-labelling config (default: the committed autolabel/config.yaml)."


@app.command("autolabel")
def autolabel(db_url: str = DB_OPTION,
              cluster: Optional[str] = CLUSTER_OPTION,
              workers: Optional[int] = WORKERS_OPTION,
              drive: Optional[List[str]] = typer.Option(None, "--drive", help="Only this drive (by name); repeat "
                                                        "for several."),
              config: Optional[Path] = typer.Option(None, "--config", help=CONFIG_HELP),
              batch: int = typer.Option(6, "--batch", min=1, help="Frames per worker task (one DB transaction)."),
              redo: bool = typer.Option(False, "--redo", help="Label again the frames this config and "
                                        "checkpoint already labelled from the same inputs (a rerun skips them)."),
              as_json: bool = JSON_OPTION) -> None:
    """Auto-label the built frames: geometric + learned BEV LiDAR detectors, 8-way TTA, soft-NMS
    fusion at 0.9, radar-response filter; replaces only pending auto boxes (never a reviewed one)."""
    spec = cluster_spec.cluster_from_options(cluster, workers)
    rep = label_runner.run_autolabel(db_url, cluster=spec, config_path=config, drives=drive, batch=batch,
                                     progress=True, log_fn=output.log, redo=redo)
    if as_json:
        output.emit_json(rep)
        return
    where = rep["cluster"] if rep["cluster"] == "in this process" else f"on {rep['cluster']}"
    done = f" ({rep['already_labelled']} already labelled, left out)" if rep["already_labelled"] else ""
    typer.echo(f"{rep['labelled']} of {rep['frames']} frames labelled by {rep['model_run']}{done} {where} "
               f"in {rep['wall_s']:.1f} s ({rep['frames_per_s']:.2f} frames/s): {rep['added']} auto boxes "
               f"written, {rep['dropped_by_filter']} dropped by the radar filter, {rep['kept_reviewed']} reviewed "
               f"boxes left alone, {rep['warnings']} degenerate sweep(s), {rep['errors']} error(s)")


@app.command("autolabel-report")
def autolabel_report(db_url: str = DB_OPTION,
                     drive: Optional[List[str]] = typer.Option(None, "--drive", help="Only this drive (by name)."),
                     as_json: bool = JSON_OPTION) -> None:
    """Quality of the auto labels against simulator truth (evaluation only): precision, recall and
    mean IoU at IoU 0.3/0.5/0.7 overall, per scene type, per range band and per pipeline stage."""
    rep = quality.quality_report(db_url, drives=drive)
    if as_json:
        output.emit_json(rep)
        return
    typer.echo(quality.format_report(rep))


@app.command("autolabel-threshold")
def autolabel_threshold(db_url: str = typer.Option(..., "--db", help=DB_HELP + " Held-out drives, built "
                                                   "and auto-labelled (their truth imported)."),
                        write: bool = typer.Option(False, "--write", help="Write the chosen threshold(s) into "
                                                   "the config file."),
                        config: Optional[Path] = typer.Option(None, "--config", help=CONFIG_HELP),
                        as_json: bool = JSON_OPTION) -> None:
    """Pick the radar-response (AUC) threshold, and the minimum fused score, by the F1 maximum
    against truth on held-out drives (evaluation only); optionally commit them to the config."""
    rep = quality.choose_thresholds(db_url, config_path=config)
    if write:
        rep["written_to"] = str(quality.write_thresholds(rep, config, command=" ".join(
            ["radarlabel autolabel-threshold", "--db", str(db_url), "--write"]
            + (["--config", str(config)] if config else []))))
    if as_json:
        output.emit_json(rep)
        return
    b = rep["best"]
    typer.echo(f"{rep['radar_format']} AUC threshold {b['auc_threshold']:.5f}, min label score {b['min_score']:.4f}, "
               f"geometric weight {b['weight_geometric']:.1f}: F1 {b['f1']:.3f}, precision {b['precision']:.3f}, "
               f"recall {b['recall']:.3f} on {rep['frames']} frames of {', '.join(rep['drives'])}"
               + (f"; written to {rep['written_to']}" if write else ""))
