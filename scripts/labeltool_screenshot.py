"""Screenshot of the label tool on a real built frame, for the README (docs/img/labeltool.png).

    .venv/bin/python scripts/labeltool_screenshot.py [--out docs/img/labeltool.png] [--work /tmp/labeltool-shot]

Simulates a short local drive (`radarlabel simulate`), builds it (autolabel.buildup), puts auto
boxes on its frames and samples the subset, serves the label tool in this process and photographs
it in Debian's headless chromium after one box has been accepted. To keep it quick the boxes come
from the geometric LiDAR detector alone (autolabel.lidar_geometric,
in the LiDAR frame, mapped into the radar frame) with the radar response of autolabel.radar_response;
scripts/labeltool_predictions_screenshot.py reuses the project and the photographing.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from playwright.sync_api import sync_playwright

from autolabel.build_commit import build_drive
from autolabel.lidar_geometric import detect_vehicles
from autolabel.radar_response import radar_response_auc
from db import queries as q
from db.engine import open_db, run_write, session_scope
from detector.rerun_serve import CHROMIUM, CHROMIUM_ARGS, free_port
from geometry.boxes import transform_boxes
from geometry.frames import apply, invert
from labeltool.app import LabelApp
from labeltool.controller import Controller
from radar.grid import BEVGrid
from review.sampling import sample_subset
from store.frame_files import load_image, load_sweep

ROOT = Path(__file__).resolve().parents[1]


def autolabel_geometric(engine) -> int:
    c = Controller(engine)
    s = c.session("screenshot")
    n = 0
    with session_scope(engine) as db:
        frames = list(q.iter_frames(db))
        views = [s.frame_view(db, f) for f in frames]
        metas = {f.id: (db.get(q.Drive, f.drive_id).meta or {}) for f in frames}
    for v in views:
        T = np.asarray(metas[v.id]["T_radar_lidar"], dtype=np.float64)
        pts = np.asarray(load_sweep(v.files), dtype=np.float64)
        lidar = apply(invert(T), pts[:, :3])
        det = detect_vehicles(lidar)
        boxes = transform_boxes(det[:, :5], T) if len(det) else np.zeros((0, 5))
        img = load_image(v.files, "img-music")
        grid = BEVGrid(float(img.x_m[0] - img.x_m[1]))
        keep = grid.contains(boxes[:, 0], boxes[:, 1]) if len(boxes) else np.zeros(0, bool)
        boxes, score = boxes[keep], det[keep, 5] if len(det) else np.zeros(0)
        auc = radar_response_auc(img.image, grid, boxes) if len(boxes) else np.zeros(0)
        rows = [{"cx": b[0], "cy": b[1], "length": b[2], "width": b[3], "yaw": b[4], "score": float(sc),
                 "auc": float(a), "provenance": {"detectors": ["geometric"], "variants": {"geometric": 8, "bev": 0},
                                                 "fused_score": float(sc) / 2}}
                for b, sc, a in zip(boxes, score, auc, strict=True)]
        run_write(engine, q.replace_pending_auto_boxes, v.id, rows)
        n += len(rows)
    return n


def make_project(work: Path, drive: Path | None = None, seed: int = 1):
    """(engine, db path) of the screenshot project: a 6 s local drive (simulated unless `drive`
    already holds one), built, with geometric auto boxes and a 50 % subset."""
    drive = drive or work / "drive"
    if not (drive / "drive.json").exists():
        subprocess.run([str(Path(sys.executable).with_name("radarlabel")), "simulate", "--out", str(drive),
                        "--seconds", "6", "--scene", "local", "--seed", str(seed), "--overwrite"], check=True)
    db = work / "project.db"
    for p in (db, Path(f"{db}-wal"), Path(f"{db}-shm")):
        p.unlink(missing_ok=True)
    engine = open_db(db, create=True)
    build_drive(drive, engine, work / "data")
    print(f"auto boxes: {autolabel_geometric(engine)}", file=sys.stderr)
    sample_subset(engine, 0.5, seed=0, doubtful_first=False)
    return engine, db


def photograph(engine, out: str, act) -> None:
    """Serve the label tool in this process, open it in Debian's headless chromium, run
    act(page, app) (the scene-specific keys and clicks), then save the page to `out` and print
    its path."""
    port = free_port()
    app = LabelApp(engine, port=port, annotator="ana")
    try:
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=CHROMIUM, args=list(CHROMIUM_ARGS))
            page = b.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(f"http://127.0.0.1:{port}/")
            page.get_by_text("saved actions: 0").wait_for(timeout=60_000)
            act(page, app)
            # viser's "software WebGL rendering" notice is about this headless machine, not the app
            page.add_style_tag(content=".mantine-Notification-root { display: none !important; }")
            time.sleep(1)
            Path(out).parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=out)
            b.close()
    finally:
        app.stop()
        engine.dispose()
    print(out)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "labeltool.png"))
    ap.add_argument("--work", default="/tmp/labeltool-shot")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    engine, _ = make_project(Path(args.work), seed=args.seed)

    def act(page, app) -> None:
        time.sleep(2)
        page.keyboard.press("y")                       # accept the nearest box
        page.get_by_text("saved actions: 1").wait_for(timeout=20_000)
        time.sleep(3)

    photograph(engine, args.out, act)
    return 0


if __name__ == "__main__":
    sys.exit(main())
