"""Score calibration (detector/score_calibration.py): the Platt fit, its use in decoding and
predict, and `radarlabel calibrate-scores` on a real SQLite DB."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from detector_fixtures import *  # noqa: F403
from sqlalchemy import select

from db.engine import open_db, session_scope
from db.models import Box
from detector.checkpoint import load_checkpoint, save_checkpoint, slim_checkpoint
from detector.platt import apply_calibration, fit_platt
from detector.train import TrainOptions, train
from radarlabel.cli import main

torch.set_num_threads(1)


def test_platt_fit_recovers_the_generating_map():
    rng = np.random.default_rng(3)
    raw = rng.uniform(0.01, 0.6, 40_000)
    truth = {"a": 2.5, "b": 1.2}
    is_tp = rng.uniform(size=raw.size) < apply_calibration(raw, truth)
    a, b = fit_platt(raw, is_tp)
    assert a == pytest.approx(2.5, rel=0.06) and b == pytest.approx(1.2, abs=0.12)


def test_calibration_is_monotone_and_identity_without_one():
    p = np.linspace(0.001, 0.999, 101)
    q = apply_calibration(p, {"a": 3.0, "b": 2.0})
    assert np.all(np.diff(q) > 0) and q[50] > p[50]
    assert np.array_equal(apply_calibration(p, None), p)


def test_platt_fit_refuses_what_it_cannot_fit():
    with pytest.raises(ValueError, match="too few detections"):
        fit_platt(np.full(100, 0.3), np.arange(100) < 10)   # 10 true positives
    rng = np.random.default_rng(0)
    s = rng.uniform(0.05, 0.9, 500)
    with pytest.raises(ValueError, match="do not rank true detections above false"):
        fit_platt(s, s < 0.3)   # higher scores are the wrong ones


@pytest.fixture(scope="module")
def split_db(sim_db_template, tmp_path_factory):
    root = tmp_path_factory.mktemp("calib")
    db = root / "radarlabel.db"
    shutil.copy(sim_db_template.db, db)
    assert main(["split", "--db", str(db), "--test", "sim-c", "--val", "sim-b"]) == 0
    assert main(["oracle-review", "--db", str(db), "--fraction", "1.0"]) == 0
    out = root / "run"
    train(TrainOptions(db=str(db), out=str(out), iterations=4, overrides={"base_channels": 4, "neck_channels": 4},
                       checkpoint_every=4, threads=1, progress=False))
    return str(db), out / "model.pt"


def test_predict_applies_the_stored_calibration_before_the_threshold(split_db, tmp_path, capsys):
    db, model = split_db
    ck = load_checkpoint(model)
    ck["model"]["head.bias"] = ck["model"]["head.bias"].clone()
    bias = ck["model"]["head.bias"].view(3, 13)
    bias[:, 0] = -1.5   # raw scores around sigmoid(-1.5) = 0.18: none would pass 0.5 uncalibrated
    plain, cal = tmp_path / "plain.pt", tmp_path / "cal.pt"
    save_checkpoint(plain, slim_checkpoint(ck))
    save_checkpoint(cal, {**slim_checkpoint(ck), "score_calibration": {"a": 1.0, "b": 3.0}})
    runs = {}
    for name, path in (("plain", plain), ("cal", cal)):
        capsys.readouterr()
        assert main(["predict", "--db", db, "--model", str(path), "--split", "test", "--name", name,
                     "--threads", "1", "--json"]) == 0
        runs[name] = json.loads(capsys.readouterr().out)
    assert runs["cal"]["score_calibrated"] and not runs["plain"]["score_calibrated"]
    assert runs["cal"]["predictions"] > runs["plain"]["predictions"]
    engine = open_db(db)
    try:
        with session_scope(engine) as s:
            scores = [b.score for b in s.scalars(select(Box).where(Box.model_run_id == runs["cal"]["run_id"]))]
    finally:
        engine.dispose()
    assert scores and min(scores) >= 0.5


def test_calibrate_scores_cli_refuses_test_split_and_untrained_models(split_db, tmp_path, capsys):
    db, model = split_db
    copy = tmp_path / "m.pt"
    shutil.copy(model, copy)
    before = copy.read_bytes()
    capsys.readouterr()
    assert main(["calibrate-scores", "--db", db, "--model", str(copy), "--split", "test"]) == 1
    assert "would leak it into the model" in capsys.readouterr().err
    # four iterations of a tiny network rank nothing: a clear error, and the checkpoint is untouched
    assert main(["calibrate-scores", "--db", db, "--model", str(copy), "--threads", "1"]) == 1
    err = capsys.readouterr().err
    assert "too few detections to calibrate scores" in err and "Traceback" not in err
    assert copy.read_bytes() == before
