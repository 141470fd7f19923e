"""`radarlabel dsp`: one raw radar frame into the paper's radar formats (.npz).

The frame is a .npy (the paper radar's complex (1024, 32) snapshot) or, with `--drive D --frame
K`, raw radar frame K of a drive (counted from 0 in its radar stream, as `render-frame` counts),
computed with the drive's radar profile. One format gives store.radar_images' .npz (`image`,
its axes, `format`, `floor_db`); `--format all` gives one .npz holding each format's arrays
under `<format>/` (`data-fft/image`, `data-fft/range_m`, ..., `img-music/y_m`) and `formats`,
their names (docs/cli.md).
"""
from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Any, Optional

import typer

from radarlabel.app import app
from radarlabel.lazy import lazy_import
from radarlabel.options import JSON_OPTION

np = lazy_import("numpy")
formats = lazy_import("radar.formats")
rig = lazy_import("radar.rig")
radar_validate = lazy_import("radar.validate")
radar_images = lazy_import("store.radar_images")
drive_writer = lazy_import("store.drive_writer")
store_drive = lazy_import("store.drive")
output = lazy_import("radarlabel.output")


class DspFormat(str, Enum):
    """radar.formats.FORMATS, or all four."""
    data_fft = "data-fft"
    data_music = "data-music"
    img_fft = "img-fft"
    img_music = "img-music"
    all = "all"


def _frame(adc: Optional[Path], drive: Optional[Path], frame: Optional[int], reverse_channels: bool,
           conjugate: bool) -> tuple[Any, Any, dict[str, Any]]:
    """(frame, its radar profile or None for a .npy snapshot, what the JSON report says of it)."""
    if (adc is None) == (drive is None):
        raise ValueError("give either an ADC .npy or --drive DRIVE --frame K")
    if adc is not None:
        if frame is not None:
            raise ValueError("--frame goes with --drive; a .npy holds one frame")
        return (rig.adapt_adc(radar_validate.load_adc(adc), reverse_channels=reverse_channels, conjugate=conjugate),
                None, {"adc": str(adc)})
    if reverse_channels or conjugate:
        raise ValueError("--reverse-channels / --conjugate adapt a .npy snapshot; a drive's radar profile "
                         "already says where its elements are")
    if frame is None:
        raise ValueError(f"--drive {drive} needs --frame K (a radar frame counted from 0)")
    rec = store_drive.open_drive(drive)
    frame = rec.frame_number(frame)
    prof = rec.radar_profile
    return rec.read_radar(frame), prof, {"drive": str(drive), "frame": frame,
                                         "t": float(rec.radar_timestamps()[frame]), "radar_profile": prof.name}


def _save_all(out: Path, images: dict[str, Any]) -> None:
    """Every format in one .npz, each under `<format>/` (atomic, like a single image)."""
    if not out.resolve().parent.is_dir():
        raise FileNotFoundError(f"output folder does not exist: {out.resolve().parent}")
    arrays: dict[str, Any] = {"formats": np.array(list(images))}
    for fmt, img in images.items():
        arrays[f"{fmt}/image"] = np.asarray(img.image, dtype=np.float32)
        arrays[f"{fmt}/floor_db"] = np.float64(img.floor_db)
        arrays.update({f"{fmt}/{k}": np.asarray(v, dtype=np.float64) for k, v in img.axes().items()})
    drive_writer.write_npz(out, arrays)


def _where(img: Any) -> str:
    peak = img.peak()
    return (f"range {peak['range_m']:.2f} m, azimuth {peak['azimuth_deg']:.1f} deg" if img.polar
            else f"x {peak['x_m']:.2f} m, y {peak['y_m']:.2f} m")


@app.command("dsp")
def dsp(adc: Optional[Path] = typer.Argument(None, help="ADC frame: .npy, complex (1024 samples, 32 channels), "
                                             "the paper radar's snapshot; or use --drive/--frame."),
        fmt: DspFormat = typer.Option(..., "--format", help="Output format, or all four in one .npz."),
        out: Path = typer.Option(..., "--out", help="Output .npz: `image` (float32 dB, max 0) and its "
                                 "axes (range_m, azimuth_rad or x_m, y_m); with --format all, each format's "
                                 "arrays under `<format>/` and their names in `formats`."),
        drive: Optional[Path] = typer.Option(None, "--drive", help="A drive folder: its radar part is enough."),
        frame: Optional[int] = typer.Option(None, "--frame", help="With --drive: the radar frame, counted from 0 "
                                            "in the drive's radar stream."),
        resolution: float = typer.Option(0.25, "--resolution", help="BEV metres per pixel for the img-* "
                                         "formats (0.25 gives 160 x 320)."),
        reverse_channels: bool = typer.Option(False, "--reverse-channels", help="Rig adaptation of a .npy: the "
                                              "rig's channel index grows to the right (radar/rig.py)."),
        conjugate: bool = typer.Option(False, "--conjugate", help="Rig adaptation of a .npy: conjugate the I/Q "
                                       "samples (radar/rig.py)."),
        as_json: bool = JSON_OPTION) -> None:
    """Range FFT and azimuth DFT or MUSIC, optionally resampled onto the BEV grid (docs/radar-dsp.md),
    of a .npy snapshot or of radar frame K of a drive with the drive's radar profile."""
    x, profile, source = _frame(adc, drive, frame, reverse_channels, conjugate)
    if fmt is DspFormat.all:
        images = formats.compute_all(x, resolution=resolution, profile=profile)
        _save_all(out, images)
    else:
        images = {fmt.value: formats.compute_format(x, fmt.value, resolution=resolution, profile=profile)}
        radar_images.save_radar_image(out, images[fmt.value])
    if as_json:
        rep = {**source, "out": str(out), "images": {f: {"shape": list(img.image.shape), "peak": img.peak()}
                                                     for f, img in images.items()}}
        if fmt is not DspFormat.all:   # the single-format report keeps its flat keys
            img = images[fmt.value]
            rep.update({"format": img.format, "shape": list(img.image.shape), "peak": img.peak()})
        output.emit_json(rep)
        return
    for img in images.values():
        typer.echo(f"wrote {out}: {img.format} {img.image.shape[0]} x {img.image.shape[1]}, peak at {_where(img)}")
