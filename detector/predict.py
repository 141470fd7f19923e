"""Inference: `radarlabel predict` (DB frames -> a new model run) and `radarlabel detect` (one raw frame).

Both refuse a checkpoint whose radar profile or grid differs from the drive's (detector/radar_match.py):
`predict` reads each drive's profile from its DB row, `detect --drive D --frame K` from drive.json,
and a `.npy` frame is the paper radar's snapshot.

Boxes come from detector.decode.decode_outputs: score >= 0.5, rotated NMS at IoU 0.0001, stored
form (length >= width, yaw in [-pi/2, pi/2)). Each prediction row keeps the score, the six raw
sigmas (sigma_x_o, sigma_y_o, sigma_w_o, sigma_h_o, sigma_cos, sigma_sin: exp of the network's
log-sigmas, in offset units) and the uncertainty in DESIGN.md's form (var_x, cov_xy, var_y in
m^2 in the radar frame; sigma_length, sigma_width in m; sigma_yaw in rad), propagated from the
loss-implied error density (docs/detector.md, "Inference and uncertainty"). A model trained
without variance stores NULL uncertainty.

Every `predict` call writes a new model run (db.ingest.upsert_model_run) holding the checkpoint
path and sha256, its config and data format, and in `metrics.coverage` the split it covered,
the number of frames and the largest frame id at the time, which is how `eval` knows which
frames the run covers (frames without a prediction included).
"""
from __future__ import annotations

import math
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from cluster.executor import open_executor
from cluster.spec import ClusterSpec
from cluster.worker_state import worker_cached
from db.engine import open_db, run_write, session_scope
from db.ingest import replace_predictions, upsert_model_run
from db.models import SPLITS, Frame
from detector.anchors import AnchorSet
from detector.checkpoint import load_checkpoint, model_from_checkpoint
from detector.config import DetectorConfig
from detector.dataset import FrameRecord, check_input, frame_records, load_input
from detector.decode import RAW_SIGMA_COLUMNS, UNCERTAINTY_COLUMNS, Detections, decode_outputs
from detector.radar_match import check_drives, check_radar, drive_radars
from radar.formats import compute_format
from radar.profile import RadarProfile, paper_profile
from radar.validate import load_adc
from store.checksum import sha256_file
from store.drive import open_drive
from store.progress import Progress

__all__ = ["detection_rows", "predict", "predict_batch", "detect", "run_network"]


def _f(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def detection_rows(det: Detections) -> list[dict[str, Any]]:
    """One dict per detection with the DB's prediction columns (NaN -> None)."""
    rows = []
    for i in range(len(det)):
        b = det.boxes[i]
        row: dict[str, Any] = {"cx": float(b[0]), "cy": float(b[1]), "length": float(b[2]), "width": float(b[3]),
                               "yaw": float(b[4]), "score": float(det.scores[i])}
        for j, k in enumerate(UNCERTAINTY_COLUMNS):
            row[k] = _f(det.uncertainty[i, j])
        for j, k in enumerate(RAW_SIGMA_COLUMNS):
            row[f"sigma_{k}"] = _f(det.raw_sigmas[i, j])
        rows.append(row)
    return rows


def run_network(net: torch.nn.Module, cfg: DetectorConfig, anchors: AnchorSet, x: np.ndarray, device: Any = "cpu",
                score_threshold: float | None = None, calibration: dict | None = None) -> list[Detections]:
    """Detections for a batch of inputs (B, C, H, W) float32; scores mapped by `calibration`
    (a checkpoint's score_calibration) when given."""
    with torch.inference_mode():
        out = net(torch.as_tensor(x, device=device))
    return decode_outputs(out, cfg, anchors, score_threshold=score_threshold, calibration=calibration)


def _device(device: str | None) -> torch.device:
    return torch.device(device) if device else torch.device("cuda" if torch.cuda.is_available() else "cpu")


def load_model(model: str, threads: int | None = None, device: str | None = None
               ) -> tuple[dict[str, Any], torch.nn.Module, DetectorConfig, AnchorSet, torch.device]:
    """(checkpoint dict, network in eval mode, config, anchors, torch device) of a checkpoint file,
    with torch's CPU threads set: what predict, detect and the score calibration start from."""
    if threads:
        torch.set_num_threads(int(threads))
    dev = _device(device)
    ckpt = load_checkpoint(model)
    net, cfg, anchors = model_from_checkpoint(ckpt, dev)
    return ckpt, net, cfg, anchors, dev


def predict(db: str, model: str, split: str | None = None, *, run_name: str | None = None, batch_size: int = 8,
            threads: int | None = None, device: str | None = None, progress: bool = True,
            frame_ids: Sequence[int] | None = None, score_threshold: float | None = None,
            cluster: ClusterSpec | None = None, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Predict every frame of `split` (None: all) and store the boxes as a new model run. Batches
    of frames are tasks on `cluster` (default: this process); this process writes the rows.

    score_threshold None: the config's (0.5, the paper's); a lower one keeps more boxes, e.g. to
    measure how well the scores rank detections independently of the operating point."""
    if split is not None and split not in SPLITS:
        raise ValueError(f"split {split!r} is not one of {', '.join(SPLITS)}")
    if score_threshold is not None and not 0.0 < float(score_threshold) < 1.0:
        raise ValueError(f"score threshold must be in (0, 1), got {score_threshold}")
    sha = sha256_file(model)
    ckpt, _net, cfg, _anchors, _dev = _worker_model(model, sha, threads, device)
    thr = cfg.score_threshold if score_threshold is None else float(score_threshold)
    engine = open_db(db)
    try:
        records = frame_records(engine, cfg.data_format, split=split, frame_ids=frame_ids, db_url=db)
        if not records:
            raise ValueError(f"no frames to predict in the {split or 'whole'} split" if split else
                             "the database holds no frames to predict")
        lacking = [r for r in records if not r.path]
        if lacking:
            raise ValueError(f"{len(lacking)} of {len(records)} frames have no {cfg.data_format} array "
                             f"(first: frame {lacking[0].frame_id}); {ckpt['path']} needs {cfg.data_format} inputs")
        with session_scope(engine) as s:   # another radar's or grid's drives: refused before any write
            check_drives(cfg, drive_radars(s, {r.drive_id for r in records}).values(), ckpt["path"])
        load_input(records[0], cfg)  # a checkpoint for another grid fails here, before any write
        with engine.connect() as conn:
            max_id = int(conn.execute(select(func.max(Frame.id))).scalar() or 0)
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
        name = run_name or f"{Path(model).stem}-{sha[:8]}-{stamp}"
        coverage = {"split": split, "frames": len(records), "max_frame_id": max_id,
                    "frame_ids": list(frame_ids) if frame_ids is not None else None, "score_threshold": thr}
        run_id = run_write(engine, lambda s: upsert_model_run(
            s, name, kind="radar_detector", config=cfg.to_dict(), checkpoint_path=str(Path(model).resolve()),
            checkpoint_sha256=sha, data_format=cfg.data_format,
            metrics={"coverage": coverage, "iteration": ckpt.get("iteration"),
                     "score_calibration": ckpt.get("score_calibration")},
            notes=f"radarlabel predict, {cfg.name} {cfg.data_format}, score >= {thr}, "
                  f"NMS IoU {cfg.nms_iou}").id)
        t0 = time.monotonic()
        n_pred = 0
        bar = Progress("predict", "frame", len(records), enabled=progress)
        try:
            with open_executor(cluster or ClusterSpec("in-process"), log, preload=("detector.predict",)) as ex:
                for start in range(0, len(records), batch_size):
                    ex.submit(predict_batch, records[start:start + batch_size], model, sha, thr, threads, device)
                for task in ex.completed():
                    rows = task.result()

                    def write(s: Session, rows: list[tuple[int, list[dict[str, Any]]]] = rows) -> int:
                        return sum(replace_predictions(s, run_id, fid, boxes) for fid, boxes in rows)

                    n_pred += run_write(engine, write)
                    bar.update(len(rows))
                cluster_label = ex.label
        finally:
            bar.close()
        seconds = time.monotonic() - t0
    finally:
        engine.dispose()
    return {"run": name, "run_id": run_id, "frames": len(records), "predictions": n_pred, "split": split,
            "data_format": cfg.data_format, "checkpoint": str(model), "checkpoint_sha256": sha,
            "seconds": seconds, "ms_per_frame": 1000.0 * seconds / len(records),
            "uncertainty": bool(cfg.use_variance), "score_threshold": thr,
            "score_calibrated": ckpt.get("score_calibration") is not None, "cluster": cluster_label}


def _worker_model(model: str, sha: str, threads: int | None, device: str | None) -> tuple:
    """The checkpoint's network on this worker process, loaded by its first batch."""
    return worker_cached(("predict-model", model, sha, threads, device), lambda: load_model(model, threads, device))


def predict_batch(records: list[FrameRecord], model: str, sha: str, score_threshold: float, threads: int | None,
                  device: str | None) -> list[tuple[int, list[dict[str, Any]]]]:
    """The task of `predict`: one forward pass over a batch of frames (no DB); their rows."""
    ckpt, net, cfg, anchors, dev = _worker_model(model, sha, threads, device)
    x = np.stack([load_input(r, cfg) for r in records])
    dets = run_network(net, cfg, anchors, x, dev, score_threshold, ckpt.get("score_calibration"))
    return [(r.frame_id, detection_rows(d)) for r, d in zip(records, dets, strict=True)]


def _raw_frame(adc_path: str | None, drive: str | None, frame: int | None
               ) -> tuple[np.ndarray, RadarProfile | None, str]:
    """(frame, its radar profile or None for the paper radar's .npy snapshot, what it is)."""
    if (adc_path is None) == (drive is None):
        raise ValueError("give either a raw ADC .npy or --drive DRIVE --frame K")
    if drive is None:
        assert adc_path is not None
        return load_adc(adc_path), None, str(adc_path)
    if frame is None:
        raise ValueError(f"--drive {drive} needs --frame K, a radar frame counted from 0")
    rec = open_drive(drive)
    frame = rec.frame_number(frame)
    return rec.read_radar(frame), rec.radar_profile, f"{drive} radar frame {frame}"


def detect(adc_path: str | None, model: str, *, drive: str | None = None, frame: int | None = None,
           threads: int | None = None, device: str | None = None) -> dict[str, Any]:
    """One raw radar frame end to end: DSP into the checkpoint's format, network, decoding; returns
    the boxes with uncertainty and the timings. The frame is a .npy (the paper radar's complex
    (1024, 32) snapshot) or radar frame `frame` of `drive`, computed with the drive's radar
    profile; a checkpoint trained for another radar is refused."""
    ckpt, net, cfg, anchors, dev = load_model(model, threads, device)
    adc, profile, what = _raw_frame(adc_path, drive, frame)
    check_radar(cfg, profile if profile is not None else paper_profile(), ckpt["path"],
                what if profile is not None else f"{what} (a .npy frame is the paper radar's snapshot)")
    t0 = time.monotonic()
    img = compute_format(adc, cfg.data_format, cfg.bev_resolution, profile=profile)
    t1 = time.monotonic()
    x = check_input(np.asarray(img.image, dtype=np.float32), cfg, f"{what} after the DSP")
    det = run_network(net, cfg, anchors, x[None], dev, calibration=ckpt.get("score_calibration"))[0]
    t2 = time.monotonic()
    return {"adc": str(adc_path) if adc_path is not None else None, "drive": drive, "frame": frame,
            "radar_profile": (profile or paper_profile()).name, "checkpoint": str(model),
            "data_format": cfg.data_format, "boxes": detection_rows(det), "dsp_ms": 1000 * (t1 - t0),
            "network_ms": 1000 * (t2 - t1), "uncertainty": bool(cfg.use_variance)}
