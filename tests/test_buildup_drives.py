"""Managing drives: manual overrides win and re-derive the frames, remove refuses with human labels."""
from __future__ import annotations

import json
import math
import sqlite3
from pathlib import Path

import buildup_fixtures
import pytest
from buildup_fixtures import STATIC_SECONDS, frame_rows, run_cli
from sqlalchemy import select

from db import queries as q
from db.engine import open_db, run_write, session_scope
from db.models import Box, Drive, Frame
from store.data_folder import load_sweep_arrays

# The session fixtures of tests/buildup_fixtures.py this module uses (by parameter name).
moving_drive = buildup_fixtures.moving_drive
static_drive = buildup_fixtures.static_drive


@pytest.fixture(scope="module")
def fresh(tmp_path_factory, moving_drive):
    root = tmp_path_factory.mktemp("overrides")
    db, data = root / "db.sqlite", root / "data"
    assert run_cli(["build", moving_drive, "--db", db, "--data", data, "--workers", "1"]) == 0
    return {"db": db, "data": data, "drive": moving_drive}


def _frames(engine) -> dict[int, Frame]:
    with session_scope(engine) as s:
        return {f.index: f for f in s.scalars(select(Frame))}


def test_manual_offset_wins_rederives_and_keeps_human_work(fresh, capsys):
    eng = open_db(fresh["db"])
    try:
        before = _frames(eng)
        with session_scope(eng) as s:
            est = s.scalar(select(Drive.clock_offset_s))
        # auto boxes on every frame, a human box and a verified frame
        for f in before.values():
            run_write(eng, q.replace_pending_auto_boxes, f.id, [dict(cx=12.0, cy=3.0, length=4.5, width=1.8, yaw=0.1)])
        human = run_write(eng, q.add_box, before[1].id, annotator="ann", cx=15.0, cy=-2.0, length=4.4, width=1.9,
                          yaw=0.0).id
        capsys.readouterr()
        new = est + 0.031          # 31 ms: every frame pairs with another radar frame
        assert run_cli(["drive", "set-offset", "moving", "--db", fresh["db"], "--offset-ms", new * 1e3,
                        "--json"]) == 0
        rep = json.loads(capsys.readouterr().out)
        after = _frames(eng)
        moved = [i for i in before if after[i].radar_t != before[i].radar_t]
        assert len(moved) >= len(before) - 1 and rep["frames_built"] == len(moved)
        for i in after:
            assert abs(after[i].radar_t - (after[i].lidar_t + new)) <= 0.0101
        with session_scope(eng) as s:
            d = s.scalar(select(Drive))
            assert d.override_clock_offset_s == pytest.approx(new) and d.effective_clock_offset_s == pytest.approx(new)
            assert d.clock_offset_s == est                       # the estimate is kept beside it
            pending = {s.get(Frame, b.frame_id).index for b in s.scalars(
                select(Box).where(Box.source == "auto", Box.review == "pending", Box.deleted_at.is_(None)))}
            assert not pending & set(moved)                      # auto labels are redone
            hb = s.get(Box, human)
            assert hb is not None and hb.deleted_at is None and (hb.cx, hb.cy) == (15.0, -2.0)
            flagged = {f.index for f in s.scalars(select(Frame).where(Frame.geometry_changed.is_(True)))}
        assert flagged == ({1} & set(moved))
        # a plain rebuild keeps the manual offset
        assert run_cli(["build", fresh["drive"], "--db", fresh["db"], "--workers", "1"]) == 0
        again = _frames(eng)
        assert {i: f.radar_t for i, f in again.items()} == {i: f.radar_t for i, f in after.items()}
    finally:
        eng.dispose()


def test_manual_calibration_wins_and_moves_every_sweep(fresh, capsys):
    eng = open_db(fresh["db"])
    try:
        before = _frames(eng)
        with session_scope(eng) as s:
            d = s.scalar(select(Drive))
            x, y, yaw = d.calib_x, d.calib_y, d.calib_yaw
        capsys.readouterr()
        assert run_cli(["drive", "set-calibration", "moving", "--db", fresh["db"], "--x", x + 0.2, "--y", y,
                        "--yaw-deg", math.degrees(yaw) + 1.0, "--json"]) == 0
        rep = json.loads(capsys.readouterr().out)
        after = _frames(eng)
        assert rep["frames_built"] == len(after) == len(before)
        assert all(after[i].sweep_sha256 != before[i].sweep_sha256 for i in after)
        with session_scope(eng) as s:
            d = s.scalar(select(Drive))
            assert d.effective_calibration == pytest.approx((x + 0.2, y, yaw + math.radians(1.0)))
            data_dir = d.data_dir
        sw = load_sweep_arrays(Path(data_dir) / after[0].sweep_path)
        assert sw["T_radar_lidar"][0, 3] == pytest.approx(x + 0.2)
        assert math.atan2(sw["T_radar_lidar"][1, 0], sw["T_radar_lidar"][0, 0]) == pytest.approx(yaw + math.radians(1))
        capsys.readouterr()
        assert run_cli(["drive", "list", "--db", fresh["db"], "--json"]) == 0
        listed = json.loads(capsys.readouterr().out)["drives"][0]
        assert listed["calibration"]["manual"] and listed["clock_offset_manual"] and listed["frames"] == len(after)
    finally:
        eng.dispose()


def test_remove_refuses_while_human_labels_exist(tmp_path, static_drive, capsys):
    db, data = tmp_path / "db.sqlite", tmp_path / "data"
    assert run_cli(["build", static_drive, "--db", db, "--data", data, "--workers", "1", "--no-truth"]) == 0
    eng = open_db(db)
    try:
        with session_scope(eng) as s:
            fid = s.scalar(select(Frame.id).order_by(Frame.index))
            data_dir = Path(s.scalar(select(Drive.data_dir)))
        run_write(eng, q.add_box, fid, annotator="ann", cx=10.0, cy=6.0, length=4.5, width=1.8, yaw=0.0)
    finally:
        eng.dispose()
    capsys.readouterr()
    assert run_cli(["drive", "remove", "static", "--db", db]) == 1
    err = capsys.readouterr().err
    assert "human" in err and "--force" in err and err.count("\n") == 1
    assert data_dir.is_dir() and len(frame_rows(db)) == 2 * STATIC_SECONDS
    assert run_cli(["drive", "remove", "static", "--db", db, "--force"]) == 1   # --force alone loses nothing
    assert "--export" in capsys.readouterr().err and len(frame_rows(db)) == 2 * STATIC_SECONDS
    assert run_cli(["drive", "remove", "static", "--db", db, "--force", "--export", tmp_path / "kept", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["frames_removed"] == 2 * STATIC_SECONDS and rep["human_labels_removed"] == 1 and rep["data_removed"]
    kept = [json.loads(x) for x in (tmp_path / "kept" / "static-human-work.jsonl").read_text().splitlines()]
    assert rep["exported"]["boxes"] == 1 and len(kept) == 1 and kept[0]["frame_id"] == fid
    box = kept[0]["boxes"][0]
    assert box["source"] == "human" and (box["cx"], box["cy"], box["length"]) == (10.0, 6.0, 4.5)
    assert not data_dir.exists() and frame_rows(db) == []
    con = sqlite3.connect(str(db))
    try:
        assert con.execute("SELECT count(*) FROM drives").fetchone()[0] == 0
        assert con.execute("SELECT count(*) FROM boxes").fetchone()[0] == 0
    finally:
        con.close()
