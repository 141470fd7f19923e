"""`radarlabel export-drive`: a drive in the vendors' formats, to import back (docs/import.md)."""
from __future__ import annotations

import shlex
from enum import Enum
from pathlib import Path

import typer

from radarlabel.app import app
from radarlabel.lazy import lazy_import
from radarlabel.options import JSON_OPTION

drive_export = lazy_import("store.drive_export")
store_drive = lazy_import("store.drive")
output = lazy_import("radarlabel.output")
progress = lazy_import("store.progress")


class DriveExport(str, Enum):
    """store.drive_export.EXPORTS."""
    dca1000 = "dca1000"
    rosbag2 = "rosbag2"
    kitti = "kitti"


def _import_command(target: str, drive: str, res: dict) -> str:
    """The `radarlabel import` line that reads the export back into DRIVE."""
    q = shlex.quote
    if target == "dca1000":
        return (f"radarlabel import radar-dca1000 {q(drive)} --bin {q(res['bin'])} --config {q(res['config'])} "
                f"--board {q(res['board'])} --start-time {res['start_time']!r}")
    if target == "rosbag2":
        return f"radarlabel import lidar-bag {q(drive)} --bag {q(res['bag'])} --topic {q(res['topic'])}"
    return (f"radarlabel import lidar-files {q(drive)} --dir {q(res['dir'])} --format kitti "
            f"--timestamps {q(res['timestamps'])}")


@app.command("export-drive")
def export_drive(drive_dir: Path = typer.Argument(..., help="The drive folder to export."),
                 to: DriveExport = typer.Option(..., "--to", help="dca1000: the radar as a 2-lane DCA1000 "
                                                "capture + mmWave SDK .cfg + board file; rosbag2: the LiDAR as a "
                                                "ROS 2 bag of Velodyne-style PointCloud2; kitti: the LiDAR as "
                                                "KITTI .bin files + timestamps.txt (no per-point times)."),
                 out: Path = typer.Argument(..., help="Folder to write (created if missing)."),
                 storage: str = typer.Option("sqlite3", "--storage", help="rosbag2 only: sqlite3 or mcap."),
                 topic: str = typer.Option("/velodyne_points", "--topic", help="rosbag2 only: the topic."),
                 as_json: bool = JSON_OPTION) -> None:
    """Export a drive's radar or LiDAR in a vendor format (and rig.yaml), with the import line
    that reads it back."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder")
    d = store_drive.open_drive(drive_dir)
    total = d.n_radar_frames if to is DriveExport.dca1000 else len(d.lidar_sweeps())
    bar = progress.Progress(f"export {to.value}", "frame" if to is DriveExport.dca1000 else "sweep", total)
    try:
        if to is DriveExport.rosbag2:
            res = drive_export.export_rosbag2(d, out, topic=topic, storage=storage, progress=bar.update)
        else:
            res = drive_export.EXPORTS[to.value](d, out, progress=bar.update)
    finally:
        bar.close()
    res["import"] = _import_command(to.value, "NEW_DRIVE", res)
    res["import_rig"] = f"radarlabel import rig NEW_DRIVE --rig {shlex.quote(res['rig'])}"
    if as_json:
        output.emit_json({"drive": str(drive_dir), "to": to.value, **res})
        return
    typer.echo(f"exported {drive_dir} as {to.value} to {out}; read it back with\n  {res['import']}\n"
               f"  {res['import_rig']}")
