"""docs/img/autolabel-filter.png: auto boxes before and after the false-positive filter, over
both BEV radar images (the filter's pipeline.radar_format first, and img-music) and the LiDAR
sweep, for one auto-labelled frame of a DB (evaluation figure: the truth outlines come from
db.eval_truth).

    .venv/bin/python scripts/figure_autolabel_filter.py --db DB [--frame-id N] [--out docs/img/autolabel-filter.png]

Without --frame-id the frame with the most boxes the filter dropped (and at least one it kept)
is drawn.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from autolabel.config import load_autolabel_config
from autolabel.quality import load_eval_frames
from radar.grid import BEVGrid
from radarlabel.figures import autolabel_filter_png
from store.data_folder import load_array, load_sweep_arrays


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True)
    ap.add_argument("--frame-id", type=int, default=None)
    ap.add_argument("--out", default="docs/img/autolabel-filter.png")
    a = ap.parse_args()
    frames = load_eval_frames(a.db)
    if a.frame_id is not None:
        frames = [f for f in frames if f["frame_id"] == a.frame_id]
        if not frames:
            raise SystemExit(f"no auto-labelled frame {a.frame_id}")
        f = frames[0]
    else:
        def key(fr):
            kept = fr["stages"].get("kept", np.zeros(0, bool)).astype(bool)
            return (int(kept.any()), int((~kept).sum()), int(kept.sum()))
        f = max(frames, key=key)
    st = f["stages"]
    cfg = load_autolabel_config()
    fmt = cfg.pipeline.radar_format
    paths = {"img-fft": f["img_fft_path"], "img-music": f["img_music_path"]}
    order = [fmt] + [k for k in paths if k != fmt]
    images = {k: load_array(Path(f["data_dir"]) / paths[k]) for k in order}
    img = images[fmt]
    sw = load_sweep_arrays(Path(f["data_dir"]) / f["sweep_path"])
    out = autolabel_filter_png(images, BEVGrid(40.0 / img.shape[0]), sw["points"], st["fused"], st["kept"], st["auc"],
                               a.out, truth=f["gt"],
                               threshold=f"label score >= {cfg.pipeline.min_score:.3f} and AUC >= "
                                         f"{cfg.radar_filter.auc_threshold:.4f}",
                               title=f"{f['drive']}, frame {f['index']} ({f['scene']})", filter_format=fmt,
                               scores=st.get("label_score"))
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
