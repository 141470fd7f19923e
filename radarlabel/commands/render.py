"""`radarlabel render-frame`: the four radar formats of one raw frame of a drive, as a PNG."""
from __future__ import annotations

from pathlib import Path

import typer

from radarlabel.app import app
from radarlabel.lazy import lazy_import
from radarlabel.options import JSON_OPTION

formats = lazy_import("radar.formats")
figures = lazy_import("radarlabel.figures")
store_drive = lazy_import("store.drive")
output = lazy_import("radarlabel.output")


@app.command("render-frame")
def render_frame(
    drive_dir: Path = typer.Argument(..., help="A drive folder (docs/drive-format.md)."),
    out: Path = typer.Option(..., "--out", help="PNG to write."),
    frame: int = typer.Option(-1, "--frame", help="Radar frame index; -1 means the middle frame."),
    resolution: float = typer.Option(0.25, "--resolution", help="BEV resolution in m/px."),
    json_out: bool = JSON_OPTION,
) -> None:
    """Compute data-fft, img-fft, data-music and img-music of one radar frame and draw them side by side."""
    drive = store_drive.open_drive(drive_dir)
    i = drive.frame_number(drive.n_radar_frames // 2 if frame < 0 else frame)
    images = formats.compute_all(drive.read_radar(i), resolution, profile=drive.radar_profile)
    t = float(drive.radar_timestamps()[i])
    path = figures.four_formats_png(images, out, title=f"{Path(drive_dir).name}: radar frame {i} (t = {t:.2f} s)")
    if json_out:
        output.emit_json({"drive": str(drive_dir), "frame": i, "t": t, "out": str(path)})
    else:
        output.log(f"wrote {path}")
