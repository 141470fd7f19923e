"""Shared timing helpers for benchmarks: medians over repeats, ratios against a same-run baseline."""
from __future__ import annotations

import statistics
import time
from typing import Callable


def median_time(fn: Callable[[], object], repeats: int = 7, warmup: int = 1) -> float:
    """Median wall time of fn() in seconds over `repeats` runs after `warmup` discarded runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def row(what: str, value: float, unit: str, baseline: float | None = None,
        baseline_what: str = "", higher_is_better: bool = False) -> dict:
    """One table row. ratio = how many times better than the baseline (>1 means better)."""
    ratio = None
    if baseline is not None and value:
        ratio = (value / baseline) if higher_is_better else (baseline / value)
    return {"what": what, "value": value, "unit": unit, "baseline": baseline,
            "baseline_what": baseline_what, "ratio": ratio}
