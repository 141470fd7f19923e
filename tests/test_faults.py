"""Faults: kill -9 in the middle of work, a full disk, a read-only data folder, a busy database.

Each kill happens while work is in flight, detected from the outside (rows in the DB, files in the
data folder, the progress bar, acknowledged actions), never after a fixed sleep. After a restart:
no duplicate row, no lost human edit, no partial row, no array file that fails its checksum.

Full disk: a tiny tmpfs (`mount -t tmpfs -o size=...`), mounted inside a private mount namespace
(`unshare -m`, as root; `unshare -r -m`, a user namespace, otherwise), so the mount disappears with
the command and nothing is left mounted if a test dies. /dev/full is used where the output is a
stream, not an atomically replaced file (stdout). Read-only: the folder is chmod 555; as root,
which ignores permission bits, the command runs with CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH
dropped from its bounding set (`setpriv`), so it stays uid 0 (and can run the venv under /root)
but is refused like an ordinary user.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from buildup_fixtures import *  # noqa: F403
from buildup_fixtures import copy_built, frame_rows, run_cli
from labeltool_fixtures import *  # noqa: F403
from sqlalchemy import select

from autolabel.label_runner import REVIEWED_IOU
from autolabel.run import stage_path
from db import queries as q
from db.engine import RetryPolicy, open_db, run_write, session_scope
from db.errors import DatabaseBusyError
from db.models import Drive, Frame
from detector.checkpoint import load_checkpoint
from detector.train import TrainOptions, train
from geometry.boxes import rotated_iou
from labeltool.controller import Controller, ControllerConfig
from store.checksum import sha256_file
from store.data_folder import load_array
from store.frame_files import FrameFiles, clear_cache, load_image, load_sweep

REPO = Path(__file__).resolve().parents[1]
RL = str(Path(sys.executable).with_name("radarlabel"))
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
KINDS = ("data_fft", "data_music", "img_fft", "img_music", "sweep")
# These faults are of files (SQLite's lock, the disk): the label-tool project on its SQLite backend only.
SQLITE_PROJECT = pytest.mark.parametrize("project_template", ["sqlite"], indirect=True)


# ----------------------------------------------------------------------------- helpers
class _Pipe:
    """Collects a child's pipe in a thread (tqdm writes \\r-separated updates, not lines)."""

    def __init__(self, pipe) -> None:
        self._buf = bytearray()
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._run, args=(pipe,), daemon=True)
        self._t.start()

    def _run(self, pipe) -> None:
        while True:
            chunk = os.read(pipe.fileno(), 65536)
            if not chunk:
                return
            with self._lock:
                self._buf += chunk

    def text(self) -> str:
        with self._lock:
            return self._buf.decode(errors="replace")

    def join(self) -> str:
        self._t.join(10)
        return self.text()


def _wait_then_kill(proc: subprocess.Popen, cond, what: str, timeout: float = 120.0) -> None:
    """Poll cond() every 20 ms; SIGKILL the process the moment it holds. Fails if the process
    ended (finished or crashed) before that: the kill must land while work is in flight."""
    t0 = time.monotonic()
    try:
        while not cond():
            assert proc.poll() is None, f"the process ended (rc {proc.returncode}) before {what}"
            assert time.monotonic() - t0 < timeout, f"timed out waiting for {what}"
            time.sleep(0.02)
        assert proc.poll() is None, f"the process ended before it could be killed ({what})"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        assert proc.returncode == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def _ro_con(db: Path) -> sqlite3.Connection:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5.0)
    con.row_factory = sqlite3.Row
    return con


def _count(db: Path, sql: str) -> int:
    if not Path(db).exists():
        return 0
    try:
        con = _ro_con(db)
        try:
            return int(con.execute(sql).fetchone()[0])
        finally:
            con.close()
    except sqlite3.Error:   # not created yet / schema not there yet
        return 0


def _integrity(db: Path) -> str:
    con = sqlite3.connect(db)
    try:
        return con.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        con.close()


def _rows(db: Path, sql: str, *args) -> list[dict]:
    con = _ro_con(db)
    try:
        return [dict(r) for r in con.execute(sql, args)]
    finally:
        con.close()


def _check_frames_through_the_reader(db: Path) -> int:
    """Every frame row's five files, read the way the label tool reads them (store.frame_files:
    the sha256 in the row is checked before the array is used; the polar images, which the label
    tool does not show, by the same checksum and store.data_folder.load_array). Returns the number
    of frames."""
    clear_cache()
    eng = open_db(str(db))
    n = 0
    try:
        with session_scope(eng) as s:
            for f, d in s.execute(select(Frame, Drive).join(Drive, Drive.id == Frame.drive_id)):
                files = FrameFiles.from_rows(f, d.data_dir, None, d.meta)
                for fmt in ("img-fft", "img-music"):
                    assert np.isfinite(load_image(files, fmt).image).all()
                for kind in ("data_fft", "data_music"):
                    path = Path(d.data_dir) / getattr(f, f"{kind}_path")
                    assert sha256_file(path) == getattr(f, f"{kind}_sha256")
                    assert np.isfinite(load_array(path)).all()
                assert load_sweep(files).shape[0] == f.sweep_n_points
                n += 1
    finally:
        eng.dispose()
    return n


def _one_error_line(stderr: str) -> str:
    """The single `radarlabel: error: ...` line of a failed command (progress bars aside)."""
    assert "Traceback" not in stderr, stderr[-3000:]
    lines = [ln.strip() for ln in re.split(r"[\r\n]", stderr) if "radarlabel: error:" in ln]
    assert len(lines) == 1, stderr[-3000:]
    return lines[0][lines[0].index("radarlabel: error:"):]


# ----------------------------------------------------------------------------- kill -9: build
def test_build_killed_twice_resumes_to_exactly_the_uninterrupted_build(tmp_path, built_moving):
    """First kill: arrays of the first batch on disk, no row committed yet. Second kill: the first
    batch committed, the second in flight. The resumed build equals an uninterrupted one byte for
    byte (same frames, same pairing, same sha256 of every array file)."""
    drive = built_moving["drive"]
    db, data = tmp_path / "db.sqlite", tmp_path / "data"
    cmd = [RL, "build", str(drive), "--db", str(db), "--data", str(data), "--workers", "1"]
    frame0 = data / "moving" / "frames" / "000000"

    p = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_then_kill(p, lambda: frame0.is_dir() and any(frame0.glob("*.np[yz]")), "the first array file")
    assert _count(db, "SELECT count(*) FROM frames") == 0       # no row without its files

    p = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_then_kill(p, lambda: _count(db, "SELECT count(*) FROM frames") >= 1, "the first committed batch")
    assert _integrity(db) == "ok"
    part = frame_rows(db)
    ref = frame_rows(built_moving["db"])
    assert 1 <= len(part) < len(ref)
    assert _check_frames_through_the_reader(db) == len(part)    # committed rows: complete, valid files

    assert run_cli(["build", drive, "--db", db, "--data", data, "--workers", "1"]) == 0
    rows = frame_rows(db)
    key = ["frame_index", "radar_t", "lidar_t", "sweep_n_points"] + [f"{k}_sha256" for k in KINDS]
    assert [[r[k] for k in key] for r in rows] == [[r[k] for k in key] for r in ref]
    assert {r["id"] for r in part} <= {r["id"] for r in rows}   # committed rows were kept, not re-inserted
    assert _integrity(db) == "ok" and _check_frames_through_the_reader(db) == len(ref)
    assert not list(data.rglob("*.tmp"))


# ----------------------------------------------------------------------------- kill -9: autolabel
_LIVE_AUTO = ("SELECT * FROM boxes WHERE frame_id = ? AND source = 'auto' AND review = 'pending' "
              "AND deleted_at IS NULL ORDER BY id")


def _frames(db: Path) -> list[dict]:
    return _rows(db, "SELECT frames.id, frames.frame_index AS idx, drives.data_dir FROM frames "
                     "JOIN drives ON drives.id = frames.drive_id ORDER BY frames.frame_index")


def _stage_kept(data_dir: str, index: int) -> int | None:
    p = stage_path(data_dir, index)
    if not p.is_file():
        return None
    with np.load(p, allow_pickle=False) as z:
        return int(np.asarray(z["kept"]).sum())


def _reviewed(db: Path) -> list[dict]:
    """Every box a human touched: human boxes and auto boxes that are no longer pending."""
    return _rows(db, "SELECT id, frame_id, source, review, cx, cy, length, width, yaw, version, deleted_at, "
                     "deleted_reason, corrects_box_id FROM boxes WHERE source = 'human' OR "
                     "(source = 'auto' AND review != 'pending') ORDER BY id")


def test_autolabel_killed_mid_run_loses_no_review_and_resumes_without_duplicates(tmp_path, built_moving):
    d = copy_built(built_moving, tmp_path / "al")
    db = d["db"]
    frames = _frames(db)
    assert len(frames) == 6
    eng = open_db(str(db))
    try:  # human work before auto-labelling: a drawn box, and a frame verified with it
        run_write(eng, q.add_box, frames[2]["id"], annotator="ana", cx=12.0, cy=3.0, length=4.5, width=1.8,
                  yaw=0.1)
        run_write(eng, q.mark_frame, frames[5]["id"], "verified", annotator="ana")
    finally:
        eng.dispose()
    audit0 = _count(db, "SELECT count(*) FROM audit_log")

    # stderr is a pipe, so progress comes as plain lines; RADARLABEL_PROGRESS_S=0 writes one per frame.
    p = subprocess.Popen([RL, "autolabel", "--db", str(db), "--batch", "1"], env={**ENV, "RADARLABEL_PROGRESS_S": "0"},
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = _Pipe(p.stderr)

    def done() -> int:
        m = re.findall(r"(\d+)/5 frames", err.text())
        return int(m[-1]) if m else 0

    _wait_then_kill(p, lambda: 2 <= done() < 5, "two of five frames labelled")
    err.join()
    assert _integrity(db) == "ok"
    assert _count(db, "SELECT count(*) FROM audit_log") == audit0          # auto-labelling is no human action
    with_boxes = 0
    for f in frames:   # a frame's boxes come in one transaction with its stage file written before it
        n = len(_rows(db, _LIVE_AUTO, f["id"]))
        kept = _stage_kept(f["data_dir"], f["idx"])
        if n:
            with_boxes += 1
            assert kept == n, (f, kept, n)
    assert with_boxes >= 1 and not _rows(db, _LIVE_AUTO, frames[5]["id"])

    # Between the kill and the restart a reviewer works on a labelled frame.
    target = next(f for f in frames if len(_rows(db, _LIVE_AUTO, f["id"])) >= 3)
    a, b, c = _rows(db, _LIVE_AUTO, target["id"])[:3]
    eng = open_db(str(db))
    try:
        run_write(eng, q.accept_box, a["id"], annotator="ana", expected_version=a["version"])
        run_write(eng, q.edit_box, b["id"], annotator="ana", expected_version=b["version"], length=b["length"] + 0.4)
        run_write(eng, q.reject_box, c["id"], annotator="ana", expected_version=c["version"])
    finally:
        eng.dispose()
    reviewed = _reviewed(db)
    assert len(reviewed) == 5   # the drawn box, accepted a, superseded b + its correction, rejected c

    assert run_cli(["autolabel", "--db", db, "--batch", "1"]) == 0
    assert _integrity(db) == "ok"
    assert _reviewed(db) == reviewed                                         # not one human edit lost
    assert frames[5]["id"] not in {r["frame_id"] for r in _rows(db, "SELECT frame_id FROM boxes WHERE source='auto'")}
    run = _rows(db, "SELECT id FROM model_runs WHERE kind = 'autolabel'")
    assert len(run) == 1
    for f in frames[:5]:
        live = _rows(db, _LIVE_AUTO, f["id"])
        labels = [r for r in reviewed if r["frame_id"] == f["id"] and r["deleted_at"] is None]
        kept = _stage_kept(f["data_dir"], f["idx"])
        assert len(live) == kept if not labels else len(live) <= kept       # the run's boxes, once
        assert all(r["model_run_id"] == run[0]["id"] for r in live)
        geo = {tuple(round(r[k], 6) for k in ("cx", "cy", "length", "width", "yaw")) for r in live}
        assert len(geo) == len(live)                                         # no box twice
        if labels and live:  # a re-run must not put a new pending box on top of a reviewed one
            iou = rotated_iou(np.array([[r[k] for k in ("cx", "cy", "length", "width", "yaw")] for r in live]),
                              np.array([[r[k] for k in ("cx", "cy", "length", "width", "yaw")] for r in labels]))
            assert iou.max() < REVIEWED_IOU, (f["id"], iou.max())
    assert not list(Path(d["data"]).rglob("*.tmp"))


# ----------------------------------------------------------------------------- kill -9: train
_TRAIN = r"""
import sys
from detector.train import TrainOptions, train
train(TrainOptions(db=sys.argv[1], out=sys.argv[2], labels="auto", iterations=int(sys.argv[3]), resume=True,
                   overrides={"base_channels": 4, "neck_channels": 4}, checkpoint_every=4, log_every=1, threads=1,
                   progress=False))
"""


def _split_copy(tmp_path: Path, project_template) -> Path:
    """A copy of the SQLite review project with its frames split into train/val/test (train needs it)."""
    db = tmp_path / "review.db"
    shutil.copy(project_template.db_url, db)
    assert run_cli(["split", "--db", db]) == 0
    return db


def _log_iterations(path: Path) -> list[int]:
    return [json.loads(line)["iteration"] for line in path.read_text().splitlines()]


@SQLITE_PROJECT
def test_killed_training_resumes_with_an_intact_checkpoint_and_no_duplicate_log_rows(tmp_path, project_template):
    db = _split_copy(tmp_path, project_template)
    out = tmp_path / "run"
    log = out / "train_log.jsonl"

    def logged_past_checkpoint() -> bool:   # iterations logged that the last checkpoint does not hold
        try:
            it = _log_iterations(log)
        except (OSError, ValueError, KeyError):
            return False
        return (out / "checkpoint.pt").is_file() and len(it) >= 5 and it[-1] % 4 != 0

    p = subprocess.Popen([sys.executable, "-c", _TRAIN, str(db), str(out), "400"], env=ENV, cwd=REPO,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_then_kill(p, logged_past_checkpoint, "a log row past the last checkpoint")
    ck = load_checkpoint(out / "checkpoint.pt")                   # never a half-written checkpoint
    done = int(ck["iteration"])
    assert done >= 4 and done % 4 == 0 and max(_log_iterations(log)) > done
    assert [h["iteration"] for h in ck["train"]["history"]] == list(range(1, done + 1))

    res = train(TrainOptions(db=str(db), out=str(out), labels="auto", iterations=done + 6, resume=True,
                             overrides={"base_channels": 4, "neck_channels": 4}, checkpoint_every=4, log_every=1,
                             threads=1, progress=False))
    assert res["iterations"] == done + 6 and res["iterations_this_run"] == 6
    assert _log_iterations(log) == list(range(1, done + 7))       # each iteration once, no partial line
    assert load_checkpoint(out / "checkpoint.pt")["iteration"] == done + 6
    assert not list(out.glob(".tmp-*"))


# ----------------------------------------------------------------------------- kill -9: review actions
_REVIEWER = r"""
import json, sys
from db.engine import open_db
from labeltool.controller import Controller, ControllerConfig

c = Controller(open_db(sys.argv[1]), ControllerConfig(gold_share=0.0))
s = c.session("ana")
assert s.open_first().ok
n = 0


def ack(action, r, **extra):
    global n
    if not r.ok:
        print(json.dumps({"refused": action, "message": r.message}), flush=True)
        sys.exit(3)
    n += 1
    print(json.dumps({"n": n, "action": action, **extra}), flush=True)   # after the commit: acknowledged


while True:
    fid = s.frame.id
    pending = [b for b in s.boxes if b.source == "auto" and b.review == "pending"]
    a, b, c_ = pending[:3]
    s.select(a.id); ack("accept", s.accept(), box=a.id)
    s.select(b.id); r = s.edit(length=b.length + 0.4); ack("edit", r, box=b.id, human=s.selected, length=b.length + 0.4)
    s.select(c_.id); ack("reject", s.reject(), box=c_.id)
    r = s.add_box(20.0, -2.0); ack("add", r, human=s.selected)
    ack("verify", s.mark("verified"), frame=fid)
"""


@SQLITE_PROJECT
def test_review_actions_killed_mid_session_keep_every_acknowledged_edit(project):
    p = subprocess.Popen([sys.executable, "-c", _REVIEWER, str(project)], env=ENV, cwd=REPO, stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL)
    out = _Pipe(p.stdout)
    _wait_then_kill(p, lambda: out.text().count("\n") >= 7, "seven acknowledged actions")
    acks = [json.loads(line) for line in out.join().splitlines()]
    assert acks and not any("refused" in a for a in acks), acks
    assert _integrity(project) == "ok"
    box = {r["id"]: r for r in _rows(project, "SELECT * FROM boxes")}
    for a in acks:
        if a["action"] == "accept":
            assert box[a["box"]]["review"] == "accepted"
        elif a["action"] == "reject":
            assert box[a["box"]]["review"] == "rejected"
        elif a["action"] == "edit":
            h = box[a["human"]]
            assert h["source"] == "human" and h["deleted_at"] is None and h["corrects_box_id"] == a["box"]
            assert h["length"] == pytest.approx(a["length"])
            assert box[a["box"]]["deleted_reason"] == "superseded"
        elif a["action"] == "add":
            assert box[a["human"]]["review"] == "added" and box[a["human"]]["deleted_at"] is None
        else:
            assert _rows(project, "SELECT verification FROM frames WHERE id = ?", a["frame"])[0]["verification"] \
                == "verified"
    audit = _rows(project, "SELECT action FROM audit_log ORDER BY id")
    names = {"accept": "accept_box", "edit": "edit_box", "reject": "reject_box", "add": "add_box",
             "verify": "mark_frame"}
    assert [x["action"] for x in audit[:len(acks)]] == [names[a["action"]] for a in acks]
    assert len(audit) - len(acks) in (0, 1)          # at most the one action in flight at the kill
    # no half action: every superseded auto box has exactly one live correction
    for r in box.values():
        if r["deleted_reason"] == "superseded":
            assert sum(1 for h in box.values() if h["corrects_box_id"] == r["id"] and h["deleted_at"] is None) == 1


# ----------------------------------------------------------------------------- full disk
_TINY_FS = r"""
import hashlib, json, os, subprocess, sys
spec = json.loads(sys.argv[1])
subprocess.run(["mount", "-t", "tmpfs", "-o", "size=" + spec["size"], "tmpfs", spec["mount"]], check=True)
p = subprocess.run(spec["argv"], capture_output=True, text=True)
files = {}
for d, _, names in os.walk(spec["mount"]):
    for n in names:
        f = os.path.join(d, n)
        with open(f, "rb") as fh:
            files[os.path.relpath(f, spec["mount"])] = [os.path.getsize(f), hashlib.sha256(fh.read()).hexdigest()]
print(json.dumps({"rc": p.returncode, "stdout": p.stdout, "stderr": p.stderr, "files": files}))
"""


def _namespace_prefix() -> list[str]:
    """unshare -m (root) or unshare -r -m (a user namespace): a mount namespace of our own."""
    for prefix in (["unshare", "-m", "--propagation", "private"], ["unshare", "-r", "-m", "--propagation", "private"]):
        if subprocess.run([*prefix, "true"], capture_output=True).returncode == 0:
            return prefix
    raise AssertionError("cannot make a private mount namespace (needs root or user namespaces) for the tmpfs")


def on_tiny_fs(mount: Path, size: str, argv: list[str]) -> dict:
    """Run argv with a `size` tmpfs mounted at `mount` (which exists only for that run); returns
    rc, stdout, stderr and the files left on the tmpfs ({relpath: [bytes, sha256]})."""
    mount.mkdir(parents=True, exist_ok=True)
    spec = json.dumps({"mount": str(mount), "size": size, "argv": argv})
    p = subprocess.run([*_namespace_prefix(), sys.executable, "-c", _TINY_FS, spec], capture_output=True, text=True,
                       env=ENV, cwd=REPO, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout)


def _named_enospc(line: str, folder: Path) -> None:
    assert "No space left on device" in line and str(folder) in line, line


def test_simulate_on_a_full_disk_names_the_file_and_leaves_no_partial_file(tmp_path):
    mnt = tmp_path / "mnt"
    r = on_tiny_fs(mnt, "8m", [RL, "simulate", "--out", str(mnt / "d"), "--seconds", "0.2",
                                 "--calib-seconds", "0.2"])
    assert r["rc"] == 1
    _named_enospc(_one_error_line(r["stderr"]), mnt / "d")
    assert r["files"] and not [f for f in r["files"] if f.endswith(".tmp")]
    assert "drive.json" not in r["files"]          # the recording is not marked complete


def test_build_onto_a_full_disk_reports_the_file_and_commits_no_row(tmp_path, built_moving):
    mnt, db = tmp_path / "mnt", tmp_path / "db.sqlite"
    r = on_tiny_fs(mnt, "4m", [RL, "build", str(built_moving["drive"]), "--db", str(db), "--data", str(mnt),
                               "--workers", "1", "--json"])
    assert r["rc"] == 1 and "Traceback" not in r["stderr"]
    rep = json.loads(r["stdout"])["drives"][0]
    assert rep["state"] == "failed" and "\n" not in rep["error"]
    _named_enospc(rep["error"], mnt / "moving" / "frames")
    assert not [f for f in r["files"] if f.endswith(".tmp")]
    assert any(f.startswith("moving/frames/000000/") for f in r["files"])   # it did get some way
    assert _count(db, "SELECT count(*) FROM frames") == 0                   # a row only with all its files
    assert _rows(db, "SELECT build_state FROM drives")[0]["build_state"] == "failed"


@SQLITE_PROJECT
def test_export_onto_a_full_disk_leaves_no_partial_label_file(tmp_path, project):
    eng = open_db(project)
    try:
        for (fid,) in _ro_con(project).execute("SELECT id FROM frames ORDER BY id LIMIT 8").fetchall():
            run_write(eng, q.accept_all, fid, annotator="ana")
            run_write(eng, q.mark_frame, fid, "verified", annotator="ana")
    finally:
        eng.dispose()
    mnt = tmp_path / "mnt"
    r = on_tiny_fs(mnt, "4k", [RL, "export", "--db", str(project), "--out", str(mnt / "ex"), "--format", "json"])
    assert r["rc"] == 1
    _named_enospc(_one_error_line(r["stderr"]), mnt / "ex")
    assert r["files"] == {}                        # no temporary file, no truncated labels.jsonl


@SQLITE_PROJECT
def test_training_onto_a_full_disk_names_the_checkpoint(tmp_path, project_template):
    db = _split_copy(tmp_path, project_template)
    mnt = tmp_path / "mnt"
    r = on_tiny_fs(mnt, "64k", [RL, "train", "--db", str(db), "--out", str(mnt / "run"), "--labels", "auto",
                                "--iterations", "4", "--checkpoint-every", "2", "--set", "base_channels=4",
                                "--set", "neck_channels=4", "--threads", "1"])
    assert r["rc"] == 1
    line = _one_error_line(r["stderr"])
    _named_enospc(line, mnt / "run" / "checkpoint.pt")
    assert not [f for f in r["files"] if ".tmp" in f]


@SQLITE_PROJECT
def test_json_output_to_dev_full_is_a_clear_error(tmp_path, project):
    with open("/dev/full", "w") as full:
        p = subprocess.run([RL, "status", "--db", str(project), "--json"], stdout=full, stderr=subprocess.PIPE,
                           text=True, env=ENV, timeout=60)
    assert p.returncode == 1
    assert _one_error_line(p.stderr) == "radarlabel: error: [Errno 28] No space left on device: '<stdout>'"


# ----------------------------------------------------------------------------- read-only data folder
def _unprivileged(argv: list[str]) -> list[str]:
    if os.geteuid() != 0:
        return argv
    return ["setpriv", "--bounding-set", "-dac_override,-dac_read_search", "--", *argv]


def _run_unprivileged(argv: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(_unprivileged(argv), capture_output=True, text=True, env=ENV, cwd=REPO, timeout=300)


@contextmanager
def _read_only(*folders: Path):
    """chmod 555 every folder under `folders` (files stay as they are), restored afterwards."""
    dirs = [d for f in folders for d in [f, *(p for p in f.rglob("*") if p.is_dir())]]
    for d in dirs:
        d.chmod(0o555)
    try:
        yield
    finally:
        for d in dirs:
            d.chmod(0o755)


def test_build_into_a_read_only_data_folder(tmp_path, built_moving):
    ro, db = tmp_path / "ro", tmp_path / "db.sqlite"
    ro.mkdir()
    with _read_only(ro):
        p = _run_unprivileged([RL, "build", str(built_moving["drive"]), "--db", str(db), "--data", str(ro),
                               "--workers", "1", "--json"])
    assert p.returncode == 1 and "Traceback" not in p.stderr
    err = json.loads(p.stdout)["drives"][0]["error"]
    assert "Permission denied" in err and str(ro / "moving") in err and "\n" not in err
    assert not list(ro.rglob("*")) and _count(db, "SELECT count(*) FROM frames") == 0


def test_autolabel_with_a_read_only_data_folder_stops_with_one_message(tmp_path, built_moving):
    d = copy_built(built_moving, tmp_path / "al")
    before = set(Path(d["data"]).rglob("*"))
    with _read_only(Path(d["data"])):
        p = _run_unprivileged([RL, "autolabel", "--db", str(d["db"])])
    assert p.returncode == 1
    line = _one_error_line(p.stderr)
    assert "Permission denied" in line and str(Path(d["data"]) / "moving" / "autolabel") in line
    assert set(Path(d["data"]).rglob("*")) == before                # nothing written, nothing partial
    assert _count(d["db"], "SELECT count(*) FROM boxes") == 0


@SQLITE_PROJECT
def test_simulate_and_export_into_a_read_only_folder(tmp_path, project):
    ro = tmp_path / "ro"
    ro.mkdir()
    with _read_only(ro):
        sim = _run_unprivileged([RL, "simulate", "--out", str(ro / "d"), "--seconds", "0.2", "--calib-seconds", "0.2"])
        exp = _run_unprivileged([RL, "export", "--db", str(project), "--out", str(ro / "ex"), "--format", "json"])
    for p, path in ((sim, ro / "d"), (exp, ro / "ex")):
        assert p.returncode == 1
        line = _one_error_line(p.stderr)
        assert "Permission denied" in line and str(path) in line, line
    assert not list(ro.iterdir())


# ----------------------------------------------------------------------------- busy database
_LOCKER = r"""
import sqlite3, sys
con = sqlite3.connect(sys.argv[1], isolation_level=None)
con.execute("BEGIN IMMEDIATE")            # the write lock, held until stdin closes
print("locked", flush=True)
sys.stdin.read()
con.execute("ROLLBACK")
"""


@contextmanager
def write_locked(db: Path):
    """Another process holds SQLite's write lock on db (an open BEGIN IMMEDIATE transaction)."""
    p = subprocess.Popen([sys.executable, "-c", _LOCKER, str(db)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        yield
    finally:
        p.stdin.close()
        p.wait(10)


@SQLITE_PROJECT
def test_busy_write_is_retried_with_backoff_then_reported(project):
    eng = open_db(project, busy_timeout_s=0.05)
    policy = RetryPolicy(attempts=4, base_delay_s=0.05, max_delay_s=0.15, jitter=0.0)
    attempts, retries = [], []

    def work(s):
        attempts.append(time.monotonic())
        return q.get_or_create_annotator(s, "zoe").id

    try:
        with write_locked(project):
            t0 = time.monotonic()
            with pytest.raises(DatabaseBusyError) as err:
                run_write(eng, work, policy=policy, on_retry=lambda n, delay, exc: retries.append((n, delay)))
            took = time.monotonic() - t0
        assert len(attempts) == 4 and [n for n, _ in retries] == [1, 2, 3]
        assert [d for _, d in retries] == pytest.approx([0.05, 0.10, 0.15])     # doubling, capped at max
        gaps = np.diff(attempts)                                                # busy wait + backoff each
        assert np.all(gaps >= np.array([0.05, 0.10, 0.15]) + 0.04)
        assert 0.30 + 4 * 0.04 <= took < 3.0
        msg = str(err.value)
        assert str(project) in msg and "4 attempts" in msg and "busy/locked" in msg and "\n" not in msg
        assert _count(project, "SELECT count(*) FROM annotators WHERE name = 'zoe'") == 0
        retries.clear()
        assert run_write(eng, work, policy=policy, on_retry=lambda n, d, e: retries.append(n)) and retries == []
    finally:
        eng.dispose()


@SQLITE_PROJECT
def test_busy_database_from_the_cli_and_from_the_label_tool(tmp_path, built_moving, project):
    d = copy_built(built_moving, tmp_path / "busy")
    with write_locked(d["db"]):   # the CLI: default policy, 5 attempts after the 2 s SQLite busy timeout each
        t0 = time.monotonic()
        p = subprocess.run([RL, "sample", "--db", str(d["db"]), "--fraction", "0.5"], capture_output=True, text=True,
                           env=ENV, timeout=120)
        took = time.monotonic() - t0
    assert p.returncode == 1
    line = _one_error_line(p.stderr)
    assert re.fullmatch(r"radarlabel: error: database sqlite:///\S+db\.sqlite stayed busy/locked through 5 attempts "
                        r"over \d+\.\d s \(database is locked\); another process holds a write lock - retry later or "
                        r"stop the other writer", line), line
    assert 5 * 2.0 + 1.5 <= took < 40
    assert _count(d["db"], "SELECT count(*) FROM frames WHERE in_subset") == 0

    c = Controller(open_db(project, busy_timeout_s=0.05), ControllerConfig(gold_share=0.0))
    try:
        s = c.session("ana")
        assert s.open_first().ok
        box = s.boxes[0]
        s.select(box.id)
        with write_locked(project):
            r = s.accept()
        assert not r.ok and r.message.startswith("Not saved, the database is busy: ") and "5 attempts" in r.message
        assert _rows(project, "SELECT review, version FROM boxes WHERE id = ?", box.id)[0] == \
            {"review": box.review, "version": box.version}
        s.select(box.id)
        assert s.accept().ok                       # the lock is gone: the same action goes through
    finally:
        c.engine.dispose()
