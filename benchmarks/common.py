"""Shared timing helpers for benchmarks: medians over repeats, ratios against a same-run baseline."""
from __future__ import annotations

import importlib
import resource
import statistics
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Callable, Hashable, TypeVar

K = TypeVar("K", bound=Hashable)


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


def interleaved_medians(fns: dict[K, Callable[[], object]], repeats: dict[K, int] | int,
                        warmup: int = 1) -> dict[K, float]:
    """Median wall time (s) of each fn, with the calls of all fns interleaved over the run.

    Each fn's calls are spread evenly over one shared timeline (a fn with 3 repeats runs at the
    start, middle and end, between the calls of one with 41), so a change of machine load during
    the run hits the baseline and the candidate alike. `warmup` discarded calls of each fn first.
    """
    reps = {k: (repeats if isinstance(repeats, int) else repeats[k]) for k in fns}
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    slots = sorted(((i + 0.5) / reps[k], j, k) for j, k in enumerate(fns) for i in range(reps[k]))
    times: dict[K, list[float]] = {k: [] for k in fns}
    for _pos, _j, k in slots:
        t0 = time.perf_counter()
        fns[k]()
        times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (0..100) of values, linear between order statistics."""
    if not values:
        raise ValueError("percentile of no values")
    s = sorted(values)
    pos = (len(s) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def peak_rss_kb() -> int:
    """Peak resident set of this process in KiB.

    VmHWM from /proc (Linux) is reset by exec; ru_maxrss is not (a child started by a big parent
    inherits the parent's peak), so getrusage is only the fallback.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


# ----------------------------------------------------------------------------- PostgreSQL
def tests_module(name: str) -> ModuleType:
    """A module of tests/ (test support: the throwaway PostgreSQL cluster, the headless client)."""
    tests = str(Path(__file__).resolve().parent.parent / "tests")
    if tests not in sys.path:
        sys.path.insert(0, tests)
    return importlib.import_module(name)


def postgres_url() -> str:
    """The admin URL of a PostgreSQL server for the benchmarks: RADARLABEL_TEST_PG_URL when set, else
    the throwaway loopback cluster of tests/pg_server.py (started on first use, stopped at exit).
    Raises RuntimeError saying why when there is none (RADARLABEL_TEST_PG=0, no binaries)."""
    pg_server = tests_module("pg_server")
    try:
        url = pg_server.url()
    except pg_server.PgUnavailable as exc:
        raise RuntimeError(str(exc)) from None
    if url is None:
        raise RuntimeError(f"PostgreSQL switched off ({pg_server.OPT_OUT_ENV}=0)")
    return url


def pg_create_database(prefix: str, template: str | None = None) -> str:
    """A new database on postgres_url()'s server (a copy of `template` when given); its URL."""
    postgres_url()
    return tests_module("db_fixtures").pg_create_database(template, prefix=prefix)


def pg_drop_database(url: str) -> None:
    tests_module("db_fixtures").pg_drop_database(url)


def pg_is_throwaway() -> bool:
    """Whether postgres_url() is the throwaway cluster this process started (not a given server)."""
    return tests_module("pg_server")._cluster is not None
