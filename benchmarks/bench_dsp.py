"""Radar DSP speed on one core: img-fft and img-music per frame, and the vectorised MUSIC against
the straightforward per-range-bin loop of the same MUSIC (radar.music.music_loop), same process.

The measurement runs in a subprocess started with OMP/OPENBLAS/MKL_NUM_THREADS=1 (set before
numpy is imported; OPENBLAS_CORETYPE is left as the environment has it) and OpenCV limited to
one thread. The frame is radar.synthetic.demo_scene_adc: a guardrail through every range bin
plus ten car clusters, so nearly every one of the 380 range bins holds one to six sources.
Fast and baseline runs alternate, so machine load hits both alike.

Run alone: .venv/bin/python -m benchmarks.run --only bench_dsp --out /tmp/bench_dsp.md
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys

import cv2
import numpy as np

from benchmarks.common import median_time, row
from radar.fft import range_fft
from radar.formats import compute_all, compute_format, grids
from radar.music import music, music_loop
from radar.synthetic import demo_scene_adc, point_targets_adc

COMMAND = ".venv/bin/python -m benchmarks.run --only bench_dsp --out /tmp/bench_dsp.md"
TARGET_MS = 20.0
TARGET_RATIO = 10.0


def _alternating(fns: dict, rounds: int, repeats: int) -> dict:
    """Per fn: the median over rounds of median_time(fn, repeats), and (key + "_best") the
    quickest round's median, the fns taking turns so that machine load hits all alike."""
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            out[k].append(median_time(fn, repeats=repeats, warmup=1))
    res = {k: statistics.median(v) for k, v in out.items()}
    res.update({k + "_best": min(v) for k, v in out.items()})
    return res


def _worker(quick: bool) -> dict:
    cv2.setNumThreads(1)
    adc = demo_scene_adc(seed=0)
    sparse = point_targets_adc([20.0], [0.3], [1.0], noise_std=0.05, rng=np.random.default_rng(0))
    bev, polar = grids(0.25)
    y = range_fft(adc, polar.n_range)
    orders = np.bincount(music(y, polar).order, minlength=7).tolist()
    rounds, rep = (2, 3) if quick else (5, 7)

    t = _alternating({
        "img_music": lambda: compute_format(adc, "img-music"),
        "img_music_loop": lambda: compute_format(adc, "img-music", music_impl=music_loop),
    }, rounds, rep)
    t.update(_alternating({
        "music": lambda: music(y, polar),
        "music_loop": lambda: music_loop(y, polar),
    }, rounds, rep))
    t.update(_alternating({
        "img_fft": lambda: compute_format(adc, "img-fft"),
        "all4": lambda: compute_all(adc),
        "img_music_sparse": lambda: compute_format(sparse, "img-music"),
        "img_music_0125": lambda: compute_format(adc, "img-music", resolution=0.125),
    }, rounds, rep))
    t = {k: v * 1e3 for k, v in t.items()}
    t["load"] = os.getloadavg()[0]
    t["orders"] = orders
    t["threads"] = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                    "MKL_NUM_THREADS", "OPENBLAS_CORETYPE")}
    t["cv2_threads"] = cv2.getNumThreads()
    t["n_range"], t["n_azimuth"] = polar.shape
    return t


def run(quick: bool = False) -> dict:
    env = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        env[k] = "1"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cmd = [sys.executable, "-m", "benchmarks.bench_dsp", "--worker"] + (["--quick"] if quick else [])
    proc = subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"bench_dsp worker failed:\n{proc.stderr}")
    t = json.loads(proc.stdout.strip().splitlines()[-1])

    stage_ratio = t["music_loop"] / t["music"]
    e2e_ratio = t["img_music_loop"] / t["img_music"]
    rows = [
        row("img-music, one frame, 0.25 m/px (160 x 320)", t["img_music"], "ms",
            t["img_music_loop"], "same pipeline with music_loop"),
        row("img-music throughput", 1e3 / t["img_music"], "frames/s",
            1e3 / t["img_music_loop"], "with music_loop", higher_is_better=True),
        row(f"MUSIC stage alone ({t['n_range']} range bins x {t['n_azimuth']} columns)", t["music"], "ms",
            t["music_loop"], "music_loop, per-range-bin loop"),
        row("img-fft, one frame, 0.25 m/px", t["img_fft"], "ms"),
        row("img-fft throughput", 1e3 / t["img_fft"], "frames/s", higher_is_better=True),
        row("all four formats (compute_all, shared FFT and MUSIC)", t["all4"], "ms"),
        row("img-music, sparse frame (one scatterer)", t["img_music_sparse"], "ms"),
        row("img-music, 0.125 m/px (320 x 640)", t["img_music_0125"], "ms"),
    ]
    ok_ms = "met" if t["img_music"] <= TARGET_MS else "NOT met"
    ok_ratio = "met" if stage_ratio >= TARGET_RATIO else "NOT met"
    notes = (f"One core (threads: {t['threads']}, OpenCV threads {t['cv2_threads']}). Frame: "
             f"radar.synthetic.demo_scene_adc(seed=0), MDL orders per range bin (0..6): {t['orders']}. "
             f"Targets: img-music <= {TARGET_MS:.0f} ms per frame ({ok_ms}: {t['img_music']:.1f} ms); "
             f"MUSIC >= {TARGET_RATIO:.0f}x faster than the per-bin loop ({ok_ratio}: "
             f"{stage_ratio:.1f}x for the MUSIC stage, {e2e_ratio:.1f}x end to end for img-music). "
             f"Quickest round: img-music {t['img_music_best']:.1f} ms vs {t['img_music_loop_best']:.1f} ms "
             f"with the loop; MUSIC {t['music_best']:.1f} ms vs {t['music_loop_best']:.1f} ms "
             f"({t['music_loop_best'] / t['music_best']:.1f}x); img-fft {t['img_fft_best']:.2f} ms. "
             f"Load average at the end: {t['load']:.1f} on {os.cpu_count()} cores. "
             "The vectorised MUSIC's cost is dominated by one batched LAPACK eigvalsh of the 380 "
             "real 16 x 16 covariances (see docs/radar-dsp.md).")
    return {"title": "Radar DSP (radar/): img-fft and img-music per frame", "command": COMMAND,
            "rows": rows, "notes": notes}


if __name__ == "__main__":
    if "--worker" in sys.argv:
        print(json.dumps(_worker("--quick" in sys.argv)))
    else:
        res = run(quick="--quick" in sys.argv)
        for r in res["rows"]:
            print(r)
        print(res["notes"])
