"""A command that fails leaves no new database, folder or file behind (issue 14 item 5, docs/cli.md),
and never removes one that existed before it.

Each command runs through radarlabel.cli.main with an input that fails after the command began
writing (drives that all fail, a drive too short for one sweep, a garbage cloud file, a drive the DB
lacks, frames whose arrays are missing), into paths under a folder that does not exist yet:
afterwards the folder is still absent.
The counterparts run the same failures into a database or folder that was there before, and check
that it is kept, byte for byte where the command had nothing to write.
"""
from __future__ import annotations

import hashlib
import math
import sqlite3
from pathlib import Path

import pytest
from db_fixtures import add_drive
from test_import_cli import write_bag
from test_import_readers import velodyne_points

from db.engine import open_db
from radarlabel.cli import main
from sim.simulate import SimOptions, simulate_drive

START = 1_700_000_000.0


def run(*args: object) -> int:
    return main([str(a) for a in args])


def snapshot(root: Path) -> dict[str, str]:
    """Every path under root with the sha256 of each file (a folder: 'dir')."""
    return {str(p.relative_to(root)): "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*"))}


def rows(db: Path, table: str) -> int:
    con = sqlite3.connect(str(db))
    try:
        return int(con.execute(f"SELECT count(*) FROM {table}").fetchone()[0])
    finally:
        con.close()


@pytest.fixture
def labelled_db(tmp_path: Path) -> Path:
    """A DB that existed before the command: a drive of 3 frames with 2 auto boxes each, split train
    (its arrays are missing, so anything that reads them fails)."""
    db = tmp_path / "before" / "labels.db"
    engine = open_db(db, create=True)
    add_drive(engine, "d1", 3, 2, split="train")
    engine.dispose()
    return db


@pytest.fixture(scope="module")
def short_drive(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("drives") / "short"
    simulate_drive(out, SimOptions(seconds=2.0, scene="local", seed=2, calib_seconds=1.0, progress=False))
    return out


def test_build_of_drives_that_all_failed_creates_no_db_and_no_data_folder(tmp_path: Path) -> None:
    new = tmp_path / "new"
    rc = run("build", tmp_path / "no-such-drive", tmp_path / "also-missing", "--db", new / "x.db",
             "--data", new / "data", "--workers", "1")
    assert rc == 1
    assert not new.exists(), sorted(new.rglob("*"))


def test_build_that_fails_keeps_an_existing_db_and_creates_no_data_folder(tmp_path: Path, labelled_db: Path) -> None:
    before = snapshot(labelled_db.parent)
    rc = run("build", tmp_path / "no-such-drive", "--db", labelled_db, "--data", tmp_path / "new" / "data",
             "--workers", "1")
    assert rc == 1
    assert not (tmp_path / "new").exists()
    assert rows(labelled_db, "frames") == 3 and rows(labelled_db, "boxes") == 6
    assert set(snapshot(labelled_db.parent)) >= set(before)   # nothing of it removed (SQLite may add side files)


def test_build_that_fails_in_part_keeps_the_new_db_with_the_drive_it_built(tmp_path: Path, short_drive: Path) -> None:
    db, data = tmp_path / "new" / "x.db", tmp_path / "new" / "data"
    rc = run("build", short_drive, tmp_path / "no-such-drive", "--db", db, "--data", data, "--workers", "1")
    assert rc == 1
    assert rows(db, "frames") > 0
    assert any(p.is_file() for p in data.rglob("*"))


def test_simulate_that_fails_leaves_no_drive_folder(tmp_path: Path) -> None:
    rc = run("simulate", "--out", tmp_path / "new" / "drive", "--seconds", "0.05")   # refused: < 1 LiDAR sweep,
    assert rc == 1                                                                    # once the folder was made
    assert not (tmp_path / "new").exists(), sorted((tmp_path / "new").rglob("*"))


def test_simulate_refused_on_an_existing_drive_keeps_it(tmp_path: Path) -> None:
    drive = tmp_path / "drive"
    drive.mkdir()
    (drive / "notes.txt").write_text("mine")
    assert run("simulate", "--out", drive, "--seconds", "0.2") == 1
    assert snapshot(drive) == {"notes.txt": hashlib.sha256(b"mine").hexdigest()}


def garbage_clouds(tmp_path: Path) -> tuple[Path, Path]:
    folder = tmp_path / "clouds"
    folder.mkdir()
    (folder / "000000.pcd").write_text("not a point cloud\n")
    ts = tmp_path / "times.txt"
    ts.write_text(f"{START}\n")
    return folder, ts


def test_import_lidar_files_that_fails_leaves_no_new_drive_folder(tmp_path: Path) -> None:
    folder, ts = garbage_clouds(tmp_path)
    rc = run("import", "lidar-files", tmp_path / "new" / "drive", "--dir", folder, "--format", "pcd",
             "--timestamps", ts)
    assert rc == 1
    assert not (tmp_path / "new").exists(), sorted((tmp_path / "new").rglob("*"))


def test_import_that_fails_keeps_an_existing_drive_folder(tmp_path: Path) -> None:
    folder, ts = garbage_clouds(tmp_path)
    drive = tmp_path / "drive"
    drive.mkdir()
    before = snapshot(drive)
    assert run("import", "lidar-files", drive, "--dir", folder, "--format", "pcd", "--timestamps", ts) == 1
    assert drive.is_dir() and snapshot(drive) == before


def test_import_lidar_bag_of_an_unknown_topic_leaves_no_new_drive_folder(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "bag", "ros1", [(velodyne_points(), START), (velodyne_points(), START + 0.1)])
    rc = run("import", "lidar-bag", tmp_path / "new" / "drive", "--bag", bag, "--topic", "/no_such_topic")
    assert rc == 1
    assert not (tmp_path / "new").exists()


def test_import_rig_that_fails_leaves_no_new_drive_folder(tmp_path: Path) -> None:
    rig = tmp_path / "rig.yaml"
    rig.write_text("rig_id: only-an-id\n")
    assert run("import", "rig", tmp_path / "new" / "drive", "--rig", rig) == 1
    assert not (tmp_path / "new").exists()


def test_export_that_fails_leaves_no_new_folder(tmp_path: Path, labelled_db: Path) -> None:
    rc = run("export", "--db", labelled_db, "--format", "json", "--out", tmp_path / "new" / "out",
             "--drive", "no-such-drive")
    assert rc == 1
    assert not (tmp_path / "new").exists()


def test_export_that_fails_keeps_an_existing_folder(tmp_path: Path, labelled_db: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "earlier.json").write_text("{}")
    before = snapshot(out)
    assert run("export", "--db", labelled_db, "--format", "json", "--out", out, "--drive", "no-such-drive") == 1
    assert snapshot(out) == before


def test_train_that_fails_leaves_no_new_out_folder(tmp_path: Path, labelled_db: Path) -> None:
    rc = run("train", "--db", labelled_db, "--out", tmp_path / "new" / "run", "--labels", "auto",
             "--iterations", "1", "--device", "cpu", "--threads", "1")   # the frames' arrays are missing
    assert rc == 1
    assert not (tmp_path / "new").exists()
    assert rows(labelled_db, "boxes") == 6


def test_predict_that_fails_creates_nothing_and_keeps_the_db(tmp_path: Path, labelled_db: Path) -> None:
    before = snapshot(labelled_db.parent)
    assert run("predict", "--db", labelled_db, "--model", tmp_path / "no-such.pt") == 1
    assert run("predict", "--db", tmp_path / "new" / "x.db", "--model", tmp_path / "no-such.pt") == 1
    assert not (tmp_path / "new").exists()
    assert snapshot(labelled_db.parent) == before
    assert rows(labelled_db, "model_runs") == 0


def test_sample_that_fails_creates_no_db_and_keeps_an_existing_one(tmp_path: Path, labelled_db: Path) -> None:
    assert run("sample", "--db", tmp_path / "new" / "x.db") == 1
    assert not (tmp_path / "new").exists()
    before = snapshot(labelled_db.parent)
    assert run("sample", "--db", labelled_db, "--fraction", str(math.nan)) == 1
    assert snapshot(labelled_db.parent) == before

