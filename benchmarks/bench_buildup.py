"""Dataset buildup speed: frames per second of `radarlabel build` in one process.

A short simulated drive (cached under RADARLABEL_BENCH_CACHE, default /tmp/radarlabel-bench) is
hard-linked into 2 copies, and the build of both runs in this process into fresh databases:
frames/s of the whole build (validation, calibration, sync, arrays, DB). The build on Dask
workers is measured by bench_cluster. A second pair of rows isolates
the per-frame stage (radar formats + re-packed sweep + files): compute_all's shared range FFT,
azimuth DFT and MUSIC against four separate compute_format calls.

Run alone: .venv/bin/python -m benchmarks.run --only bench_buildup --out /tmp/bench_buildup.md
"""
from __future__ import annotations

import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from autolabel.inputs import open_inputs
from autolabel.runner import run_build
from benchmarks.common import median_time, row
from radar.formats import FORMATS, compute_all, compute_format
from sim.simulate import SimOptions, simulate_drive

COMMAND = ".venv/bin/python -m benchmarks.run --only bench_buildup --out /tmp/bench_buildup.md"


def _cache() -> Path:
    return Path(os.environ.get("RADARLABEL_BENCH_CACHE", "/tmp/radarlabel-bench")) / "buildup"


def _drive(seconds: float) -> Path:
    d = _cache() / f"local-{seconds:g}s"
    if not (d / "drive.json").is_file():
        if d.exists():
            shutil.rmtree(d)
        d.parent.mkdir(parents=True, exist_ok=True)
        simulate_drive(d, SimOptions(seconds=seconds, scene="local", seed=21, calib_seconds=1.0, progress=False))
    return d


def _copies(src: Path, root: Path, n: int) -> list[Path]:
    out = []
    for i in range(n):
        dst = root / f"drive{i}"
        shutil.copytree(src, dst, copy_function=os.link)
        out.append(dst)
    return out


def _build(paths: list[Path], root: Path) -> tuple[float, int]:
    db = root / "build.sqlite"
    t0 = time.perf_counter()
    rep = run_build([str(p) for p in paths], str(db), root / "data", progress=False, import_truth=False)
    wall = time.perf_counter() - t0
    assert rep["failed"] == 0, rep
    return wall, rep["frames_built"]


def run(quick: bool = False) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    seconds = 3.0 if quick else 6.0
    src = _drive(seconds)
    n = 2
    rows = []
    rounds = 1 if quick else 2
    rate: list[float] = []
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-buildup-") as tmp:
        root = Path(tmp)
        paths = _copies(src, root, n)
        for r in range(rounds):
            sub = root / f"r{r}"
            sub.mkdir(exist_ok=True)
            wall, frames = _build(paths, sub)
            rate.append(frames / wall)
            shutil.rmtree(sub)
    rows.append(row(f"build, in this process ({n} drives, whole pipeline)", statistics.median(rate), "frames/s"))
    # Per-frame radar stage: shared intermediate results against four separate formats.
    inp = open_inputs(src)
    adc = inp.drive.read_radar(10)
    prof = inp.drive.radar_profile
    rep = 3 if quick else 7
    shared = median_time(lambda: compute_all(adc, profile=prof), repeats=rep)
    separate = median_time(lambda: [compute_format(adc, f, profile=prof) for f in FORMATS], repeats=rep)
    rows.append(row("four radar formats of one frame (compute_all, shared FFT/MUSIC)", shared * 1e3, "ms",
                    separate * 1e3, "four separate compute_format calls"))
    notes = (f"Drive: simulated local scene, {seconds:g} s + 1 s calibration, seed 21, built at 2 Hz "
             f"({int(round(2 * seconds))} frames per drive), {rounds} round(s), median. "
             "The build figures include validation of every file, calibration, clock sync, pairing, the four "
             "radar formats and the sweep of each frame, atomic writes and the DB commits. "
             f"Load average when the benchmark started: {load0:.1f} on {os.cpu_count()} cores.")
    return {"title": "Dataset buildup (radarlabel build)", "command": COMMAND, "rows": rows, "notes": notes}
