"""Compile the numba kernels of MUSIC once, at install time, so no user command pays for it.

A fresh checkout has no numba cache: the first MUSIC call then spends tens of seconds compiling
(radar/smalleig.py, the covariance kernel in radar/music.py) before its first frame. This runs
one small frame through `music`, which compiles every kernel with the argument types the
pipeline uses and writes the cache next to the sources. `scripts/install.sh` runs it.

    python -m radar.warm_up
"""
from __future__ import annotations

import sys
import time

from radar.fft import range_fft
from radar.formats import grids
from radar.music import music
from radar.synthetic import demo_scene_adc


def warm_up() -> float:
    """Run MUSIC on one synthetic frame; the seconds it took (compiling, or loading the cache)."""
    t0 = time.perf_counter()
    polar = grids(0.25)[1]
    music(range_fft(demo_scene_adc(1, noise_std=0.05), polar.n_range), polar)
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"radar.warm_up: MUSIC kernels ready in {warm_up():.1f} s", file=sys.stderr)
