"""Session fixtures for the buildup tests: short simulated drives, simulated once per session.

Import with `from buildup_fixtures import *` (pytest puts tests/ on sys.path).

* `moving_drive`: a 3 s local drive (the ego drives at ~11 m/s past parked cars and traffic) with a
  1 s calibration sequence and truth.
* `static_drive`: a 2 s drive where the ego and everything around it stand still (parked cars,
  poles, a wall), written with the simulator's own sensor models; no truth folder.
* `built_moving`: `moving_drive` built once into a session DB (read-only use!).
* `copy_built(src, dst)`: a private copy of a built DB and its data folder (arrays hard-linked).
* `damaged_copy(src, dst, damage)`: a drive copy whose files are hard links except the damaged ones.
"""
from __future__ import annotations

import math
import os
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from db.engine import open_db, run_write
from db.ingest import upsert_drive
from radarlabel.cli import main
from sim.calibration import build_calibration
from sim.radar_model import RadarConfig, RadarModel
from sim.rig import Clocks, Rig
from sim.simulate import CALIB_T0, DRIVE_T0, SimOptions, _sequence, drive_metadata, simulate_drive
from sim.world import BUILDING, CAR, METAL_POLE, POLE, VEHICLE, WALL, ObjectTable, StaticWorld
from store.drive import DriveWriter

MOVING = dict(seconds=3.0, scene="local", seed=2, calib_seconds=1.0)
STATIC_SECONDS = 2.0

__all__ = ["MOVING", "STATIC_SECONDS", "moving_drive", "static_drive", "built_moving", "damaged_copy",
           "write_static_drive", "run_cli", "frame_rows", "copy_built"]


def write_static_drive(out: Path, seconds: float = STATIC_SECONDS, seed: int = 77) -> Path:
    """A drive in which nothing moves: ego parked, parked cars, poles and a wall around it."""
    cfg = RadarConfig()
    rig = Rig.from_id(f"static-rig-{seed}", cfg)
    clocks = Clocks.draw(seed)
    tab = ObjectTable()
    rng = np.random.default_rng(seed)
    for i in range(6):   # parked cars ahead-left, in the radar's view
        x, y = 8.0 + 6.0 * i, 6.0 + rng.uniform(-0.5, 0.5)
        tab.add(x, y, 4.5, 1.8, rng.uniform(-0.05, 0.05), 0.0, 1.5, VEHICLE, 0.4, CAR)
    for i in range(5):
        tab.add(6.0 + 7.0 * i, -4.0, 0.2, 0.2, 0.0, 0.0, 5.0, POLE, 0.4, METAL_POLE)
    tab.add(25.0, 16.0, 30.0, 0.4, 0.0, 0.0, 6.0, WALL, 0.4, BUILDING)
    world = StaticWorld(tab, ego_pose=(0.0, 0.0, 0.0), scene="parking-lot")
    calib_world, _ = build_calibration(rig, seed, cfg)
    model = RadarModel(rig.T_ego_radar, rig.artefacts, cfg)
    writer = DriveWriter(out)
    stats = {"radar_s": 0.0, "lidar_s": 0.0, "truth_s": 0.0, "clipped": 0, "scatterers": 0}
    start = math.radians(45.0)
    _sequence(writer, "calibration", calib_world, rig, model, clocks, CALIB_T0, 25, 5, [seed, 7], start, False,
              None, stats)
    n = int(round(seconds * 50))
    _sequence(writer, "drive", world, rig, model, clocks, DRIVE_T0, n, int(round(seconds * 10)), [seed, 8], start,
              False, None, stats)
    writer.finish(drive_metadata(rig.rig_id, cfg, 0, 0))
    return out


def damaged_copy(src: Path, dst: Path, damage) -> Path:
    """Copy a drive as hard links, then call damage(dst); a damaged file must be replaced (new
    inode), never edited in place, so the source stays intact: use `replace_file`."""
    shutil.copytree(src, dst, copy_function=os.link)
    damage(dst)
    return dst


def run_cli(args: list[str]) -> int:
    return main([str(a) for a in args])


def frame_rows(db_path: Path) -> list[dict]:
    con = sqlite3.connect(str(db_path))
    con.row_factory = sqlite3.Row
    try:
        return [dict(r) for r in con.execute("SELECT frames.*, drives.name AS drive_name, drives.data_dir AS data_dir "
                                             "FROM frames JOIN drives ON drives.id = frames.drive_id "
                                             "ORDER BY drive_id, frame_index")]
    finally:
        con.close()


def copy_built(src: dict, dst: Path) -> dict:
    """A private copy of a built DB: the DB copied (sqlite backup), the arrays hard-linked, data_dir moved."""
    dst.mkdir(parents=True)
    db = dst / "db.sqlite"
    with sqlite3.connect(src["db"]) as a, sqlite3.connect(db) as b:   # WAL-safe copy
        a.backup(b)
    data = dst / "data"
    shutil.copytree(src["data"], data, copy_function=os.link)
    con = sqlite3.connect(db)
    names = [r[0] for r in con.execute("SELECT name FROM drives")]
    con.close()
    engine = open_db(str(db))
    try:
        for n in names:
            run_write(engine, upsert_drive, n, data_dir=str(data / n))
    finally:
        engine.dispose()
    return {"db": db, "data": data, "drive": src["drive"]}


@pytest.fixture(scope="session")
def moving_drive(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("buildup_drives") / "moving"
    simulate_drive(out, SimOptions(progress=False, **MOVING))
    return out


@pytest.fixture(scope="session")
def static_drive(tmp_path_factory) -> Path:
    return write_static_drive(tmp_path_factory.mktemp("buildup_static") / "static")


@pytest.fixture(scope="session")
def built_moving(tmp_path_factory, moving_drive) -> dict:
    """moving_drive built with one worker into a session DB; do not modify it."""
    root = tmp_path_factory.mktemp("buildup_built")
    db, data = root / "db.sqlite", root / "data"
    rc = run_cli(["build", moving_drive, "--db", db, "--data", data, "--workers", "1", "--json"])
    assert rc == 0
    return {"db": db, "data": data, "drive": moving_drive}
