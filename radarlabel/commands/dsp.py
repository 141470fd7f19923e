"""`radarlabel dsp`: one raw ADC frame (.npy) into one of the paper's four radar formats (.npz)."""
from __future__ import annotations

from pathlib import Path

import typer

from radarlabel.app import app
from radarlabel.lazy import lazy_import
from radarlabel.options import JSON_OPTION, Format

formats = lazy_import("radar.formats")
rig = lazy_import("radar.rig")
radar_validate = lazy_import("radar.validate")
radar_images = lazy_import("store.radar_images")
output = lazy_import("radarlabel.output")


@app.command("dsp")
def dsp(adc: Path = typer.Argument(..., help="ADC frame: .npy, complex (1024 samples, 32 channels)."),
        fmt: Format = typer.Option(..., "--format", help="Output format."),
        out: Path = typer.Option(..., "--out", help="Output .npz: `image` (float32 dB, max 0) and its "
                                 "axes (range_m, azimuth_rad or x_m, y_m)."),
        resolution: float = typer.Option(0.25, "--resolution", help="BEV metres per pixel for the img-* "
                                         "formats (0.25 gives 160 x 320)."),
        reverse_channels: bool = typer.Option(False, "--reverse-channels", help="Rig adaptation: the "
                                              "rig's channel index grows to the right (radar/rig.py)."),
        conjugate: bool = typer.Option(False, "--conjugate", help="Rig adaptation: conjugate the I/Q "
                                       "samples (radar/rig.py)."),
        as_json: bool = JSON_OPTION) -> None:
    """Range FFT and azimuth DFT or MUSIC, optionally resampled onto the BEV grid (docs/radar-dsp.md)."""
    frame = rig.adapt_adc(radar_validate.load_adc(adc), reverse_channels=reverse_channels, conjugate=conjugate)
    img = formats.compute_format(frame, fmt.value, resolution=resolution)
    radar_images.save_radar_image(out, img)
    peak = img.peak()
    if as_json:
        output.emit_json({"format": img.format, "shape": list(img.image.shape), "out": str(out), "peak": peak})
        return
    where = (f"range {peak['range_m']:.2f} m, azimuth {peak['azimuth_deg']:.1f} deg" if img.polar
             else f"x {peak['x_m']:.2f} m, y {peak['y_m']:.2f} m")
    typer.echo(f"wrote {out}: {img.format} {img.image.shape[0]} x {img.image.shape[1]}, peak at {where}")
