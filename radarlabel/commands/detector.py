"""The radar detector's commands: split, anchors, train, predict, detect, eval, oracle-review
(docs/training.md)."""
from __future__ import annotations

import math
import os
from typing import List, Optional

import typer

from radarlabel.app import app
from radarlabel.database import with_engine
from radarlabel.lazy import lazy_import
from radarlabel.new_outputs import new_outputs
from radarlabel.options import CLUSTER_OPTION, DB_OPTION, JSON_OPTION, ConfigName, Format, Labels, Split

cluster_spec = lazy_import("cluster.spec")
dataset = lazy_import("detector.dataset")
evaluate = lazy_import("detector.evaluate")
predict = lazy_import("detector.predict")
score_calibration = lazy_import("detector.score_calibration")
splits = lazy_import("detector.splits")
training = lazy_import("detector.train")
oracle = lazy_import("review.oracle")
output = lazy_import("radarlabel.output")


def _pct(v: float | None) -> str:
    return "  n/a " if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:6.2f}"


@app.command("split")
def split_cmd(db_url: str = DB_OPTION,
              make: bool = typer.Option(True, "--make/--show", help="Assign drives that have no split yet "
                                        "(default), or only show the current splits."),
              test: List[str] = typer.Option([], "--test", help="Drive name (glob) to put in the test split; "
                                             "repeatable."),
              val: List[str] = typer.Option([], "--val", help="Drive name (glob) for the val split; repeatable."),
              train: List[str] = typer.Option([], "--train", help="Drive name (glob) for the train split; "
                                              "repeatable."),
              seed: int = typer.Option(0, "--seed", help="Seed of the drive order for automatic assignment."),
              reset: bool = typer.Option(False, "--reset", help="Reassign every drive (a test drive may move!)."),
              as_json: bool = JSON_OPTION) -> None:
    """Make or show the train/val/test split, by drive: every frame of a drive is in one split.
    Drives without a split go, in a seeded order, to the split furthest below 70/15/15 % of the
    frames; drives already split keep theirs."""
    rep = with_engine(db_url, lambda engine: (
        splits.make_splits(engine, seed=seed, test=test, val=val, train=train, reset=reset) if make
        else splits.show_splits(engine)))
    if output.emit_report(rep, as_json):
        return
    for s, d in rep.splits.items():
        names = [n for n, v in rep.drives.items() if v["split"].split("+")[0] == s]
        typer.echo(f"{s:5s}: {d['drives']} drives, {d['frames']} frames  {', '.join(names)}")
    if rep.changed:
        typer.echo(f"assigned now: {', '.join(rep.changed)}")


@app.command("anchors")
def anchors_cmd(db_url: str = DB_OPTION,
                labels: Labels = typer.Option(Labels.both, "--labels", help="Which labels of the train split."),
                k: int = typer.Option(3, "--k", help="Number of anchor orientations."),
                as_json: bool = JSON_OPTION) -> None:
    """Anchors from the training split: the mean box size and k-means centres of the yaws (periodic
    distance). Falls back to a 4.6 x 1.9 m car at the paper's 30/115/136 deg (-60/+25/+46 deg yaw
    here) when the split has fewer than 20 boxes."""
    if k < 1:
        raise ValueError(f"--k must be at least 1, got {k}")
    boxes = with_engine(db_url, lambda engine: dataset.training_boxes(engine, labels.value, "train"))
    note = None if len(boxes) else f"the train split holds no {labels.value} labels (run `radarlabel split` first?)"
    anchors, how = training.anchors_for(boxes, k=k)
    out = {**anchors.to_dict(), "yaws_deg": [math.degrees(y) for y in anchors.yaws], "boxes": int(len(boxes)),
           "from": how, "note": note}
    if as_json:
        output.emit_json(out)
        return
    typer.echo(f"anchors ({how}): {anchors.length:.3f} x {anchors.width:.3f} m, yaws "
               f"{', '.join(f'{d:.1f}' for d in out['yaws_deg'])} deg")
    if note:
        typer.echo(f"note: {note}")


@app.command("train")
def train_cmd(db_url: str = DB_OPTION,
              config: ConfigName = typer.Option(ConfigName.cpu_small, "--config", help="Detector preset."),
              out: str = typer.Option(..., "--out", help="Folder for checkpoint.pt, model.pt, train_log.jsonl."),
              labels: Labels = typer.Option(Labels.verified, "--labels", help="verified: human-verified frames' "
                                            "final boxes; auto: the other frames' auto labels; both."),
              fmt: Optional[Format] = typer.Option(None, "--format", help="Input data format (default: the "
                                                   "preset's, img-music)."),
              no_variance: bool = typer.Option(False, "--no-variance", help="Plain smooth-L1, no sigmas (ablation)."),
              no_augment: bool = typer.Option(False, "--no-augment", help="No intensity jitter, no flips."),
              phase_augment: bool = typer.Option(False, "--phase-augment", help="DSP phase-offset augmentation "
                                                 "on the raw ADC (reads the drive; slower)."),
              iterations: Optional[int] = typer.Option(None, "--iterations", help="Iterations (default: the "
                                                       "preset's; cpu-small 12000, paper 500000)."),
              resume: bool = typer.Option(False, "--resume", help="Continue from OUT/checkpoint.pt."),
              override: List[str] = typer.Option([], "--set", help="Config override KEY=VALUE, e.g. "
                                                 "base_channels=16 or nll_weighting=none; repeatable."),
              soft_negatives: float = typer.Option(0.0, "--soft-negatives", help="P > 0: negative anchors "
                                                   "overlapping a box get objectness weight (1 - IoU)^P "
                                                   "(docs/training.md)."),
              ignore_iou: float = typer.Option(1.0, "--ignore-iou", help="Negative anchors overlapping a box "
                                               "with IoU > this are ignored in the objectness loss (1: none)."),
              checkpoint_every: int = typer.Option(500, "--checkpoint-every", help="Iterations between checkpoints."),
              max_minutes: Optional[float] = typer.Option(None, "--max-minutes", help="Stop (with a checkpoint) "
                                                          "after this many minutes; --resume continues."),
              threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads."),
              workers: int = typer.Option(0, "--workers", help="DataLoader worker processes."),
              device: Optional[str] = typer.Option(None, "--device", help="cpu, cuda, cuda:1 ... (default: CUDA "
                                                   "when present)."),
              as_json: bool = JSON_OPTION) -> None:
    """Train the radar detector on the DB's labels (train split). Progress bar with loss and ETA on
    stderr; checkpoints in OUT; multi-GPU with `torchrun --nproc_per_node=N -m radarlabel train ...`."""
    if iterations is not None and iterations < 1:
        raise ValueError(f"--iterations must be positive, got {iterations}")
    with new_outputs(out, keep_filled=True):   # failed before a checkpoint: no empty --out stays
        res = training.train(training.TrainOptions(
            db=db_url, out=out, config=config.value, labels=labels.value, data_format=fmt.value if fmt else None,
            use_variance=not no_variance, augment=not no_augment, phase_augment=phase_augment,
            iterations=iterations, resume=resume, overrides=training.parse_overrides(override), workers=workers,
            checkpoint_every=checkpoint_every, threads=threads, device=device, soft_negatives=soft_negatives,
            ignore_iou=ignore_iou, max_seconds=None if max_minutes is None else 60.0 * max_minutes))
    if int(os.environ.get("RANK", "0")) != 0:  # torchrun: rank 0 reports
        return
    if as_json:
        output.emit_json(res)
        return
    fl = res["final_loss"]
    typer.echo(f"{res['stopped']}: {res['iterations']}/{res['target_iterations']} iterations "
               f"({res['iterations_this_run']} now, {res['it_per_s'] or 0:.2f} it/s) on {res['frames']} frames; "
               f"loss {fl.get('total', float('nan')):.4f}; checkpoint {res['checkpoint']}")


@app.command("predict")
def predict_cmd(db_url: str = DB_OPTION,
                model: str = typer.Option(..., "--model", help="Checkpoint (model.pt or checkpoint.pt)."),
                split: Optional[Split] = typer.Option(None, "--split", help="Only this split (default: every frame)."),
                name: Optional[str] = typer.Option(None, "--name", help="Model run name (default: from the "
                                                   "checkpoint and the time)."),
                batch: int = typer.Option(8, "--batch", help="Frames per forward pass."),
                score_threshold: Optional[float] = typer.Option(None, "--score-threshold", help="Keep boxes scoring "
                                                                "at least this (default: the config's 0.5)."),
                threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads."),
                device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (default: CUDA when "
                                                     "present)."),
                cluster: Optional[str] = CLUSTER_OPTION,
                as_json: bool = JSON_OPTION) -> None:
    """Run the detector on DB frames and store the boxes, with their six raw sigmas and the derived
    uncertainty, as a new model run (score >= 0.5, rotated NMS at IoU 0.0001)."""
    if batch < 1:
        raise ValueError(f"--batch must be positive, got {batch}")
    res = predict.predict(db_url, model, split.value if split else None, run_name=name, batch_size=batch,
                          threads=threads, device=device, score_threshold=score_threshold,
                          cluster=cluster_spec.cluster_from_options(cluster), log=output.log)
    if as_json:
        output.emit_json(res)
        return
    typer.echo(f"model run {res['run']} (id {res['run_id']}): {res['predictions']} boxes on {res['frames']} "
               f"frames, {res['ms_per_frame']:.1f} ms/frame")


@app.command("calibrate-scores")
def calibrate_cmd(db_url: str = DB_OPTION,
                  model: str = typer.Option(..., "--model", help="Checkpoint to calibrate (rewritten in place)."),
                  split: Split = typer.Option(Split.val, "--split", help="Held-out split to fit on (not test)."),
                  truth: bool = typer.Option(False, "--truth", help="Fit against the simulator truth instead of "
                                             "the verified labels."),
                  iou: float = typer.Option(0.5, "--iou", help="IoU at which a detection counts as right."),
                  threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads."),
                  as_json: bool = JSON_OPTION) -> None:
    """Fit the score calibration sigmoid(a logit(p) + b) on a held-out split and store it in the
    checkpoint, so that the 0.5 threshold means "as likely right as not" (docs/training.md)."""
    res = score_calibration.calibrate_checkpoint(db_url, model, split=split.value, truth=truth, iou=iou,
                                                 threads=threads)
    if as_json:
        output.emit_json(res)
        return
    k = res["kept_at_threshold"]
    typer.echo(f"{res['checkpoint']}: a={res['a']:.3f} b={res['b']:.3f} from {res['detections']} detections "
               f"({res['true_positives']} right at IoU {res['iou']}) on {res['frames']} {res['split']} frames; "
               f"raw score {res['raw_score_at_0.5']:.3f} now scores 0.5; at {k['threshold']} it keeps "
               f"{k['detections']} detections ({k['true_positives']} right; {k['raw_detections']} before)")


@app.command("detect")
def detect_cmd(adc: Optional[str] = typer.Argument(None, help="Raw ADC frame: .npy, complex (1024, 32), the "
                                                    "paper radar's snapshot; or use --drive/--frame."),
               model: str = typer.Option(..., "--model", help="Checkpoint."),
               drive: Optional[str] = typer.Option(None, "--drive", help="A drive folder: its radar part is enough."),
               frame: Optional[int] = typer.Option(None, "--frame", help="With --drive: the radar frame, counted "
                                                   "from 0 in the drive's radar stream."),
               threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads."),
               as_json: bool = JSON_OPTION) -> None:
    """One raw radar frame end to end (DSP into the checkpoint's format with the drive's radar profile,
    network, decoding): boxes with their uncertainty in the radar frame. A checkpoint trained for
    another radar profile than the frame's is refused."""
    res = predict.detect(adc, model, drive=drive, frame=frame, threads=threads)
    if as_json:
        output.emit_json(res)
        return
    typer.echo(f"{len(res['boxes'])} boxes ({res['data_format']}, DSP {res['dsp_ms']:.1f} ms, network "
               f"{res['network_ms']:.1f} ms)")
    typer.echo("   score     x      y    len   wid   yaw_deg   sd_x   sd_y  sd_len sd_wid sd_yaw_deg")
    for b in res["boxes"]:
        sx = math.sqrt(b["var_x"]) if b["var_x"] is not None else float("nan")
        sy = math.sqrt(b["var_y"]) if b["var_y"] is not None else float("nan")
        sl = b["sigma_length"] if b["sigma_length"] is not None else float("nan")
        sw = b["sigma_width"] if b["sigma_width"] is not None else float("nan")
        syaw = math.degrees(b["sigma_yaw"]) if b["sigma_yaw"] is not None else float("nan")
        typer.echo(f"  {b['score']:.3f} {b['cx']:6.2f} {b['cy']:6.2f} {b['length']:5.2f} {b['width']:5.2f} "
                   f"{math.degrees(b['yaw']):8.1f} {sx:6.2f} {sy:6.2f} {sl:6.2f} {sw:6.2f} {syaw:8.1f}")


@app.command("eval")
def eval_cmd(db_url: str = DB_OPTION,
             run: Optional[str] = typer.Option(None, "--run", help="Model run name or id (default: the newest)."),
             split: Optional[Split] = typer.Option(None, "--split", help="Only this split (default: every frame "
                                                   "the run covers)."),
             truth: bool = typer.Option(False, "--truth", help="Score against the simulator's truth (radar-visible "
                                        "vehicles in the BEV grid; others ignored) instead of verified labels."),
             as_json: bool = JSON_OPTION) -> None:
    """AP at oriented IoU 0.3 / 0.5 / 0.7 (all-point interpolated), per scene, per range band and in
    the effective region (<= 30 m, +-60 deg), and the calibration of the predicted uncertainty."""
    rep = evaluate.evaluate(db_url, run, split.value if split else None, truth)
    if as_json:
        output.emit_json(rep)
        return
    typer.echo(f"model run {rep['run']['name']} on {rep['frames']} frames vs {rep['truth']}: "
               f"{rep['truth_boxes']} truth boxes, {rep['predictions']} predictions")
    typer.echo("                      AP@0.3  AP@0.5  AP@0.7  truth")
    typer.echo(f"  all                 {_pct(rep['ap']['0.3'])}  {_pct(rep['ap']['0.5'])}  "
               f"{_pct(rep['ap']['0.7'])}  {rep['truth_boxes']}")
    for title, d in (("scene", rep["per_scene"]), ("range", rep["per_range"])):
        for k, v in d.items():
            typer.echo(f"  {title} {k:14s} {_pct(v['0.3'])}  {_pct(v['0.5'])}  {_pct(v['0.7'])}  {v['truth_boxes']}")
    e = rep["effective_region"]
    typer.echo(f"  effective region    {_pct(e['0.3'])}  {_pct(e['0.5'])}  {_pct(e['0.7'])}  {e['truth_boxes']}")
    c = rep["calibration"]
    if c.get("position"):
        p = c["position"]
        typer.echo(f"  calibration ({c['n']} matched): centres inside 1 sigma {_pct(p['inside_1sigma'])} % "
                   f"(expected {_pct(p['expected_1sigma'])} %), 2 sigma {_pct(p['inside_2sigma'])} % "
                   f"(expected {_pct(p['expected_2sigma'])} %)")


@app.command("oracle-review")
def oracle_cmd(db_url: str = DB_OPTION,
               annotator: str = typer.Option("oracle", "--annotator", help="Name the actions are recorded under."),
               fraction: Optional[float] = typer.Option(None, "--fraction", help="Grow the verification subset to "
                                                        "this share first (default: 0.25 when there is no subset)."),
               seed: int = typer.Option(0, "--seed", help="Seed of the subset draw."),
               accept_iou: float = typer.Option(0.95, "--accept-iou", help="An auto box this close (IoU) to the truth "
                                                "is accepted as it is; others are edited to the truth."),
               limit: Optional[int] = typer.Option(None, "--limit", help="Review at most this many frames."),
               as_json: bool = JSON_OPTION) -> None:
    """Play a reviewer that corrects the subset's auto labels to the simulator's truth through the
    label tool's DB actions (accept / edit / reject / add / scene / mark verified), so every
    correction lands in the audit log like a person's."""
    if not 0.0 < accept_iou <= 1.0:
        raise ValueError(f"--accept-iou must be in (0, 1], got {accept_iou}")
    rep = oracle.oracle_review(db_url, annotator=annotator, fraction=fraction, seed=seed, accept_iou=accept_iou,
                               limit=limit)
    if output.emit_report(rep, as_json):
        return
    typer.echo(f"{rep.annotator} verified {rep.reviewed} of {rep.subset_frames} subset frames: {rep.accepted} "
               f"accepted, {rep.edited} edited, {rep.rejected} rejected, {rep.added} added, {rep.scenes_set} "
               f"scenes tagged ({rep.skipped_verified} already verified, {rep.skipped_leased} leased)")
