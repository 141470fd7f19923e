"""`radarlabel train-lidar`: train the learned LiDAR BEV detector on simulated drives (docs/autolabel.md)."""
from __future__ import annotations

import time
from pathlib import Path
from typing import List, Optional

import typer

from radarlabel.app import app
from radarlabel.lazy import lazy_import
from radarlabel.options import JSON_OPTION

torch = lazy_import("torch")
lidar_bev_train = lazy_import("autolabel.lidar_bev_train")
lidar_training = lazy_import("autolabel.lidar_training")
output = lazy_import("radarlabel.output")


@app.command("train-lidar")
def train_lidar(out: Path = typer.Option(Path("checkpoints/lidar-bev.pt"), "--out",
                                         help="Checkpoint to write (its path should contain 'lidar')."),
                drives: Optional[List[Path]] = typer.Option(None, "--drives", help="Simulated drive folders "
                                                            "(with truth/); repeat the option for several."),
                iterations: int = typer.Option(4000, "--iterations", help="Training steps (batch of --batch)."),
                every: int = typer.Option(2, "--every", help="Use every N-th sweep of each drive."),
                min_points: int = typer.Option(10, "--min-points", help="Returns a vehicle needs to be a "
                                               "positive; vehicles with fewer (but some) are ignored."),
                batch: int = typer.Option(4, "--batch", help="Sweeps per step."),
                lr: float = typer.Option(1e-3, "--lr", help="Adam learning rate (warm-up, cosine decay)."),
                width: int = typer.Option(12, "--width", help="Base channel width of the network."),
                seed: int = typer.Option(0, "--seed", help="Seed of initialisation and sampling."),
                cache: Optional[Path] = typer.Option(None, "--cache", help="Sample cache (.npz): read if it "
                                                     "exists, else written after preparing the drives."),
                threads: int = typer.Option(1, "--threads", help="torch CPU threads."),
                as_json: bool = JSON_OPTION) -> None:
    """Train the learned LiDAR BEV detector (ComplexYOLO-style, detector/ network) on simulated
    drives against the simulator's LiDAR-time truth, and write its checkpoint."""
    torch.set_num_threads(max(1, threads))
    if "lidar" not in str(out).lower():
        raise ValueError(f"--out {out}: the path of a LiDAR weight file must contain 'lidar'")
    t0 = time.perf_counter()
    if cache is not None and cache.is_file():
        samples, info = lidar_training.load_samples(cache)
        output.log(f"loaded {len(samples)} samples from {cache}")
    else:
        if not drives:
            raise ValueError("give --drives (simulated drive folders) or an existing --cache")
        samples, info = lidar_training.build_samples([str(d) for d in drives], every=every, min_points=min_points)
        if cache is not None:
            lidar_training.save_samples(cache, samples, info)
            output.log(f"cached {len(samples)} samples in {cache}")
    prep_s = time.perf_counter() - t0
    output.log(f"{info['n_samples']} samples, {info['n_positive']} positive boxes, {info['n_ignored']} ignored "
               f"({prep_s:.0f} s)")

    def progress(rec: dict) -> None:
        output.log(f"step {rec['step']:5d}  loss {rec['loss']:.3f} (smoothed {rec['smoothed']:.3f})  "
                   f"obj {rec['obj']:.3f}  reg {rec['reg']:.3f}  pos {rec['num_pos']}  lr {rec['lr']:.2e}  "
                   f"{rec['elapsed_s']:.0f} s")

    meta = {"command": "radarlabel train-lidar " + " ".join(
                [f"--out {out}"] + [f"--drives {d}" for d in (drives or [])]
                + [f"--iterations {iterations}", f"--every {every}", f"--min-points {min_points}",
                   f"--batch {batch}", f"--lr {lr:g}", f"--width {width}", f"--seed {seed}"]),
            "data": info}
    res = lidar_bev_train.train_lidar_bev(samples, out, iterations=iterations, batch_size=batch, lr=lr,
                                          base_channels=width, seed=seed, meta=meta, progress=progress)
    summary = {"checkpoint": str(res.checkpoint), "iterations": res.iterations, "train_seconds": res.seconds,
               "prepare_seconds": prep_s, "final_smoothed_loss": res.final_loss,
               "size_bytes": res.checkpoint.stat().st_size, "samples": info["n_samples"],
               "positives": info["n_positive"], "drives": info["drives"]}
    if as_json:
        output.emit_json(summary)
        return
    typer.echo(f"wrote {res.checkpoint} ({summary['size_bytes'] / 1e6:.2f} MB) after {res.iterations} steps "
               f"in {res.seconds:.0f} s, smoothed loss {res.final_loss:.3f}")
