"""Training the radar detector on the DB's labels: `radarlabel train` (docs/training.md).

Adam (lr 5e-4) with cosine annealing and warm restarts (torch CosineAnnealingWarmRestarts,
T_0 = config.cosine_period, stepped every iteration), batch 4, the loss of detector/loss.py.
Labels come from db.queries.training_set on the train split (detector.dataset.collect_records);
anchors from the training boxes (detector.anchors.compute_anchors), or the documented default
when there are fewer than MIN_ANCHOR_BOXES boxes.

Checkpoints (detector/checkpoint.py) go to OUT/checkpoint.pt every `checkpoint_every`
iterations and at the end, atomically; OUT/model.pt is the slim copy for prediction, and
OUT/train_log.jsonl gets one line of mean losses per `log_every` iterations. `resume=True`
restores model, optimiser, scheduler, iteration and RNG state and continues the same epoch at
the same batch (the sampler order is a function of seed and epoch only, and augmentation draws a
function of (seed, epoch, frame)), so a killed run continues where its last checkpoint left off.
The config records the radar profile of the training drives (they must share one radar and one
build grid), and a resume onto drives of another radar or grid is refused (detector/radar_match.py).

Devices: CUDA when present, else CPU. Multi-GPU: run under `torchrun --nproc_per_node=G`; with
WORLD_SIZE > 1 the process group is initialised (NCCL on CUDA, Gloo on CPU), the model is wrapped
in DistributedDataParallel (BatchNorm converted to SyncBatchNorm on CUDA), each rank reads its share of
every epoch through a DistributedSampler, and rank 0 alone writes checkpoints and logs. (This
path could not be run on the development machine, which has no GPU.)
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from torch.utils.data.distributed import DistributedSampler

from db.engine import open_db, session_scope
from detector.anchors import AnchorSet, Targets, build_targets, compute_anchors, default_anchors, overlapping_anchors
from detector.checkpoint import check_compatible, load_checkpoint, save_checkpoint, slim_checkpoint
from detector.config import DetectorConfig, preset
from detector.dataset import AugmentConfig, FrameRecord, RadarFrameDataset, collate, collect_records, records_boxes
from detector.loss import detection_loss
from detector.net import build_network
from detector.radar_match import DriveRadar, check_radar, common_radar, drive_radars
from radar.grid import BEVGrid
from store.atomic import atomic_replace
from store.progress import Progress

__all__ = ["TrainOptions", "train", "MIN_ANCHOR_BOXES", "anchors_for", "parse_overrides", "make_config",
           "mean_loss", "soften_negatives"]

MIN_ANCHOR_BOXES = 20
CHECKPOINT_NAME = "checkpoint.pt"
MODEL_NAME = "model.pt"
LOG_NAME = "train_log.jsonl"


@dataclass
class TrainOptions:
    db: str
    out: str
    config: str = "cpu-small"
    labels: str = "verified"
    data_format: str | None = None
    use_variance: bool = True
    augment: bool = True
    phase_augment: bool = False
    iterations: int | None = None
    resume: bool = False
    overrides: dict[str, Any] = field(default_factory=dict)
    workers: int = 0
    checkpoint_every: int = 500
    log_every: int = 50
    threads: int | None = None
    device: str | None = None
    progress: bool = True
    max_seconds: float | None = None   # stop (with a checkpoint) after this much wall time
    grad_clip: float = 0.0             # max gradient norm; 0 = off
    soft_negatives: float = 0.0        # p > 0: negatives overlapping a box get objectness weight (1 - IoU)^p
    ignore_iou: float = 1.0            # build_targets' ignore threshold: negatives with IoU > this get weight 0


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """["base_channels=8", "nll_weighting=none"] -> typed dict (JSON values, else strings)."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"config override {item!r} is not KEY=VALUE")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except ValueError:
            out[k.strip()] = v
    return out


def make_config(name: str, data_format: str | None = None, use_variance: bool = True,
                iterations: int | None = None, overrides: dict[str, Any] | None = None) -> DetectorConfig:
    changes = dict(overrides or {})
    if data_format is not None:
        changes["data_format"] = data_format
    if not use_variance:
        changes["use_variance"] = False
    if iterations is not None:
        changes["iterations"] = int(iterations)
    for k in ("anchor_length", "anchor_width", "anchor_yaws"):
        if k in changes:
            raise ValueError(f"{k} is learned from the training split (see `radarlabel anchors`), not an override")
    try:
        return preset(name, **changes)
    except TypeError as exc:
        raise ValueError(f"bad config override: {exc}") from None


def anchors_for(boxes: np.ndarray, k: int = 3, seed: int = 0) -> tuple[AnchorSet, str]:
    """(anchors, how): k-means of the training boxes, or the paper's default with too few boxes."""
    if len(boxes) >= MIN_ANCHOR_BOXES:
        return compute_anchors(boxes, k=k, seed=seed), f"k-means of {len(boxes)} training boxes"
    return default_anchors(), (f"default (4.6 x 1.9 m, paper orientations): only {len(boxes)} training boxes, "
                               f"fewer than {MIN_ANCHOR_BOXES}")


def mean_loss(net: torch.nn.Module, records: Sequence[FrameRecord], cfg: DetectorConfig, anchors: AnchorSet,
              batch_size: int = 4) -> dict[str, float]:
    """Mean loss parts over `records` (no augmentation, no gradient; BatchNorm on batch statistics,
    as in training, without touching its running averages)."""
    ds = RadarFrameDataset(records, cfg, None)
    saved = {k: v.clone() for k, v in net.state_dict().items()}
    net.train()
    sums: dict[str, float] = {}
    n = 0
    with torch.no_grad():
        for start in range(0, len(ds), batch_size):
            x, boxes, _ = collate([ds[i] for i in range(start, min(len(ds), start + batch_size))])
            parts = detection_loss(net(x), build_targets(boxes, anchors, cfg.head_grid()), cfg)
            for k in ("total", "obj", "reg", "nll"):
                sums[k] = sums.get(k, 0.0) + float(parts[k])
            n += 1
    net.load_state_dict(saved)
    net.eval()
    return {k: v / max(n, 1) for k, v in sums.items()}


def soften_negatives(targets: Targets, boxes_list: Sequence[np.ndarray], anchors: AnchorSet, grid: BEVGrid,
                     power: float) -> Targets:
    """Down-weight the objectness loss of negative anchors that overlap a ground-truth box.

    Each box keeps its single positive anchor (detector.anchors.assign). Every other anchor whose
    box, at its own cell centre and orientation, overlaps a ground-truth box with rotated IoU u
    gets the weight (1 - u)^power instead of 1 (the smallest over boxes), in the spirit of
    CenterNet's penalty reduction near object centres: the cells next to a car's centre cell see
    almost the same input, and pushing them to 0 with full weight holds the positive's score near
    the share of positives among its look-alikes (about 0.2 measured) instead of above the 0.5
    inference threshold. Anchors that do not overlap a box keep weight 1.
    """
    if power <= 0:
        return targets
    w = targets.weight.numpy().copy()
    pos = targets.pos.numpy()
    for f, boxes in enumerate(boxes_list):
        for box in np.asarray(boxes, dtype=np.float64).reshape(-1, 5):
            a, r, c, iou = overlapping_anchors(box, anchors, grid)
            keep = ~pos[f, a, r, c]
            a, r, c, iou = a[keep], r[keep], c[keep], iou[keep]
            w[f, a, r, c] = np.minimum(w[f, a, r, c], (1.0 - iou) ** power)
    targets.weight = torch.from_numpy(w)
    return targets


class _BatchList:
    """A batch sampler over precomputed batches (so a resumed epoch can skip batches unread)."""

    def __init__(self, batches: list[list[int]]) -> None:
        self.batches = batches

    def __iter__(self):
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


def _epoch_batches(n: int, bs: int, epoch: int, seed: int, world: int, rank: int) -> list[list[int]]:
    # DistributedSampler needs only len() of what it samples: the indices 0..n-1 stand in for the dataset
    sampler: DistributedSampler = DistributedSampler(range(n), num_replicas=world, rank=rank,  # type: ignore[arg-type]
                                                     shuffle=True, seed=seed, drop_last=True)
    sampler.set_epoch(epoch)
    idx = list(sampler)
    return [idx[i:i + bs] for i in range(0, len(idx) - bs + 1, bs)]


def _dist_setup(device: str | None) -> tuple[int, int, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if not dist.is_initialized():
            dist.init_process_group(backend=backend)
        rank = dist.get_rank()
        local = int(os.environ.get("LOCAL_RANK", rank))
        if torch.cuda.is_available():
            torch.cuda.set_device(local)
            dev = torch.device("cuda", local)
        else:
            dev = torch.device("cpu")
        return world, rank, dev
    if device:
        return 1, 0, torch.device(device)
    return 1, 0, torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- the steps of `train`


def _remove_partial_saves(out: Path) -> None:
    """Partial files of a writer killed mid-save (never read as checkpoints)."""
    if out.is_dir():
        for tmp in out.glob(".tmp-*.pt"):
            tmp.unlink(missing_ok=True)


def _checkpoint_to_resume(opts: TrainOptions, cfg: DetectorConfig, out: Path
                          ) -> tuple[dict[str, Any] | None, DetectorConfig]:
    """(checkpoint or None, config to train with): refuses an existing checkpoint without
    --resume, and a resume with other labels, soft negatives, ignore IoU or config."""
    ckpt_path = out / CHECKPOINT_NAME
    if not ckpt_path.exists():
        if opts.resume:
            _log(f"train: no checkpoint in {out} yet; starting from scratch")
        return None, cfg
    if not opts.resume:
        raise ValueError(f"{out} already holds a checkpoint; pass --resume to continue it or choose another --out")
    ckpt = load_checkpoint(ckpt_path)
    ck_cfg = check_compatible(ckpt, data_format=cfg.data_format, config=cfg, where=f"(resuming into {out})")
    prev = ckpt.get("train", {}).get("options", {})
    if prev.get("labels") not in (None, opts.labels):
        raise ValueError(f"{ckpt_path} was trained with --labels {prev.get('labels')}, not {opts.labels}")
    for key, flag, default in (("soft_negatives", "--soft-negatives", 0.0), ("ignore_iou", "--ignore-iou", 1.0)):
        if float(prev.get(key, default)) != float(getattr(opts, key)):
            raise ValueError(f"{ckpt_path} was trained with {flag} {prev.get(key, default)}, "
                             f"not {getattr(opts, key)}")
    return ckpt, ck_cfg.replace(iterations=cfg.iterations)


def _training_records(opts: TrainOptions, cfg: DetectorConfig) -> tuple[list[FrameRecord], DriveRadar]:
    """The train split's records and the one radar (profile, build grid) of their drives."""
    engine = open_db(opts.db)
    try:
        records = collect_records(engine, cfg.data_format, opts.labels, "train", db_url=opts.db)
        with session_scope(engine) as s:
            radars = drive_radars(s, {r.drive_id for r in records})
        return records, common_radar(radars.values(), f"the train split of {opts.db}")
    finally:
        engine.dispose()


def _epoch_dataset(records: list[FrameRecord], cfg: DetectorConfig, opts: TrainOptions,
                   world: int) -> RadarFrameDataset:
    """The augmented dataset; fewer frames than one batch (of every rank) are repeated."""
    aug = AugmentConfig(phase=opts.phase_augment) if opts.augment else AugmentConfig(
        jitter=False, flip=False, phase=opts.phase_augment)
    dataset_records = list(records)
    need = cfg.batch_size * world
    if len(dataset_records) < need:
        dataset_records = dataset_records * math.ceil(need / len(dataset_records))
    return RadarFrameDataset(dataset_records, cfg, aug, seed=cfg.seed)


@dataclass
class _Run:
    """One training run: its network and optimiser, and what the loop advances and saves."""

    opts: TrainOptions
    cfg: DetectorConfig
    anchors: AnchorSet
    anchors_from: str
    records: list[FrameRecord]
    out: Path
    world: int
    rank: int
    device: torch.device
    net: torch.nn.Module            # the network (SyncBatchNorm-converted under DDP on CUDA)
    model: torch.nn.Module          # net, or its DistributedDataParallel wrapper
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.CosineAnnealingWarmRestarts
    it: int = 0
    history: list[dict[str, float]] = field(default_factory=list)
    elapsed_before: float = 0.0     # seconds trained before this process (from the checkpoint)
    t0: float = 0.0                 # time.monotonic() when this process's loop started

    @property
    def ckpt_path(self) -> Path:
        return self.out / CHECKPOINT_NAME

    @property
    def model_path(self) -> Path:
        return self.out / MODEL_NAME

    @property
    def log_path(self) -> Path:
        return self.out / LOG_NAME

    @property
    def train_drives(self) -> list[str]:
        return sorted({r.drive for r in self.records})

    def seconds(self) -> float:
        """Training seconds so far, over every process of this run."""
        return self.elapsed_before + time.monotonic() - self.t0

    def snapshot(self, seconds: float) -> dict[str, Any]:
        options = {k: v for k, v in asdict(self.opts).items() if k not in ("db", "progress")}
        return {"config": self.cfg.to_dict(), "anchors": self.anchors.to_dict(), "data_format": self.cfg.data_format,
                "model": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
                "optimizer": self.opt.state_dict(), "scheduler": self.sched.state_dict(), "iteration": self.it,
                "rng": torch.get_rng_state(),
                "train": {"options": options, "history": self.history, "seconds": seconds,
                          "frames": len(self.records), "boxes": int(len(records_boxes(self.records))),
                          "drives": self.train_drives, "anchors_from": self.anchors_from}}

    def save(self) -> None:
        """checkpoint.pt and its slim copy model.pt (rank 0 only)."""
        if self.rank == 0:
            body = self.snapshot(self.seconds())
            save_checkpoint(self.ckpt_path, body)
            save_checkpoint(self.model_path, slim_checkpoint(body))


def _build_run(opts: TrainOptions, cfg: DetectorConfig, anchors: AnchorSet, how: str, records: list[FrameRecord],
               out: Path, world: int, rank: int, device: torch.device) -> _Run:
    """The network (seeded; DistributedDataParallel with WORLD_SIZE > 1), Adam and the schedule."""
    torch.manual_seed(cfg.seed)
    net = build_network(cfg).to(device)
    model: torch.nn.Module = net
    if world > 1:
        if device.type == "cuda":  # SyncBatchNorm is GPU-only; Gloo on CPU keeps per-rank BatchNorm
            net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(net).to(device)
        model = DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(opt, T_0=cfg.cosine_period)
    return _Run(opts, cfg, anchors, how, records, out, world, rank, device, net, model, opt, sched)


def _restore(run: _Run, ckpt: dict[str, Any]) -> None:
    """Model, optimiser, scheduler, iteration, history and RNG state of the checkpoint; the log is
    rewritten to the checkpoint's history."""
    run.net.load_state_dict(ckpt["model"])
    if "optimizer" not in ckpt or "scheduler" not in ckpt:
        raise ValueError(f"{run.ckpt_path} is a slim (prediction-only) checkpoint; it cannot be resumed")
    run.opt.load_state_dict(ckpt["optimizer"])
    run.sched.load_state_dict(ckpt["scheduler"])
    run.it = int(ckpt.get("iteration", 0))
    run.history = list(ckpt.get("train", {}).get("history", []))
    run.elapsed_before = float(ckpt.get("train", {}).get("seconds", 0.0))
    if "rng" in ckpt:
        torch.set_rng_state(ckpt["rng"])
    if run.rank == 0 and run.log_path.exists():
        # Rows logged after the checkpoint are trained again now: the log becomes the
        # checkpoint's history (every row up to its iteration), so each iteration is logged once
        # and a line a kill cut short is gone.
        tmp = run.out / f".tmp-{LOG_NAME}"
        with atomic_replace(tmp, run.log_path):
            with open(tmp, "w") as f:
                f.writelines(json.dumps(row) + "\n" for row in run.history)


def _step(run: _Run, x: torch.Tensor, boxes: list[np.ndarray], head_grid: BEVGrid) -> dict[str, torch.Tensor]:
    """One optimiser step on a batch; returns the loss parts."""
    opts = run.opts
    targets = soften_negatives(build_targets(boxes, run.anchors, head_grid, ignore_iou=opts.ignore_iou), boxes,
                               run.anchors, head_grid, opts.soft_negatives).to(run.device)
    parts = detection_loss(run.model(x.to(run.device, non_blocking=True)), targets, run.cfg)
    loss = parts["total"]
    if not torch.isfinite(loss):
        raise RuntimeError(f"the loss became {loss.item()} at iteration {run.it}; lower the learning rate "
                           "or check the inputs")
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    if opts.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(run.net.parameters(), opts.grad_clip)
    run.opt.step()
    run.sched.step()
    run.it += 1
    return parts


def _log_row(run: _Run, sums: dict[str, float], n_sum: int, bar: Progress) -> None:
    """One history row of the mean losses since the last one (and a line of train_log.jsonl)."""
    row = {"iteration": run.it, **{k: v / n_sum for k, v in sums.items()},
           "lr": float(run.opt.param_groups[0]["lr"]), "seconds": run.seconds()}
    run.history.append(row)
    bar.set_postfix(loss=f"{row['total']:.3f}", obj=f"{row['obj']:.3f}", reg=f"{row['reg']:.2f}")
    if run.rank == 0:
        with open(run.log_path, "a") as f:
            f.write(json.dumps(row) + "\n")


def _train_loop(run: _Run, dataset: RadarFrameDataset, n_batches: int, bar: Progress) -> tuple[str, int]:
    """Iterate to cfg.iterations (or the time limit), logging and saving on schedule; returns
    (how it stopped, the iteration last saved)."""
    cfg, opts = run.cfg, run.opts
    head_grid = cfg.head_grid()
    sums: dict[str, float] = {}
    n_sum = 0
    stopped = "done"
    last_saved = run.it
    while run.it < cfg.iterations:
        epoch, skip = divmod(run.it, n_batches)
        dataset.set_epoch(epoch)
        batches = _epoch_batches(len(dataset), cfg.batch_size, epoch, cfg.seed, run.world, run.rank)[skip:]
        loader = DataLoader(dataset, batch_sampler=_BatchList(batches), collate_fn=collate,
                            num_workers=opts.workers)
        for x, boxes, _ids in loader:
            parts = _step(run, x, boxes, head_grid)
            for k in ("total", "obj", "reg", "nll", "sl1"):
                sums[k] = sums.get(k, 0.0) + float(parts[k].detach())
            sums["num_pos"] = sums.get("num_pos", 0.0) + float(parts["num_pos"])
            n_sum += 1
            bar.update(1)
            if run.it % max(1, opts.log_every) == 0 or run.it == cfg.iterations:
                _log_row(run, sums, n_sum, bar)
                sums, n_sum = {}, 0
            if run.it % max(1, opts.checkpoint_every) == 0:
                run.save()
                last_saved = run.it
            if opts.max_seconds is not None and time.monotonic() - run.t0 > opts.max_seconds:
                stopped = "time limit"
                break
            if run.it >= cfg.iterations:
                break
        if stopped != "done":
            break
    return stopped, last_saved


def _summary(run: _Run, ckpt: dict[str, Any] | None, stopped: str, ran: float) -> dict[str, Any]:
    opts, cfg = run.opts, run.cfg
    done = run.it - int(ckpt.get("iteration", 0) if ckpt else 0)
    last = run.history[-1] if run.history else {}
    return {"out": str(run.out), "checkpoint": str(run.ckpt_path), "model": str(run.model_path),
            "iterations": run.it, "target_iterations": cfg.iterations, "stopped": stopped,
            "iterations_this_run": done, "seconds_this_run": ran, "it_per_s": done / ran if ran > 0 else None,
            "frames": len(run.records), "boxes": int(len(records_boxes(run.records))), "labels": opts.labels,
            "data_format": cfg.data_format, "use_variance": cfg.use_variance, "augment": opts.augment,
            "phase_augment": opts.phase_augment, "anchors": run.anchors.to_dict(), "anchors_from": run.anchors_from,
            "final_loss": last, "train_drives": run.train_drives, "device": str(run.device), "world_size": run.world}


def train(opts: TrainOptions) -> dict[str, Any]:
    """Train (or resume) and return a summary dict; see the module docstring."""
    if opts.threads:
        torch.set_num_threads(int(opts.threads))
    world, rank, device = _dist_setup(opts.device)
    out = Path(opts.out)
    cfg = make_config(opts.config, opts.data_format, opts.use_variance, opts.iterations, opts.overrides)
    if rank == 0:
        _remove_partial_saves(out)
    ckpt, cfg = _checkpoint_to_resume(opts, cfg, out)
    records, radar = _training_records(opts, cfg)
    if ckpt is not None:   # resuming on another radar's or another grid's drives is refused
        check_radar(cfg, radar, str(out / CHECKPOINT_NAME))
    cfg = cfg.replace(radar_profile=radar.profile)   # the checkpoint records its training data's radar
    if ckpt is None:
        anchors, how = anchors_for(records_boxes(records), k=3, seed=cfg.seed)
        cfg = cfg.with_anchors(anchors)
    else:
        anchors, how = AnchorSet.from_dict(ckpt["anchors"]), "from the checkpoint"
    if rank == 0:
        _log(f"train: {len(records)} frames, {len(records_boxes(records))} boxes ({opts.labels} labels), "
             f"{cfg.data_format}, anchors {how}: {anchors.length:.2f} x {anchors.width:.2f} m, yaws "
             f"{', '.join(f'{math.degrees(y):.0f}' for y in anchors.yaws)} deg; device {device}, world {world}")
    dataset = _epoch_dataset(records, cfg, opts, world)
    n_batches = len(_epoch_batches(len(dataset), cfg.batch_size, 0, cfg.seed, world, rank))
    run = _build_run(opts, cfg, anchors, how, records, out, world, rank, device)
    if ckpt is not None:
        _restore(run, ckpt)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    run.t0 = time.monotonic()
    bar = Progress("train", "it", cfg.iterations, initial=run.it, enabled=opts.progress and rank == 0)
    run.model.train()
    try:
        stopped, last_saved = _train_loop(run, dataset, n_batches, bar)
    except KeyboardInterrupt:  # Ctrl-C: keep what was learned, then stop
        bar.close()
        run.save()
        raise
    bar.close()
    if run.it != last_saved or not run.ckpt_path.exists():
        run.save()
    if world > 1:
        dist.barrier()
    return _summary(run, ckpt, stopped, time.monotonic() - run.t0)
