"""`radarlabel import radar-dca1000 | lidar-bag | lidar-files | rig`: real recordings into a drive
folder, one part per command (docs/import.md; the assembly rules are store.drive_parts')."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Optional

import typer

from radarlabel.app import app
from radarlabel.lazy import lazy_import
from radarlabel.new_outputs import new_outputs
from radarlabel.options import JSON_OPTION

drive_parts = lazy_import("store.drive_parts")
progress = lazy_import("store.progress")
output = lazy_import("radarlabel.output")

import_app = typer.Typer(help="Real recordings into a drive folder, one part per command: radar (DCA1000), "
                         "LiDAR (ROS bag or PCD/KITTI files), rig (docs/import.md). `radarlabel validate` "
                         "passes once all three are in.", no_args_is_help=True)
app.add_typer(import_app, name="import")

DRIVE_ARG: Any = typer.Argument(..., help="Drive folder (created if missing; docs/drive-format.md).")
OVERWRITE: Any = typer.Option(False, "--overwrite", help="Replace the part if the drive has it already.")


class _Bar:
    """Progress on stderr (store.progress: a bar on a terminal, plain lines in a log), fed (done, total)
    by an importer."""

    def __init__(self, desc: str, unit: str):
        self.bar = progress.Progress(desc, unit)

    def __call__(self, done: int, total: int) -> None:
        self.bar.set_done(done, total or None)

    def close(self) -> None:
        self.bar.close()


def _with_bar(drive: Path, desc: str, unit: str, run: Callable[[Callable[[int, int], None]], Any]) -> Any:
    """run(bar) into drive; a drive folder that this failed import created does not stay."""
    bar = _Bar(desc, unit)
    try:
        with new_outputs(drive):
            return run(bar)
    finally:
        bar.close()


def _finish(rep: dict, as_json: bool, line: str, warnings: list[str]) -> None:
    for w in warnings:
        output.log(f"warning: {w}")
    if as_json:
        output.emit_json({**rep, "warnings": warnings})
    else:
        typer.echo(line)
        missing = rep["parts_missing"]
        typer.echo(f"{rep['drive']}: parts {', '.join(rep['parts'])}"
                   + (f"; still missing {', '.join(missing)}" if missing else "; complete: `radarlabel validate "
                      f"{rep['drive']}`, then `radarlabel build`"))


def _parts(drive: Path, meta: dict) -> dict[str, Any]:
    present = sorted(meta.get("parts", {}))
    return {"drive": str(drive), "parts": present,
            "parts_missing": [p for p in ("radar", "lidar", "rig") if p not in present]}


@import_app.command("radar-dca1000")
def radar_dca1000(drive: Path = DRIVE_ARG,
                  bins: list[Path] = typer.Option(..., "--bin", help="A DCA1000 raw capture file (adc_data.bin, "
                                                  "*_Raw_0.bin); repeat in order for a capture split in files."),
                  config: Path = typer.Option(..., "--config", help="The capture's mmWave SDK .cfg or mmWave "
                                              "Studio *.mmwave.json."),
                  board: str = typer.Option(..., "--board", help="Antenna layout: a shipped board "
                                            "(awr1843boost, iwr1443boost) or a YAML file (docs/radar-profile.md)."),
                  lanes: int = typer.Option(2, "--lanes", help="LVDS lanes: 2 = xWR16xx/18xx/68xx, 4 = xWR14xx."),
                  start_time: Optional[float] = typer.Option(None, "--start-time", help="Unix time (s) of the "
                                                             "first frame; frame k is at start + k x the frame "
                                                             "period (radar clock)."),
                  overwrite: bool = OVERWRITE,
                  as_json: bool = JSON_OPTION) -> None:
    """A DCA1000 raw ADC capture as the drive's radar part: every chirp of every frame, in ~1 s
    chunks, with the radar profile from the configuration and the board."""
    if start_time is None:
        raise ValueError("--start-time UNIX_S is needed: a DCA1000 capture records no time of its own "
                         "(docs/import.md says where to find it)")
    if lanes not in (2, 4):
        raise ValueError(f"--lanes must be 2 or 4, got {lanes}")
    rep = _with_bar(drive, "radar", "frame", lambda bar: drive_parts.import_radar_dca1000(
        drive, bins, config, board, start_time, lanes=lanes, overwrite=overwrite, progress=bar))
    summary = drive_parts.radar_summary(rep.meta)
    out = {**_parts(drive, rep.meta), "part": "radar", "frames": rep.frames, "chunks": rep.chunks,
           "chunk_frames": rep.chunk_frames, **summary, "time": rep.meta["sequences"]["drive"]["radar_time"],
           "overwrote": rep.overwrote}
    _finish(out, as_json, f"{drive}: radar part from {len(bins)} file(s): {rep.frames} frames in {rep.chunks} "
            f"chunk(s), profile {summary['profile']} {tuple(summary['frame_shape'])}, "
            f"{summary['range_resolution_m']:.3f} m range bins, {summary['n_azimuth']} azimuth elements",
            rep.warnings)


def _lidar_report(drive: Path, rep: Any, as_json: bool, what: str) -> None:
    out = {**_parts(drive, rep.meta), "part": "lidar", "sweeps": rep.sweeps, "points": rep.points,
           "time_field": rep.time_field, "time_from_azimuth": "azimuth" in rep.time_fields,
           "dropped_nan": rep.dropped_nan, "dropped_zero": rep.dropped_zero, "rate_hz": 1.0 / rep.period_s,
           "n_beams": rep.meta["lidar"]["n_beams"], "model": rep.meta["lidar"]["model"],
           "time": rep.meta["sequences"]["drive"]["lidar_time"], "overwrote": rep.overwrote}
    _finish(out, as_json, f"{drive}: lidar part from {what}: {rep.sweeps} sweeps, {rep.points} points, "
            f"{out['n_beams']} rings, time from {rep.time_field!r}, dropped {rep.dropped_nan} NaN and "
            f"{rep.dropped_zero} zero points", rep.warnings)


@import_app.command("lidar-bag")
def lidar_bag(drive: Path = DRIVE_ARG,
              bag: Path = typer.Option(..., "--bag", help="A ROS 1 .bag file or a ROS 2 bag folder (sqlite3 or "
                                       "MCAP)."),
              topic: str = typer.Option(..., "--topic", help="The sensor_msgs/PointCloud2 topic."),
              model: Optional[str] = typer.Option(None, "--model", help="LiDAR model for drive.json's lidar "
                                                  "section (default: unknown; the rig file names it too)."),
              rate_hz: Optional[float] = typer.Option(None, "--rate-hz", help="Sweeps per second (default: "
                                                      "from the first message stamps)."),
              overwrite: bool = OVERWRITE,
              as_json: bool = JSON_OPTION) -> None:
    """PointCloud2 messages from a ROS bag as the drive's LiDAR part, one sweep per message: per-point
    times from the driver's field (or the azimuth), rings 0 = highest, NaN and zero points dropped."""
    rep = _with_bar(drive, "lidar", "sweep", lambda bar: drive_parts.import_lidar_bag(
        drive, bag, topic, model=model, rate_hz=rate_hz, overwrite=overwrite, progress=bar))
    _lidar_report(drive, rep, as_json, f"{bag} {topic}")


@import_app.command("lidar-files")
def lidar_files(drive: Path = DRIVE_ARG,
                folder: Path = typer.Option(..., "--dir", help="Folder of cloud files, one sweep a file, in "
                                            "name order."),
                fmt: str = typer.Option(..., "--format", help="pcd or kitti (float32 x, y, z, reflectance .bin)."),
                timestamps: Path = typer.Option(..., "--timestamps", help="One line per file: seconds or "
                                                "KITTI's YYYY-MM-DD HH:MM:SS.fffffffff (UTC)."),
                model: Optional[str] = typer.Option(None, "--model", help="LiDAR model for drive.json."),
                overwrite: bool = OVERWRITE,
                as_json: bool = JSON_OPTION) -> None:
    """A folder of PCD or KITTI .bin clouds as the drive's LiDAR part (KITTI has no per-point time:
    it is derived from the azimuth, and the report says so)."""
    rep = _with_bar(drive, "lidar", "sweep", lambda bar: drive_parts.import_lidar_files(
        drive, folder, fmt, timestamps, model=model, overwrite=overwrite, progress=bar))
    _lidar_report(drive, rep, as_json, f"{folder} ({fmt})")


@import_app.command("rig")
def rig(drive: Path = DRIVE_ARG,
        rig_file: Path = typer.Option(..., "--rig", help="rig.yaml: rig_id, radar {board, mount}, lidar "
                                      "{model, mount} (docs/drive-format.md)."),
        overwrite: bool = OVERWRITE,
        as_json: bool = JSON_OPTION) -> None:
    """The rig file as the drive's rig part: its id and the sensors' nominal (CAD) mounts."""
    with new_outputs(drive):
        meta, warnings = drive_parts.import_rig(drive, rig_file, overwrite=overwrite)
    out = {**_parts(drive, meta), "part": "rig", "rig_id": meta["rig_id"], "radar_board": meta["rig"]["radar"]["board"],
           "lidar_model": meta["rig"]["lidar"]["model"]}
    _finish(out, as_json, f"{drive}: rig part {meta['rig_id']} (radar {out['radar_board']}, LiDAR "
            f"{out['lidar_model']})", warnings)

