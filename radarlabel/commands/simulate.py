"""`radarlabel simulate`: write a synthetic drive folder (radar ADC, LiDAR, calibration, truth)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import typer

from radarlabel.app import app
from radarlabel.lazy import lazy_import
from radarlabel.new_outputs import new_outputs
from radarlabel.options import JSON_OPTION, Scene

sim_simulate = lazy_import("sim.simulate")
output = lazy_import("radarlabel.output")


@app.command("simulate")
def simulate(out: Path = typer.Option(..., "--out", help="Drive folder to write (must be empty, or --overwrite)."),
             seconds: float = typer.Option(..., "--seconds", help="Length of the drive in seconds (50 radar "
                                           "frames and 10 LiDAR sweeps per second)."),
             scene: Scene = typer.Option(Scene.mixed, "--scene", help="Scene type; `mixed` follows the paper's "
                                         "shares 22/47/22/7/2 %."),
             seed: int = typer.Option(0, "--seed", help="Seed: the same seed gives identical files."),
             rig: Optional[str] = typer.Option(None, "--rig", help="Rig id (true mounts and radar artefacts); "
                                               "default: one rig per seed."),
             lidar_start_deg: float = typer.Option(45.0, "--lidar-start-deg", help="LiDAR scan start azimuth "
                                                   "(LiDAR frame, CCW from forward); the default lies inside the "
                                                   "radar's field of view."),
             calib_seconds: float = typer.Option(2.5, "--calib-seconds", help="Length of the calibration "
                                                 "sequence."),
             radar_profile: str = typer.Option("paper", "--radar-profile", help="Radar to simulate: `paper` (the "
                                               "paper's 1024-sample 32-RX corner radar) or `awr1843boost` (TI "
                                               "AWR1843BOOST, TDM-MIMO TX0/TX2 x 4 RX, 16 loops, 256 samples; "
                                               "sim/profiles/awr1843boost.cfg)."),
             overwrite: bool = typer.Option(False, "--overwrite", help="Replace a drive already in --out."),
             as_json: bool = JSON_OPTION) -> None:
    """Simulate a drive: FMCW radar ADC (every chirp) at 50 Hz, a 64-beam LiDAR at 10 Hz on its own clock, a
    calibration sequence with corner reflectors, and the truth (docs/sim.md, docs/drive-format.md)."""
    if not (calib_seconds >= 0.2 and math.isfinite(calib_seconds)):
        raise ValueError(f"--calib-seconds must be at least 0.2, got {calib_seconds}")
    if not math.isfinite(lidar_start_deg):
        raise ValueError(f"--lidar-start-deg must be a finite angle in degrees, got {lidar_start_deg}")
    options = sim_simulate.SimOptions(seconds=seconds, scene=scene.value, seed=seed, rig_id=rig,
                                      lidar_start_azimuth=math.radians(lidar_start_deg),
                                      calib_seconds=calib_seconds, overwrite=overwrite, progress=True,
                                      radar_profile=radar_profile)
    # A failed simulate leaves no new empty folder; a partial drive (no drive.json: never marked
    # complete) stays, as tests/test_faults.py's full-disk test expects.
    with new_outputs(out, keep_filled=True):
        res = sim_simulate.simulate_drive(out, options)
    if as_json:
        output.emit_json(res)
        return
    typer.echo(f"wrote {res['drive']}: {res['scene']} drive of {res['seconds']:g} s ({res['radar_frames']} radar "
               f"frames, {res['lidar_sweeps']} LiDAR sweeps) + calibration, rig {res['rig_id']}, "
               f"{res['wall_s']:.1f} s wall, {res['clipped_samples']} clipped ADC samples")
