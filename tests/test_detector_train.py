"""Detector training, prediction, evaluation and the oracle reviewer on a real SQLite DB built
from a short simulated drive (tests/detector_fixtures.py)."""
from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from detector_fixtures import *  # noqa: F403
from sqlalchemy import select

from db import queries as q
from db.engine import open_db, run_write, session_scope
from db.eval_truth import truth_for_frame
from db.models import Annotator, AuditLog, Box, Frame
from detector.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from detector.dataset import (
    AugmentConfig,
    FrameRecord,
    RadarFrameDataset,
    collect_records,
    frame_records,
    load_input,
    phase_offset_adc,
    shift_boxes_polar,
)
from detector.decode import UNCERTAINTY_COLUMNS
from detector.rerun_serve import free_port
from detector.train import TrainOptions, make_config, mean_loss, soften_negatives, train
from geometry.boxes import mirror_boxes_y, rotated_iou
from radar.fft import range_fft
from radar.grid import BEVGrid
from radar.synthetic import point_targets_adc
from radarlabel.cli import main

torch.set_num_threads(1)
TINY = {"base_channels": 4, "neck_channels": 4}
TINY_ARGS = ["--set", "base_channels=4", "--set", "neck_channels=4", "--threads", "1"]
RL = str(Path(sys.executable).with_name("radarlabel"))


def _cli(*args: str) -> int:
    return main([str(a) for a in args])


def _cli_json(capsys, *args: str) -> dict:
    capsys.readouterr()
    rc = _cli(*args, "--json")
    out = capsys.readouterr().out
    assert rc == 0, out
    return json.loads(out)


@pytest.fixture(scope="session")
def reviewed_template(sim_db_template, tmp_path_factory) -> SimDB:  # noqa: F405
    """The template split (sim-c = test, others by the rule) and every frame oracle-reviewed."""
    root = tmp_path_factory.mktemp("reviewed")
    db = root / "radarlabel.db"
    shutil.copy(sim_db_template.db, db)
    assert main(["split", "--db", str(db), "--test", "sim-c", "--val", "sim-b"]) == 0
    assert main(["oracle-review", "--db", str(db), "--fraction", "1.0"]) == 0
    return SimDB(str(db), sim_db_template.data_root, sim_db_template.recording, sim_db_template.frame_ids)  # noqa: F405


@pytest.fixture
def reviewed(reviewed_template, tmp_path) -> SimDB:  # noqa: F405
    db = tmp_path / "radarlabel.db"
    shutil.copy(reviewed_template.db, db)
    return SimDB(str(db), reviewed_template.data_root, reviewed_template.recording,  # noqa: F405
                 reviewed_template.frame_ids)


@pytest.fixture(scope="session")
def trained(reviewed_template, tmp_path_factory):
    """A tiny network trained for 24 iterations (checkpoint every 8) on the reviewed train split."""
    out = tmp_path_factory.mktemp("trained") / "run"
    res = train(TrainOptions(db=reviewed_template.db, out=str(out), iterations=24, overrides=TINY,
                             checkpoint_every=8, log_every=4, threads=1, progress=False))
    return out, res


# ----------------------------------------------------------------------------- splits

def test_split_by_drive_never_trains_on_a_test_drive(sim_db, capsys):
    rep = _cli_json(capsys, "split", "--db", sim_db.db)
    splits = {name: d["split"] for name, d in rep["drives"].items()}
    assert set(splits.values()) <= {"train", "val", "test"} and "test" in splits.values()
    again = _cli_json(capsys, "split", "--db", sim_db.db, "--show")
    assert {n: d["split"] for n, d in again["drives"].items()} == splits and again["changed"] == []
    engine = open_db(sim_db.db)
    try:
        with session_scope(engine) as s:  # every frame of a drive shares its split
            for name, ids in sim_db.frame_ids.items():
                assert {s.get(Frame, i).split for i in ids} == {splits[name]}
        recs = collect_records(engine, "img-music", "auto", "train")
        test_drives = {n for n, sp in splits.items() if sp == "test"}
        assert recs and not {r.drive for r in recs} & test_drives
        # a frame of a training drive moved to test makes the whole drive untrainable
        train_drive = next(n for n, sp in splits.items() if sp == "train")
        run_write(engine, q.set_split, [sim_db.frame_ids[train_drive][0]], "test")
        with pytest.raises(AssertionError, match="test frames"):
            collect_records(engine, "img-music", "auto", "train")
    finally:
        engine.dispose()


# ----------------------------------------------------------------------------- dataset

def _spot_record(tmp_path: Path, fmt: str, box: np.ndarray) -> FrameRecord:
    """A record whose image is dark except a bright pixel at the box centre."""
    cfg = make_config("cpu-small", fmt)
    img = np.full(cfg.input_shape[1:], -120.0, dtype=np.float32)
    if cfg.is_polar:
        r, c = cfg.polar_grid().ra_to_rc(np.hypot(box[0], box[1]), np.arctan2(box[1], box[0]))
    else:
        r, c = cfg.bev_grid().xy_to_rc(box[0], box[1])
    img[int(round(float(r))), int(round(float(c)))] = 0.0
    path = tmp_path / f"{fmt}.npy"
    np.save(path, img)
    return FrameRecord(frame_id=1, drive_id=1, drive="d", split="train", index=0, radar_t=0.0, path=str(path),
                       sha256=None, recording=None, scene=None, boxes=box[None].copy())


@pytest.mark.parametrize("fmt", ["img-music", "data-fft"])
def test_flip_mirrors_boxes_consistently_with_the_image(tmp_path, fmt):
    box = np.array([17.3, 9.6, 4.6, 1.9, 0.4])
    rec = _spot_record(tmp_path, fmt, box)
    cfg = make_config("cpu-small", fmt)
    plain = RadarFrameDataset([rec], cfg, None)
    flipped = RadarFrameDataset([rec], cfg, AugmentConfig(jitter=False, flip=True, flip_prob=1.0))
    x0, b0 = plain.sample(0)
    x1, b1 = flipped.sample(0)
    np.testing.assert_array_equal(x1, x0[..., ::-1])
    np.testing.assert_allclose(b1, mirror_boxes_y(b0))
    assert b1[0, 1] == pytest.approx(-9.6) and b1[0, 4] == pytest.approx(-0.4)
    # the bright pixel of the flipped image sits where the mirrored box centre maps on the grid
    r, c = np.unravel_index(int(np.argmax(x1[0])), x1.shape[1:])
    if cfg.is_polar:
        er, ec = cfg.polar_grid().ra_to_rc(np.hypot(*b1[0, :2]), np.arctan2(b1[0, 1], b1[0, 0]))
    else:
        er, ec = BEVGrid().xy_to_rc(b1[0, 0], b1[0, 1])
    assert (r, c) == (int(round(float(er))), int(round(float(ec))))


def test_jitter_is_seeded_and_bounded(sim_db):
    engine = open_db(sim_db.db)
    try:
        recs = frame_records(engine, "img-music", db_url=sim_db.db)[:2]
    finally:
        engine.dispose()
    cfg = make_config("cpu-small")
    aug = AugmentConfig(flip=False)
    a, b = RadarFrameDataset(recs, cfg, aug, seed=3), RadarFrameDataset(recs, cfg, aug, seed=3)
    xa, xb, x0 = a.sample(0)[0], b.sample(0)[0], load_input(recs[0], cfg)
    np.testing.assert_array_equal(xa, xb)
    assert not np.array_equal(xa, x0) and xa.min() >= -120.0 and xa.max() <= 0.0
    a.set_epoch(1)
    assert not np.array_equal(a.sample(0)[0], xa)


def test_phase_offset_shifts_range_and_azimuth_peaks():
    r0, az0, db, du = 12.0, math.radians(20.0), 10, 0.1
    adc = point_targets_adc([r0], [az0])
    spec0 = np.abs(range_fft(adc, 380)).sum(axis=1)
    spec1 = np.abs(range_fft(phase_offset_adc(adc, db, 0.0), 380)).sum(axis=1)
    assert int(np.argmax(spec1)) - int(np.argmax(spec0)) == db
    # azimuth: the channel phase ramp pi*sin(az) grows by pi*du
    shifted = phase_offset_adc(adc, 0.0, du)
    b = int(round(r0 / 0.15))
    ramp = np.angle(range_fft(shifted, 380)[b, 1:] / range_fft(shifted, 380)[b, :-1]) / math.pi
    assert np.median(ramp) == pytest.approx(math.sin(az0) + du, abs=1e-3)
    moved = shift_boxes_polar(np.array([[r0 * math.cos(az0), r0 * math.sin(az0), 4.6, 1.9, 0.3]]), db * 0.15, du)
    assert np.hypot(*moved[0, :2]) == pytest.approx(r0 + db * 0.15)
    assert math.sin(math.atan2(moved[0, 1], moved[0, 0])) == pytest.approx(math.sin(az0) + du)


def test_phase_augmentation_reads_the_raw_frame_of_the_record(sim_db):
    """With a zero shift, the recomputed format equals the stored one: the raw frame is found by time."""
    engine = open_db(sim_db.db)
    try:
        rec = frame_records(engine, "img-fft", db_url=sim_db.db)[4]
    finally:
        engine.dispose()
    cfg = make_config("cpu-small", "img-fft")
    ds = RadarFrameDataset([rec], cfg, AugmentConfig(jitter=False, flip=False, phase=True, phase_prob=1.0,
                                                     range_shift_bins=0.0, max_du=0.0))
    x, _ = ds.sample(0)
    np.testing.assert_allclose(x, load_input(rec, cfg), atol=1e-3)
    ds2 = RadarFrameDataset([rec], cfg, AugmentConfig(jitter=False, flip=False, phase=True, phase_prob=1.0))
    assert not np.allclose(ds2.sample(0)[0], x, atol=1e-3)


def test_nan_input_and_checksum_are_refused(sim_db, tmp_path):
    engine = open_db(sim_db.db)
    try:
        rec = frame_records(engine, "img-music", db_url=sim_db.db)[0]
    finally:
        engine.dispose()
    cfg = make_config("cpu-small")
    arr = np.load(rec.path)
    arr[5, 7] = np.nan
    bad = tmp_path / "nan.npy"
    np.save(bad, arr)
    with pytest.raises(ValueError, match="1 NaN"):
        load_input(FrameRecord(**{**rec.__dict__, "path": str(bad), "sha256": None}), cfg)
    with pytest.raises(ValueError, match="sha256"):
        load_input(FrameRecord(**{**rec.__dict__, "path": str(bad)}), cfg)


def test_soft_negatives_lower_only_negatives_overlapping_a_box():
    from detector.anchors import build_targets, default_anchors

    grid = BEVGrid(1.0)
    anchors = default_anchors()
    boxes = [np.array([[20.3, 5.2, 4.6, 1.9, anchors.yaws[1]]])]
    t = soften_negatives(build_targets(boxes, anchors, grid), boxes, anchors, grid, 2.0)
    w, pos = t.weight.numpy()[0], t.pos.numpy()[0]
    assert pos.sum() == 1 and w[pos].item() == 1.0
    a, r, c = np.argwhere(pos)[0]
    assert 0.0 < w[a, r, c + 1] < 0.5 and w[a, r + 1, c] < 1.0   # look-alike neighbours
    assert w[a, r + 10, c] == 1.0 and (w < 1.0).sum() < 150   # everything far away is untouched


def test_ignore_band_zeroes_only_negatives_with_high_iou():
    from detector.anchors import build_targets, default_anchors, overlapping_anchors

    grid = BEVGrid(1.0)
    anchors = default_anchors()
    box = np.array([20.3, 5.2, 4.6, 1.9, anchors.yaws[1]])
    t = build_targets([box[None]], anchors, grid, ignore_iou=0.4)
    w, pos = t.weight.numpy()[0], t.pos.numpy()[0]
    assert pos.sum() == 1 and w[pos].item() == 1.0  # the single positive keeps its full weight
    a, r, c, iou = overlapping_anchors(box, anchors, grid)
    neg = ~pos[a, r, c]
    got = w[a[neg], r[neg], c[neg]]
    assert (iou[neg] > 0.4).any() and (iou[neg] <= 0.4).any()
    assert np.all(got[iou[neg] > 0.4] == 0.0) and np.all(got[iou[neg] <= 0.4] == 1.0)


# ----------------------------------------------------------------------------- training errors

def test_train_refuses_empty_split_and_missing_labels(sim_db, tmp_path, capsys):
    base = ["train", "--db", sim_db.db, "--out", tmp_path / "o", "--iterations", "2", *TINY_ARGS]
    capsys.readouterr()
    assert _cli(*base) == 1
    assert "train split is empty" in capsys.readouterr().err
    assert _cli("split", "--db", sim_db.db) == 0
    assert _cli(*base) == 1
    assert "no verified frames" in capsys.readouterr().err
    engine = open_db(sim_db.db)  # remove every auto label: --labels auto has nothing left
    try:
        with session_scope(engine, write=True) as s:
            for b in s.scalars(select(Box).where(Box.source == "auto")):
                s.delete(b)
    finally:
        engine.dispose()
    assert _cli(*base, "--labels", "auto") == 1
    assert "no auto labels" in capsys.readouterr().err


def test_training_reduces_the_loss_and_checkpoints_hold_everything(trained, reviewed_template):
    out, res = trained
    assert res["iterations"] == 24 and res["frames"] > 0 and res["stopped"] == "done"
    ck = load_checkpoint(out / "checkpoint.pt")
    assert ck["iteration"] == 24 and ck["data_format"] == "img-music"
    assert {"config", "anchors", "optimizer", "scheduler", "model", "train"} <= set(ck)
    assert ck["config"]["anchor_yaws"] == ck["anchors"]["yaws"] and ck["scheduler"]["last_epoch"] == 24
    slim = load_checkpoint(out / "model.pt")
    assert "optimizer" not in slim and os.path.getsize(out / "model.pt") < os.path.getsize(out / "checkpoint.pt")
    net, cfg, anchors = model_from_checkpoint(slim)
    for k, v in net.state_dict().items():
        torch.testing.assert_close(v, ck["model"][k])
    log = [json.loads(x) for x in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in log] == [4, 8, 12, 16, 20, 24]
    engine = open_db(reviewed_template.db)
    try:
        recs = collect_records(engine, cfg.data_format, "verified", "train")
    finally:
        engine.dispose()
    torch.manual_seed(cfg.seed)
    from detector.net import build_network

    before = mean_loss(build_network(cfg), recs, cfg, anchors)["total"]
    after = mean_loss(net, recs, cfg, anchors)["total"]
    assert after < 0.8 * before, (before, after)


def test_resume_continues_exactly_and_refuses_mismatches(reviewed, tmp_path, capsys):
    opts = dict(db=reviewed.db, overrides=TINY, checkpoint_every=100, log_every=2, threads=1, progress=False,
                augment=True)
    full = train(TrainOptions(out=str(tmp_path / "full"), iterations=8, **opts))
    train(TrainOptions(out=str(tmp_path / "part"), iterations=4, **opts))
    res = train(TrainOptions(out=str(tmp_path / "part"), iterations=8, resume=True, **opts))
    assert res["iterations_this_run"] == 4 and res["iterations"] == full["iterations"] == 8
    a, b = load_checkpoint(tmp_path / "full" / "checkpoint.pt"), load_checkpoint(tmp_path / "part" / "checkpoint.pt")
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-4, atol=1e-5)
    part = ["train", "--db", reviewed.db, "--out", tmp_path / "part", "--iterations", "9", "--resume"]
    capsys.readouterr()
    assert _cli(*part, "--format", "img-fft", *TINY_ARGS) == 1
    assert "trained on img-music inputs, not img-fft" in capsys.readouterr().err
    assert _cli(*part, "--set", "base_channels=8", "--set", "neck_channels=4") == 1
    assert "another detector config" in capsys.readouterr().err
    assert _cli(*part, "--no-variance", *TINY_ARGS) == 1
    assert "use_variance" in capsys.readouterr().err
    assert _cli("train", "--db", reviewed.db, "--out", tmp_path / "part", "--iterations", "9", *TINY_ARGS) == 1
    assert "pass --resume" in capsys.readouterr().err


def test_killed_training_resumes_from_its_last_checkpoint(reviewed, tmp_path):
    out = tmp_path / "killed"
    cmd = [RL, "train", "--db", reviewed.db, "--out", str(out), "--iterations", "400", "--checkpoint-every", "3",
           *TINY_ARGS]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not (out / "checkpoint.pt").exists():
            time.sleep(0.2)
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done = load_checkpoint(out / "checkpoint.pt")["iteration"]
    assert 3 <= done < 400 and done % 3 == 0
    res = train(TrainOptions(db=reviewed.db, out=str(out), iterations=done + 2, resume=True, overrides=TINY,
                             threads=1, progress=False))
    assert res["iterations"] == done + 2 and res["iterations_this_run"] == 2
    assert not list(out.glob(".tmp-*"))  # a partial file of a save cut by the kill is cleaned up


def test_distributed_data_parallel_on_two_cpu_processes(reviewed, tmp_path):
    """The torchrun path (WORLD_SIZE > 1: process group, DistributedSampler, DDP) with Gloo on CPU."""
    out = tmp_path / "ddp"
    torchrun = str(Path(sys.executable).with_name("torchrun"))
    cmd = [torchrun, "--nproc_per_node=2", f"--master_port={free_port()}", "-m", "radarlabel", "train",
           "--db", reviewed.db, "--out", str(out), "--iterations", "3", "--json", *TINY_ARGS]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=240,
                         env={**os.environ, "OMP_NUM_THREADS": "1"}, cwd=str(Path(__file__).resolve().parents[1]))
    assert res.returncode == 0, res.stderr[-2000:]
    lines = [x for x in res.stdout.splitlines() if x.startswith("{")]
    assert len(lines) == 1  # rank 0 alone reports
    rep = json.loads(lines[0])
    assert rep["world_size"] == 2 and rep["iterations"] == 3
    assert load_checkpoint(out / "checkpoint.pt")["iteration"] == 3


# ----------------------------------------------------------------------------- predict / eval

def _hot(ckpt_path: Path, out: Path) -> Path:
    """The trained checkpoint with its objectness bias raised, so it predicts boxes everywhere."""
    ck = load_checkpoint(ckpt_path)
    bias = ck["model"]["head.bias"].clone().view(3, 13)
    bias[:, 0] = 8.0
    ck["model"]["head.bias"] = bias.reshape(-1)
    ck.pop("path")
    save_checkpoint(out, ck)
    return out


def test_predict_writes_a_model_run_with_uncertainty_and_eval_reports(trained, reviewed, tmp_path, capsys):
    hot = _hot(trained[0] / "model.pt", tmp_path / "hot.pt")
    res = _cli_json(capsys, "predict", "--db", reviewed.db, "--model", hot, "--split", "test")
    assert res["frames"] == len(reviewed.frame_ids["sim-c"]) and res["predictions"] > 0
    engine = open_db(reviewed.db)
    try:
        with session_scope(engine) as s:
            boxes = list(s.scalars(select(Box).where(Box.model_run_id == res["run_id"])))
            assert {b.frame_id for b in boxes} <= set(reviewed.frame_ids["sim-c"])
            for b in boxes:
                assert b.source == "prediction" and b.score >= 0.5
                vals = [getattr(b, c) for c in UNCERTAINTY_COLUMNS] + [getattr(b, f"sigma_{c}") for c in
                                                                        ("x_o", "y_o", "w_o", "h_o", "cos", "sin")]
                assert all(v is not None and math.isfinite(v) for v in vals)
                assert b.var_x > 0 and b.var_y > 0 and b.var_x * b.var_y > b.cov_xy ** 2
            # no two kept predictions of a frame overlap (NMS at IoU 0.0001)
            for fid in {b.frame_id for b in boxes}:
                arr = np.array([x.params for x in boxes if x.frame_id == fid])
                iou = rotated_iou(arr, arr) - np.eye(len(arr))
                assert iou.max() <= 1e-4
    finally:
        engine.dispose()
    for extra in ([], ["--truth"]):
        rep = _cli_json(capsys, "eval", "--db", reviewed.db, *extra)
        assert rep["run"]["id"] == res["run_id"] and rep["frames"] == res["frames"]
        assert set(rep) >= {"ap", "per_scene", "per_range", "effective_region", "calibration"}
        assert set(rep["ap"]) == {"0.3", "0.5", "0.7"}
        assert set(rep["per_range"]) == {"0-10", "10-20", "20-30", "30-40", ">40"}
        vals = list(rep["ap"].values())
        vals += [v for d in (*rep["per_scene"].values(), *rep["per_range"].values(), rep["effective_region"])
                 for k, v in d.items() if k in ("0.3", "0.5", "0.7")]
        assert all(v is None or 0.0 <= v <= 1.0 for v in vals)
        cal = rep["calibration"]
        if cal["n"]:
            p = cal["position"]
            assert 0 <= p["inside_1sigma"] <= p["inside_2sigma"] <= 1
            assert 0.39 <= p["expected_1sigma"] <= 0.53 and 0.86 <= p["expected_2sigma"] <= 0.87
    capsys.readouterr()
    assert _cli("eval", "--db", reviewed.db, "--split", "val") == 1
    assert "covers the test split, not val" in capsys.readouterr().err


def test_eval_of_truth_copied_as_predictions_is_perfect(reviewed, capsys):
    ids = reviewed.frame_ids["sim-c"] + reviewed.frame_ids["sim-a"]
    engine = open_db(reviewed.db)
    try:
        def write(s):
            run = q.upsert_model_run(s, "perfect", metrics={"coverage": {"split": None, "frame_ids": ids}})
            for fid in ids:
                tb = [t for t in truth_for_frame(s, fid) if t.radar_visible and t.in_grid]
                q.replace_predictions(s, run.id, fid, [dict(cx=t.cx, cy=t.cy, length=t.length, width=t.width,
                                                            yaw=t.yaw, score=0.9 - 0.01 * k) for k, t in enumerate(tb)])
        run_write(engine, write)
    finally:
        engine.dispose()
    for extra in (["--truth"], []):
        rep = _cli_json(capsys, "eval", "--db", reviewed.db, "--run", "perfect", *extra)
        assert rep["truth_boxes"] > 0
        assert rep["ap"] == {"0.3": 1.0, "0.5": 1.0, "0.7": 1.0}
        for d in rep["per_range"].values():
            assert all(d[k] in (1.0, None) for k in ("0.3", "0.5", "0.7"))
    assert _cli_json(capsys, "eval", "--db", reviewed.db, "--run", "perfect", "--split", "test", "--truth")[
        "frames"] == len(reviewed.frame_ids["sim-c"])


def test_oracle_review_acts_through_the_label_tool_actions(sim_db, capsys):
    rep = _cli_json(capsys, "oracle-review", "--db", sim_db.db, "--annotator", "oracle-1")
    assert rep["subset_sampled"] > 0 and rep["reviewed"] == rep["subset_frames"] > 0
    assert rep["edited"] + rep["accepted"] > 0 and rep["rejected"] > 0
    engine = open_db(sim_db.db)
    try:
        with session_scope(engine) as s:
            who = s.scalar(select(Annotator.id).where(Annotator.name == "oracle-1"))
            actions = [a.action for a in s.scalars(select(AuditLog).where(AuditLog.annotator_id == who))]
            assert actions.count("mark_frame") == rep["reviewed"]
            assert actions.count("edit_box") == rep["edited"] and actions.count("reject_box") == rep["rejected"]
            assert actions.count("add_box") == rep["added"] and actions.count("accept_box") == rep["accepted"]
            for f in s.scalars(select(Frame).where(Frame.in_subset.is_(True))):
                assert f.verification == "verified" and f.verified_by_id == who and f.scene is not None
            # final labels of verified frames are the radar-visible truth
            for f, boxes in q.training_set(s, labels="verified", split=None):
                tb = np.array([[t.cx, t.cy, t.length, t.width, t.yaw] for t in truth_for_frame(s, f.id)
                               if t.radar_visible and t.in_grid]).reshape(-1, 5)
                lb = np.array([b.params for b in boxes]).reshape(-1, 5)
                assert len(lb) == len(tb)
                if len(tb):
                    assert (rotated_iou(tb, lb).max(axis=1) >= 0.95).all()
    finally:
        engine.dispose()
    again = _cli_json(capsys, "oracle-review", "--db", sim_db.db, "--annotator", "oracle-1")
    assert again["reviewed"] == 0 and again["skipped_verified"] == rep["subset_frames"]


def test_detect_runs_one_raw_frame_end_to_end(trained, sim_db, tmp_path, capsys):
    from store.drive import open_drive

    adc = tmp_path / "frame.npy"
    np.save(adc, open_drive(sim_db.recording).read_radar(40)[0, 0].T)   # the paper radar's (1024, 32) snapshot
    hot = _hot(trained[0] / "model.pt", tmp_path / "hot.pt")
    res = _cli_json(capsys, "detect", adc, "--model", hot)
    assert res["data_format"] == "img-music" and len(res["boxes"]) > 0
    assert all(b["score"] >= 0.5 and b["var_x"] > 0 and b["sigma_yaw"] > 0 for b in res["boxes"])
    capsys.readouterr()
    assert _cli("detect", tmp_path / "missing.npy", "--model", hot) == 1
    assert "not found" in capsys.readouterr().err
