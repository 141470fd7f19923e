"""The label tool's single-box write path on the paper-scale DB (bench_db's `edits` part).

Issue 15 moved PostgreSQL's counters from 0001's row-level triggers to 0004's statement-level
ones with transition tables, which made bulk changes one counter update per statement; this
checks that one person's single-box action, the common write, did not get slower for it.

Each timed call is one action as labeltool.session_base.transact commits it: one run_write
transaction that renews the annotator's lease on the box's frame (db.actions.acquire_lease) and
runs the action through labeltool.box_ops.DBOps with the box's expected version, on a different
random pending auto box every call: accept it, or edit its length (the edit sends all five
fields, as the label tool's typed edit does; an auto box stays as superseded and a new human
correction carries the edit). On PostgreSQL the two trigger kinds alternate in rounds (ABBA),
switched by the migrations themselves: down to 0003 restores 0001's row triggers, up to head puts
0004's statement triggers back (0005's empty autolabel_frames table is dropped and made again on
the way). The SQLite calls (row triggers, the only kind it has) are interleaved into every round.
"""
from __future__ import annotations

import random
import statistics
from dataclasses import dataclass
from typing import Any, Callable, Iterator

from alembic import command
from sqlalchemy import select, text
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from benchmarks.common import interleaved_medians, row
from db import queries as q
from db.engine import alembic_config, run_write, session_scope, upgrade
from db.models import Box, utcnow
from labeltool.box_ops import DBOps
from labeltool.config import ControllerConfig
from labeltool.views import BOX_FIELDS

ANNOTATOR = "bench-editor"
ACTIONS = ("accept one box", "edit one box's length")
ROW_LEVEL_REVISION = "0003"   # the revision before 0004: 0001's row-level counter triggers
LEVELS = ("statement", "row")
LENGTH_STEP_M = 0.25          # the typed length: the box's own plus this
CALLS = 41                    # timed calls per action, backend and slot (two slots per round)


@dataclass(frozen=True)
class Target:
    """A pending auto box as the label tool shows it: id, version, frame, the five edited fields."""

    box_id: int
    version: int
    frame_id: int
    values: dict[str, float]


def pick_targets(engine: Engine, n: int, rng: random.Random) -> list[Target]:
    """n distinct random live pending auto boxes (each is acted on once, so its version holds)."""
    cols = [getattr(Box, k) for k in BOX_FIELDS]
    with Session(engine) as s:
        ids = list(s.scalars(select(Box.id).where(Box.source == "auto", Box.review == "pending",
                                                  Box.deleted_at.is_(None))))
        if len(ids) < n:
            raise ValueError(f"the DB has {len(ids)} pending auto boxes; the edits bench needs {n}")
        chosen = rng.sample(ids, n)
        rows = {r.id: r for r in s.execute(select(Box.id, Box.version, Box.frame_id, *cols)
                                           .where(Box.id.in_(chosen)))}
    return [Target(i, rows[i].version, rows[i].frame_id, {k: float(getattr(rows[i], k)) for k in BOX_FIELDS})
            for i in chosen]


def action_fn(engine: Engine, action: str, targets: Iterator[Target]) -> Callable[[], Any]:
    """One call = one label-tool action on the next target, its own write transaction."""
    ttl = ControllerConfig().lease_ttl_s

    def call() -> Any:
        t = next(targets)
        now = utcnow()

        def work(s: Session) -> Any:
            q.acquire_lease(s, t.frame_id, annotator=ANNOTATOR, ttl_s=ttl, now=now)
            ops = DBOps(s, ANNOTATOR, t.frame_id, now)
            if action == ACTIONS[0]:
                return ops.accept(t.box_id, t.version)
            return ops.edit(t.box_id, t.version, **dict(t.values, length=t.values["length"] + LENGTH_STEP_M))

        return run_write(engine, work)
    return call


def set_counter_triggers(engine: Engine, level: str) -> None:
    """PostgreSQL: 'row' migrates down to 0003 (0001's row triggers), 'statement' back up to head."""
    if level == "statement":
        upgrade(engine, "head")
    else:
        cfg = alembic_config()
        with engine.connect() as conn, conn.begin():
            cfg.attributes["connection"] = conn
            command.downgrade(cfg, ROW_LEVEL_REVISION)
    found = counter_trigger_level(engine)
    if found != level:
        raise RuntimeError(f"counter triggers are {found}-level after switching to {level}-level")


def counter_trigger_level(engine: Engine) -> str:
    """'row' or 'statement': the kind of the boxes table's counter triggers (pg_trigger.tgtype bit 0)."""
    with engine.connect() as conn:
        kinds = {bool(r[0] & 1) for r in conn.execute(text(
            "SELECT tgtype FROM pg_trigger WHERE tgrelid = 'boxes'::regclass AND tgname LIKE 'trg_boxes_count%'"))}
    if len(kinds) != 1:
        raise RuntimeError(f"boxes has {'no' if not kinds else 'mixed'} counter triggers")
    return "row" if kinds.pop() else "statement"


def _summary(engine: Engine, exact: bool) -> dict:
    with session_scope(engine) as s:
        return q.progress_summary(s, exact=exact)


def _check_counts(name: str, engine: Engine, before: dict, accepts: int, edits: int) -> None:
    """The counters equal `status --exact`, and the exact counts moved by what the calls did."""
    counters, exact = _summary(engine, False), _summary(engine, True)
    if counters != exact:
        raise AssertionError(f"{name}: counters {counters} differ from the recount {exact} after the edits")
    want = {("boxes", "auto"): -edits, ("boxes", "human"): edits, ("review", "pending"): -accepts - edits,
            ("review", "accepted"): accepts, ("review", "edited"): edits}
    for (part, key), delta in want.items():
        got = exact[part].get(key, 0) - before[part].get(key, 0)
        if got != delta:
            raise AssertionError(f"{name}: {part}[{key}] moved by {got}, the calls should have moved it by {delta}")


def measure(engines: dict[str, Engine], rounds: int, calls: int = CALLS,
            seed: int = 0) -> dict[tuple[str, str, str], list[float]]:
    """(backend, trigger level, action) -> the median seconds per call of each slot it ran in.

    A round is two slots, one per PostgreSQL trigger level (the order alternates between rounds);
    each slot interleaves `calls` calls of every action on every backend (one warm-up call each).
    PostgreSQL is left at head. The counts are checked on every backend at the end.
    """
    rng = random.Random(seed)
    pg = engines.get("postgresql")
    slots = 2 * rounds if pg is not None else rounds
    per_slot = calls + 1
    before = {b: _summary(e, True) for b, e in engines.items()}
    for b, e in engines.items():
        if before[b] != _summary(e, False):
            raise AssertionError(f"{b}: the counters differ from the recount before the edits")
    pools = {}
    for b, e in engines.items():   # disjoint: an edited box is never accepted, nor the other way round
        targets = pick_targets(e, len(ACTIONS) * slots * per_slot, rng)
        pools.update({(b, a): iter(targets[i::len(ACTIONS)]) for i, a in enumerate(ACTIONS)})
    out: dict[tuple[str, str, str], list[float]] = {}
    try:
        for slot in range(slots):
            level = LEVELS[(slot + slot // 2) % 2]          # statement, row, row, statement, ...
            if pg is not None:
                set_counter_triggers(pg, level)
            fns = {(b, "row" if b == "sqlite" else level, a): action_fn(e, a, pools[(b, a)])
                   for b, e in engines.items() for a in ACTIONS}
            for k, v in interleaved_medians(fns, calls, warmup=1).items():
                out.setdefault(k, []).append(v)
    finally:
        if pg is not None and counter_trigger_level(pg) != "statement":
            set_counter_triggers(pg, "statement")
    n = slots * per_slot
    for b, e in engines.items():
        _check_counts(b, e, before[b], n, n)
    return out


def medians_ms(slot_medians: dict[tuple[str, str, str], list[float]]) -> dict[tuple[str, str, str], float]:
    """Median over the slots of each key's per-slot medians, in ms."""
    return {k: 1000.0 * statistics.median(v) for k, v in slot_medians.items()}


def rows(slot_medians: dict[tuple[str, str, str], list[float]], names: list[str]) -> list[dict]:
    """Table rows, ms per action; on PostgreSQL the row-trigger slots are the baseline."""
    med = medians_ms(slot_medians)
    out = []
    for b in names:
        for action in ACTIONS:
            if b == "sqlite":
                out.append(row(f"sqlite: {action} (row counter triggers, the only kind SQLite has)",
                               med[(b, "row", action)], "ms"))
            else:
                out.append(row(f"{b}: {action} (statement-level counter triggers)", med[(b, "statement", action)],
                               "ms", med[(b, "row", action)], "same with 0001's row triggers, same run"))
    return out


def note(slot_medians: dict[tuple[str, str, str], list[float]], rounds: int, names: list[str]) -> str:
    """What the rows measured, for bench_db's notes; on PostgreSQL with the spread of the rounds."""
    pg = ""
    if "postgresql" in names:
        spread = []
        for action in ACTIONS:
            stmt, row_level = (slot_medians[("postgresql", level, action)] for level in LEVELS)
            ratios = [r / s for s, r in zip(stmt, row_level, strict=True)]
            spread.append(f"{action} {min(ratios):.2f}-{max(ratios):.2f}")
        pg = ("On PostgreSQL the slots alternate between 0004's statement-level counter triggers and, as the "
              "baseline, 0001's row-level ones (the migrations down to 0003 and back up to head between slots; "
              "0001's row triggers fire on UPDATE OF the counted columns only, 0004's on every UPDATE, the lease "
              "renewal's included, which they net to no change); the ratio of one round's two slots (row / "
              "statement) ranged " + ", ".join(spread) + ". ")
    return (f"Single-box writes: each call is one label-tool action in its own run_write transaction (the "
            f"lease renewal, then db.actions through labeltool.box_ops.DBOps with the expected version) on a "
            f"different random pending auto box: accept it, or edit its length (a new human correction "
            f"supersedes it); {rounds} round(s) of two slots, each slot {CALLS} calls per action and "
            f"backend, all interleaved; value = median of the per-slot medians. " + pg +
            "SQLite (row triggers only) runs in every slot, on a copy of the cached file. Afterwards the "
            "counters equal the GROUP BY recount (status --exact) on every backend, and the recount moved by "
            "exactly what the calls did. ")
