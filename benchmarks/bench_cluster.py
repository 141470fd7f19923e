"""`build` and `autolabel` on the executor back ends (docs/cluster.md): in this process, Dask
`local:1` and Dask `local:2`, over the same frames in the same run.

Data: two simulated mixed drives of 30 s (seeds 4411 and 4412, 60 frames each at 2 Hz: 120
frames), cached under RADARLABEL_BENCH_CACHE (default /tmp/radarlabel-bench/cluster). Each build
goes into a fresh DB and data folder; each auto-labelling run relabels every frame of the DB the
in-process build made (`redo`). Throughput is frames / (wall time - the cluster's start-up), the
start-up is reported apart. With RADARLABEL_BENCH_ROUNDS > 1 (default 1: a round is about ten
minutes here) the settings alternate over the rounds, so machine load hits each.

Also measured: the scheduling overhead per task (no-op tasks through the executor on local:2),
and the single writer's commit rate (the client's time in DB writes per committed frame), which
give the projection in docs/cluster.md.

Run alone: .venv/bin/python -m benchmarks.run --only bench_cluster --out /tmp/bench_cluster.md
"""
from __future__ import annotations

import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from autolabel.label_runner import run_autolabel
from autolabel.runner import run_build
from benchmarks.common import row
from cluster.executor import open_executor
from cluster.spec import ClusterSpec
from sim.simulate import SimOptions, simulate_drive

COMMAND = ".venv/bin/python -m benchmarks.run --only bench_cluster --out /tmp/bench_cluster.md"
SEEDS = (4411, 4412)
SETTINGS = {"in-process": ClusterSpec("in-process"), "local:1": ClusterSpec("local", 1),
            "local:2": ClusterSpec("local", 2)}


def _cache() -> Path:
    return Path(os.environ.get("RADARLABEL_BENCH_CACHE", "/tmp/radarlabel-bench")) / "cluster"


def _drives(seconds: float) -> list[Path]:
    out = []
    for seed in SEEDS:
        d = _cache() / f"mixed-{seed}-{seconds:g}s"
        if not (d / "READY").is_file():
            if d.exists():
                shutil.rmtree(d)
            simulate_drive(d, SimOptions(seconds=seconds, scene="mixed", seed=seed, progress=False))
            (d / "READY").write_text("ok\n")
        out.append(d)
    return out


def _noop(i: int) -> int:
    return i


def _task_overhead(n_tasks: int) -> tuple[float, float]:
    """(seconds per no-op task, wall / tasks) on local:2, start-up excluded."""
    with open_executor(SETTINGS["local:2"]) as ex:
        for i in range(20):                      # warm the workers' connections
            ex.submit(_noop, i)
        list(ex.completed())
        t0 = time.perf_counter()
        for i in range(n_tasks):
            ex.submit(_noop, i)
        n = sum(1 for _ in ex.completed())
        wall = time.perf_counter() - t0
    return wall / n, wall


def run(quick: bool = False) -> dict:
    seconds = 6.0 if quick else 30.0
    drives = _drives(seconds)
    rounds = int(os.environ.get("RADARLABEL_BENCH_ROUNDS", "1"))
    build: dict[str, list[dict]] = {k: [] for k in SETTINGS}
    label: dict[str, list[dict]] = {k: [] for k in SETTINGS}
    load0 = os.getloadavg()[0]
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-cluster-") as tmp:
        root = Path(tmp)
        labelled_db = None
        for r in range(rounds):
            order = list(SETTINGS) if r % 2 == 0 else list(reversed(SETTINGS))
            for name in order:
                sub = root / f"r{r}-{name}"
                rep = run_build([str(d) for d in drives], str(sub / "db.sqlite"), sub / "data", cluster=SETTINGS[name],
                                progress=False, import_truth=False)
                assert rep["failed"] == 0, rep
                build[name].append(rep)
                if name == "in-process" and labelled_db is None:
                    labelled_db = sub / "db.sqlite"
                else:
                    shutil.rmtree(sub)
            assert labelled_db is not None
            for name in order:
                label[name].append(run_autolabel(str(labelled_db), cluster=SETTINGS[name], progress=False, redo=True))
        per_task, _ = _task_overhead(100 if quick else 400)

    def rate(reps: list[dict], key: str) -> float:
        return statistics.median(r[key] / (r["wall_s"] - r["cluster_startup_s"]) for r in reps)

    b = {k: rate(v, "frames_built") for k, v in build.items()}
    a = {k: rate(v, "labelled") for k, v in label.items()}
    n_frames = build["in-process"][0]["frames_built"]
    startup = {k: statistics.median(r["cluster_startup_s"] for r in build[k] + label[k])
               for k in ("local:1", "local:2")}
    build_commit = statistics.median(r["frames_committed"] / r["commit_s"] for v in build.values() for r in v)
    label_commit = statistics.median(r["labelled"] / r["commit_s"] for v in label.values() for r in v)
    rows = [
        row(f"`build`, {n_frames} frames, Dask local:2", b["local:2"], "frames/s", b["local:1"], "Dask local:1",
            higher_is_better=True),
        row(f"`build`, {n_frames} frames, Dask local:1", b["local:1"], "frames/s", b["in-process"],
            "in this process", higher_is_better=True),
        row(f"`autolabel`, {n_frames} frames, Dask local:2", a["local:2"], "frames/s", a["local:1"], "Dask local:1",
            higher_is_better=True),
        row(f"`autolabel`, {n_frames} frames, Dask local:1", a["local:1"], "frames/s", a["in-process"],
            "in this process", higher_is_better=True),
        row("cluster start-up, local:1 (workers import the stage's modules)", startup["local:1"], "s"),
        row("cluster start-up, local:2", startup["local:2"], "s"),
        row("scheduling overhead per task (no-op tasks, local:2)", 1e3 * per_task, "ms"),
        row("single writer: `build` frame rows committed", build_commit, "frames/s"),
        row("single writer: `autolabel` frames committed (boxes + mark)", label_commit, "frames/s"),
    ]
    notes = (f"Drives: simulated mixed, seeds {SEEDS}, {seconds:g} s each, built at 2 Hz ({n_frames} frames); "
             f"{rounds} round(s) per setting, alternating, median. Throughput excludes the cluster's start-up "
             f"(reported apart); `build` tasks are one plan per drive and batches of 4 frames, `autolabel` "
             f"tasks batches of 6 frames. Every setting computes on one thread per process (the auto-labeller "
             f"sets torch to 1 thread; the DSP is single-threaded). Writer rates are the client's time inside "
             f"DB transactions (SQLite, WAL, synchronous=FULL). Load average when the benchmark started: "
             f"{load0:.1f} on {os.cpu_count()} cores. Whole bench took {time.perf_counter() - t_all:.0f} s.")
    return {"title": "Past one machine: build and autolabel on Dask", "command": COMMAND, "rows": rows,
            "notes": notes, "raw": {"build": b, "autolabel": a, "startup": startup, "per_task_s": per_task,
                                    "build_commit_fps": build_commit, "label_commit_fps": label_commit}}
