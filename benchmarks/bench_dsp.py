"""Radar DSP speed on one core: img-fft and img-music per frame, and the vectorised MUSIC against
the straightforward per-range-bin loop of the same MUSIC (radar.music.music_loop), same process.

The measurement runs in a subprocess started with OMP/OPENBLAS/MKL_NUM_THREADS=1 (set before
numpy is imported; OPENBLAS_CORETYPE is left as the environment has it) and OpenCV limited to
one thread. Two radars:
- the paper's (32 elements, L = 16, cap 6): radar.synthetic.demo_scene_adc, a guardrail through
  every range bin plus ten car clusters, so nearly every one of the 380 range bins holds one to
  six sources;
- an AWR1843BOOST TDM-MIMO profile (TX0 then TX2: 8 azimuth elements, L = 4, cap 2; 256
  samples at 10 Msps, 25 MHz/us, 16 loops): a cube of the same kind of scene (guardrail plus
  cars, moving cars Doppler-shifted), written straight from the ADC convention. Its MUSIC
  baseline is music_loop on the same virtual range spectrum.
Targets (the issue's): the MUSIC stage at least 10x the per-bin loop, and img-music end to end
at most 0.1x the loop's MUSIC stage alone, for both radars. Fast and baseline runs alternate, so
machine load hits both alike.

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
from radar.music import MusicConfig, music, music_loop
from radar.profile import RadarProfile, VirtualElement, board_array
from radar.synthetic import demo_scene_adc, point_targets_adc
from radar.virtual_array import virtual_range_spectrum

COMMAND = ".venv/bin/python -m benchmarks.run --only bench_dsp --out /tmp/bench_dsp.md"
TARGET_MS = 20.0      # the earlier 50 Hz budget for the paper radar's img-music
TARGET_RATIO = 10.0   # MUSIC stage vs music_loop, and music_loop's stage vs img-music end to end
C = 299_792_458.0


def awr_profile() -> RadarProfile:
    """AWR1843BOOST TDM-MIMO: TX0 then TX2 (8 azimuth elements), 256 samples, 10 Msps, 25 MHz/us."""
    els = tuple(VirtualElement(int(e["tx"]), int(e["rx"]), float(e["p_y"]), float(e["p_z"]))
                for e in board_array("awr1843boost")["elements"] if e["tx"] in (0, 2))
    return RadarProfile(name="awr1843boost-tdm", samples_per_chirp=256, sample_rate_hz=10e6, slope_hz_per_s=25e12,
                        start_freq_hz=77e9, frame_period_s=0.05, tx_order=(0, 2), n_loops=16, n_rx=4,
                        chirp_period_s=67e-6, elements=els)


def awr_scene_cube(prof: RadarProfile, seed: int = 0, noise_std: float = 0.05) -> np.ndarray:
    """(loops, slots, rx, samples) complex64 of demo_scene_adc's kind of scene for `prof`: a guardrail
    at y = +3 m (a scatterer every 0.45 m to 56 m) and ten six-scatterer cars, some moving
    (+-10 m/s), amplitudes as 1/r^2, random phases, circular white noise."""
    rng = np.random.default_rng(seed)
    xs = np.arange(2.0, 56.0, 0.45)
    r, az, v = list(np.hypot(xs, 3.0)), list(np.arctan2(3.0, xs)), [0.0] * len(xs)
    amp = [0.3] * len(xs)
    for _ in range(10):
        cx, cy, speed = rng.uniform(3.0, 45.0), rng.uniform(-35.0, 35.0), rng.uniform(-10.0, 10.0)
        x, y = cx + rng.uniform(-2.3, 2.3, 6), cy + rng.uniform(-1.0, 1.0, 6)
        r += list(np.hypot(x, y))
        az += list(np.arctan2(y, x))
        v += [speed] * 6
        amp += list(rng.uniform(0.3, 2.0, 6))
    rr, phi, vv = np.array(r), np.array(az), np.array(v)
    a = np.array(amp) * (10.0 / rr) ** 2 * np.exp(2j * np.pi * rng.uniform(size=rr.size))
    n = np.arange(prof.samples_per_chirp)
    cube = np.zeros((prof.n_loops, len(prof.tx_order), prof.n_rx, prof.samples_per_chirp), np.complex128)
    for loop in range(prof.n_loops):
        for slot, tx in enumerate(prof.tx_order):
            rt = rr + vv * prof.chirp_index(loop, slot) * prof.chirp_period_s
            beat = 2.0 * prof.slope_hz_per_s * rt / C
            fast = np.exp(2j * np.pi * np.outer(n, beat) / prof.sample_rate_hz) \
                * (a * np.exp(4j * np.pi * rt / prof.wavelength_m))[None, :]
            for e in prof.elements:
                if e.tx == tx:
                    cube[loop, slot, e.rx] += fast @ np.exp(1j * np.pi * e.p_y * np.sin(phi))
    cube += (noise_std / np.sqrt(2.0)) * (rng.standard_normal(cube.shape) + 1j * rng.standard_normal(cube.shape))
    return cube.astype(np.complex64)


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
    prof = awr_profile()
    cube = awr_scene_cube(prof)
    _, polar8 = grids(0.25, prof)
    y8 = virtual_range_spectrum(cube, prof, polar8.n_range)
    cfg8 = MusicConfig.for_elements(prof.n_azimuth)
    music(y8, polar8, cfg8)   # compiles (or loads) the numba kernels before any timing
    orders = np.bincount(music(y, polar).order, minlength=7).tolist()
    orders8 = np.bincount(music(y8, polar8, cfg8).order, minlength=cfg8.max_order + 1).tolist()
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
    t.update(_alternating({
        "img_music8": lambda: compute_format(cube, "img-music", profile=prof),
        "img_music8_loop": lambda: compute_format(cube, "img-music", profile=prof, music_impl=music_loop),
        "music8": lambda: music(y8, polar8, cfg8),
        "music8_loop": lambda: music_loop(y8, polar8, cfg8),
        "img_fft8": lambda: compute_format(cube, "img-fft", profile=prof),
    }, rounds, rep))
    t = {k: v * 1e3 for k, v in t.items()}
    t["load"] = os.getloadavg()[0]
    t["orders"], t["orders8"] = orders, orders8
    t["threads"] = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                    "MKL_NUM_THREADS", "OPENBLAS_CORETYPE")}
    t["cv2_threads"] = cv2.getNumThreads()
    t["n_range"], t["n_azimuth"] = polar.shape
    t["n_range8"] = polar8.n_range
    t["L8"], t["cap8"] = cfg8.subarray, cfg8.max_order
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

    rows = [
        row("img-music, one frame, 0.25 m/px (160 x 320)", t["img_music"], "ms",
            t["img_music_loop"], "same pipeline with music_loop"),
        row("img-music throughput", 1e3 / t["img_music"], "frames/s",
            1e3 / t["img_music_loop"], "with music_loop", higher_is_better=True),
        row(f"MUSIC stage alone ({t['n_range']} range bins x {t['n_azimuth']} columns, L = 16)", t["music"], "ms",
            t["music_loop"], "music_loop, per-range-bin loop"),
        row("img-music end to end vs the loop's MUSIC stage alone", t["img_music"], "ms",
            t["music_loop"], "music_loop stage"),
        row("img-fft, one frame, 0.25 m/px", t["img_fft"], "ms"),
        row("img-fft throughput", 1e3 / t["img_fft"], "frames/s", higher_is_better=True),
        row("all four formats (compute_all, shared FFT and MUSIC)", t["all4"], "ms"),
        row("img-music, sparse frame (one scatterer)", t["img_music_sparse"], "ms"),
        row("img-music, 0.125 m/px (320 x 640)", t["img_music_0125"], "ms"),
        row("8 elements (AWR1843BOOST TX0+TX2, 16 loops): img-music, 0.25 m/px", t["img_music8"], "ms",
            t["img_music8_loop"], "same pipeline with music_loop"),
        row(f"8 elements: MUSIC stage alone ({t['n_range8']} range bins x {t['n_azimuth']} columns, "
            f"L = {t['L8']})", t["music8"], "ms", t["music8_loop"], "music_loop on the same virtual spectrum"),
        row("8 elements: img-music end to end vs the loop's MUSIC stage alone", t["img_music8"], "ms",
            t["music8_loop"], "music_loop stage"),
        row("8 elements: img-fft, 0.25 m/px", t["img_fft8"], "ms"),
    ]

    def verdict(ok: bool) -> str:
        return "met" if ok else "NOT met"

    checks = []
    for tag, m, ml, img in (("paper radar (32 elements)", "music", "music_loop", "img_music"),
                            ("8 elements", "music8", "music8_loop", "img_music8")):
        stage, e2e = t[ml] / t[m], t[ml] / t[img]
        checks.append(f"{tag}: MUSIC stage {stage:.1f}x the loop ({verdict(stage >= TARGET_RATIO)}, target >= "
                      f"{TARGET_RATIO:.0f}x); img-music {t[img]:.1f} ms = {1 / e2e:.3f}x the loop's MUSIC stage "
                      f"of {t[ml]:.1f} ms ({verdict(e2e >= TARGET_RATIO)}, target <= {1 / TARGET_RATIO:.1f}x)")
    notes = (f"One core (threads: {t['threads']}, OpenCV threads {t['cv2_threads']}). Frames: "
             f"radar.synthetic.demo_scene_adc(seed=0), MDL orders per range bin (0..6): {t['orders']}; "
             f"8 elements: bench_dsp.awr_scene_cube(seed=0), MUSIC L = {t['L8']}, cap {t['cap8']}, orders "
             f"{t['orders8']}. Targets: " + "; ".join(checks) + ". "
             f"Paper radar img-music <= {TARGET_MS:.0f} ms per frame: {verdict(t['img_music'] <= TARGET_MS)} "
             f"({t['img_music']:.1f} ms). "
             f"Quickest round: img-music {t['img_music_best']:.1f} ms vs {t['img_music_loop_best']:.1f} ms "
             f"with the loop; MUSIC {t['music_best']:.1f} ms vs {t['music_loop_best']:.1f} ms "
             f"({t['music_loop_best'] / t['music_best']:.1f}x); 8 elements: MUSIC {t['music8_best']:.2f} ms vs "
             f"{t['music8_loop_best']:.1f} ms ({t['music8_loop_best'] / t['music8_best']:.1f}x), img-music "
             f"{t['img_music8_best']:.1f} ms, img-fft {t['img_fft8_best']:.1f} ms; paper img-fft "
             f"{t['img_fft_best']:.2f} ms. Load average at the end: {t['load']:.1f} on {os.cpu_count()} cores. "
             "The vectorised MUSIC's eigenvalues come from compiled kernels (radar/smalleig.py, numba) that "
             "run all range bins in lockstep; see docs/radar-dsp.md.")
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
