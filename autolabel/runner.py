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

import ctypes
import os
import signal
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

PR_SET_PDEATHSIG = 1
_ENGINES: dict[str, object] = {}


def set_parent_death_signal(sig: int = signal.SIGKILL) -> bool:
    """Ask Linux to send `sig` to this process when its parent exits. False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _init_worker(parent_pid: int) -> None:
    set_parent_death_signal(signal.SIGKILL)
    if os.getppid() != parent_pid:   # the parent died before prctl took effect
        os._exit(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's to handle


def _engine(url: str):
    from db.engine import open_db

    eng = _ENGINES.get(url)
    if eng is None:
        eng = _ENGINES[url] = open_db(url)
    return eng


def _plan_task(path: str, url: str, data_root: str, options):
    from autolabel.buildup import plan_drive

    return plan_drive(path, _engine(url), data_root, options)


def _frames_task(plan, pairs, url: str) -> int:
    from autolabel.buildup import build_frames, commit_frames

    return commit_frames(_engine(url), plan, build_frames(plan, pairs))


def _truth_task(plan, url: str) -> int | None:
    """Evaluation support: import simulator truth at the kept frames (only for simulated drives)."""
    if not (Path(plan.source) / "truth" / "meta.json").is_file():
        return None
    from autolabel.truth_import import import_truth

    return import_truth(_engine(url), plan.drive_id, plan.source)


@dataclass
class _DriveState:
    path: str
    plan: object | None = None
    pending: int = 0
    built: int = 0
    errors: list[str] = field(default_factory=list)
    report: dict | None = None


def run_build(paths: list[str | Path], url: str, data_root: str | Path, options=None, workers: int = 1,
              batch: int = 4, import_truth: bool = True, progress: bool = True,
              log: Callable[[str], None] | None = None) -> dict:
    """Build every drive; returns {"drives": [per-drive report], "frames_built", "wall_s", ...}.

    A drive that cannot be built is reported with its error and the others go on.
    """
    from autolabel.buildup import BuildOptions, finish_drive
    from db.engine import normalize_url, open_db

    options = options or BuildOptions()
    url = normalize_url(url)
    t0 = time.perf_counter()
    open_db(url, create=True).dispose()      # create the schema before any worker opens it
    data_root = str(Path(data_root).resolve())
    Path(data_root).mkdir(parents=True, exist_ok=True)
    say = log or (lambda m: None)
    states = [_DriveState(str(Path(p).resolve())) for p in paths]
    seen: dict[str, int] = {}
    for i, st in enumerate(states):   # the same folder twice is built once
        if st.path in seen:
            st.report = {"drive": Path(st.path).name, "path": st.path, "state": "skipped",
                         "error": f"listed twice (same as argument {seen[st.path] + 1})"}
        seen.setdefault(st.path, i)
    bar = None

    def make_bar():
        if not progress:
            return None
        from tqdm import tqdm

        return tqdm(total=0, unit="frame", desc="build", file=sys.stderr, dynamic_ncols=True)

    def finish(st: _DriveState) -> None:
        try:
            st.report = finish_drive(_engine(url), st.plan, st.built, st.errors)
            if import_truth and not st.errors:
                n = _truth_task(st.plan, url)
                if n is not None:
                    st.report["truth_boxes"] = n
        except Exception as exc:  # noqa: BLE001
            st.report = {**st.plan.summary, "state": "failed", "error": f"{type(exc).__name__}: {exc}"}
        say(_line(st.report))

    def planned(st: _DriveState, plan) -> list[list]:
        st.plan = plan
        todo = plan.todo
        if bar is not None:
            bar.total += len(todo)
            bar.refresh()
        return [todo[i:i + batch] for i in range(0, len(todo), batch)]

    def failed(st: _DriveState, exc: BaseException) -> None:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if not isinstance(exc, (ValueError, OSError, LookupError, RuntimeError)):
            msg = f"{type(exc).__name__}: {msg}"
        st.report = {"drive": Path(st.path).name, "path": st.path, "state": "failed", "error": msg}
        say(_line(st.report))

    todo_states = [st for st in states if st.report is None]
    if workers <= 1:
        bar = make_bar()
        for st in todo_states:
            try:
                plan = _plan_task(st.path, url, data_root, options)
            except Exception as exc:  # noqa: BLE001 - reported, the other drives go on
                failed(st, exc)
                continue
            for chunk in planned(st, plan):
                try:
                    st.built += _frames_task(plan, chunk, url)
                except Exception as exc:  # noqa: BLE001
                    st.errors.append(f"frames {chunk[0].index}..{chunk[-1].index}: {type(exc).__name__}: {exc}")
                if bar is not None:
                    bar.update(len(chunk))
            finish(st)
    else:
        import multiprocessing as mp

        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")   # one thread per worker: the workers are the parallelism
        import autolabel.buildup  # noqa: F401 - imported before the fork, so workers start at once
        import radar.formats  # noqa: F401
        method = "fork" if sys.platform.startswith("linux") else "spawn"
        ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context(method),
                                 initializer=_init_worker, initargs=(os.getpid(),))
        futures: dict[Future, tuple[str, _DriveState, list | None]] = {}
        try:
            for st in todo_states:
                futures[ex.submit(_plan_task, st.path, url, data_root, options)] = ("plan", st, None)
            bar = make_bar()     # after the workers exist: no thread of ours is forked
            while futures:
                done, _ = wait(list(futures), return_when=FIRST_COMPLETED)
                for f in done:
                    kind, st, chunk = futures.pop(f)
                    exc = f.exception()
                    if kind == "plan":
                        if exc is not None:
                            failed(st, exc)
                            continue
                        chunks = planned(st, f.result())
                        st.pending = len(chunks)
                        for c in chunks:
                            futures[ex.submit(_frames_task, st.plan, c, url)] = ("frames", st, c)
                        if not chunks:
                            finish(st)
                    else:
                        if exc is not None:
                            st.errors.append(f"frames {chunk[0].index}..{chunk[-1].index}: "
                                             f"{type(exc).__name__}: {exc}")
                        else:
                            st.built += f.result()
                        if bar is not None:
                            bar.update(len(chunk))
                        st.pending -= 1
                        if st.pending == 0:
                            finish(st)
        except BaseException:
            for p in list(getattr(ex, "_processes", {}).values()):   # do not wait for running tasks
                p.kill()
            ex.shutdown(wait=False, cancel_futures=True)
            raise
        ex.shutdown(wait=True)
    if bar is not None:
        bar.close()
    reports = [st.report for st in states]
    return {"drives": reports, "db": url, "data": data_root,
            "built": sum(1 for r in reports if r and r.get("state") == "built"),
            "failed": sum(1 for r in reports if r and r.get("state") == "failed"),
            "frames_built": sum(int(r.get("frames_built", 0)) for r in reports if r),
            "frames": sum(int(r.get("frames", 0)) for r in reports if r),
            "workers": workers, "wall_s": time.perf_counter() - t0}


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
