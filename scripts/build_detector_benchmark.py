"""Build the detector's synthetic benchmark DB straight from simulated drives (docs/training.md).

A stand-in for the LiDAR side of `radarlabel build` where only the radar side matters: it keeps
every radar frame at --rate-hz (default 5 Hz, a 50 Hz drive's every 10th frame), computes the
radar formats with radar.formats (the build's DSP), stores them like the build's data folder
(docs/data-folder.md: DATA/<drive>/frames/<index:06d>/<kind>.npy, float16 polar / float32 BEV,
sha256 in the frames table) and imports the simulator's truth at each frame (db.eval_truth).
No LiDAR sweep and no auto labels: labels come from `radarlabel oracle-review`, or from
`radarlabel autolabel` on a DB made by `radarlabel build`.

    .venv/bin/python scripts/build_detector_benchmark.py --db bench.db --data DATA DRIVE...

Re-running skips drives already in the DB with the same number of frames.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from sqlalchemy import func, select

from db import queries as q
from db.engine import open_db, run_write, session_scope
from db.eval_truth import replace_truth_boxes
from db.models import Drive, Frame
from radar.formats import compute_all, compute_format
from sim.truth import open_truth
from store.data_folder import array_kind, frame_relpath, npy_bytes, radar_array, write_atomic
from store.drive import open_drive

FORMATS = ("data-fft", "data-music", "img-fft", "img-music")


def build(db: str, data: Path, drives: list[Path], rate_hz: float, formats: tuple[str, ...]) -> None:
    engine = open_db(db, create=True)
    try:
        for path in drives:
            name = path.name
            drive = open_drive(path)
            truth = open_truth(path)
            t = drive.radar_timestamps()
            step = max(1, int(round(1.0 / (drive.radar_profile.frame_period_s * rate_hz))))
            picks = list(range(0, len(t), step))
            with session_scope(engine) as s:
                have = s.scalar(select(func.count()).select_from(Frame).join(Drive).where(Drive.name == name)) or 0
            if have == len(picks):
                print(f"{name}: already built ({have} frames)", file=sys.stderr)
                continue
            ddir = (data / name).resolve()
            t0 = time.monotonic()
            rows, truths = [], []
            for index, i in enumerate(picks):
                adc = drive.read_radar(i)
                prof = drive.radar_profile
                imgs = (compute_all(adc, profile=prof) if len(formats) == 4
                        else {f: compute_format(adc, f, profile=prof) for f in formats})
                row = {"index": index, "radar_t": float(t[i])}
                for fmt in formats:
                    kind = array_kind(fmt)
                    rel = frame_relpath(index, kind)
                    row[f"{kind}_path"] = rel
                    row[f"{kind}_sha256"] = write_atomic(ddir / rel, npy_bytes(radar_array(kind, imgs[fmt].image)))
                rows.append(row)
                tr = truth.radar_frame(i)
                truths.append([{"object_id": int(tr["id"][k]), "cx": float(b[0]), "cy": float(b[1]),
                                "length": float(b[2]), "width": float(b[3]), "yaw": float(b[4]),
                                "radar_visible": bool(tr["radar_visible"][k]), "in_grid": bool(tr["in_bev"][k]),
                                "category": {1: "car", 2: "van", 3: "truck"}.get(int(tr["cls"][k]), "car")}
                               for k, b in enumerate(tr["radar_box"])])

            def work(s, name=name, ddir=ddir, rows=rows, truths=truths, drive=drive, path=path):
                d = q.upsert_drive(s, name, rig_id=drive.rig_id, source_path=str(path.resolve()), data_dir=str(ddir),
                                   build_state="built", meta={"builder": "scripts/build_detector_benchmark.py",
                                                              "rate_hz": rate_hz, "formats": list(formats)})
                q.upsert_frames(s, d.id, rows)
                ids = [f.id for f in q.iter_frames(s, drive_id=d.id)]
                for fid, tr in zip(ids, truths, strict=False):  # a drive built before with more frames keeps them
                    replace_truth_boxes(s, fid, tr)
                return len(ids)

            n = run_write(engine, work)
            print(f"{name}: {n} frames in {time.monotonic() - t0:.0f} s", file=sys.stderr)
    finally:
        engine.dispose()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True)
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--rate-hz", type=float, default=5.0)
    ap.add_argument("--formats", default=",".join(FORMATS))
    ap.add_argument("drives", nargs="+", type=Path)
    a = ap.parse_args()
    fmts = tuple(f for f in a.formats.split(",") if f)
    bad = [f for f in fmts if f not in FORMATS]
    if bad:
        ap.error(f"unknown formats {bad}")
    build(a.db, a.data, a.drives, a.rate_hz, fmts)


if __name__ == "__main__":
    main()
