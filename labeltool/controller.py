"""The label tool's logic, independent of viser: one Controller per server, one ReviewSession per
browser (labeltool.session).

The Controller holds what every session of a server shares: the engine, the config, the clock,
the data folder, and the cached figures of the progress panel and of the review queue (which
ranks frames by disagreement between a model run and the labels, review.queries.review_queue).

Where the rest lives: views (what a client sees, Result), config (ControllerConfig), session and
the modules it is made of (session_base, navigation, box_actions, box_ops, history, gold,
prediction_actions, predictions). `Controller` and `ControllerConfig` are imported from here.
"""
from __future__ import annotations

import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, TypeVar

from sqlalchemy.engine import Engine

from db import queries as q
from db.engine import session_scope, sqlite_path
from db.models import utcnow
from labeltool.config import ControllerConfig
from labeltool.session import ReviewSession
from review import queries as lq

__all__ = ["Controller", "ControllerConfig", "ReviewSession"]

K = TypeVar("K")
V = TypeVar("V")


class Controller:
    """Shared by every session of one server: the engine, the config, progress caching."""

    def __init__(self, engine: Engine, config: ControllerConfig | None = None, *,
                 clock: Callable[[], datetime] = utcnow, data_base_dir: str | Path | None = None) -> None:
        self.engine = engine
        self.config = config or ControllerConfig()
        self.clock = clock
        if data_base_dir is None:
            p = sqlite_path(str(engine.url))
            data_base_dir = p.parent if p is not None else None
        self.data_base_dir = Path(data_base_dir) if data_base_dir is not None else None
        self._progress_cache: dict[str, tuple[float, dict[str, Any]]] = {}
        self._queue_cache: dict[tuple[int, str], tuple[float, list[dict[str, Any]]]] = {}
        self._lock = threading.Lock()

    def session(self, annotator: str) -> ReviewSession:
        return ReviewSession(self, annotator)

    def _cached(self, cache: dict[K, tuple[float, V]], key: K, max_age_s: float, compute: Callable[[], V]) -> V:
        """cache[key] when it is younger than max_age_s, else compute() (outside the lock), kept."""
        now = time.monotonic()
        with self._lock:
            hit = cache.get(key)
            if hit is not None and now - hit[0] < max_age_s:
                return hit[1]
        out = compute()
        with self._lock:
            cache[key] = (now, out)
        return out

    def progress(self, annotator: str, *, max_age_s: float = 5.0) -> dict[str, Any]:
        """The progress panel's figures (cached for max_age_s; corrections and agreement scan)."""
        def compute() -> dict[str, Any]:
            with session_scope(self.engine) as s:
                summary = q.progress_summary(s)
                return {"summary": summary,
                        "target": summary["verification"]["subset"],
                        "subset_verified": summary["verification"]["subset_verified"],
                        "scenes": lq.verified_scene_distribution(s),
                        "rate": lq.annotator_rate(s, annotator, now=self.clock()),
                        "corrections": lq.correction_stats(s),
                        "agreement": lq.agreement_report(s)}

        return self._cached(self._progress_cache, annotator, max_age_s, compute)

    def invalidate_progress(self) -> None:
        with self._lock:
            self._progress_cache.clear()

    # ------------------------------------------------------------------ predictions
    def prediction_runs(self) -> list[tuple[int, str]]:
        """(id, name) of the radar-detector runs that hold predictions, newest first."""
        with session_scope(self.engine) as s:
            return [(r.id, r.name) for r in lq.prediction_runs(s)]

    def review_queue(self, run_id: int, order: str = "disagreement", *, max_age_s: float | None = None
                     ) -> list[dict[str, Any]]:
        """The review queue of a run (review.queries.review_queue), cached for max_age_s
        (default config.queue_max_age_s): the disagreement scan reads every covered frame."""
        age = self.config.queue_max_age_s if max_age_s is None else max_age_s

        def compute() -> list[dict[str, Any]]:
            with session_scope(self.engine) as s:
                return lq.review_queue(s, run_id, order, limit=self.config.queue_limit,
                                       iou_threshold=self.config.prediction_iou)

        return self._cached(self._queue_cache, (int(run_id), order), age, compute)
