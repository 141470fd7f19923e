"""Label tool: five simulated reviewers at once on one server, on SQLite and on PostgreSQL.

- One label-tool server (labeltool.app.LabelApp) runs in its own process; each simulated reviewer
  is a headless viser client (tests/wsclient.py: viser's wire protocol, no browser) in its own
  process, so neither the clients' decoding nor each other's work shares a Python interpreter
  with the server.
- Each client first types its own annotator name into the "Annotator" panel (so the frame leases
  keep them on different frames) and then reviews as fast as the server lets it, one action at a
  time: select a box (J), accept it (Y), select the next box (J), type a new length into the
  "Length (m)" field (committed by the app after its 0.4 s typing pause), accept all (G), mark
  the frame verified (V, which opens the next unverified frame). A frame that opens read-only
  because another client leased it first (two clients asked for the next free frame at once) is
  left with "Next unverified frame" (U), as a person would.
- Latency: from sending an action until the side panel's status line (the last update the app
  sends for an action; it holds the action's result and the saved-action counter) arrives.
  Throughput: acknowledged actions per second of wall time.
- Baseline: one client reviewing alone on the same server, in the same run; single and
  five-client phases alternate. The other four clients stay connected and idle while one works.
- After the run the database is checked: every acknowledged write (accept, edit, accept all,
  mark verified) of each annotator must be in the audit log, one row each, and every frame a
  client saw marked verified must be verified by that annotator.

The review project is labeltool.synthetic's (frames with a 100k-point sweep, two radar images
and 5 pending auto boxes) with its files reused cyclically for more frames. Gold frames are off
(ControllerConfig(gold_share=0)) so every acknowledged action is a DB write or a pure selection.

Run alone: .venv/bin/python -m benchmarks.run --only bench_labeltool_clients --out /tmp/clients.md
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import statistics
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path

from sqlalchemy import func, select

from benchmarks.common import percentile, pg_create_database, pg_drop_database, pg_is_throwaway, row
from benchmarks.review_client import ACK_TIMEOUT_S, client_main
from db import queries as q
from db.engine import open_db, run_write, session_scope
from db.models import Annotator, AuditLog, Drive, Frame
from detector.rerun_serve import free_port
from labeltool.app import LabelApp
from labeltool.controller import ControllerConfig
from labeltool.synthetic import write_fixture

N_CLIENTS = 5
N_POINTS = 100_000
BOXES_PER_FRAME = 5
DISTINCT_FRAMES = 24          # frames with their own files; more frames reuse them cyclically
AUDIT_ACTION = {"accept": "accept_box", "edit": "edit_box", "accept_all": "accept_all", "verify": "mark_frame"}


# ----------------------------------------------------------------------------- the project
def make_project(db: str, data_root: Path, n_frames: int) -> None:
    """labeltool.synthetic's project with DISTINCT_FRAMES frames on disk, grown to n_frames frames
    (the extra frames point at the same files and carry the same auto boxes), all in the subset."""
    write_fixture(db, data_root, n_drives=1, n_frames=DISTINCT_FRAMES, boxes_per_frame=BOXES_PER_FRAME,
                  n_points=N_POINTS, seed=11)
    engine = open_db(db)
    try:
        with session_scope(engine) as s:
            drive_id = s.scalars(select(Drive.id)).one()
            templates = []
            for f in q.iter_frames(s, drive_id=drive_id):
                files = {f"{k}_{c}": getattr(f, f"{k}_{c}") for k in ("img_music", "img_fft", "sweep")
                         for c in ("path", "sha256")}
                boxes = [{"cx": b.cx, "cy": b.cy, "length": b.length, "width": b.width, "yaw": b.yaw,
                          "score": b.score, "auc": b.auc, "z": b.z, "height": b.height,
                          "lidar_points": b.lidar_points, "provenance": b.provenance}
                         for b in q.frame_with_boxes(s, f.id).boxes]
                templates.append((dict(files, sweep_n_points=f.sweep_n_points), boxes))
        rows = [dict(templates[i % DISTINCT_FRAMES][0], index=i, radar_t=100.0 + 0.5 * i, lidar_t=100.004 + 0.5 * i)
                for i in range(DISTINCT_FRAMES, n_frames)]

        def grow(s):
            q.upsert_frames(s, drive_id, rows)
            new = [f for f in q.iter_frames(s, drive_id=drive_id) if f.index >= DISTINCT_FRAMES]
            for f in new:
                q.replace_pending_auto_boxes(s, f.id, templates[f.index % DISTINCT_FRAMES][1])
            ids = [f.id for f in sorted(new, key=lambda f: f.index)]
            q.add_to_subset(s, ids)
            return len(ids)

        run_write(engine, grow)
    finally:
        engine.dispose()


# ----------------------------------------------------------------------------- server process
def _server_main(conn, db_url: str) -> None:
    """The label tool in a process of its own; answers "stats" (saved actions per session) and "stop"."""
    try:
        engine = open_db(db_url)
        app = LabelApp(engine, port=free_port(), annotator="bench", config=ControllerConfig(gold_share=0.0))
        conn.send(("ready", app.port))
        while True:
            msg = conn.recv()
            if msg == "stats":
                conn.send({ui.session.annotator: ui.session.saved_actions for ui in list(app.clients.values())})
            elif msg == "stop":
                break
        app.stop()
        engine.dispose()
        conn.send("stopped")
    except Exception:  # noqa: BLE001 - reported to the parent, which fails the benchmark with it
        conn.send(("error", traceback.format_exc()))



def _recv(conn, what: str, timeout: float = 180.0):
    if not conn.poll(timeout):
        raise TimeoutError(f"bench_labeltool_clients: no answer from the {what} within {timeout:.0f} s")
    msg = conn.recv()
    if isinstance(msg, tuple) and msg[0] == "error":
        raise RuntimeError(f"bench_labeltool_clients: the {what} failed:\n{msg[1]}")
    return msg


# ----------------------------------------------------------------------------- one backend
def _bench_backend(db_url: str, rounds: int, seconds: float) -> dict:
    ctx = mp.get_context("spawn")
    procs = []
    conns = []
    try:
        parent, child = ctx.Pipe()
        server = ctx.Process(target=_server_main, args=(child, db_url), daemon=True)
        server.start()
        procs.append(server)
        _tag, port = _recv(parent, "label-tool server")
        url = f"http://127.0.0.1:{port}/"
        names = [f"bench-c{i}" for i in range(N_CLIENTS)]
        for name in names:   # one at a time: each takes its own frame before the next connects
            a, b = ctx.Pipe()
            p = ctx.Process(target=client_main, args=(b, url, name), daemon=True)
            p.start()
            procs.append(p)
            conns.append(a)
            _recv(a, f"client {name}")
        phases: dict[str, list[list[dict]]] = {"single": [], "five": []}
        for r in range(rounds):
            for phase in (("single", "five") if r % 2 == 0 else ("five", "single")):
                active = conns[:1] if phase == "single" else conns
                for c in active:
                    c.send(("run", seconds))
                phases[phase].append([_recv(c, "client", seconds + 2 * ACK_TIMEOUT_S)[1] for c in active])
        totals = []
        for c in conns:
            c.send(("totals",))
            totals.append(_recv(c, "client")[1])
        parent.send("stats")
        saved = _recv(parent, "label-tool server")
        for c in conns:
            c.send(("stop",))
        parent.send("stop")
        _recv(parent, "label-tool server", 60.0)
    finally:
        for p in procs:
            p.join(10)
            if p.is_alive():
                p.terminate()
                p.join(5)
    check = _check_db(db_url, totals, saved)
    return {"phases": phases, "totals": totals, "check": check}


def _check_db(db_url: str, totals: list[dict], saved: dict) -> dict:
    """Every acknowledged write is in the DB: audit rows per annotator and action, verified frames."""
    engine = open_db(db_url)
    problems = []
    n_acks = n_rows = 0
    try:
        with session_scope(engine) as s:
            audit = Counter({(who, act): n for who, act, n in s.execute(
                select(Annotator.name, AuditLog.action, func.count())
                .join(Annotator, Annotator.id == AuditLog.annotator_id)
                .group_by(Annotator.name, AuditLog.action))})
            for t in totals:
                want = Counter({AUDIT_ACTION[k]: n for k, n in t["acks"].items()})
                have = Counter({act: n for (who, act), n in audit.items() if who == t["name"]})
                n_acks += sum(want.values())
                n_rows += sum(have.values())
                if want != have:
                    problems.append(f"{t['name']}: acknowledged {dict(want)}, audit log {dict(have)}")
                if saved.get(t["name"]) != t["saved"] or t["saved"] != sum(want.values()):
                    problems.append(f"{t['name']}: client saw {t['saved']} saved actions, server counted "
                                    f"{saved.get(t['name'])}, acknowledged writes {sum(want.values())}")
                me = s.scalar(select(Annotator.id).where(Annotator.name == t["name"]))
                verified = set(s.scalars(select(Frame.index).where(Frame.verified_by_id == me,
                                                                   Frame.verification == "verified")))
                if verified != set(t["verified_frames"]):
                    problems.append(f"{t['name']}: frames verified per client {sorted(t['verified_frames'])[:5]}..., "
                                    f"per DB {sorted(verified)[:5]}...")
            others = {who for (who, _a) in audit} - {t["name"] for t in totals}
            if others:
                problems.append(f"audit rows by annotators no client was: {sorted(others)}")
    finally:
        engine.dispose()
    return {"acks": n_acks, "audit_rows": n_rows, "problems": problems}


def _summarise(res: dict) -> dict:
    """Medians over rounds of throughput; pooled latency percentiles per phase."""
    out = {}
    for phase, runs in res["phases"].items():
        per_client: list[float] = []
        total: list[float] = []
        lat: list[float] = []
        lat_switch: list[float] = []
        lat_edit: list[float] = []
        lat_write: list[float] = []
        races = refused = 0
        for clients in runs:
            wall = max(c["seconds"] for c in clients)
            total.append(sum(len(c["actions"]) for c in clients) / wall)
            per_client.extend(len(c["actions"]) / c["seconds"] for c in clients)
            for c in clients:
                races += c["lease_races"]
                refused += c["refused"]
                for kind, ms, _wrote in c["actions"]:
                    (lat_edit if kind == "edit" else lat).append(ms)
                    if kind in ("verify", "next_unverified"):
                        lat_switch.append(ms)
                    if kind in ("accept", "accept_all"):
                        lat_write.append(ms)
        out[phase] = {"total": statistics.median(total), "per_client": statistics.median(per_client),
                      "p50": percentile(lat, 50), "p95": percentile(lat, 95),
                      "switch_p95": percentile(lat_switch, 95), "write_p95": percentile(lat_write, 95),
                      "edit_p50": percentile(lat_edit, 50) if lat_edit else None,
                      "n": len(lat) + len(lat_edit), "races": races, "refused": refused}
    return out


# ----------------------------------------------------------------------------- the benchmark
def run(quick: bool = False) -> dict:
    t_start = time.perf_counter()
    rounds, seconds, n_frames = (1, 6.0, 240) if quick else (3, 15.0, 1200)
    load0 = os.getloadavg()[0]
    tmp = Path(tempfile.mkdtemp(prefix="bench-clients-"))
    results: dict[str, dict] = {}
    errors: dict[str, str] = {}
    timing: dict[str, float] = {}
    try:
        for backend in ("sqlite", "postgresql"):
            t0 = time.perf_counter()
            db = None
            try:
                db = str(tmp / "review.db") if backend == "sqlite" else pg_create_database("rl_bench_clients")
                make_project(db, tmp / f"data-{backend}", n_frames)
                results[backend] = _bench_backend(db, rounds, seconds)
            except Exception as exc:  # the other backend's figures still count
                if backend == "sqlite":
                    raise
                errors[backend] = f"{type(exc).__name__}: {exc}"
                print(f"bench_labeltool_clients: {backend} part failed: {errors[backend]}", file=sys.stderr)
            finally:
                if db is not None and backend == "postgresql":
                    pg_drop_database(db)
            timing[backend] = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows = []
    notes = []
    for backend, res in results.items():
        s = _summarise(res)
        one, five = s["single"], s["five"]
        base = "1 client alone, same server and run"
        rows += [
            row(f"{backend}: 1 client reviewing alone", one["total"], "actions/s"),
            row(f"{backend}: {N_CLIENTS} clients at once, all together", five["total"], "actions/s", one["total"],
                base, True),
            row(f"{backend}: {N_CLIENTS} clients at once, per client", five["per_client"], "actions/s",
                one["per_client"], base, True),
            row(f"{backend}: {N_CLIENTS} clients, action -> acknowledgement p50", five["p50"], "ms", one["p50"], base),
            row(f"{backend}: {N_CLIENTS} clients, action -> acknowledgement p95", five["p95"], "ms", one["p95"], base),
            row(f"{backend}: {N_CLIENTS} clients, accept / accept all (DB write) p95", five["write_p95"], "ms",
                one["write_p95"], base),
            row(f"{backend}: {N_CLIENTS} clients, mark verified / next unverified -> next frame drawn p95",
                five["switch_p95"], "ms", one["switch_p95"], base),
        ]
        chk = res["check"]
        notes.append(
            f"{backend}: {five['n']} actions in the five-client phases, {one['n']} alone; typed length edits "
            f"(0.4 s typing pause included) p50 {five['edit_p50']:.0f} ms with {N_CLIENTS} clients, "
            f"{one['edit_p50']:.0f} ms alone (not in the p50 / p95 rows); {five['races']} lease races (a frame opened "
            f"read-only because another client took it first, left with U), {five['refused'] + one['refused']} "
            f"refused actions. DB check: {chk['acks']} acknowledged writes by {N_CLIENTS} annotators, "
            f"{chk['audit_rows']} audit rows; "
            + ("every acknowledged write is in the audit log once and every frame a client marked verified is "
               "verified by it: nothing lost." if not chk["problems"] else "PROBLEMS: " + "; ".join(chk["problems"]))
            + f" ({timing[backend]:.0f} s)")
    for backend, err in errors.items():
        notes.append(f"{backend} part NOT run: {err}")
    bad = [b for b, r in results.items() if r["check"]["problems"]]
    pg = ""
    if "postgresql" in results:
        pg = "PostgreSQL on " + ("the throwaway loopback cluster of tests/pg_server.py (fsync and synchronous_commit "
                                 "off: its test settings). " if pg_is_throwaway() else
                                 "the server RADARLABEL_TEST_PG_URL names. ")
    text = (f"One server process, {N_CLIENTS} client processes (headless viser clients), loopback websockets. "
            f"{rounds} round(s) of a {seconds:.0f} s single-client phase and a {seconds:.0f} s {N_CLIENTS}-client "
            f"phase, alternating; throughput is the median over rounds, latency percentiles pool every action of "
            f"a phase kind (select, accept, accept all, mark verified, next unverified; typed edits apart). "
            f"Project: {n_frames} frames in the subset, {BOXES_PER_FRAME} pending auto boxes each, "
            f"{N_POINTS:,}-point sweeps (ground returns hidden, the default view); SQLite file in WAL mode with "
            f"synchronous=FULL (every acknowledged action is on disk). " + pg + " ".join(notes) +
            f" Load average at start / end: {load0:.1f} / {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (other "
            f"jobs running raise every figure). Whole bench took {time.perf_counter() - t_start:.0f} s.")
    if bad:
        raise AssertionError(f"acknowledged actions missing from the DB on {', '.join(bad)}: {text}")
    return {"title": f"Label tool: {N_CLIENTS} reviewers at once on one server (SQLite and PostgreSQL)",
            "command": ".venv/bin/python -m benchmarks.run --only bench_labeltool_clients", "rows": rows,
            "notes": text}


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
