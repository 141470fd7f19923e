"""The one executor interface of the per-frame and per-drive work (build, autolabel, predict).

Two implementations behind `open_executor`:
- `InProcessExecutor` runs each task in this process when the caller asks for the next result:
  today's default, so `make demo` starts no cluster;
- `DaskExecutor` submits the tasks to Dask distributed: a `LocalCluster` of single-threaded
  worker processes (`local:N`) or a running scheduler (`tcp://HOST:PORT`).

The callers follow one pattern: workers compute and return row payloads (they write only array
files, atomically, into the data folder), and the caller, the only DB writer, commits each result
as it arrives. So a task may run twice (Dask re-runs the tasks of a worker that died) without
harm, and tasks take no DB engine, torch model or open3d object along: they rebuild what they need
on the worker once (`cluster.worker_state.worker_cached`).

    with open_executor(spec) as ex:
        for item in items:
            ex.submit(work, item, tag=item)
        for task in ex.completed():       # in completion order; submit() may add more meanwhile
            commit(task.tag, task.result())
"""
from __future__ import annotations

import importlib.util
import logging
import time
from abc import ABC, abstractmethod
from collections import deque
from typing import Any, Callable, Iterator

from cluster.spec import CLUSTER_ENV, ClusterSpec
from store.messages import exception_line

__all__ = ["Task", "Executor", "InProcessExecutor", "DaskExecutor", "open_executor", "WORKER_ENV",
           "NANNY_CONFIG", "CONNECT_TIMEOUT_S"]

# One thread per worker process: the workers are the parallelism (numpy, torch, numba, OpenBLAS).
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "NUMBA_NUM_THREADS": "1"}
# Dask's nannies set MALLOC_TRIM_THRESHOLD_=65536 in their workers. A fixed trim threshold also
# fixes glibc's mmap threshold at 128 KiB, so every large numpy array is mmap'ed and unmapped
# again: our tasks ran 1.7x slower on a worker than in this process (docs/cluster.md). Unset, the
# workers keep glibc's adaptive thresholds. Workers started by `dask worker` need the same setting
# in a Dask config file on their machine (docs/cluster.md shows it).
NANNY_CONFIG = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}
CONNECT_TIMEOUT_S = 10.0
WORKERS_TIMEOUT_S = 60.0


class Task:
    """One submitted call: `tag` is the caller's, `result()` returns or raises the call's outcome."""

    def __init__(self, tag: Any) -> None:
        self.tag = tag
        self._value: Any = None
        self._error: BaseException | None = None

    def result(self) -> Any:
        if self._error is not None:
            raise self._error
        return self._value

    @property
    def error(self) -> BaseException | None:
        """The exception the call raised (None when it returned)."""
        return self._error


class Executor(ABC):
    """Submit calls, then take their results as they complete. `label` names the back end,
    `workers` counts its worker processes, `dashboard` is the Dask dashboard's URL (or None),
    `startup_s` is how long the back end took to start (reported apart from the work)."""

    label: str = ""
    workers: int = 1
    dashboard: str | None = None
    startup_s: float = 0.0

    @abstractmethod
    def submit(self, fn: Callable[..., Any], *args: Any, tag: Any = None) -> Task:
        """Schedule fn(*args); its Task comes out of `completed()`."""

    @abstractmethod
    def completed(self) -> Iterator[Task]:
        """Every submitted task, each once, as it completes, until none is left (tasks submitted
        while iterating included)."""

    def share(self, obj: Any) -> Any:
        """`obj` as an argument for many tasks: sent to the cluster once, not with each task."""
        return obj

    @abstractmethod
    def close(self) -> None:
        """Stop the back end; tasks not yet taken are cancelled."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class InProcessExecutor(Executor):
    """Each task runs here, in submission order, when `completed()` reaches it."""

    label = "in this process"

    def __init__(self) -> None:
        self._queue: deque[tuple[Task, Callable[..., Any], tuple]] = deque()

    def submit(self, fn: Callable[..., Any], *args: Any, tag: Any = None) -> Task:
        task = Task(tag)
        self._queue.append((task, fn, args))
        return task

    def completed(self) -> Iterator[Task]:
        while self._queue:
            task, fn, args = self._queue.popleft()
            try:
                task._value = fn(*args)
            except Exception as exc:  # noqa: BLE001 - the caller reads it from the task, as from Dask
                task._error = exc
            yield task

    def close(self) -> None:
        self._queue.clear()


class _Preload:
    """A Dask worker plugin that imports the stage's modules when a worker starts (also a worker
    the nanny restarts), so the import time counts as start-up, not as the first task's work, and
    a worker that cannot import them says so before any task runs."""

    def __init__(self, modules: tuple[str, ...]) -> None:
        self.modules = modules

    def setup(self, worker: Any) -> None:
        for name in self.modules:
            importlib.import_module(name)


class DaskExecutor(Executor):
    """Tasks on Dask distributed workers. A worker that dies mid-task is replaced (LocalCluster's
    nanny restarts it) and the scheduler runs its tasks again elsewhere. `preload` names the
    modules every worker imports at start."""

    def __init__(self, spec: ClusterSpec, preload: tuple[str, ...] = ()) -> None:
        import dask
        from distributed import Client, LocalCluster

        t0 = time.perf_counter()
        self._cluster: Any = None
        if spec.kind == "local":
            dashboard = ":0" if importlib.util.find_spec("bokeh") is not None else None
            with dask.config.set(NANNY_CONFIG):
                self._cluster = LocalCluster(n_workers=spec.n_workers, threads_per_worker=1, processes=True,
                                             dashboard_address=dashboard, silence_logs=logging.CRITICAL,
                                             env=dict(WORKER_ENV))
            self._client = Client(self._cluster, set_as_default=False)
        else:
            try:
                self._client = Client(spec.address, timeout=f"{CONNECT_TIMEOUT_S:g}s", set_as_default=False)
            except OSError as exc:
                raise ConnectionError(f"cannot reach the Dask scheduler at {spec.address} (from {spec.source}): "
                                      f"{exception_line(exc)}; start one with `dask scheduler`, or fix the "
                                      f"address (--cluster or ${CLUSTER_ENV})") from None
            try:
                self._client.wait_for_workers(1, timeout=WORKERS_TIMEOUT_S)
            except TimeoutError:
                self._client.close()
                raise ConnectionError(f"the Dask scheduler at {spec.address} has no workers after "
                                      f"{WORKERS_TIMEOUT_S:g} s; start some with "
                                      f"`dask worker {spec.address}`") from None
        if preload:
            self._preload(preload, spec)
        self.workers = len(self._client.scheduler_info(n_workers=-1).get("workers", {}))
        self.label = f"{spec.label} ({self.workers} worker{'s' if self.workers != 1 else ''})"
        link = self._client.dashboard_link if (self._cluster is None or dashboard) else None
        self.dashboard = str(link) if link else None
        self.startup_s = time.perf_counter() - t0
        self._pending: dict[Any, tuple[Task, Any]] = {}   # future key -> (task, future)
        self._as_completed: Any = None

    def _preload(self, modules: tuple[str, ...], spec: ClusterSpec) -> None:
        from distributed import WorkerPlugin

        plugin = type("RadarlabelPreload", (_Preload, WorkerPlugin), {})(modules)
        try:
            self._client.register_plugin(plugin, name="radarlabel-preload")
        except Exception as exc:  # noqa: BLE001 - one line instead of a worker's traceback
            self.close()
            raise RuntimeError(f"a Dask worker of {spec.label} cannot import {', '.join(modules)} "
                               f"({exception_line(exc)}); install radarlabel on every worker") from None

    def submit(self, fn: Callable[..., Any], *args: Any, tag: Any = None) -> Task:
        task = Task(tag)
        future = self._client.submit(fn, *args, pure=False)
        self._pending[future.key] = (task, future)
        if self._as_completed is not None:
            self._as_completed.add(future)
        return task

    def share(self, obj: Any) -> Any:
        return self._client.scatter(obj, hash=False)

    def completed(self) -> Iterator[Task]:
        from distributed import as_completed

        self._as_completed = as_completed([f for _, f in self._pending.values()],
                                          loop=self._client.loop)
        try:
            for future in self._as_completed:
                task, _ = self._pending.pop(future.key)
                try:
                    task._value = future.result()
                except Exception as exc:  # noqa: BLE001 - the caller reads it from the task
                    task._error = exc
                future.release()
                yield task
        finally:
            self._as_completed = None

    def close(self) -> None:
        try:
            self._client.close()
        finally:
            if self._cluster is not None:
                self._cluster.close()


def open_executor(spec: ClusterSpec, log: Callable[[str], None] | None = None,
                  preload: tuple[str, ...] = ()) -> Executor:
    """The executor of `spec`; a Dask one imports `preload` on its workers and says where its
    dashboard is."""
    if spec.kind == "in-process":
        return InProcessExecutor()
    ex = DaskExecutor(spec, preload)
    if log is not None:
        dash = f"; dashboard {ex.dashboard}" if ex.dashboard else ""
        log(f"cluster: {ex.label}, started in {ex.startup_s:.1f} s{dash}")
    return ex
