"""Bad input, a build killed half-way and resumed, no orphaned workers, a drive without motion."""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import buildup_fixtures
import numpy as np
import pytest
from buildup_fixtures import MOVING, STATIC_SECONDS, damaged_copy, frame_rows, run_cli

from autolabel.drives import list_drives
from db.engine import open_db
from radarlabel.cli import main
from store.drive import write_json, write_npz

# The session fixtures of tests/buildup_fixtures.py this module uses (by parameter name).
moving_drive = buildup_fixtures.moving_drive
static_drive = buildup_fixtures.static_drive

REPO = Path(__file__).resolve().parents[1]


def _replace_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".new")
    tmp.write_bytes(data)
    os.replace(tmp, path)      # a new inode: the hard-linked original stays intact


def _damage(root: Path) -> None:
    """Truncated sweep 11, missing sweep 20 (a LiDAR gap), radar chunk 1 with inconsistent shapes,
    non-monotonic timestamps in radar chunk 2."""
    meta = json.loads((root / "drive.json").read_text())
    f = root / "lidar" / "sweep_000011.npz"
    _replace_bytes(f, f.read_bytes()[: f.stat().st_size // 2])
    (root / "lidar" / "sweep_000020.npz").unlink()
    c1 = root / "radar" / "chunk_000001.npz"
    with np.load(c1) as z:
        adc, t = z["adc"], z["t"]
    tmp = root / "radar" / "bad.npz"
    write_npz(tmp, {"adc": adc[:, :, :, :31], "t": t})
    os.replace(tmp, c1)
    meta["files"]["radar/chunk_000001.npz"]["bytes"] = c1.stat().st_size   # so the shape check is reached
    c2 = root / "radar" / "chunk_000002.npz"
    with np.load(c2) as z:
        adc, t = z["adc"], z["t"].copy()
    t[31] = t[29] - 0.5
    write_npz(tmp, {"adc": adc, "t": t})
    os.replace(tmp, c2)
    write_json(root / "drive.json", meta)


def _break(root: Path) -> None:
    _replace_bytes(root / "drive.json", b'{"format": "radarlabel-drive", "version": 1, "radar": {')


def _files_valid(rows: list[dict]) -> bool:
    return all(hashlib.sha256((Path(r["data_dir"]) / r[f"{k}_path"]).read_bytes()).hexdigest() == r[f"{k}_sha256"]
               for r in rows for k in ("data_fft", "data_music", "img_fft", "img_music", "sweep"))


@pytest.fixture(scope="module")
def mixed_bag(tmp_path_factory, moving_drive, static_drive):
    root = tmp_path_factory.mktemp("bad_input")
    damaged = damaged_copy(moving_drive, root / "damaged", _damage)
    broken = damaged_copy(moving_drive, root / "broken", _break)
    db, data = root / "db.sqlite", root / "data"

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main([str(a) for a in ["build", broken, damaged, static_drive, "--db", db, "--data", data,
                                    "--workers", "1", "--json"]])
    rep = json.loads(out.getvalue())
    return {"rc": rc, "report": {r["drive"]: r for r in rep["drives"]}, "db": db, "moving_t": moving_drive}


def test_a_broken_drive_fails_with_a_clear_message_and_leaves_nothing(mixed_bag):
    r = mixed_bag["report"]["broken"]
    assert mixed_bag["rc"] == 1 and r["state"] == "failed"
    assert "drive.json" in r["error"] and "\n" not in r["error"]
    con = sqlite3.connect(str(mixed_bag["db"]))
    try:
        assert [n for (n,) in con.execute("SELECT name FROM drives ORDER BY name")] == ["damaged", "static"]
    finally:
        con.close()


def test_damaged_frames_are_skipped_and_reported_the_rest_is_built(mixed_bag):
    r = mixed_bag["report"]["damaged"]
    assert r["state"] == "built"
    notes = " ".join(r["notes"])
    for code in ("truncated_file", "bad_shape", "non_monotonic", "lidar_gap"):
        assert code in notes, code
    rows = [x for x in frame_rows(mixed_bag["db"]) if x["drive_name"] == "damaged"]
    idx = {x["frame_index"] for x in rows}
    # frame 2 needs sweep 11 (truncated), frame 3 radar chunk 1 (bad shapes), frame 4 sweep 20 (missing)
    assert not idx & {2, 3, 4} and {0, 1} <= idx
    with np.load(mixed_bag["moving_t"] / "radar" / "chunk_000002.npz") as z:
        bad_t = z["t"][29] - 0.5
    assert all(abs(x["radar_t"] - bad_t) > 1e-9 for x in rows)
    assert _files_valid(frame_rows(mixed_bag["db"]))      # nothing partial: every row has its arrays


def test_offset_without_motion_is_not_confident(mixed_bag):
    r = mixed_bag["report"]["static"]
    assert r["state"] == "built" and r["frames"] == 2 * STATIC_SECONDS
    assert r["sync"]["confidence"] < 0.5 and r["sync"]["confident"] is False
    assert any("not confident" in n for n in r["notes"])

    eng = open_db(mixed_bag["db"])
    try:
        d = {x["drive"]: x for x in list_drives(eng)}["static"]
    finally:
        eng.dispose()
    assert d["clock_offset_confidence"] < 0.5 and d["clock_offset_confident"] is False


def _count_frames(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1.0)
        try:
            return con.execute("SELECT count(*) FROM frames").fetchone()[0]
        finally:
            con.close()
    except sqlite3.Error:
        return 0


def _build_cmd(drives, db, data, *extra) -> list[str]:
    return [sys.executable, "-m", "radarlabel", "build", *map(str, drives), "--db", str(db), "--data", str(data),
            *extra]


def test_a_killed_build_resumes_where_it_stopped(tmp_path, moving_drive, capsys):
    db, data = tmp_path / "db.sqlite", tmp_path / "data"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.Popen(_build_cmd([moving_drive], db, data, "--workers", "1", "--rate-hz", "10"), cwd=REPO,
                         env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while _count_frames(db) < 4 and p.poll() is None and time.monotonic() - t0 < 120:
            time.sleep(0.05)
        assert p.poll() is None, "the build finished before it could be killed"
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
    first = frame_rows(db)
    assert 4 <= len(first) < 25 and _files_valid(first)
    capsys.readouterr()
    assert run_cli(["build", moving_drive, "--db", db, "--workers", "1", "--rate-hz", "10", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)["drives"][0]
    rows = frame_rows(db)
    assert rep["frames"] == len(rows) and abs(len(rows) - 10 * MOVING["seconds"]) <= 2
    assert rep["frames_unchanged"] >= len(first) and rep["frames_built"] == len(rows) - rep["frames_unchanged"]
    assert len({r["frame_index"] for r in rows}) == len(rows) and _files_valid(rows)
    assert {r["id"] for r in first} <= {r["id"] for r in rows}
    assert not list(Path(data).rglob("*.tmp"))


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def test_a_killed_build_leaves_no_orphaned_worker(tmp_path, moving_drive, static_drive):
    db, data = tmp_path / "db.sqlite", tmp_path / "data"
    p = subprocess.Popen(_build_cmd([moving_drive, static_drive], db, data, "--workers", "2"), cwd=REPO,
                         env=dict(os.environ, OMP_NUM_THREADS="1"), stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60 and p.poll() is None:
            workers = [c for c in _children(p.pid) if _alive(c)] if _alive(p.pid) else []
            if len(workers) >= 2:
                break
            time.sleep(0.1)
        assert len(workers) >= 2 and p.poll() is None, "workers did not start"
        time.sleep(1.0)                      # let them get into their work
        everyone = _children(p.pid)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
    t0 = time.monotonic()
    while any(_alive(c) for c in everyone) and time.monotonic() - t0 < 15:
        time.sleep(0.1)
    assert not [c for c in everyone if _alive(c)], "orphaned worker processes survived the killed build"
