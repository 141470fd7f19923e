"""Simulation speed: simulated seconds per wall second on one core, per scene type, with the
breakdown radar vs LiDAR vs the rest, and the radar ADC synthesis against a per-scatterer loop
of the same formula measured in the same run.

Each scene runs in a child process with every BLAS/OpenMP thread variable set to 1 (the
parent has already imported numpy with its own thread pool).
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import row
from sim.radar_model import RadarModel, naive_synthesize
from sim.rig import Rig
from sim.scenes import build_drive
from sim.simulate import DRIVE_T0, SimOptions, simulate_drive

SCENES = ("highway", "local", "crossing", "parking-lot", "other", "mixed")
ONE_CORE = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                             "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")}


def _worker(scene: str, seconds: float, naive_frames: int) -> dict:
    seed = 11
    with tempfile.TemporaryDirectory() as tmp:
        res = simulate_drive(Path(tmp) / "d", SimOptions(seconds=seconds, scene=scene, seed=seed,
                                                         calib_seconds=0.2, progress=False))
    frames = res["radar_frames"] + res["calibration"]["radar_frames"]
    sweeps = res["lidar_sweeps"] + res["calibration"]["lidar_sweeps"]
    # ADC synthesis alone: the matrix product against the per-scatterer loop, same centres.
    rig = Rig.from_id(res["rig_id"])
    model = RadarModel(rig.T_ego_radar, rig.artefacts)
    world = build_drive(scene, seconds, seed, t_start=DRIVE_T0).world
    rng = np.random.default_rng(0)
    fast, slow, sizes = [], [], []
    for i in range(naive_frames):
        snap = world.snapshot(DRIVE_T0 + (i + 0.5) * seconds / naive_frames)
        sc, _ = model.scatterers(snap)
        a = model.amplitudes(sc, rng)
        r = sc.rng_m + sc.rdot * model.config.range_doppler_s
        sizes.append(len(sc))
        t0 = time.perf_counter()
        for _ in range(5):
            x = model.synthesize(r, sc.u, a, dtype=np.complex128)   # as frames are made
        fast.append((time.perf_counter() - t0) / 5)
        t0 = time.perf_counter()
        y = naive_synthesize(r, sc.u, a)
        slow.append(time.perf_counter() - t0)
        assert np.abs(x - y).max() <= 1e-3 * max(np.abs(y).max(), 1e-30)
    return {"scene": scene, "sim_s": seconds + 0.2, "wall_s": res["wall_s"],
            "radar_ms": 1e3 * res["radar_s"] / frames, "lidar_ms": 1e3 * res["lidar_s"] / sweeps,
            "other_s": res["wall_s"] - res["radar_s"] - res["lidar_s"],
            "synth_ms": 1e3 * statistics.median(fast), "naive_ms": 1e3 * statistics.median(slow),
            "scatterers": statistics.median(sizes)}


def _run_child(scene: str, seconds: float, naive_frames: int) -> dict:
    env = dict(os.environ, **ONE_CORE)
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-m", "benchmarks.bench_sim", "--worker", scene, str(seconds),
                          str(naive_frames)], cwd=root, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(quick: bool = False) -> dict:
    seconds = 2.0 if quick else 8.0
    naive_frames = 2 if quick else 5
    rows = []
    results = [_run_child(s, seconds, naive_frames) for s in SCENES]
    for r in results:
        rate = r["sim_s"] / r["wall_s"]
        rows.append(row(f"{r['scene']}: simulated seconds per wall second (one core)", rate, "sim-s/s",
                        baseline=0.5, baseline_what="budget: 2 s per simulated second", higher_is_better=True))
    for r in results:
        rows.append(row(f"{r['scene']}: radar frame (centres + ADC + noise + truth flags)", r["radar_ms"], "ms"))
        rows.append(row(f"{r['scene']}: LiDAR sweep (sim/lidar.py)", r["lidar_ms"], "ms"))
        rows.append(row(f"{r['scene']}: world, truth, files per simulated second",
                        r["other_s"] / r["sim_s"] * 1e3, "ms"))
    for r in results:
        rows.append(row(f"{r['scene']}: ADC synthesis (complex128), (1024 x S) @ (S x 32), S = {r['scatterers']:.0f}",
                        r["synth_ms"], "ms", baseline=r["naive_ms"],
                        baseline_what="per-scatterer loop of the same formula"))
    cmd = ".venv/bin/python -m benchmarks.run --only bench_sim" + (" --quick" if quick else "")
    notes = (f"Drives of {seconds:g} s plus a 0.2 s calibration sequence, seed 11, written to a temporary "
             "folder; the rate includes building the world (20 s of traffic pre-roll), the calibration "
             "sequence, the truth tables and the files. Radar and LiDAR times are per frame / sweep. "
             "The synthesis rows time only the ADC sum on the same scattering centres, median of "
             f"{naive_frames} frames.")
    return {"title": "Synthetic drives (sim/)", "command": cmd, "rows": rows, "notes": notes}


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--worker":
        print(json.dumps(_worker(sys.argv[2], float(sys.argv[3]), int(sys.argv[4]))))
    else:
        print(json.dumps(run(quick="--quick" in sys.argv), indent=1))
