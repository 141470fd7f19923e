"""State a worker process builds once and keeps for all its tasks: detectors, networks, DB-free
caches. A Dask task must not carry torch or open3d objects (they do not pickle, or are large), so
each task names what it needs by a key, and the first task on a worker builds it.

In this process (the in-process executor) the same cache serves the caller's own tasks.
"""
from __future__ import annotations

import threading
from typing import Any, Callable, Hashable, TypeVar

__all__ = ["worker_cached", "clear_worker_cache"]

T = TypeVar("T")
_CACHE: dict[Hashable, Any] = {}
_LOCK = threading.Lock()
MAX_ENTRIES = 4   # a worker rarely needs more than one model per kind; old ones are dropped


def worker_cached(key: Hashable, make: Callable[[], T]) -> T:
    """The value cached under `key` in this process, made by `make()` the first time."""
    with _LOCK:   # a worker with several threads builds a model once, not once per thread
        if key not in _CACHE:
            if len(_CACHE) >= MAX_ENTRIES:
                _CACHE.pop(next(iter(_CACHE)))
            _CACHE[key] = make()
        return _CACHE[key]


def clear_worker_cache() -> None:
    with _LOCK:
        _CACHE.clear()
