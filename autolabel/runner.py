"""Building many drives (`radarlabel build`) on the executor of cluster.executor.

Tasks: one `plan` task per drive (validate, calibrate, sync, pair: autolabel.buildup.compute_plan),
then `frames` tasks of a few frames each (compute the arrays and write them atomically into the
data folder; return the frame rows). Tasks never open the DB. This process is the only writer: it
reads each drive's stored row before its plan is submitted, and commits each plan and each batch of
frame rows as it comes back (autolabel.build_commit; idempotent upserts by drive and frame index).
So a task that Dask runs twice, after its worker died, changes nothing, and a build killed at any
point resumes where it stopped: a rerun rebuilds only frames whose row or array files are missing.

In this process (the default) the tasks run one after the other; on Dask (`--cluster local:N`,
`--cluster tcp://HOST:PORT`) the plans of all drives, then their frame batches, spread over the
workers, which on a cluster must see the drive folders and the data folder at the same paths.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from sqlalchemy.engine import Engine

from autolabel.build_commit import commit_frames, commit_plan, finish_drive, read_stored, record_plan_failure
from autolabel.buildup import BuildOptions, DrivePlan, PlanFailure, StoredDrive, build_frames, compute_plan
from autolabel.pairing import Pair
from cluster.executor import Executor, open_executor
from cluster.spec import ClusterSpec
from db.engine import normalize_url, open_db
from store.messages import exception_line
from store.progress import Progress


def _plan_task(path: str, known: StoredDrive, data_root: str, options: BuildOptions) -> Any:
    return compute_plan(path, known, data_root, options)


def _frames_task(plan: DrivePlan, pairs: list[Pair]) -> list[dict]:
    return build_frames(plan, pairs)


def _truth_task(engine: Engine, plan: DrivePlan) -> int | None:
    """Evaluation support: import simulator truth at the kept frames (only for simulated drives)."""
    if not (Path(plan.source) / "truth" / "meta.json").is_file():
        return None
    # The pipeline's modules load no simulator truth (tests/test_autolabel_run.py checks that
    # importing autolabel.run, which imports this module, leaves sim.truth out): truth import is
    # evaluation support, loaded only when a simulated drive's truth is imported.
    from autolabel.truth_import import import_truth

    return import_truth(engine, plan.drive_id, plan.source)


@dataclass
class _DriveState:
    path: str
    plan: DrivePlan | None = None
    pending: int = 0
    built: int = 0
    errors: list[str] = field(default_factory=list)
    report: dict | None = None


def run_build(paths: list[str | Path], url: str, data_root: str | Path, options: BuildOptions | None = None,
              cluster: ClusterSpec | None = None, batch: int = 4, import_truth: bool = True, progress: bool = True,
              log: Callable[[str], None] | None = None) -> dict:
    """Build every drive; returns {"drives": [per-drive report], "frames_built", "wall_s", ...}.

    A drive that cannot be built is reported with its error and the others go on. `wall_s`
    includes the cluster's start-up, which is also reported apart (`cluster_startup_s`).
    """
    url = normalize_url(url)
    t0 = time.perf_counter()
    engine = open_db(url, create=True)
    data_root = str(Path(data_root).resolve())
    Path(data_root).mkdir(parents=True, exist_ok=True)
    states = _drive_states(paths)
    say = log or (lambda m: None)
    spec = cluster or ClusterSpec("in-process")
    try:
        with open_executor(spec, say, preload=("autolabel.runner",)) as ex:
            build = _Build(engine, ex, data_root, options or BuildOptions(), batch, import_truth, progress, say)
            build.run([st for st in states if st.report is None])
            startup, label, n_workers = ex.startup_s, ex.label, ex.workers
            commit_s, committed = build.commit_s, build.committed
    finally:
        engine.dispose()
    reports = [st.report for st in states]
    return {"drives": reports, "db": url, "data": data_root,
            "built": sum(1 for r in reports if r and r.get("state") == "built"),
            "failed": sum(1 for r in reports if r and r.get("state") == "failed"),
            "frames_built": sum(int(r.get("frames_built", 0)) for r in reports if r),
            "frames": sum(int(r.get("frames", 0)) for r in reports if r),
            "cluster": label, "workers": n_workers, "cluster_startup_s": startup,
            "commit_s": commit_s, "frames_committed": committed, "wall_s": time.perf_counter() - t0}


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
    """The build of several drives: plan each, build its frames in chunks, finish it. This object
    lives in the client and does every DB write."""

    engine: Engine
    ex: Executor
    data_root: str
    options: BuildOptions
    batch: int
    import_truth: bool
    progress: bool
    say: Callable[[str], None]
    bar: Any = None
    commit_s: float = 0.0          # this process's time in DB writes (the single writer's load)
    committed: int = 0

    def run(self, states: list[_DriveState]) -> None:
        """Submit every drive's plan, then its frame batches as the plan comes back; commit each
        result as it arrives."""
        self.bar = Progress("build", "frame", enabled=self.progress)
        try:
            for st in states:
                try:
                    known = read_stored(self.engine, st.path)
                except Exception as exc:  # noqa: BLE001 - reported, the other drives go on
                    self.failed(st, exc)
                    continue
                self.ex.submit(_plan_task, st.path, known, self.data_root, self.options, tag=("plan", st, None))
            for task in self.ex.completed():
                kind, st, chunk = task.tag
                if kind == "plan":
                    self.plan_done(st, task.error, None if task.error else task.result())
                else:
                    self.frames_done(st, chunk, task.error, None if task.error else task.result())
        finally:
            self.bar.close()

    def plan_done(self, st: _DriveState, exc: BaseException | None, planned: Any) -> None:
        """Commit a drive's plan and submit its frame batches (or finish it when there are none)."""
        try:
            if exc is not None:
                raise exc
            t0 = time.perf_counter()
            plan = commit_plan(self.engine, planned)
            self.commit_s += time.perf_counter() - t0
        except PlanFailure as failure:
            record_plan_failure(self.engine, failure)
            self.failed(st, failure)
            return
        except Exception as err:  # noqa: BLE001 - reported, the other drives go on
            self.failed(st, err)
            return
        st.plan = plan
        chunks = [plan.todo[i:i + self.batch] for i in range(0, len(plan.todo), self.batch)]
        self.bar.add_total(len(plan.todo))
        st.pending = len(chunks)
        shared = self.ex.share(plan) if len(chunks) > 1 else plan
        for c in chunks:
            self.ex.submit(_frames_task, shared, c, tag=("frames", st, c))
        if not chunks:
            self.finish(st)

    def frames_done(self, st: _DriveState, chunk: list[Pair], exc: BaseException | None,
                    rows: list[dict] | None) -> None:
        """Commit a batch's frame rows (one transaction)."""
        assert st.plan is not None
        try:
            if exc is not None:
                raise exc
            t0 = time.perf_counter()
            n = commit_frames(self.engine, st.plan, rows or [])
            self.commit_s += time.perf_counter() - t0
            st.built += n
            self.committed += n
        except Exception as err:  # noqa: BLE001 - a failed batch is reported, the rest goes on
            st.errors.append(f"frames {chunk[0].index}..{chunk[-1].index}: {exception_line(err)}")
        self.bar.update(len(chunk))
        st.pending -= 1
        if st.pending == 0:
            self.finish(st)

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
            st.report = finish_drive(self.engine, st.plan, st.built, st.errors)
            if self.import_truth and not st.errors:
                n = _truth_task(self.engine, st.plan)
                if n is not None:
                    st.report["truth_boxes"] = n
        except Exception as exc:  # noqa: BLE001 - the drive is reported failed, the others go on
            st.report = {**st.plan.summary, "state": "failed", "error": exception_line(exc)}
        self.say(_line(st.report))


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


__all__ = ["run_build"]
