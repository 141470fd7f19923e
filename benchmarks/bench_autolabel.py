"""Whole LiDAR auto-labelling of a frame (autolabel/run.py): frames/s on one core.

Data: a simulated mixed drive (seed 4401, not used for training, threshold or evaluation),
built with `radarlabel build` into a cached DB (RADARLABEL_BENCH_CACHE, default
/tmp/radarlabel-bench/autolabel). One frame's work: read its re-packed sweep and radar image,
the geometric detector (once = its 8 TTA sets), the learned BEV detector on the 8 TTA variants,
soft-NMS fusion of the 16 sets, the transform into the radar frame, the AUC filter, the stage
file and the DB write (one transaction).

Rows, each with a baseline from the same run:
- one core, in this process, median per frame with TTA batching (the sweep rasterised once,
  the 8 variants as pixel permutations in one forward pass) vs without (each variant's points
  transformed, rasterised and run alone, autolabel.tta.run_tta's path); both run the BEV
  network's prediction copy (detector.net_inference: BatchNorm folded, channels_last).
`autolabel` over many frames on Dask workers is measured by bench_cluster.
"""
from __future__ import annotations

import os
import shutil
import statistics
import time
from dataclasses import replace
from pathlib import Path

import torch

from autolabel.config import load_autolabel_config
from autolabel.label_runner import select_frames
from autolabel.run import label_frame, load_detectors
from benchmarks.common import row
from db.engine import head_revision, open_db, run_write
from db.ingest import replace_pending_auto_boxes
from radarlabel.cli import main
from sim.simulate import SimOptions, simulate_drive

SEED = 4401


def _cache() -> Path:
    return Path(os.environ.get("RADARLABEL_BENCH_CACHE", "/tmp/radarlabel-bench")) / "autolabel"


def _built(seconds: float) -> tuple[Path, Path]:
    """(db, data) of the benchmark drive, simulated and built once per cache."""
    root = _cache() / f"s{SEED}-{seconds:g}s-rev{head_revision()}"   # a schema change rebuilds it
    db, data, drive = root / "bench.db", root / "data", root / f"bench-{SEED}"
    if not (root / "READY").is_file():
        if root.exists():
            shutil.rmtree(root)
        root.mkdir(parents=True)
        simulate_drive(drive, SimOptions(seconds=seconds, scene="mixed", seed=SEED, progress=False))
        rc = main(["build", str(drive), "--db", str(db), "--data", str(data), "--workers", "1", "--json"])
        if rc != 0:
            raise RuntimeError("benchmark drive did not build")
        (root / "READY").write_text("ok\n")
    return db, data


def _per_frame(db: Path, cfg, frames, repeats: int) -> tuple[float, dict]:
    """Median seconds per frame (label + DB write) in this process, and median stage timings."""
    det = load_detectors(cfg)
    engine = open_db(str(db))
    try:
        label_frame(frames[0], det, cfg)                 # warm-up: first torch pass, open3d
        times: list[float] = []
        parts: dict[str, list[float]] = {}
        for _ in range(repeats):
            for fr in frames:
                t0 = time.perf_counter()
                res = label_frame(fr, det, cfg)
                t_label = time.perf_counter() - t0
                run_write(engine, replace_pending_auto_boxes, fr["id"], res.rows)
                times.append(time.perf_counter() - t0)
                # label_frame outside label_sweep: reading (checksums) and transforming the arrays, the stage file
                timings = {**res.timings, "read+stage": t_label - res.timings.get("total", 0.0)}
                for k, v in timings.items():
                    parts.setdefault(k, []).append(v)
    finally:
        engine.dispose()
    return statistics.median(times), {k: statistics.median(v) for k, v in parts.items()}


def run(quick: bool = False) -> dict:
    torch.set_num_threads(1)
    seconds = 10.0 if quick else 60.0
    db, _ = _built(seconds)
    cfg = load_autolabel_config()
    engine = open_db(str(db))
    try:
        frames = select_frames(engine, None, "bench")
    finally:
        engine.dispose()
    sample = frames[: (4 if quick else 10)]
    reps = 1 if quick else 2
    t_batched, parts = _per_frame(db, cfg, sample, reps)
    cfg_plain = replace(cfg, lidar_bev=replace(cfg.lidar_bev, batch_tta=False))
    t_plain, parts_plain = _per_frame(db, cfg_plain, sample, 1)
    cores = os.cpu_count() or 1
    load = os.getloadavg()[0]
    ms = {k: round(1e3 * v, 1) for k, v in parts.items()}
    rows = [
        row("whole auto-labelling of a frame, one core (TTA batched)", 1.0 / t_batched, "frames/s",
            1.0 / t_plain, "TTA not batched: 8 rasterisations + 8 forward passes", higher_is_better=True),
        row("median time per frame, one core (TTA batched)", 1e3 * t_batched, "ms", 1e3 * t_plain,
            "TTA not batched"),
    ]
    notes = (f"Drive: simulated mixed, seed {SEED}, {seconds:g} s, built at 2 Hz ({len(frames)} frames); "
             f"per-frame figures over {len(sample)} frames x {reps} repeat(s) after one warm-up frame. "
             f"Median stage times per frame (TTA batched, ms): {ms}; not batched: "
             f"BEV {1e3 * parts_plain.get('bev', float('nan')):.1f} ms. torch threads 1; "
             f"load average {load:.1f} on {cores} cores at the end (other jobs share the machine). "
             f"'read+stage' is label_frame outside label_sweep (reading and checksumming the arrays, "
             f"the point transform, the stage file). Before issue 15's changes (BENCHMARKS.md of 2026-12-14, "
             f"this machine): 2.9 frames/s, 344 ms per frame; stages check 24.0, geometric 93.7, bev 159.5, "
             f"fusion 4.5, filter 2.8, rows 4.1, total 282 ms. Goal (issue 15): >= 5 frames/s on one core.")
    return {"title": "LiDAR auto-labelling, whole frame", "command":
            ".venv/bin/python -m benchmarks.run --only bench_autolabel --out /tmp/bench_autolabel.md",
            "rows": rows, "notes": notes}
