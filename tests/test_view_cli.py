"""`radarlabel view` on real SQLite DBs: the recording read back with rerun's own reader.

Two DBs, each built once per session and only read by the tests:
- `labelled`: labeltool.synthetic's project (one drive, 6 frames with img-music images and
  LiDAR sweeps) with 4 frames verified through db.actions (one box rejected, one corrected by
  3 m, one added) and a model run whose predictions are written with replace_predictions and
  made-up covariances. The predictions are built so the answer is known without the matcher:
  per scored frame one prediction 0.1 m off the first label (IoU ~0.96), one shifted along the
  second label's length to IoU 0.4 (a TP at --iou 0.3, an FP at 0.5), one far from every box;
  the remaining labels are missed.
- `simulated`: tests/detector_fixtures' 1 s simulated drive (real DSP images, simulator truth,
  pending auto labels only, nothing verified) with predictions on every radar-visible in-grid
  truth box, one on an ignore box and one false alarm: the recording scores against truth.
"""
from __future__ import annotations

import json
import math
import select
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from detector_fixtures import build_sim_db

from db import queries as q
from db.engine import open_db, run_write
from db.eval_truth import truth_for_frame
from detector.rerun_view import (
    CLASS_FN,
    CLASS_FP,
    CLASS_IGNORED,
    CLASS_PRED,
    CLASS_TP,
    CLASS_TRUTH,
    CLASSES,
    ENTITY,
    read_entity_rows,
)
from detector.view_data import parse_frame_spec
from geometry.boxes import box_corners, rotated_iou
from geometry.uncertainty_shapes import MIN_ELLIPSE_SEMI_AXIS_M, MIN_WEDGE_HALF_ANGLE_RAD
from radar.grid import BEVGrid
from radarlabel.cli import main

RL = str(Path(sys.executable).with_name("radarlabel"))
WHO = "tester"
MID_IOU = 0.4
FAR = (30.0, -30.0, 4.4, 1.8, 0.3)


def _rotated_cov(a: float, b: float, theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    r = np.array([[c, -s], [s, c]])
    return r @ np.diag([a * a, b * b]) @ r.T


def _along(box, d: float) -> list[float]:
    """The box moved by d metres along its length axis."""
    cx, cy, length, width, yaw = box
    return [cx + d * math.cos(yaw), cy + d * math.sin(yaw), length, width, yaw]


def _pred_row(box, score: float, k: int, with_unc: bool = True) -> dict:
    row = dict(zip(("cx", "cy", "length", "width", "yaw"), map(float, box), strict=True), score=score)
    if with_unc:
        cov = _rotated_cov(0.6, 0.25, 0.3 + 0.5 * k)
        row.update(var_x=cov[0, 0], cov_xy=cov[0, 1], var_y=cov[1, 1], sigma_length=0.3, sigma_width=0.12,
                   sigma_yaw=0.08 + 0.02 * k, sigma_x_o=0.1, sigma_y_o=0.1, sigma_w_o=0.05, sigma_h_o=0.05,
                   sigma_cos=0.02, sigma_sin=0.02)
    return row


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="session")
def labelled(tmp_path_factory):
    """The labelled project, its expected final labels and the predictions as written."""
    from labeltool.synthetic import write_fixture

    root = tmp_path_factory.mktemp("view-labelled")
    fx = write_fixture(root / "review.db", root / "data", n_drives=1, n_frames=6, boxes_per_frame=3,
                       n_points=3000, seed=3)
    engine = open_db(fx.db_url)
    expected: dict[int, dict] = {}

    def review(s):
        out = {}
        for pos, fid in enumerate(fx.frame_ids):
            boxes = q.frame_with_boxes(s, fid).boxes
            labels = [list(b.params) for b in boxes]
            if pos == 1:     # the third box is rejected: not a final label
                q.reject_box(s, boxes[2].id, annotator=WHO, expected_version=boxes[2].version)
                labels = labels[:2]
            if pos == 2:     # the first box is corrected 3 m forward: the correction is the label
                q.edit_box(s, boxes[0].id, annotator=WHO, expected_version=boxes[0].version, cx=boxes[0].cx + 3.0)
                labels[0][0] += 3.0
            if pos == 3:     # a box the auto-labeller missed
                q.add_box(s, fid, annotator=WHO, cx=30.0, cy=25.0, length=4.2, width=1.8, yaw=0.2)
                labels.append([30.0, 25.0, 4.2, 1.8, 0.2])
            if pos <= 3:
                q.accept_all(s, fid, annotator=WHO)
                q.mark_frame(s, fid, "verified", annotator=WHO)
            out[fid] = {"position": pos, "labels": np.array(labels), "verified": pos <= 3}
        return out

    expected = run_write(engine, review)
    max_id = max(fx.frame_ids)

    def predict(s):
        older = q.upsert_model_run(s, "older-run", kind="radar_detector")
        run = q.upsert_model_run(s, "tiny-run", kind="radar_detector", data_format="img-music",
                                 metrics={"coverage": {"split": None, "frames": 6, "max_frame_id": max_id,
                                                       "frame_ids": None}})
        for fid, e in expected.items():
            lab = e["labels"]
            if e["position"] == 5:       # covered, but the model found nothing
                e["preds"] = []
                continue
            length = lab[1][2]
            d_mid = length * (1 - MID_IOU) / (1 + MID_IOU)     # (L - d) / (L + d) = MID_IOU
            rows = [_pred_row(_along(lab[0], 0.1), 0.9, 0),
                    _pred_row(_along(lab[1], d_mid), 0.7, 1),
                    _pred_row(FAR, 0.6, 2, with_unc=e["position"] != 3)]   # frame 3: one stored without sigmas
            q.replace_predictions(s, run.id, fid, rows)
            e["preds"] = rows
        q.replace_predictions(s, older.id, fx.frame_ids[0], [_pred_row(FAR, 0.5, 0)])
        return run.id

    run_write(engine, predict)
    engine.dispose()
    return {"db": fx.db_url, "frames": [expected[f] for f in fx.frame_ids], "frame_ids": fx.frame_ids,
            "data_root": fx.data_root}


@pytest.fixture(scope="session")
def simulated(tmp_path_factory):
    """The simulated DB (no verified frame) with predictions against its truth."""
    root = tmp_path_factory.mktemp("view-sim")
    sim = build_sim_db(root, seconds=1.0)
    ids = [i for v in sim.frame_ids.values() for i in v]
    engine = open_db(sim.db)
    frames = {}

    def predict(s):
        run = q.upsert_model_run(s, "sim-run", kind="radar_detector", data_format="img-music")
        for fid in ids:
            rows = truth_for_frame(s, fid)
            b = np.array([[t.cx, t.cy, t.length, t.width, t.yaw] for t in rows]).reshape(-1, 5)
            keep = np.array([t.radar_visible and t.in_grid for t in rows], dtype=bool)
            truth, ignore = b[keep], b[~keep]
            preds = [_pred_row(t + [0.05, 0, 0, 0, 0], 0.9, 0) for t in truth]
            # A prediction exactly on an ignore box that overlaps no truth box: counts neither way.
            free = [g for g in ignore if not len(truth) or rotated_iou(g[None], truth).max() == 0]
            if free:
                preds.append(_pred_row(free[0], 0.8, 1))
            # A false alarm clear of every vehicle of the table.
            for cx in np.arange(5.0, 40.0, 2.5):
                fa = np.array([cx, 33.0, 4.0, 1.8, 0.0])
                if not len(b) or rotated_iou(fa[None], b).max() == 0:
                    break
            else:
                raise AssertionError(f"frame {fid}: no free place for the false alarm")
            preds.append(_pred_row(fa, 0.55, 2))
            q.replace_predictions(s, run.id, fid, preds)
            frames[fid] = {"truth": truth, "ignore": ignore, "n_ignored_pred": int(bool(free)), "preds": preds}

    run_write(engine, predict)
    engine.dispose()
    return {"db": sim.db, "frame_ids": ids, "frames": [frames[i] for i in ids]}


def _view(capsys, *args) -> dict:
    capsys.readouterr()
    rc = main(["view", *map(str, args), "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    return json.loads(out)


def _fail(capsys, *args) -> str:
    capsys.readouterr()
    rc = main(["view", *map(str, args)])
    out, err = capsys.readouterr()
    assert rc == 1, (out, err)
    assert err.startswith("radarlabel: error: ") and err.count("\n") == 1, err
    return err


def _timed(path, entity):
    return [r for r in read_entity_rows(path, entity) if "frame" in r]


def _to_metres(grid: BEVGrid, strip) -> np.ndarray:
    """Pixel (u, v) back to radar-frame metres, written out here rather than imported:
    u = (y_half - y) / res, v = (x_max - x) / res."""
    uv = np.asarray(strip, dtype=np.float64)
    return np.column_stack([grid.x_max - uv[:, 1] * grid.resolution, grid.y_half - uv[:, 0] * grid.resolution])


def _expected_counts(labels: np.ndarray, iou: float) -> tuple[int, int, int]:
    """TP, FP, FN of the constructed predictions (module docstring), no matcher involved."""
    tp = 1 + (MID_IOU >= iou)
    return tp, 3 - tp, len(labels) - tp


# ----------------------------------------------------------------------------- labels


@pytest.fixture(scope="session")
def labelled_rrd(labelled, tmp_path_factory):
    out = tmp_path_factory.mktemp("view-out") / "labelled.rrd"
    rc = main(["view", "--db", labelled["db"], "--out", str(out)])
    assert rc == 0
    return out


def test_view_json_report(labelled, capsys, tmp_path):
    rep = _view(capsys, "--db", labelled["db"], "--out", tmp_path / "v.rrd")
    assert rep["run"]["name"] == "tiny-run"                     # the newest radar_detector run
    assert rep["frames"] == 6 and rep["run"]["frames_covered"] == 6
    assert rep["positions"] == list(range(6)) and rep["frame_ids"] == labelled["frame_ids"]
    assert rep["reference"] == "labels" and rep["scored_frames"] == 4
    want = np.sum([_expected_counts(f["labels"], 0.5) for f in labelled["frames"] if f["verified"]], axis=0)
    assert (rep["tp"], rep["fp"], rep["fn"]) == tuple(int(v) for v in want)
    assert rep["predictions"] == sum(len(f["preds"]) for f in labelled["frames"])
    assert Path(rep["out"]).stat().st_size == rep["bytes"] > 100_000
    assert rep["open"]["native"].endswith(f"rerun {tmp_path / 'v.rrd'}")
    assert "--serve" in rep["open"]["web"]


def test_view_frames_boxes_and_classes(labelled, labelled_rrd):
    frames = labelled["frames"]
    radar = _timed(labelled_rrd, ENTITY["radar"])
    assert [r["frame"] for r in radar] == list(range(6))
    # sensor_time is a duration timeline (int ns), the frame's radar time.
    assert [r["sensor_time"] for r in radar] == [round((100.0 + 0.5 * i) * 1e9) for i in range(6)]
    preds, gts = _timed(labelled_rrd, ENTITY["pred"]), _timed(labelled_rrd, ENTITY["gt"])
    grid = BEVGrid(0.25)
    for i, f in enumerate(frames):
        assert len(preds[i]["LineStrips2D:strips"]) == len(f["preds"])
        cls = preds[i]["LineStrips2D:class_ids"]
        gcls = gts[i]["LineStrips2D:class_ids"]
        if not f["verified"]:
            assert set(cls) <= {CLASS_PRED} and gts[i]["LineStrips2D:strips"] == []
            continue
        assert cls == [CLASS_TP, CLASS_FP, CLASS_FP]
        # The reference boxes are the final labels: the correction, not the superseded auto box;
        # no rejected box; the added one. Only the first label is matched (the rest are FN).
        got = np.array([_to_metres(grid, s)[:4].mean(axis=0) for s in gts[i]["LineStrips2D:strips"]])
        assert len(got) == len(f["labels"])
        which = [int(np.argmin(np.linalg.norm(f["labels"][:, :2] - g, axis=1))) for g in got]
        assert sorted(which) == list(range(len(f["labels"])))
        np.testing.assert_allclose(got, f["labels"][which, :2], atol=1e-3)
        assert gcls == [CLASS_TRUTH if w == 0 else CLASS_FN for w in which]
    counts = {k: _timed(labelled_rrd, ENTITY[k]) for k in ("tp", "fp", "fn")}
    assert [r["frame"] for r in counts["tp"]] == [0, 1, 2, 3]      # no counts on unscored frames
    for k, name in enumerate(("tp", "fp", "fn")):
        assert [r["Scalars:scalars"][0] for r in counts[name]] == \
            [_expected_counts(f["labels"], 0.5)[k] for f in frames[:4]]
    info = _timed(labelled_rrd, ENTITY["info"])
    assert "reference: labels; TP 1, FP 2, FN 2 at IoU 0.5" in info[0]["TextDocument:text"][0]
    assert "drive drive-00, frame index 0" in info[0]["TextDocument:text"][0]
    assert "| FP | 0.60 |" in info[3]["TextDocument:text"][0] and "- | - | - | -" in info[3]["TextDocument:text"][0]
    assert "0 predictions, no truth" in info[5]["TextDocument:text"][0]


def test_view_arrays_image_and_lidar(labelled, labelled_rrd):
    row = _timed(labelled_rrd, ENTITY["radar"])[0]
    fmt = row["Image:format"][0]
    assert (fmt["height"], fmt["width"]) == (160, 320)
    img = np.frombuffer(bytes(row["Image:buffer"][0]), dtype=np.uint8).reshape(160, 320)
    stored = np.load(labelled["data_root"] / "drive-00" / "frames" / "000000" / "img_music.npy")
    want = np.clip(np.rint((stored.astype(np.float64) + 60.0) * 255.0 / 60.0), 0, 255)
    assert np.abs(img.astype(int) - want).max() <= 1 and (img.astype(int) == want).mean() > 0.99
    lidar = _timed(labelled_rrd, ENTITY["lidar"])
    assert all(len(r["Points3D:positions"]) == 3000 for r in lidar)
    with np.load(labelled["data_root"] / "drive-00" / "frames" / "000002" / "sweep.npz") as z:
        np.testing.assert_allclose(np.array(lidar[2]["Points3D:positions"]), z["points"][:, :3], atol=1e-6)


def test_view_ellipses_match_the_stored_covariance(labelled, labelled_rrd):
    grid = BEVGrid(0.25)
    for key, k in (("ellipse_1sigma", 1.0), ("ellipse_2sigma", 2.0)):
        rows = _timed(labelled_rrd, ENTITY[key])
        for i, f in enumerate(labelled["frames"]):
            with_unc = [p for p in f["preds"] if "var_x" in p]
            strips = rows[i]["LineStrips2D:strips"]
            assert len(strips) == len(with_unc)
            for p, strip in zip(with_unc, strips, strict=True):
                cov = np.array([[p["var_x"], p["cov_xy"]], [p["cov_xy"], p["var_y"]]])
                lam, vec = np.linalg.eigh(cov)
                xy = _to_metres(grid, strip)[:-1] - [p["cx"], p["cy"]]
                r = np.linalg.norm(xy, axis=1)
                assert r.max() == pytest.approx(k * math.sqrt(lam[1]), rel=1e-4)     # major semi-axis
                minor = max(math.sqrt(lam[0]), MIN_ELLIPSE_SEMI_AXIS_M)              # the display minimum
                assert r.min() == pytest.approx(k * minor, rel=1e-4)                 # minor semi-axis
                far = xy[np.argmax(r)] / r.max()
                assert abs(far @ vec[:, 1]) == pytest.approx(1.0, abs=1e-6)        # along the major eigenvector
                # ... which is the rotation the covariance was made with (0.6 m along theta).
                assert math.sqrt(lam[1]) == pytest.approx(0.6) and math.sqrt(lam[0]) == pytest.approx(0.25)
    wedges = _timed(labelled_rrd, ENTITY["yaw_wedge"])
    for i, f in enumerate(labelled["frames"]):
        for p, w in zip([p for p in f["preds"] if "var_x" in p], wedges[i]["LineStrips2D:strips"], strict=True):
            arc = _to_metres(grid, w)[1:17] - [p["cx"], p["cy"]]
            ang = np.arctan2(arc[:, 1], arc[:, 0]) - p["yaw"]
            ang = (ang + math.pi / 2) % math.pi - math.pi / 2
            half = max(p["sigma_yaw"], MIN_WEDGE_HALF_ANGLE_RAD)
            assert ang.min() == pytest.approx(-half, abs=1e-4)
            assert ang.max() == pytest.approx(half, abs=1e-4)
    sig = _timed(labelled_rrd, ENTITY["sigma_position"])
    assert [r["frame"] for r in sig] == [0, 1, 2, 3, 4]                   # frame 5 has no prediction
    assert sig[0]["Scalars:scalars"][0] == pytest.approx(math.sqrt(0.5 * (0.6 ** 2 + 0.25 ** 2)))


def test_view_boxes_3d_rotation(labelled, labelled_rrd):
    boxes = _timed(labelled_rrd, ENTITY["pred_3d"])
    for i, f in enumerate(labelled["frames"]):
        if not f["preds"]:
            assert boxes[i].get("Boxes3D:half_sizes") in (None, [])
            continue
        qt = np.array(boxes[i]["Boxes3D:quaternions"])
        yaw = 2 * np.arctan2(qt[:, 2], qt[:, 3])
        np.testing.assert_allclose(np.cos(yaw - [p["yaw"] for p in f["preds"]]), 1.0, atol=1e-6)
        half = np.array(boxes[i]["Boxes3D:half_sizes"])
        np.testing.assert_allclose(half[:, :2], 0.5 * np.array([[p["length"], p["width"]] for p in f["preds"]]),
                                   rtol=1e-6)


def test_view_recording_verifies(labelled_rrd):
    rerun = Path(sys.executable).with_name("rerun")
    res = subprocess.run([str(rerun), "rrd", "verify", str(labelled_rrd)], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr[-2000:]


def test_view_iou_and_frame_selection(labelled, capsys, tmp_path):
    rep = _view(capsys, "--db", labelled["db"], "--run", "tiny-run", "--frames", "1,3:5", "--iou", "0.3",
                "--out", tmp_path / "sel.rrd")
    assert rep["positions"] == [1, 3, 4] and rep["scored_frames"] == 2
    frames = [labelled["frames"][i] for i in (1, 3)]
    want = np.sum([_expected_counts(f["labels"], 0.3) for f in frames], axis=0)
    assert (rep["tp"], rep["fp"], rep["fn"]) == tuple(int(v) for v in want)
    preds = _timed(tmp_path / "sel.rrd", ENTITY["pred"])
    assert [r["frame"] for r in preds] == [1, 3, 4]                      # the timeline keeps the positions
    assert preds[0]["LineStrips2D:class_ids"] == [CLASS_TP, CLASS_TP, CLASS_FP]
    # The older run, by name and by id: one prediction on the first frame only (a run without
    # coverage covers the frames it has predictions on).
    rep = _view(capsys, "--db", labelled["db"], "--run", "older-run", "--out", tmp_path / "old.rrd")
    assert rep["frames"] == 1 and rep["predictions"] == 1 and (rep["tp"], rep["fp"]) == (0, 1)
    again = _view(capsys, "--db", labelled["db"], "--run", str(rep["run"]["id"]), "--out", tmp_path / "old2.rrd")
    assert again["run"]["name"] == "older-run"


def test_view_default_out_and_human_output(labelled, capsys, tmp_path):
    db = tmp_path / "copy.db"
    shutil.copy(labelled["db"], db)
    capsys.readouterr()
    # The drive's data folder is absolute in this DB, so the copy still finds its arrays.
    assert main(["view", "--db", str(db), "--frames", "0"]) == 0
    out = capsys.readouterr().out.splitlines()
    path = tmp_path / "view-tiny-run.rrd"
    assert path.is_file()
    assert out[0].startswith(f"wrote {path}: 1 of the 6 frames of model run tiny-run")
    assert "TP 1, FP 2, FN 2 at IoU 0.5" in out[0]
    assert out[1] == f"open it with: {Path(sys.executable).with_name('rerun')} {path}"
    assert out[2].startswith("or in a browser on this machine: radarlabel view --db") and out[2].endswith("--serve")


def test_view_truth_choice_labels_required(labelled, simulated, capsys, tmp_path):
    err = _fail(capsys, "--db", simulated["db"], "--truth", "labels", "--out", tmp_path / "x.rrd")
    assert "none of the 10 selected frames of model run sim-run is verified" in err
    err = _fail(capsys, "--db", labelled["db"], "--truth", "sim", "--out", tmp_path / "x.rrd")
    assert "no simulator truth" in err
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- simulator truth


def test_view_simulated_drive_without_labels_draws_truth(simulated, capsys, tmp_path):
    rep = _view(capsys, "--db", simulated["db"], "--out", tmp_path / "sim.rrd")
    frames = simulated["frames"]
    assert rep["reference"] == "sim" and rep["frames"] == rep["scored_frames"] == len(frames) == 10
    assert rep["tp"] == sum(len(f["truth"]) for f in frames) > 0
    assert rep["fp"] == len(frames) and rep["fn"] == 0
    assert rep["ignored"] == sum(f["n_ignored_pred"] for f in frames) > 0
    path = tmp_path / "sim.rrd"
    preds, gts, ign = (_timed(path, ENTITY[k]) for k in ("pred", "gt", "ignore"))
    info = _timed(path, ENTITY["info"])
    n_drawn_ignore = 0
    for i, f in enumerate(frames):
        assert len(gts[i]["LineStrips2D:strips"]) == len(f["truth"])
        # Drawn: the ignore boxes with a corner inside 0..40 m x -40..40 m (all of them count).
        corners = box_corners(f["ignore"]) if len(f["ignore"]) else np.zeros((0, 4, 2))
        inside = ((corners[..., 0] >= 0) & (corners[..., 0] < 40) & (np.abs(corners[..., 1]) < 40)).any(axis=1)
        assert len(ign[i]["LineStrips2D:strips"]) == int(inside.sum())
        n_drawn_ignore += int(inside.sum())
        assert set(ign[i]["LineStrips2D:class_ids"]) <= {CLASS_IGNORED}
        want = [CLASS_TP] * len(f["truth"]) + [CLASS_IGNORED] * f["n_ignored_pred"] + [CLASS_FP]
        assert preds[i]["LineStrips2D:class_ids"] == want
        text = info[i]["TextDocument:text"][0]
        assert "reference: simulator truth" in text and "scene: " in text
    assert 0 < n_drawn_ignore < sum(len(f["ignore"]) for f in frames)   # some drawn, some far outside
    assert len(_timed(path, ENTITY["radar"])) == 10
    assert all(r.get("Points3D:positions") in (None, []) for r in _timed(path, ENTITY["lidar"]))  # no sweeps


# ----------------------------------------------------------------------------- bad input


def test_parse_frame_spec():
    assert parse_frame_spec(None, 5) == [0, 1, 2, 3, 4]
    assert parse_frame_spec("0:40", 5) == [0, 1, 2, 3, 4]                 # a range past the end is cut
    assert parse_frame_spec("3, 1,1", 5) == [1, 3]
    assert parse_frame_spec("2:", 5) == [2, 3, 4] and parse_frame_spec(":2", 5) == [0, 1]
    assert parse_frame_spec("0:5:2,4", 5) == [0, 2, 4]
    for spec, msg in (("5", r"position 5 is out of range; the run covers 5 frames \(positions 0..4\)"),
                      ("7:9", "selects no frame"), ("2:2", "selects no frame"), ("a", "is not a frame position"),
                      ("1,,2", "is not a frame position"), ("-1", "is not a frame position"),
                      ("0:4:0", "step"), ("1:2:3:4", "is not a frame position")):
        with pytest.raises(ValueError, match=msg):
            parse_frame_spec(spec, 5)


def test_view_bad_input(labelled, capsys, tmp_path):
    db = labelled["db"]
    out = tmp_path / "x.rrd"
    assert "no model run named or numbered 'nope'" in _fail(capsys, "--db", db, "--run", "nope", "--out", out)
    assert "--frames '9:12' selects no frame; the run covers 6 frames" in _fail(capsys, "--db", db, "--frames",
                                                                                   "9:12", "--out", out)
    assert "is not a frame position" in _fail(capsys, "--db", db, "--frames", "1-3", "--out", out)
    assert "position 6 is out of range" in _fail(capsys, "--db", db, "--frames", "6", "--out", out)
    assert "--iou must be in (0, 1]" in _fail(capsys, "--db", db, "--iou", "0", "--out", out)
    assert "--out must be a .rrd file" in _fail(capsys, "--db", db, "--out", tmp_path / "x.txt")
    assert "no radarlabel database" in _fail(capsys, "--db", tmp_path / "missing.db", "--out", out)
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        err = _fail(capsys, "--db", db, "--out", out, "--serve", "--web-port", port)
    assert f"--web-port {port} is already in use" in err                # refused before any work
    empty = tmp_path / "empty.db"
    open_db(empty, create=True).dispose()
    assert "holds no model run" in _fail(capsys, "--db", empty, "--out", out)
    assert not out.exists()


def test_view_corrupt_array_names_the_file(labelled, capsys, tmp_path):
    """A replaced image file is reported with its path; no partial recording is left."""
    data = tmp_path / "data"
    shutil.copytree(labelled["data_root"], data)
    db = tmp_path / "moved.db"
    shutil.copy(labelled["db"], db)
    import sqlite3

    con = sqlite3.connect(db)
    con.execute("UPDATE drives SET data_dir = ?", (str(data / "drive-00"),))
    con.commit()
    con.close()
    bad = data / "drive-00" / "frames" / "000001" / "img_music.npy"
    np.save(bad, np.zeros((160, 320), dtype=np.float32))
    err = _fail(capsys, "--db", db, "--out", tmp_path / "c.rrd")
    assert "frame " in err and "img-music file is corrupt or was replaced" in err and str(bad) in err
    assert not (tmp_path / "c.rrd").exists() and not list(tmp_path.glob(".c.rrd*"))


# ----------------------------------------------------------------------------- web viewer


def _read_line(proc: subprocess.Popen, timeout_s: float, err: Path) -> str:
    """The first stdout line of `proc` within timeout_s; on failure the process is stopped first,
    so reading what it wrote to `err` cannot block."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 0.5)
        if ready:
            return proc.stdout.readline()
        if proc.poll() is not None:
            break
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=20)
    raise AssertionError(f"no line from `radarlabel view --serve` in {timeout_s:.0f} s (rc {proc.returncode}): "
                         f"{err.read_text()[-2000:]}")


def test_view_serve_shows_the_recording_in_the_browser(labelled, tmp_path):
    """`radarlabel view --serve` writes the recording, serves it on loopback and the bundled web
    viewer draws it in headless Chromium with every non-loopback request refused."""
    from detector.rerun_serve import CHROMIUM, capture_screenshot, check_port, free_port

    assert Path(CHROMIUM).exists()
    web, grpc = free_port(), free_port()
    err = tmp_path / "view-stderr.txt"
    with open(err, "w") as err_fh:   # a file, not a pipe: a full pipe would stall the server
        proc = subprocess.Popen([RL, "view", "--db", labelled["db"], "--frames", "0:2", "--out",
                                 str(tmp_path / "s.rrd"), "--serve", "--web-port", str(web), "--grpc-port", str(grpc)],
                                stdout=subprocess.PIPE, stderr=err_fh, text=True)
    try:
        line = _read_line(proc, 120, err)
        assert line.startswith("web viewer: http://127.0.0.1:"), line
        url = line.split()[2]
        colours = [CLASSES[CLASS_TP][1][:3], CLASSES[CLASS_FN][1][:3]]
        # Typically drawn 30-40 s after the page opens (software rendering, WebAssembly compile).
        img, info = capture_screenshot(url, tmp_path / "viewer.png", timeout_s=90, viewport=(960, 600),
                                       expect_colours=colours, settle_s=0, poll_s=2.0)
        assert proc.poll() is None                                        # still serving
    finally:
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=20)
    assert rc == 0, err.read_text()[-2000:]
    check_port(web, "web port")                                           # both ports released
    check_port(grpc, "gRPC port")
    assert info["drawn"], f"the recording's boxes never appeared ({info['seconds']:.0f} s)"
    assert (tmp_path / "viewer.png").stat().st_size > 10_000
    flat = img.reshape(-1, 3)
    assert len(np.unique(flat[::7], axis=0)) > 500 and img.std() > 20  # not blank
    for c in colours:
        near = (np.abs(flat.astype(int) - np.array(c)).max(axis=1) <= 40).sum()
        assert near >= 20, f"colour {c} not on screen"
