"""DB at the paper's scale: 102,544 frames, ~5 boxes each, 25 % in the verification subset.

Times (median over repeats, each call in a fresh session with varied inputs) the label tool's hot
queries against a naive baseline measured in the same run (load the rows into Python and filter
there), and streams the training set end to end in a child process to record its peak RSS next
to the naive load's. The filled SQLite file is cached (RADARLABEL_BENCH_CACHE, default
/tmp/radarlabel-bench) and rebuilt when the schema revision or the fill changes.

Run alone: .venv/bin/python -m benchmarks.run --only bench_db --out /tmp/bench_db.md
"""
from __future__ import annotations

import argparse
import json
import os
import random
import resource
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.common import median_time, row

N_FRAMES = 102_544
BOXES_PER_FRAME = 5.0
FILL_VERSION = 2  # bump when db/synthetic.py changes what it writes
LIMIT_MS = 20.0


def cache_dir() -> Path:
    return Path(os.environ.get("RADARLABEL_BENCH_CACHE", "/tmp/radarlabel-bench"))


def cached_db() -> tuple[Path, dict]:
    """The filled DB file (building it on first use) and its fill statistics."""
    from db.engine import head_revision, open_db
    from db.synthetic import fill_synthetic, stats_dict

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


# ----------------------------------------------------------------------------- child: memory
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


def _child(mode: str, db_path: str) -> dict:
    """Runs in a fresh process so ru_maxrss is this measurement's peak alone."""
    from sqlalchemy import select
    from sqlalchemy.orm import Session

    from db.engine import open_db
    from db.models import Box, Frame
    from db.queries import CURRENT_REVIEW, FINAL_REVIEW, training_set

    engine = open_db(db_path)
    with Session(engine) as s:  # warm imports and the connection before the baseline RSS
        s.scalar(select(Frame.id).limit(1))
    rss0 = peak_rss_kb()
    t0 = time.perf_counter()
    n_frames = n_boxes = 0
    with Session(engine) as s:
        if mode == "stream":
            for _frame, boxes in training_set(s, "both", "train"):
                n_frames += 1
                n_boxes += len(boxes)
        else:  # naive: every frame and box row fetched into Python, grouped there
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
    dt = time.perf_counter() - t0
    engine.dispose()
    return {"frames": n_frames, "boxes": n_boxes, "seconds": dt, "rss0_kb": rss0,
            "peak_kb": peak_rss_kb()}


def _run_child(mode: str, db_path: Path) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-m", "benchmarks.bench_db", "--child", mode, "--db", str(db_path)],
                         capture_output=True, text=True, check=True, env=env,
                         cwd=str(Path(__file__).resolve().parent.parent))
    return json.loads(out.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- timings
def run(quick: bool = False) -> dict:
    from sqlalchemy import select
    from sqlalchemy.orm import Session

    from db import queries as q
    from db.engine import open_db
    from db.models import Box, Frame

    t_start = time.perf_counter()
    path, fill = cached_db()
    # Memory first, in fresh child processes, before this process holds anything big.
    stream = _run_child("stream", path)
    naive_stream = _run_child("naive", path)
    assert (stream["frames"], stream["boxes"]) == (naive_stream["frames"], naive_stream["boxes"])
    engine = open_db(path)
    repeats, naive_repeats = (9, 1) if quick else (41, 3)
    rng = random.Random(0)
    with Session(engine) as s:
        subset_ids = list(s.scalars(select(Frame.id).where(Frame.in_subset.is_(True)).order_by(Frame.subset_order)))
        all_ids = [rng.randint(1, N_FRAMES) for _ in range(256)]
        summary = q.progress_summary(s)
    afters = [None] + [rng.choice(subset_ids) for _ in range(255)]

    def cycler(values):
        it = iter(values * 1000)
        return lambda: next(it)

    next_after = cycler(afters)
    next_id = cycler(all_ids)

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
    F, B = Frame.__table__, Box.__table__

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
            out = {"frames": len(frames), "subset": sum(f.in_subset for f in frames),
                   "boxes": {}, "review": {}}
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
    assert t_next_unverified() is not None
    with Session(engine) as s:
        fast = q.next_unverified_frame(s)
        assert n_next_unverified().id == fast.id
        assert q.progress_summary(s) == q.progress_summary(s, exact=True)

    ms = 1000.0
    fast_nu = median_time(t_next_unverified, repeats=repeats) * ms
    fast_sum = median_time(t_summary, repeats=repeats) * ms
    fast_fb = median_time(t_frame_boxes, repeats=repeats) * ms
    fast_nf = median_time(t_next_frame, repeats=repeats) * ms
    exact_sum = median_time(t_summary_exact, repeats=max(3, repeats // 8)) * ms
    naive_nu = median_time(n_next_unverified, repeats=naive_repeats, warmup=0) * ms
    naive_sum = median_time(n_summary, repeats=naive_repeats, warmup=0) * ms
    naive_fb = median_time(n_frame_boxes, repeats=naive_repeats, warmup=0) * ms
    naive_nf = median_time(n_next_frame, repeats=naive_repeats, warmup=0) * ms
    engine.dispose()
    mb = 1.0 / 1024.0
    naive_what = "naive: every row fetched into Python, filtered there"
    rows = [
        row("next unverified frame of the subset", fast_nu, "ms", naive_nu, naive_what),
        row("progress summary (status --json), counters", fast_sum, "ms", naive_sum, naive_what),
        row("progress summary, SQL GROUP BY recount (--exact)", exact_sum, "ms", naive_sum, naive_what),
        row("one frame with its boxes", fast_fb, "ms", naive_fb, naive_what),
        row("next frame (drive, index order)", fast_nf, "ms", naive_nf, naive_what),
        row(f"training set streamed (both, train: {stream['frames']:,} frames, {stream['boxes']:,} boxes)",
            stream["frames"] / stream["seconds"], "frames/s",
            naive_stream["frames"] / naive_stream["seconds"], "naive: load all, group in Python", True),
        row("peak RSS while streaming the training set", stream["peak_kb"] * mb, "MiB",
            naive_stream["peak_kb"] * mb, "naive load of the same set"),
        row("RSS growth during the training-set stream", (stream["peak_kb"] - stream["rss0_kb"]) * mb, "MiB",
            (naive_stream["peak_kb"] - naive_stream["rss0_kb"]) * mb, "naive load of the same set"),
    ]
    over = [r["what"] for r in rows[:5] if r["what"] != "progress summary, SQL GROUP BY recount (--exact)"
            and r["value"] >= LIMIT_MS]
    notes = (f"SQLite file in WAL mode, {path.stat().st_size / 2**20:.0f} MiB: {fill['frames']:,} frames in "
             f"{fill['drives']} drives, {fill['boxes']:,} box rows (auto, human corrections/additions, "
             f"predictions on the test split), {fill['subset']:,} frames in the subset, {fill['verified']:,} "
             f"verified. Live counts: {summary['boxes']}. The fill (db/synthetic.py) took {fill['seconds']:.0f} s"
             f"{' in this run' if fill.get('filled_in_this_run') else ' when the cache was built'}. "
             f"Each timed call opens a fresh session; inputs vary per call (random subset positions / frame ids). "
             f"Issue-3 limit: each label-tool query under {LIMIT_MS:.0f} ms: "
             f"{'met' if not over else 'MISSED for ' + ', '.join(over)}. "
             f"The training set is streamed in a child process (keyset pages of 512 frames); peak RSS is "
             f"VmHWM of that process, with {stream['rss0_kb'] * mb:.0f} MiB already used by Python, "
             f"SQLAlchemy and the open DB before the query. Whole bench took {time.perf_counter() - t_start:.0f} s.")
    return {"title": "Database at the paper's scale (102,544 frames)",
            "command": ".venv/bin/python -m benchmarks.run --only bench_db", "rows": rows, "notes": notes}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--child", choices=("stream", "naive"))
    ap.add_argument("--db")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_child(args.child, args.db)))
        return 0
    print(json.dumps(run(quick=args.quick), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
