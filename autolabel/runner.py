"""Running the buildup of many drives in parallel worker processes (`radarlabel build`).

Work units: one `plan` task per drive (validate, calibrate, sync, pair), then `frames` tasks of a
few frames each (compute and write the arrays, commit their rows). Every task opens its own DB
engine; SQLite's WAL mode, BEGIN IMMEDIATE and db.engine.run_write's retries serialise the short
write transactions. With one worker everything runs in this process.

Workers are forked from this process on Linux (before any other thread of ours runs: the pool is
started before the progress bar, and Python 3.11's pool launches all its workers before its
manager thread), so they start at once with every module already imported; elsewhere they are
spawned. Either way they are children of this process, and each asks the kernel (prctl
PR_SET_PDEATHSIG) to be killed with SIGKILL when its parent dies: a build killed with kill -9
leaves no orphaned worker. A worker that finds its parent already gone at start exits at once
(the race prctl cannot cover).
"""
from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from sqlalchemy.engine import Engine

# autolabel.buildup (and radar.formats with it) is imported here, before any fork, so that
# workers start at once.
from autolabel.buildup import BuildOptions, DrivePlan, build_frames, commit_frames, finish_drive, plan_drive
from autolabel.pairing import Pair
from autolabel.workers import init_worker_process, set_parent_death_signal
from db.engine import normalize_url, open_db
from store.progress import Progress

_ENGINES: dict[str, Engine] = {}


def _engine(url: str) -> Engine:
    eng = _ENGINES.get(url)
    if eng is None:
        eng = _ENGINES[url] = open_db(url)
    return eng


def _plan_task(path: str, url: str, data_root: str, options: BuildOptions) -> DrivePlan:
    return plan_drive(path, _engine(url), data_root, options)


def _frames_task(plan: DrivePlan, pairs: list[Pair], url: str) -> int:
    return commit_frames(_engine(url), plan, build_frames(plan, pairs))


def _truth_task(plan: DrivePlan, url: str) -> int | None:
    """Evaluation support: import simulator truth at the kept frames (only for simulated drives)."""
    if not (Path(plan.source) / "truth" / "meta.json").is_file():
        return None
    # The pipeline's modules load no simulator truth (tests/test_autolabel_run.py checks that
    # importing autolabel.run, which imports this module, leaves sim.truth out): truth import is
    # evaluation support, loaded only when a simulated drive's truth is imported.
    from autolabel.truth_import import import_truth

    return import_truth(_engine(url), plan.drive_id, plan.source)


@dataclass
class _DriveState:
    path: str
    plan: DrivePlan | None = None
    pending: int = 0
    built: int = 0
    errors: list[str] = field(default_factory=list)
    report: dict | None = None


def run_build(paths: list[str | Path], url: str, data_root: str | Path, options: BuildOptions | None = None,
              workers: int = 1, batch: int = 4, import_truth: bool = True, progress: bool = True,
              log: Callable[[str], None] | None = None) -> dict:
    """Build every drive; returns {"drives": [per-drive report], "frames_built", "wall_s", ...}.

    A drive that cannot be built is reported with its error and the others go on.
    """
    url = normalize_url(url)
    t0 = time.perf_counter()
    open_db(url, create=True).dispose()      # create the schema before any worker opens it
    data_root = str(Path(data_root).resolve())
    Path(data_root).mkdir(parents=True, exist_ok=True)
    states = _drive_states(paths)
    build = _Build(url, data_root, options or BuildOptions(), batch, import_truth, progress, log or (lambda m: None))
    todo_states = [st for st in states if st.report is None]
    if workers <= 1:
        build.run_here(todo_states)
    else:
        build.run_in_pool(todo_states, workers)
    if build.bar is not None:
        build.bar.close()
    reports = [st.report for st in states]
    return {"drives": reports, "db": url, "data": data_root,
            "built": sum(1 for r in reports if r and r.get("state") == "built"),
            "failed": sum(1 for r in reports if r and r.get("state") == "failed"),
            "frames_built": sum(int(r.get("frames_built", 0)) for r in reports if r),
            "frames": sum(int(r.get("frames", 0)) for r in reports if r),
            "workers": workers, "wall_s": time.perf_counter() - t0}


def _drive_states(paths: list[str | Path]) -> list[_DriveState]:
    """One state per argument; the same folder twice is built once (the repeat is 'skipped')."""
    states = [_DriveState(str(Path(p).resolve())) for p in paths]
    seen: dict[str, int] = {}
    for i, st in enumerate(states):
        if st.path in seen:
            st.report = {"drive": Path(st.path).name, "path": st.path, "state": "skipped",
                         "error": f"listed twice (same as argument {seen[st.path] + 1})"}
        seen.setdefault(st.path, i)
    return states


@dataclass
class _Build:
    """The build of several drives: plan each, build its frames in chunks, finish it."""

    url: str
    data_root: str
    options: BuildOptions
    batch: int
    import_truth: bool
    progress: bool
    say: Callable[[str], None]
    bar: Any = None

    def make_bar(self) -> None:
        if self.progress:
            self.bar = Progress("build", "frame")

    def planned(self, st: _DriveState, plan: DrivePlan) -> list[list[Pair]]:
        """Record a drive's plan; its work in chunks of `batch` frames."""
        st.plan = plan
        todo = plan.todo
        if self.bar is not None:
            self.bar.add_total(len(todo))
        return [todo[i:i + self.batch] for i in range(0, len(todo), self.batch)]

    def frames_done(self, st: _DriveState, chunk: list[Pair], built: int | None,
                    exc: BaseException | None) -> None:
        if exc is not None:
            st.errors.append(f"frames {chunk[0].index}..{chunk[-1].index}: {type(exc).__name__}: {exc}")
        else:
            st.built += int(built or 0)
        if self.bar is not None:
            self.bar.update(len(chunk))

    def failed(self, st: _DriveState, exc: BaseException) -> None:
        """A drive that could not be planned: reported with a one-line reason."""
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if not isinstance(exc, (ValueError, OSError, LookupError, RuntimeError)):
            msg = f"{type(exc).__name__}: {msg}"
        st.report = {"drive": Path(st.path).name, "path": st.path, "state": "failed", "error": msg}
        self.say(_line(st.report))

    def finish(self, st: _DriveState) -> None:
        """Mark the drive built or failed and, for a simulated one, import its truth."""
        assert st.plan is not None
        try:
            st.report = finish_drive(_engine(self.url), st.plan, st.built, st.errors)
            if self.import_truth and not st.errors:
                n = _truth_task(st.plan, self.url)
                if n is not None:
                    st.report["truth_boxes"] = n
        except Exception as exc:  # noqa: BLE001 - the drive is reported failed, the others go on
            st.report = {**st.plan.summary, "state": "failed", "error": f"{type(exc).__name__}: {exc}"}
        self.say(_line(st.report))

    def run_here(self, states: list[_DriveState]) -> None:
        """Every drive in this process, one after the other."""
        self.make_bar()
        for st in states:
            try:
                plan = _plan_task(st.path, self.url, self.data_root, self.options)
            except Exception as exc:  # noqa: BLE001 - reported, the other drives go on
                self.failed(st, exc)
                continue
            for chunk in self.planned(st, plan):
                try:
                    built, err = _frames_task(plan, chunk, self.url), None
                except Exception as exc:  # noqa: BLE001 - a failed chunk is reported, the rest goes on
                    built, err = None, exc
                self.frames_done(st, chunk, built, err)
            self.finish(st)

    def run_in_pool(self, states: list[_DriveState], workers: int) -> None:
        """Plans and frame chunks as tasks of forked (or spawned) worker processes."""
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")   # one thread per worker: the workers are the parallelism
        method = "fork" if sys.platform.startswith("linux") else "spawn"
        ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context(method),
                                 initializer=init_worker_process, initargs=(os.getpid(),))
        futures: dict[Future, tuple[str, _DriveState, list[Pair] | None]] = {}
        try:
            for st in states:
                futures[ex.submit(_plan_task, st.path, self.url, self.data_root, self.options)] = ("plan", st, None)
            self.make_bar()     # after the workers exist: no thread of ours is forked
            while futures:
                done, _ = wait(list(futures), return_when=FIRST_COMPLETED)
                for f in done:
                    kind, st, chunk = futures.pop(f)
                    if kind == "plan":
                        self._plan_done(ex, futures, st, f)
                    else:
                        assert chunk is not None
                        exc = f.exception()
                        self.frames_done(st, chunk, None if exc is not None else f.result(), exc)
                        st.pending -= 1
                        if st.pending == 0:
                            self.finish(st)
        except BaseException:
            for p in list(getattr(ex, "_processes", {}).values()):   # do not wait for running tasks
                p.kill()
            ex.shutdown(wait=False, cancel_futures=True)
            raise
        ex.shutdown(wait=True)

    def _plan_done(self, ex: ProcessPoolExecutor, futures: dict, st: _DriveState, f: Future) -> None:
        """A drive's plan came back: submit its frame chunks (or finish it when there are none)."""
        exc = f.exception()
        if exc is not None:
            self.failed(st, exc)
            return
        plan = f.result()
        chunks = self.planned(st, plan)
        st.pending = len(chunks)
        for c in chunks:
            futures[ex.submit(_frames_task, plan, c, self.url)] = ("frames", st, c)
        if not chunks:
            self.finish(st)


def _line(r: dict) -> str:
    if r.get("state") != "built":
        return f"{r.get('drive')}: FAILED: {r.get('error')}"
    sync = r.get("sync", {})
    conf = sync.get("confidence")
    off = r.get("offset_s", 0.0) * 1e3
    cal = r.get("calibration", {})
    cal_s = (f"calibration {cal.get('source')}" + (f" rms {cal['rms_m'] * 100:.1f} cm ({cal['n_inliers']} reflectors)"
                                                   if cal.get("rms_m") is not None else ""))
    sync_s = f"offset {off:+.2f} ms" + (f" conf {conf:.2f}{'' if sync.get('confident') else ' NOT CONFIDENT'}"
                                        if conf is not None else " (manual)")
    return (f"{r['drive']}: {r['frames']} frames ({r['frames_built']} built, {r['frames_unchanged']} unchanged), "
            f"{cal_s}, {sync_s}")


__all__ = ["run_build", "set_parent_death_signal"]
