"""docs/img/formats-by-scene.png: the four radar formats of one frame of each scene type.

Reproduce: .venv/bin/python scripts/figure_formats_by_scene.py [--out docs/img/formats-by-scene.png]
Simulates a 2 s drive per scene type (seed 7) into a temporary folder, takes its middle radar
frame, and draws the four formats with the simulator's truth boxes (green: radar-visible).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from radar.formats import compute_all
from radarlabel.figures import scenes_grid_png
from sim.truth import open_truth
from store.drive import open_drive

SCENES = ("highway", "local", "crossing", "parking-lot", "other")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/img/formats-by-scene.png")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for scene in SCENES:
            d = Path(tmp) / scene
            subprocess.run([sys.executable, "-m", "radarlabel", "simulate", "--out", str(d), "--seconds", "2",
                            "--scene", scene, "--seed", str(args.seed)], check=True, stderr=subprocess.DEVNULL)
            drive = open_drive(d)
            i = drive.n_radar_frames // 2
            imgs = compute_all(drive.read_radar(i), profile=drive.radar_profile)
            tr = open_truth(d).radar_frame(i)
            boxes = tr["radar_box"][tr["radar_visible"]] if tr else np.zeros((0, 5))
            rows.append((scene, imgs, boxes))
    print(scenes_grid_png(rows, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
