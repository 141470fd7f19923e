"""DB at the paper's scale: 102,544 frames, ~5 boxes each, 25 % in the verification subset, on
SQLite and on PostgreSQL.

- The rows are made once by db/synthetic.py into a SQLite file, cached (RADARLABEL_BENCH_CACHE,
  default /tmp/radarlabel-bench) and rebuilt when the schema revision or the fill changes. The
  PostgreSQL database is a new one on the throwaway loopback cluster of tests/pg_server.py (or the
  server RADARLABEL_TEST_PG_URL names), loaded with the same rows by COPY (counter triggers off
  during the copy, db.queries.rebuild_counters after it, then VACUUM ANALYZE), so both backends
  answer the same questions about the same data.
- The label tool's hot queries (next unverified frame, progress summary, one frame with its
  boxes, next frame) are timed against a naive baseline measured in the same run (load the rows
  into Python and filter there); each call opens a fresh session and the inputs vary per call.
  The calls of every query, fast and naive, on both backends, are interleaved over the run.
- The bulk operations (streaming the training set, drawing the 25 % subset with
  review.sampling on a copy of the DB whose subset was cleared, `radarlabel export` as JSON
  lines and as KITTI BEV files) each run in a fresh child process that records its time and its
  peak RSS (VmHWM), so each memory figure is one operation's alone. The same child loading the
  frames and boxes tables whole is the reference: no operation may come near it.
- The label tool's single-box write path (benchmarks/db_edits.py): accept one pending auto box,
  edit one box's length, each its own transaction as the label tool commits it, on a copy of the
  SQLite file and on the PostgreSQL database; there with 0004's statement-level counter triggers
  against 0001's row-level ones as the baseline, switched by the migrations in alternating rounds.

Run alone: .venv/bin/python -m benchmarks.run --only bench_db --out /tmp/bench_db.md
One part alone (JSON on stdout): .venv/bin/python -m benchmarks.bench_db --only sample --reps 3
(or --only hot; --only edits, where --reps is the rounds per trigger kind).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psycopg
from sqlalchemy import select
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session

from benchmarks import db_edits
from benchmarks.common import (
    interleaved_medians,
    peak_rss_kb,
    pg_create_database,
    pg_drop_database,
    pg_is_throwaway,
    row,
)
from db import queries as q
from db.engine import head_revision, open_db, session_scope
from db.models import Box, Frame
from db.queries import CURRENT_REVIEW, FINAL_REVIEW, training_set
from db.synthetic import fill_synthetic, stats_dict
from review.export import export_labels
from review.sampling import sample_subset

N_FRAMES = 102_544
BOXES_PER_FRAME = 5.0
FILL_VERSION = 2  # bump when db/synthetic.py changes what it writes
LIMIT_MS = 20.0
SAMPLE_FRACTION = 0.25
RSS_SHARE_LIMIT = 0.25   # an operation's RSS growth must stay below this share of the whole-table load
# tables copied into PostgreSQL, parents first (foreign keys); the counters are rebuilt, not copied
COPY_TABLES = ("annotators", "model_runs", "drives", "frames", "boxes", "truth_boxes", "gold_reviews", "audit_log")
ROOT = Path(__file__).resolve().parent.parent


def cache_dir() -> Path:
    return Path(os.environ.get("RADARLABEL_BENCH_CACHE", "/tmp/radarlabel-bench"))


def cached_db() -> tuple[Path, dict]:
    """The filled DB file (building it on first use) and its fill statistics."""
    d = cache_dir()
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"db_{N_FRAMES}_rev{head_revision()}_fill{FILL_VERSION}.sqlite"
    meta_path = path.with_suffix(".json")
    if path.exists() and meta_path.exists():
        return path, json.loads(meta_path.read_text())
    tmp = path.with_name(path.name + ".building")
    for p in (tmp, Path(str(tmp) + "-wal"), Path(str(tmp) + "-shm")):
        p.unlink(missing_ok=True)
    engine = open_db(tmp, create=True)
    stats = stats_dict(fill_synthetic(engine, N_FRAMES, BOXES_PER_FRAME,
                                      progress=lambda m: print(m, file=sys.stderr, flush=True)))
    with engine.connect() as conn:
        conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
    engine.dispose()
    os.replace(tmp, path)
    meta_tmp = meta_path.with_name(meta_path.name + ".tmp")
    meta_tmp.write_text(json.dumps(stats))
    os.replace(meta_tmp, meta_path)
    return path, dict(stats, filled_in_this_run=True)


# ----------------------------------------------------------------------------- PostgreSQL copy
def _pg_raw_exec(url: str, *sql: str) -> None:
    """Statements outside a transaction (VACUUM, settings) on url's database."""
    u = make_url(url)
    with psycopg.connect(host=u.host, port=u.port, user=u.username, dbname=u.database, autocommit=True) as conn:
        for s in sql:
            conn.execute(s)


def load_postgres(sqlite_file: Path) -> tuple[str, float]:
    """A new PostgreSQL database holding the rows of the SQLite fill; (URL, seconds it took).

    db/synthetic.py inserts through the per-row counter triggers, which on PostgreSQL update the
    same few counter rows once per inserted row inside one transaction (10,000 frames take over a
    minute, and the time grows faster than the row count), so the rows are COPYed with triggers off
    (session_replication_role = replica) and the counters rebuilt from the data afterwards.
    """
    t0 = time.perf_counter()
    url = pg_create_database("rl_bench_db")
    open_db(url, create=True).dispose()           # the schema, by the migrations
    u = make_url(url)
    src = sqlite3.connect(f"file:{sqlite_file}?mode=ro", uri=True)
    try:
        with psycopg.connect(host=u.host, port=u.port, user=u.username, dbname=u.database) as conn:
            conn.execute("SET session_replication_role = replica")
            for table in COPY_TABLES:
                pg_cols = {r[0] for r in conn.execute(
                    "SELECT column_name FROM information_schema.columns WHERE table_name = %s", (table,))}
                cols = [r[1] for r in src.execute(f'PRAGMA table_info("{table}")') if r[1] in pg_cols]
                if not cols:
                    continue
                names = ", ".join(f'"{c}"' for c in cols)
                with conn.cursor().copy(f'COPY "{table}" ({names}) FROM STDIN') as cp:
                    for r in src.execute(f'SELECT {names} FROM "{table}"'):
                        cp.write_row(r)
                if "id" in cols:
                    conn.execute(f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                                 f"coalesce((SELECT max(id) FROM \"{table}\"), 0) + 1, false)")
            conn.commit()
    finally:
        src.close()
    engine = open_db(url)
    try:
        with session_scope(engine, write=True) as s:
            q.rebuild_counters(s)
    finally:
        engine.dispose()
    _pg_raw_exec(url, "VACUUM ANALYZE")   # the cluster runs without autovacuum: stats and visibility map now
    return url, time.perf_counter() - t0


# ----------------------------------------------------------------------------- copies for sampling and edits
def _sqlite_copy(path: str, tmp: Path, what: str) -> Path:
    """A scratch copy of the (checkpointed) SQLite file: the cached one stays as filled."""
    dst = tmp / f"{what}-{time.monotonic_ns()}.sqlite"
    shutil.copyfile(path, dst)
    return dst


def _subset_free_copy(backend: str, url: str, tmp: Path) -> str:
    """A copy of the DB with the verification subset cleared (what `radarlabel sample` starts from)."""
    clear = "UPDATE frames SET in_subset = {f}, subset_order = NULL, subset_priority = NULL WHERE in_subset"
    if backend == "sqlite":
        dst = _sqlite_copy(url, tmp, "sample")
        con = sqlite3.connect(dst)
        con.execute("PRAGMA synchronous=OFF")
        con.execute(clear.format(f=0))       # the counter triggers keep stats_frame_counts right
        con.commit()
        con.close()
        return str(dst)
    pg_url = pg_create_database("rl_bench_sample", template=make_url(url).database)
    engine = open_db(pg_url)
    try:
        with session_scope(engine, write=True) as s:
            s.connection().exec_driver_sql("SET LOCAL session_replication_role = replica")
            s.connection().exec_driver_sql(clear.format(f="false"))
            q.rebuild_counters(s)
    finally:
        engine.dispose()
    _pg_raw_exec(pg_url, "VACUUM ANALYZE frames")
    return pg_url


def _drop_copy(backend: str, url: str) -> None:
    if backend == "sqlite":
        for p in (url, url + "-wal", url + "-shm"):
            Path(p).unlink(missing_ok=True)
    else:
        pg_drop_database(url)


# ----------------------------------------------------------------------------- child: one operation
HOT_CALLS = 300


def _child(op: str, db_url: str, out_dir: str | None) -> dict:
    """Runs in a fresh process, so the peak RSS is this operation's alone (the module's imports,
    review.export and review.sampling included, are loaded before the baseline is read)."""
    engine = open_db(db_url)
    with Session(engine) as s:  # warm imports and the connection before the baseline RSS
        s.scalar(select(Frame.id).limit(1))
        subset_ids = list(s.scalars(select(Frame.id).where(Frame.in_subset.is_(True)).order_by(Frame.subset_order)
                                    .limit(2000))) if op in ("next_unverified", "next_frame", "frame_boxes") else []
        max_id = s.scalar(select(Frame.id).order_by(Frame.id.desc()).limit(1)) or 1
    rng = random.Random(1)
    rss0 = peak_rss_kb()
    t0 = time.perf_counter()
    n_frames = n_boxes = 0
    with Session(engine) as s:
        if op == "stream":
            for _frame, boxes in training_set(s, "both", "train"):
                n_frames += 1
                n_boxes += len(boxes)
        elif op == "naive":  # every frame and box row fetched into Python, grouped there
            frames = [f for f in s.execute(select(Frame.__table__)).all()
                      if f.split == "train" and f.verification != "flagged"]
            by: dict[int, list] = {}
            for b in s.execute(select(Box.__table__)).all():
                if b.deleted_at is None and b.source != "prediction":
                    by.setdefault(b.frame_id, []).append(b)
            for f in frames:
                keep = FINAL_REVIEW if f.verification == "verified" else CURRENT_REVIEW
                n_frames += 1
                n_boxes += sum(1 for b in by.get(f.id, ()) if b.review in keep)
        elif op == "next_unverified":
            for _ in range(HOT_CALLS):
                n_frames += q.next_unverified_frame(s, after_frame_id=rng.choice(subset_ids)) is not None
                s.expunge_all()
        elif op == "next_frame":
            for _ in range(HOT_CALLS):
                n_frames += q.next_frame(s, rng.randint(1, max_id)) is not None
                s.expunge_all()
        elif op == "frame_boxes":
            for _ in range(HOT_CALLS):
                n_boxes += len(q.frame_with_boxes(s, rng.randint(1, max_id)).boxes)
                n_frames += 1
                s.expunge_all()
        elif op == "summary":
            for _ in range(HOT_CALLS):
                n_frames = q.progress_summary(s)["frames"]
        elif op == "summary_exact":
            n_frames = q.progress_summary(s, exact=True)["frames"]
        elif op in ("export-json", "export-kitti"):
            m = export_labels(engine, "json" if op == "export-json" else "kitti-bev", out_dir)
            n_frames, n_boxes = m["frames"], m["boxes"]
        elif op == "sample":
            r = sample_subset(engine, SAMPLE_FRACTION, seed=0)
            n_frames, n_boxes = r.added, r.adjacent_pairs
        else:
            raise ValueError(f"unknown operation {op!r}")
    dt = time.perf_counter() - t0
    engine.dispose()
    return {"op": op, "frames": n_frames, "boxes": n_boxes, "seconds": dt, "rss0_kb": rss0, "peak_kb": peak_rss_kb()}


def _run_child(op: str, db_url: str, out_dir: str | None = None) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "benchmarks.bench_db", "--child", op, "--db", db_url]
    if out_dir:
        cmd += ["--out-dir", out_dir]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(ROOT))
    if out.returncode != 0:
        raise RuntimeError(f"bench_db child {op} on {db_url} failed: {out.stderr.strip()[-2000:]}")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["growth_mib"] = (res["peak_kb"] - res["rss0_kb"]) / 1024.0
    return res


def _bulk_child(backend: str, url: str, op: str, tmp: Path) -> dict:
    """One bulk operation in a fresh child: an export into a scratch folder, the subset draw on a
    subset-free copy of the DB (both removed afterwards)."""
    out_dir = copy = None
    if op.startswith("export"):
        out_dir = str(tmp / f"export-{backend}-{time.monotonic_ns()}")
    if op == "sample":
        copy = url = _subset_free_copy(backend, url, tmp)
    try:
        return _run_child(op, url, out_dir)
    finally:
        if out_dir:
            shutil.rmtree(out_dir, ignore_errors=True)
        if copy:
            _drop_copy(backend, copy)


# ----------------------------------------------------------------------------- hot queries
def _hot_fns(engine, rng: random.Random) -> dict:
    """name -> (fast fn, naive fn or None) for the label tool's per-action queries."""
    with Session(engine) as s:
        subset_ids = list(s.scalars(select(Frame.id).where(Frame.in_subset.is_(True)).order_by(Frame.subset_order)))
        n = s.scalar(select(Frame.id).order_by(Frame.id.desc()).limit(1))
    afters = [None] + [rng.choice(subset_ids) for _ in range(255)]
    all_ids = [rng.randint(1, n) for _ in range(256)]

    def cycler(values):
        state = {"i": 0}

        def nxt():
            state["i"] += 1
            return values[state["i"] % len(values)]
        return nxt

    next_after, next_id = cycler(afters), cycler(all_ids)
    F, B = Frame.__table__, Box.__table__

    def t_next_unverified():
        with Session(engine) as s:
            return q.next_unverified_frame(s, after_frame_id=next_after())

    def t_summary():
        with Session(engine) as s:
            return q.progress_summary(s)

    def t_summary_exact():
        with Session(engine) as s:
            return q.progress_summary(s, exact=True)

    def t_frame_boxes():
        with Session(engine) as s:
            return q.frame_with_boxes(s, next_id())

    def t_next_frame():
        with Session(engine) as s:
            return q.next_frame(s, next_id())

    # Naive versions: the same answers from every row fetched into Python (Core rows, which is
    # several times faster than ORM objects, so the baseline is not a straw man).
    def n_next_unverified():
        with Session(engine) as s:
            frames = s.execute(select(F)).all()
            pending = {b.frame_id for b in s.execute(select(B)).all() if b.review == "pending" and b.deleted_at is None}
            todo = sorted((f for f in frames if f.in_subset and f.verification in ("unverified", "in_progress")),
                          key=lambda f: f.subset_order)
            return next((f for f in todo if f.id in pending), todo[0] if todo else None)

    def n_summary():
        with Session(engine) as s:
            frames = s.execute(select(F)).all()
            boxes = s.execute(select(B)).all()
            out = {"frames": len(frames), "subset": sum(bool(f.in_subset) for f in frames), "boxes": {}, "review": {}}
            for b in boxes:
                if b.deleted_at is None:
                    out["boxes"][b.source] = out["boxes"].get(b.source, 0) + 1
                    if b.review:
                        out["review"][b.review] = out["review"].get(b.review, 0) + 1
            return out

    def n_frame_boxes():
        fid = next_id()
        with Session(engine) as s:
            frame = next(f for f in s.execute(select(F)).all() if f.id == fid)
            return frame, [b for b in s.execute(select(B)).all() if b.frame_id == fid and b.deleted_at is None]

    def n_next_frame():
        fid = next_id()
        with Session(engine) as s:
            frames = sorted(s.execute(select(F)).all(), key=lambda f: (f.drive_id, f.frame_index))
            pos = next(i for i, f in enumerate(frames) if f.id == fid)
            return frames[pos + 1] if pos + 1 < len(frames) else None

    # Sanity: the fast and naive answers agree before anything is timed.
    with Session(engine) as s:
        fast = q.next_unverified_frame(s)
        assert fast is not None and n_next_unverified().id == fast.id
        assert q.progress_summary(s) == q.progress_summary(s, exact=True)
    return {"next unverified frame of the subset": (t_next_unverified, n_next_unverified),
            "progress summary (status --json), counters": (t_summary, n_summary),
            "progress summary, SQL GROUP BY recount (--exact)": (t_summary_exact, None),
            "one frame with its boxes": (t_frame_boxes, n_frame_boxes),
            "next frame (drive, index order)": (t_next_frame, n_next_frame)}


# ----------------------------------------------------------------------------- single-box writes
EDIT_ROUNDS = 6   # rounds of the full run (slots statement, row | row, statement | ...): one slot's
                  # median moves by 10-20 % with the load of a shared 2-core machine


def _edits(backends: dict, tmp: Path, rounds: int) -> dict[tuple[str, str, str], list[float]]:
    """benchmarks.db_edits on a copy of the SQLite file and on the PostgreSQL database itself (it is
    dropped after the run, and this part runs last)."""
    urls = dict(backends, sqlite=str(_sqlite_copy(backends["sqlite"], tmp, "edits")))
    engines = {b: open_db(u) for b, u in urls.items()}
    try:
        return db_edits.measure(engines, rounds)
    finally:
        for eng in engines.values():
            eng.dispose()
        _drop_copy("sqlite", urls["sqlite"])


# ----------------------------------------------------------------------------- the benchmark
def run(quick: bool = False, only: str | None = None, reps: int = 3) -> dict:
    """The whole benchmark, or with `only` one part of it (see _measure_only)."""
    t_start = time.perf_counter()
    path, fill = cached_db()
    backends = {"sqlite": str(path)}
    pg_error = pg_load_s = None
    try:
        pg_url, pg_load_s = load_postgres(path)
        backends["postgresql"] = pg_url
    except Exception as exc:  # noqa: BLE001 - the SQLite figures stand alone; the notes say why
        pg_error = f"{type(exc).__name__}: {exc}"
        print(f"bench_db: PostgreSQL part not run: {pg_error}", file=sys.stderr)
    tmp = Path(tempfile.mkdtemp(prefix="bench-db-"))
    try:
        if only:
            return _measure_only(only, reps, backends, tmp)
        return _measure(quick, path, fill, backends, pg_error, pg_load_s, tmp, t_start)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if "postgresql" in backends:
            pg_drop_database(backends["postgresql"])


ONLY_PARTS = ("sample", "hot", "edits")


def _measure_only(part: str, reps: int, backends: dict, tmp: Path) -> dict:
    """One part alone, for checking a change to it: 'sample' is the 25 % subset draw, `reps` runs
    per backend, each in a fresh child on a subset-free copy, the backends alternating (seconds);
    'hot' is the label tool's hot queries, fast calls only, interleaved (median ms); 'edits' is the
    single-box write path, `reps` rounds per PostgreSQL trigger kind (median ms, and per slot)."""
    names = list(backends)
    if part == "sample":
        runs: dict[str, list[float]] = {b: [] for b in names}
        for r in range(reps):
            for b in (names if r % 2 == 0 else names[::-1]):
                runs[b].append(_bulk_child(b, backends[b], "sample", tmp)["seconds"])
        return {f"{b}: subset draw s": {"median": statistics.median(v), "runs": v} for b, v in runs.items()}
    if part == "hot":
        engines = {b: open_db(u) for b, u in backends.items()}
        try:
            fns = {(b, what): fast for b, eng in engines.items()
                   for what, (fast, _naive) in _hot_fns(eng, random.Random(0)).items()}
            med = interleaved_medians(fns, {k: max(3, reps) if "exact" in k[1] else 41 for k in fns}, warmup=1)
        finally:
            for eng in engines.values():
                eng.dispose()
        return {f"{b}: {what} ms": 1000.0 * v for (b, what), v in med.items()}
    if part == "edits":
        slots = _edits(backends, tmp, reps)
        return {r["what"] + " ms": {"median": r["value"], "row_triggers_median": r["baseline"], "ratio": r["ratio"]}
                for r in db_edits.rows(slots, names)} | {
            f"{b}, {level}-level: {action} ms per slot": [1000.0 * v for v in vals]
            for (b, level, action), vals in slots.items()}
    raise ValueError(f"--only must be one of {', '.join(ONLY_PARTS)}, got {part!r}")


def _measure(quick: bool, path: Path, fill: dict, backends: dict, pg_error: str | None, pg_load_s: float | None,
             tmp: Path, t_start: float) -> dict:
    names = list(backends)
    # 1. Memory and bulk operations, each in a fresh child process, backends alternating.
    # runs per bulk operation: the subset draw twice in a full run (each needs a fresh copy of the
    # DB), the exports three times
    bulk_reps = {"sample": 1, "export-json": 1, "export-kitti": 1} if quick else \
        {"sample": 2, "export-json": 3, "export-kitti": 3}
    children: dict[tuple[str, str], list[dict]] = {}

    def child(backend: str, op: str) -> None:
        children.setdefault((backend, op), []).append(_bulk_child(backend, backends[backend], op, tmp))

    for op in ("naive", "stream", "next_unverified", "next_frame", "frame_boxes", "summary", "summary_exact"):
        for b in names:
            child(b, op)
    for r in range(max(bulk_reps.values())):
        for op in ("sample", "export-json", "export-kitti"):
            if r < bulk_reps[op]:
                for b in (names if r % 2 == 0 else names[::-1]):
                    child(b, op)
    for b in names:
        s, n = children[(b, "stream")][0], children[(b, "naive")][0]
        assert (s["frames"], s["boxes"]) == (n["frames"], n["boxes"]), (b, s, n)
    if len(names) == 2:  # both backends return the same training set, export and subset size
        for op in ("stream", "export-json", "sample"):
            a, c = children[(names[0], op)][0], children[(names[1], op)][0]
            assert (a["frames"], a["boxes"]) == (c["frames"], c["boxes"]), (op, a, c)

    # 2. Hot queries, fast and naive, both backends, interleaved.
    repeats_fast, repeats_naive = (9, 1) if quick else (41, 2)
    engines = {b: open_db(u) for b, u in backends.items()}
    fns, reps = {}, {}
    summaries = {}
    try:
        for b, eng in engines.items():
            with Session(eng) as s:
                summaries[b] = q.progress_summary(s)
            for what, (fast, naive) in _hot_fns(eng, random.Random(0)).items():
                exact = "exact" in what
                fns[(b, what, "fast")] = fast
                reps[(b, what, "fast")] = max(3, repeats_fast // 8) if exact else repeats_fast
                if naive is not None:
                    fns[(b, what, "naive")] = naive
                    reps[(b, what, "naive")] = repeats_naive
        if len(names) == 2:
            assert summaries[names[0]] == summaries[names[1]], summaries
        med = interleaved_medians(fns, reps, warmup=1)
    finally:
        for eng in engines.values():
            eng.dispose()

    # 3. Single-box writes (last: they change the PostgreSQL database).
    edit_rounds = 1 if quick else EDIT_ROUNDS
    edit_slots = _edits(backends, tmp, edit_rounds)

    # 4. Rows.
    ms, mb = 1000.0, 1.0 / 1024.0
    naive_what = "naive: every row fetched into Python, filtered there"
    hot_names = list(_HOT_ORDER)
    rows = []
    over: list[str] = []
    rss_lines = []
    rss_ok = True

    def bulk(b: str, op: str, key: str = "seconds") -> float:
        return statistics.median(c[key] for c in children[(b, op)])

    for b in names:
        for what in hot_names:
            fast = med[(b, what, "fast")] * ms
            naive_key = (b, what, "naive")
            base_key = naive_key if naive_key in med else (b, "progress summary (status --json), counters", "naive")
            rows.append(row(f"{b}: {what}", fast, "ms", med[base_key] * ms, naive_what))
            if "exact" not in what and fast >= LIMIT_MS:
                over.append(f"{b}: {what}")
        s, n = children[(b, "stream")][0], children[(b, "naive")][0]
        rows.append(row(f"{b}: training set streamed (both, train: {s['frames']:,} frames, {s['boxes']:,} boxes)",
                        s["frames"] / s["seconds"], "frames/s", n["frames"] / n["seconds"],
                        "naive: load all, group in Python", True))
        ref = None if b == names[0] else names[0]
        for op, label in (("sample", f"draw the {SAMPLE_FRACTION:.0%} subset (review.sampling, "
                                     f"{children[(b, 'sample')][0]['frames']:,} frames)"),
                          ("export-json", f"export JSON lines ({children[(b, 'export-json')][0]['frames']:,} "
                                          "verified frames)"),
                          ("export-kitti", "export KITTI BEV files (one file per frame)")):
            rows.append(row(f"{b}: {label}", bulk(b, op), "s", bulk(ref, op) if ref else None,
                            f"{ref}, same run" if ref else ""))
        whole = n["growth_mib"]
        growth = {op: statistics.median(c["growth_mib"] for c in children[(b, op)])
                  for op in ("stream", "next_unverified", "next_frame", "frame_boxes", "summary", "summary_exact",
                             "sample", "export-json", "export-kitti")}
        worst = max(growth, key=growth.get)
        rows.append(row(f"{b}: peak RSS growth of the hungriest operation ({worst})", growth[worst], "MiB", whole,
                        "naive load of the frames and boxes tables"))
        rss_ok = rss_ok and growth[worst] < RSS_SHARE_LIMIT * whole
        rss_lines.append(f"{b}: " + ", ".join(f"{op} {v:.1f}" for op, v in growth.items())
                         + f" MiB (whole-table load {whole:.0f} MiB, base {n['rss0_kb'] * mb:.0f} MiB)")
    rows += db_edits.rows(edit_slots, names)
    stats = fill
    live = summaries[names[0]]["boxes"]
    where = ("the throwaway loopback cluster of tests/pg_server.py (fsync, synchronous_commit and "
             "full_page_writes off, autovacuum off: its test settings)" if pg_is_throwaway()
             else "the server RADARLABEL_TEST_PG_URL names")
    pg_part = (f"PostgreSQL: a new database on {where}, loaded with the same rows by COPY in {pg_load_s:.0f} s; "
               "summaries, training set, export and subset size agree between the backends. "
               if pg_error is None else f"PostgreSQL part NOT run: {pg_error}. ")
    pg_sample = ("The subset draw writes its "
                 f"{children[(names[-1], 'sample')][0]['frames']:,} frames with one UPDATE ... FROM "
                 "(db.ingest.add_to_subset): from unnest(arrays) on PostgreSQL, where the counters follow by "
                 "statement-level triggers (migration 0004: one net delta per counter row per statement; before it, "
                 "a row trigger updated the same few counter rows once per frame, 44.8 s for this draw), from a temp "
                 "table on SQLite (row triggers). " if len(names) == 2 else "")
    notes = (f"SQLite file in WAL mode (synchronous=FULL), {path.stat().st_size / 2**20:.0f} MiB: {stats['frames']:,} "
             f"frames in {stats['drives']} drives, {stats['boxes']:,} box rows (auto, human corrections/additions, "
             f"predictions on the test split), {stats['subset']:,} frames in the subset, {stats['verified']:,} "
             f"verified. Live counts: {live}. The fill (db/synthetic.py) took {stats['seconds']:.0f} s"
             f"{' in this run' if stats.get('filled_in_this_run') else ' when the cache was built'}. " + pg_part +
             f"Each timed query call opens a fresh session; inputs vary per call (random subset positions / frame "
             f"ids); the fast and naive calls of both backends are interleaved. Issue-3 limit: each label-tool query "
             f"under {LIMIT_MS:.0f} ms: {'met' if not over else 'MISSED for ' + ', '.join(over)}. "
             f"Bulk operations: median of {bulk_reps['sample']} run(s) of the subset draw and "
             f"{bulk_reps['export-json']} "
             f"of each export per backend, every run in a fresh child process, the backends alternating; the subset "
             f"is drawn on a copy of the DB whose subset was cleared. " + pg_sample + "Peak RSS growth per "
             f"operation (VmHWM of the child minus its RSS after imports and connecting; the hot queries run "
             f"{HOT_CALLS} calls each): " + "; ".join(rss_lines) + ". No operation loads a whole table (each grows "
             f"by under {RSS_SHARE_LIMIT:.0%} of the whole-table load): {'met' if rss_ok else 'NOT MET'}. "
             f"The PostgreSQL server's own memory is not in these figures. "
             + db_edits.note(edit_slots, edit_rounds, names) +
             f"Whole bench took {time.perf_counter() - t_start:.0f} s.")
    return {"title": "Database at the paper's scale (102,544 frames), SQLite and PostgreSQL",
            "command": ".venv/bin/python -m benchmarks.run --only bench_db", "rows": rows, "notes": notes}


_HOT_ORDER = ("next unverified frame of the subset", "progress summary (status --json), counters",
              "progress summary, SQL GROUP BY recount (--exact)", "one frame with its boxes",
              "next frame (drive, index order)")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--child")
    ap.add_argument("--db")
    ap.add_argument("--out-dir")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", choices=ONLY_PARTS, help="run one part alone: the subset draw or the hot queries")
    ap.add_argument("--reps", type=int, default=3, help="with --only: subset draws per backend")
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_child(args.child, args.db, args.out_dir)))
        return 0
    print(json.dumps(run(quick=args.quick, only=args.only, reps=args.reps), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
