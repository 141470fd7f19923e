"""`radarlabel status`, `radarlabel db upgrade` and `radarlabel db current` through the real CLI."""
from __future__ import annotations

import json
from pathlib import Path

import db_fixtures
from db_fixtures import add_drive

from db import queries as q
from db.engine import current_revision, head_revision, make_engine, open_db, run_write, session_scope, upgrade
from radarlabel.cli import main

# The fixtures of tests/db_fixtures.py this module uses (by parameter name): the engine on each backend.
pg_schema_template = db_fixtures.pg_schema_template
db_url = db_fixtures.db_url
engine = db_fixtures.engine

TOP_KEYS = {"drives", "frames", "boxes", "review", "verification", "scenes"}


def test_status_json_shape_and_numbers(engine, db_url, capsys):
    ids = add_drive(engine, "d", 3, 2)
    run_write(engine, q.add_to_subset, ids[:2])
    run_write(engine, q.accept_all, ids[0], annotator="ann")
    run_write(engine, q.mark_frame, ids[0], "verified", annotator="ann")
    run_write(engine, q.set_scene, [ids[0]], "highway", annotator="ann")
    capsys.readouterr()
    assert main(["status", "--db", db_url, "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    got = json.loads(out)
    assert TOP_KEYS <= set(got)
    assert set(got["boxes"]) >= {"auto", "human", "prediction"}
    assert set(got["review"]) >= {"pending", "accepted", "rejected", "edited", "added"}
    assert set(got["verification"]) >= {"subset", "verified", "skipped", "flagged"}
    assert all(isinstance(v, int) for part in ("boxes", "review", "verification", "scenes") for v in got[part].values())
    assert (got["drives"], got["frames"]) == (1, 3)
    assert got["boxes"]["auto"] == 6 and got["review"]["accepted"] == 2 and got["review"]["pending"] == 4
    assert got["verification"]["subset"] == 2 and got["verification"]["verified"] == 1
    assert got["scenes"]["highway"] == 1
    with session_scope(engine) as s:
        assert got == q.progress_summary(s)
    assert main(["status", "--db", db_url, "--json", "--exact"]) == 0
    assert json.loads(capsys.readouterr().out) == got
    assert main(["status", "--db", db_url]) == 0
    human = capsys.readouterr().out
    assert "1 drives, 3 frames" in human and "highway" in human


def test_status_on_missing_db_is_one_clear_line(tmp_path, capsys):
    rc = main(["status", "--db", str(tmp_path / "none.db"), "--json"])
    captured = capsys.readouterr()
    assert rc == 1 and captured.out == ""
    assert captured.err.strip().count("\n") == 0 and "no radarlabel database" in captured.err


def test_db_upgrade_and_current(db_url, capsys):
    engine = make_engine(db_url)
    upgrade(engine, "0001")
    engine.dispose()
    assert main(["status", "--db", db_url]) == 1
    assert "radarlabel db upgrade" in capsys.readouterr().err
    assert main(["db", "current", "--db", db_url, "--json"]) == 0
    cur = json.loads(capsys.readouterr().out)
    assert (cur["current"], cur["up_to_date"]) == ("0001", False)
    assert main(["db", "upgrade", "--db", db_url, "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert (res["before"], res["after"], res["changed"]) == ("0001", head_revision(), True)
    if not db_url.startswith("postgresql"):
        assert res["backup"] and Path(res["backup"]).exists()
        assert current_revision(make_engine(res["backup"])) == "0001"  # the copy is the old DB
    assert main(["db", "upgrade", "--db", db_url]) == 0
    assert "already at revision" in capsys.readouterr().out
    assert main(["db", "current", "--db", db_url]) == 0
    assert "up to date" in capsys.readouterr().out
    open_db(db_url).dispose()
