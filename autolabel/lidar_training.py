"""Training data of the learned LiDAR BEV detector from simulated drives (oracle code).

Every `every`-th sweep of each drive folder is rasterised (autolabel.lidar_bev.BEVRaster) and
labelled with the simulator's LiDAR-time truth (sim.lidar_truth): a vehicle with at least
`min_points` non-ground returns, not cut by the sweep's seam and centred in the BEV square is
a positive; one with fewer returns (but some) or cut by the seam is ignored (no loss either
way); one with no return is not in the label set (nothing to see, so its place is background).
Samples can be cached in one .npz so a second training run skips the preparation.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from autolabel.lidar_bev import BEVRaster
from autolabel.lidar_bev_train import Sample
from sim.lidar_truth import LidarTimeTruth
from sim.truth import open_truth
from store.drive import open_drive
from store.progress import Progress

__all__ = ["build_samples", "save_samples", "load_samples"]


def build_samples(drives: Sequence[str | os.PathLike], every: int = 2, min_points: int = 10,
                  raster: BEVRaster | None = None, progress: bool = True) -> tuple[list[Sample], dict]:
    """Samples of the drives and a summary (drives with their seeds, counts)."""
    if every < 1:
        raise ValueError(f"--every must be a positive integer, got {every}")
    raster = raster or BEVRaster()
    samples: list[Sample] = []
    info: dict[str, Any] = {"drives": [], "every": every, "min_points": min_points}
    jobs = []
    for d in drives:
        drv = open_drive(Path(d))
        truth = open_truth(Path(d))
        sweeps = drv.lidar_sweeps()
        jobs.append((d, drv, truth, sweeps, range(0, len(sweeps), every)))
        gen = truth.meta.get("generator", {})
        info["drives"].append({"path": str(d), "seed": gen.get("seed"), "scene": gen.get("scene"),
                               "seconds": gen.get("seconds"), "sweeps_used": len(range(0, len(sweeps), every))})
    total = sum(len(j[4]) for j in jobs)
    bar = None
    if progress:
        bar = Progress("prepare", "sweep", total)
    n_pos = n_ign = 0
    try:
        for _d, _drv, truth, sweeps, idx in jobs:
            lt = LidarTimeTruth(truth)
            for j in idx:
                sw = sweeps[j]
                st = lt.sweep(sw)
                inside = raster.contains(st.boxes[:, 0], st.boxes[:, 1]) if len(st.ids) else np.zeros(0, bool)
                pos = inside & (st.n_points >= min_points) & ~st.split
                ign = ~pos & (st.n_points > 0)
                samples.append(Sample(raster.rasterize(sw.points), st.boxes[pos], st.boxes[ign]))
                n_pos += int(pos.sum())
                n_ign += int(ign.sum())
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    info.update({"n_samples": len(samples), "n_positive": n_pos, "n_ignored": n_ign})
    return samples, info


def save_samples(path: str | os.PathLike, samples: Sequence[Sample], info: dict) -> Path:
    """One .npz with the images, the boxes (concatenated, with per-sample counts) and info."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"images": np.stack([s.image for s in samples]),
              "boxes": np.concatenate([s.boxes for s in samples] + [np.zeros((0, 5))]),
              "n_boxes": np.array([len(s.boxes) for s in samples]),
              "ignore": np.concatenate([s.ignore for s in samples] + [np.zeros((0, 5))]),
              "n_ignore": np.array([len(s.ignore) for s in samples]),
              "info": np.array(json.dumps(info))}
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)  # type: ignore[arg-type]
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_samples(path: str | os.PathLike) -> tuple[list[Sample], dict]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"sample cache not found: {p}")
    with np.load(p, allow_pickle=False) as z:
        images, boxes, nb, ign, ni = z["images"], z["boxes"], z["n_boxes"], z["ignore"], z["n_ignore"]
        info = json.loads(str(z["info"]))
    cb, ci = np.r_[0, np.cumsum(nb)], np.r_[0, np.cumsum(ni)]
    samples = [Sample(images[i], boxes[cb[i]:cb[i + 1]], ign[ci[i]:ci[i + 1]]) for i in range(len(images))]
    return samples, info
