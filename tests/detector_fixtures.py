"""A real SQLite DB built from a short simulated drive, for the detector training tests.

Built once per session and copied per test (the arrays are shared, read-only):
- `radarlabel simulate` (sim.simulate.simulate_drive) writes a 3 s mixed drive (150 radar frames);
- every 5th radar frame (10 Hz) becomes a DB frame, with its four formats computed by
  radar.formats.compute_all and stored like the build's data folder (docs/data-folder.md:
  frames/<index>/<kind>.npy, float16 polar, float32 BEV, sha256 in the frames table);
- the frames are ingested as three DB drives (sim-a, sim-b, sim-c: 10 frames each) that share
  the recording as source_path, so splits by drive can be tested on one simulation;
- the simulator's truth at each frame goes to truth_boxes (db.eval_truth);
- stand-in auto labels (the auto-labeller is another module): every in-grid truth vehicle, its
  centre jittered by 0.15 m, size by 3 %, yaw by 2 deg, one in ten dropped, and a false box in
  every third frame, as pending auto boxes.

Import with `from detector_fixtures import *` (pytest puts tests/ on sys.path).
"""
from __future__ import annotations

import hashlib
import math
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from store.data_folder import array_kind

__all__ = ["SimDB", "sim_db_template", "sim_db", "build_sim_db", "FRAME_STEP"]

FRAME_STEP = 5
DRIVES = ("sim-a", "sim-b", "sim-c")


@dataclass
class SimDB:
    db: str
    data_root: Path
    recording: Path
    frame_ids: dict[str, list[int]]


def _write_npy(path: Path, arr: np.ndarray) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, arr)
    return hashlib.sha256(path.read_bytes()).hexdigest()


def build_sim_db(root: Path, seconds: float = 3.0, seed: int = 5) -> SimDB:
    from db import queries as q
    from db.engine import open_db, run_write
    from db.eval_truth import replace_truth_boxes
    from radar.formats import compute_all
    from sim.simulate import SimOptions, simulate_drive
    from sim.truth import open_truth
    from store.drive import open_drive

    rec = root / "drive"
    simulate_drive(rec, SimOptions(seconds=seconds, scene="mixed", seed=seed, calib_seconds=0.2, progress=False))
    drive = open_drive(rec)
    truth = open_truth(rec)
    t = drive.radar_timestamps()
    picks = list(range(0, len(t), FRAME_STEP))
    per_drive = np.array_split(np.array(picks), len(DRIVES))
    db = str(root / "radarlabel.db")
    engine = open_db(db, create=True)
    rng = np.random.default_rng(seed)
    frame_ids: dict[str, list[int]] = {}
    try:
        for name, radar_idx in zip(DRIVES, per_drive, strict=True):
            ddir = root / "data" / name
            rows, truths, autos = [], [], []
            for index, i in enumerate(radar_idx.tolist()):
                imgs = compute_all(drive.read_radar(i), profile=drive.radar_profile)
                row = {"index": index, "radar_t": float(t[i]), "lidar_t": float(t[i]) + 0.004}
                for fmt, img in imgs.items():
                    kind = array_kind(fmt)
                    rel = f"frames/{index:06d}/{kind}.npy"
                    dtype = np.float16 if fmt.startswith("data") else np.float32
                    row[f"{kind}_path"] = rel
                    row[f"{kind}_sha256"] = _write_npy(ddir / rel, np.asarray(img.image, dtype=dtype))
                rows.append(row)
                tr = truth.radar_frame(i)
                truths.append([{"object_id": int(tr["id"][k]), "cx": float(b[0]), "cy": float(b[1]),
                                "length": float(b[2]), "width": float(b[3]), "yaw": float(b[4]),
                                "radar_visible": bool(tr["radar_visible"][k]), "in_grid": bool(tr["in_bev"][k]),
                                "category": "car"} for k, b in enumerate(tr["radar_box"])])
                boxes = []
                for k, b in enumerate(tr["radar_box"]):
                    if not tr["in_bev"][k] or rng.uniform() < 0.1:
                        continue
                    boxes.append({"cx": b[0] + rng.normal(0, 0.15), "cy": b[1] + rng.normal(0, 0.15),
                                  "length": b[2] * rng.normal(1, 0.03), "width": b[3] * rng.normal(1, 0.03),
                                  "yaw": b[4] + math.radians(rng.normal(0, 2.0)), "score": 0.8, "auc": 0.6})
                if index % 3 == 0:
                    boxes.append({"cx": rng.uniform(5, 35), "cy": rng.uniform(-30, 30), "length": 4.5, "width": 1.8,
                                  "yaw": rng.uniform(-1.5, 1.5), "score": 0.55, "auc": 0.2})
                autos.append(boxes)

            def work(s, name=name, ddir=ddir, rows=rows, truths=truths, autos=autos):
                d = q.upsert_drive(s, name, rig_id=drive.rig_id, source_path=str(rec), data_dir=str(ddir),
                                   build_state="built")
                q.upsert_frames(s, d.id, rows)
                ids = [f.id for f in q.iter_frames(s, drive_id=d.id)]
                for fid, tr, au in zip(ids, truths, autos, strict=True):
                    replace_truth_boxes(s, fid, tr)
                    q.replace_pending_auto_boxes(s, fid, au)
                return ids

            frame_ids[name] = run_write(engine, work)
    finally:
        engine.dispose()
    return SimDB(db, root / "data", rec, frame_ids)


@pytest.fixture(scope="session")
def sim_db_template(tmp_path_factory) -> SimDB:
    return build_sim_db(tmp_path_factory.mktemp("detector-sim"))


@pytest.fixture
def sim_db(sim_db_template, tmp_path) -> SimDB:
    """A private copy of the template DB (arrays and recording shared, read-only)."""
    db = tmp_path / "radarlabel.db"
    shutil.copy(sim_db_template.db, db)
    return SimDB(str(db), sim_db_template.data_root, sim_db_template.recording, sim_db_template.frame_ids)
