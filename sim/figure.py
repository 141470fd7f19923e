"""docs/sim-scenes.png: one radar frame of each scene type (img-fft) with the truth boxes and the
LiDAR sweep overlaid, plus the calibration sequence. `python -m sim.figure --out PATH`."""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from geometry.boxes import box_corners
from geometry.frames import apply
from radar.formats import compute_format
from sim.scenes import SCENES
from sim.simulate import SimOptions, simulate_drive
from sim.truth import open_truth
from store.drive import open_drive


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="docs/sim-scenes.png")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    import matplotlib  # deferred: a figure script's optional plotting library, with its backend set first
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(18, 7.2))
    with tempfile.TemporaryDirectory() as tmp:
        for ax, scene in zip(axes.flat, list(SCENES) + ["calibration"], strict=True):
            name = "local" if scene == "calibration" else scene
            out = Path(tmp) / name
            if not out.exists():
                simulate_drive(out, SimOptions(seconds=1.0, scene=name, seed=args.seed, calib_seconds=0.5,
                                               progress=False))
            d, tr = open_drive(out), open_truth(out)
            rec = d.calibration() if scene == "calibration" else d
            i = 5 if scene == "calibration" else 25
            t = rec.radar_timestamps()[i]
            img = compute_format(rec.read_radar(i), "img-fft", profile=rec.radar_profile)
            ax.imshow(img.image, extent=[40, -40, 0, 40], vmin=-80, vmax=-10, cmap="gray")
            sw = rec.lidar_sweeps()
            j = int(np.argmin(np.abs(sw.t_start - tr.clock_offset + 0.05 - t)))
            pts = apply(tr.T_radar_lidar, sw[j].points[:, :3].astype(np.float64))
            m = pts[:, 2] > -0.35                       # above the ground
            ax.scatter(pts[m, 1], pts[m, 0], s=0.4, c="orange", alpha=0.5, linewidths=0)
            if scene == "calibration":
                r = tr.reflectors("radar")
                ax.scatter(r[:, 1], r[:, 0], s=60, facecolors="none", edgecolors="red")
            else:
                rows = tr.radar_frame(i)
                for b, v in zip(rows["radar_box"], rows["radar_visible"], strict=True):
                    c = box_corners(b[None])[0]
                    c = np.vstack([c, c[:1]])
                    ax.plot(c[:, 1], c[:, 0], "r-" if v else "c--", lw=1.0)
            ax.set_xlim(40, -40)
            ax.set_ylim(0, 40)
            ax.set_title(f"{scene} (img-fft, seed {args.seed})")
            ax.set_xlabel("y (m, radar frame)")
            ax.set_ylabel("x (m)")
    fig.suptitle("Simulated radar frames: truth boxes red (radar-visible) / cyan dashed (not), LiDAR "
                 "points orange (true extrinsics and clock offset), reflectors red circles")
    fig.tight_layout()
    out = Path(args.out)
    tmpf = out.with_name(out.name + ".tmp.png")
    fig.savefig(tmpf, dpi=80)
    tmpf.replace(out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
