"""The full LiDAR auto-labelling on a real SQLite DB built from a short simulated drive
(tests/buildup_fixtures.py `built_moving`, copied per use: its DB and arrays are read-only)."""
from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import buildup_fixtures
import numpy as np
import pytest
from buildup_fixtures import copy_built, run_cli

from autolabel.config import DEFAULT_CONFIG_PATH, PipelineConfig, load_autolabel_config
from autolabel.fusion import fuse_detections
from autolabel.label_runner import run_autolabel
from autolabel.quality import choose_thresholds, write_thresholds
from autolabel.radar_response import RadarFilterConfig
from autolabel.run import label_sweep, load_detectors, stage_path, sweep_problem
from db import queries as q
from db.engine import open_db, run_write
from geometry.boxes import enlarge_boxes, points_in_boxes, rotated_iou
from geometry.frames import apply, invert
from radar.grid import BEVGrid
from store.data_folder import load_array, load_sweep_arrays, npz_bytes, write_atomic

# The session fixtures of tests/buildup_fixtures.py this module uses (built_moving needs moving_drive).
moving_drive = buildup_fixtures.moving_drive
built_moving = buildup_fixtures.built_moving
REPO = Path(__file__).resolve().parent.parent


def _auto_boxes(db: Path) -> list[dict]:
    con = sqlite3.connect(db)
    con.row_factory = sqlite3.Row
    try:
        return [dict(r) for r in con.execute("SELECT * FROM boxes WHERE source = 'auto' ORDER BY id")]
    finally:
        con.close()


@pytest.fixture(scope="session")
def labelled(tmp_path_factory, built_moving) -> dict:
    """built_moving copied and auto-labelled once (one worker); read-only for the tests below."""
    d = copy_built(built_moving, tmp_path_factory.mktemp("autolabel_run") / "labelled")
    d["report"] = run_autolabel(str(d["db"]), progress=False)
    return d


def test_autolabel_fills_db_with_provenance(labelled):
    rep = labelled["report"]
    boxes = _auto_boxes(labelled["db"])
    assert rep["labelled"] == rep["frames"] > 0 and rep["errors"] == 0 and rep["warnings"] == 0
    assert len(boxes) == rep["added"] > 0
    frames_with = {b["frame_id"] for b in boxes}
    assert len(frames_with) >= rep["frames"] // 2

    cfg = load_autolabel_config()
    thr = cfg.radar_filter.auc_threshold
    for b in boxes:
        prov = json.loads(b["provenance"])
        assert b["review"] == "pending" and b["model_run_id"] == rep["model_run_id"]
        assert set(prov["detectors"]) <= {"geometric", "bev"} and prov["detectors"]
        assert prov["n_total_sets"] == 16 and 1 <= prov["n_sets"] <= 16
        assert prov["variants"]["geometric"] in (0, 8)          # one run counts as its 8 sets
        assert 0 <= prov["variants"]["bev"] <= 8
        assert prov["label_score"] == pytest.approx(b["score"]) and b["score"] >= cfg.pipeline.min_score
        assert 0 < prov["fused_score"] <= 1 and set(prov["detector_scores"]) == {"geometric", "bev"}
        assert b["auc"] >= thr and prov["auc"] == pytest.approx(b["auc"])
        assert prov["radar_format"] == cfg.pipeline.radar_format
        assert b["length"] >= b["width"] > 0 and -np.pi / 2 <= b["yaw"] < np.pi / 2
    # boxes are in the radar frame: their centres lie in front of the radar
    assert all(b["cx"] > -5 for b in boxes)
    # a stage file per frame, matching what was written

    con = sqlite3.connect(labelled["db"])
    rows = con.execute("SELECT frames.id, frame_index, drives.data_dir FROM frames JOIN drives "
                       "ON drives.id = frames.drive_id").fetchall()
    con.close()
    for fid, idx, ddir in rows:
        with np.load(stage_path(ddir, idx)) as z:
            assert int(z["kept"].sum()) == sum(1 for b in boxes if b["frame_id"] == fid)
            assert len(z["auc"]) == len(z["fused"]) and z["fused"].shape[1] == 6


def test_pipeline_modules_read_no_truth():
    code = ("import sys, autolabel.run, autolabel.lidar_bev, autolabel.lidar_bev_train, radarlabel.commands.autolabel;"
            "print([m for m in ('sim.truth', 'db.eval_truth', 'sim.lidar_truth') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_rerun_leaves_reviewed_boxes_alone(tmp_path, labelled):
    d = copy_built(labelled, tmp_path / "rerun")
    before = _auto_boxes(d["db"])
    assert len(before) >= 3
    a, b, c = before[0], before[1], before[2]
    engine = open_db(str(d["db"]))
    try:
        run_write(engine, q.accept_box, a["id"], annotator="ana", expected_version=a["version"])
        run_write(engine, q.edit_box, b["id"], annotator="ana", expected_version=b["version"],
                  cx=b["cx"] + 0.5, length=b["length"] + 0.2)
        run_write(engine, q.reject_box, c["id"], annotator="ana", expected_version=c["version"])
    finally:
        engine.dispose()
    reviewed = {r["id"]: r for r in _auto_boxes(d["db"]) if r["id"] in (a["id"], b["id"], c["id"])}
    con = sqlite3.connect(d["db"])
    human_before = con.execute("SELECT id, cx, cy, length, width, yaw, version FROM boxes "
                               "WHERE source='human'").fetchall()
    con.close()
    assert [reviewed[x]["review"] for x in (a["id"], b["id"], c["id"])] == ["accepted", "edited", "rejected"]
    rep = run_autolabel(str(d["db"]), progress=False, redo=True)   # as a new config would: every frame again
    assert rep["kept_reviewed"] == 3
    after = {r["id"]: r for r in _auto_boxes(d["db"])}
    for x, r in reviewed.items():                      # untouched: same row, same numbers, same version
        assert after[x] == r
    con = sqlite3.connect(d["db"])
    human_after = con.execute("SELECT id, cx, cy, length, width, yaw, version FROM boxes "
                              "WHERE source='human'").fetchall()
    con.close()
    assert human_after == human_before and len(human_after) == 1
    old_pending = {r["id"] for r in before} - set(reviewed)
    assert not old_pending & set(after)                # the pending ones were replaced
    new_pending = [r for r in after.values() if r["review"] == "pending" and r["deleted_at"] is None]
    assert len(new_pending) == rep["added"]


def _replace_sweep(path: Path, points: np.ndarray) -> str:
    """A new file (new inode: the original is a hard link into the fixture) with other points;
    returns its sha256 for the frame row (the auto-labeller checks it)."""
    arrays = load_sweep_arrays(path)
    arrays["points"] = points.astype(np.float32)
    arrays["dt"] = np.zeros(len(points), np.float32)
    return write_atomic(path, npz_bytes(arrays))


def test_degenerate_sweeps_give_no_boxes_and_a_warning(tmp_path, labelled, caplog):
    d = copy_built(labelled, tmp_path / "degenerate")
    con = sqlite3.connect(d["db"])
    rows = con.execute("SELECT frames.id, sweep_path, drives.data_dir FROM frames JOIN drives ON drives.id = "
                       "frames.drive_id ORDER BY frame_index").fetchall()
    bad = {rows[0][0]: np.zeros((0, 4)), rows[1][0]: np.full((500, 4), np.nan),
           rows[2][0]: np.tile([[5.0, 1.0, -0.3, 0.5]], (800, 1))}
    for fid, rel, ddir in rows[:3]:
        sha = _replace_sweep(Path(ddir) / rel, bad[fid])
        con.execute("UPDATE frames SET sweep_sha256 = ? WHERE id = ?", (sha, fid))
    con.commit()
    con.close()
    with caplog.at_level(logging.WARNING, logger="autolabel"):
        rep = run_autolabel(str(d["db"]), progress=False, redo=True)
    assert rep["warnings"] == 3 and rep["labelled"] == rep["frames"]
    msgs = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and "degenerate" in r.getMessage()]
    assert len(msgs) == 3
    assert any("no points" in m for m in msgs) and any("no finite point" in m for m in msgs)
    assert any("one spot" in m for m in msgs)
    live = [b for b in _auto_boxes(d["db"]) if b["deleted_at"] is None]
    assert not [b for b in live if b["frame_id"] in bad]          # no boxes on the degenerate frames
    assert {b["frame_id"] for b in live} - set(bad)                # the run went on


def test_degenerate_sweep_unit(caplog):
    assert sweep_problem(np.zeros((0, 4)))[1] == "sweep has no points"
    assert "no finite point" in sweep_problem(np.full((10, 4), np.nan))[1]
    assert "one spot" in sweep_problem(np.ones((300, 4)))[1]
    assert "not (P, >=3)" in sweep_problem(np.ones((10, 2)))[1]
    pts = np.random.default_rng(0).normal(size=(300, 4))
    pts[:5] = np.nan
    clean, why = sweep_problem(pts)
    assert why is None and len(clean) == 295


def test_filter_drops_a_box_over_empty_radar(labelled):
    """The same sweep with the radar image blanked (noise level) under one kept box: that box
    goes, the others stay."""
    con = sqlite3.connect(labelled["db"])
    rows = con.execute("SELECT sweep_path, img_music_path, drives.data_dir, frames.id FROM frames JOIN drives "
                       "ON drives.id = frames.drive_id ORDER BY frame_index").fetchall()
    counts = dict(con.execute("SELECT frame_id, count(*) FROM boxes WHERE source='auto' GROUP BY frame_id").fetchall())
    con.close()
    sweep_rel, img_rel, ddir, fid = max(rows, key=lambda r: counts.get(r[3], 0))
    cfg = load_autolabel_config()
    det = load_detectors(cfg)
    sw = load_sweep_arrays(Path(ddir) / sweep_rel)
    img = load_array(Path(ddir) / img_rel)
    pts = apply(invert(sw["T_radar_lidar"]), sw["points"].astype(np.float64))
    grid = BEVGrid()
    full = label_sweep(pts, sw["T_radar_lidar"], img, det, cfg, grid)
    assert len(full.boxes) >= 1
    region = enlarge_boxes(full.boxes, cfg.radar_filter.enlarge, cfg.radar_filter.enlarge)
    ov = rotated_iou(region, region) - np.eye(len(region))
    k = int(np.argmin(ov.max(axis=1, initial=0.0)))            # the kept box most apart from the others
    target, others = full.boxes[k], np.delete(full.boxes, k, axis=0)
    xx, yy = np.meshgrid(grid.x_m, grid.y_m, indexing="ij")
    under = points_in_boxes(np.c_[xx.ravel(), yy.ravel()], region[k:k + 1])[:, 0]
    blank = img.copy().reshape(-1)
    blank[under] = np.median(img)                              # empty radar: the noise level
    res = label_sweep(pts, sw["T_radar_lidar"], blank.reshape(img.shape), det, cfg, grid)
    if len(res.boxes):
        assert rotated_iou(target[None], res.boxes).max() < 0.5
    j = int(np.argmax(rotated_iou(target[None], res.stages["fused"][:, :5])[0]))
    assert res.stages["auc"][j] < cfg.radar_filter.auc_threshold and not res.stages["kept"][j]
    apart = ov[k] == 0                                        # boxes whose radar pixels were left alone stay
    for b in others[np.delete(apart, k)]:
        assert len(res.boxes) and rotated_iou(b[None], res.boxes).max() > 0.99


def test_report_json_shape_and_ranges(labelled, capsys):
    rc = run_cli(["autolabel-report", "--db", labelled["db"], "--json"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    thr = {"0.3", "0.5", "0.7"}

    def check(block):
        assert set(block) == thr
        for v in block.values():
            assert set(v) == {"precision", "recall", "mean_iou"}
            for x in v.values():
                assert x is None or 0.0 <= x <= 1.0
    check(rep["overall"])
    for group in ("per_scene", "per_range", "stages"):
        assert rep[group]
        for block in rep[group].values():
            check(block)
    assert set(rep["per_range"]) == {"0-10", "10-20", "20-30", "30-40", ">40"}
    assert set(rep["stages"]) == {"geometric", "geometric+tta", "bev", "bev+tta", "ensemble", "ensemble+auc",
                                  "ensemble+score", "ensemble+filter"}
    assert set(rep["per_scene"]) <= {"highway", "local", "crossing", "parking-lot", "other", "unknown"}
    for t in thr:                                                            # invariant detector
        for k, v in rep["stages"]["geometric"][t].items():
            assert v == pytest.approx(rep["stages"]["geometric+tta"][t][k])
    for t in thr:                                                            # what was written
        for k, v in rep["overall"][t].items():
            assert v == pytest.approx(rep["stages"]["ensemble+filter"][t][k])
    inv = rep["radar_invisible"]
    assert inv["found_by_lidar"] == inv["dropped_by_filter"] + inv["kept_by_filter"] <= inv["vehicles"]
    c = rep["counts"]["stages"]["ensemble"]["0.5"]
    assert c["tp"] + c["fn"] == rep["counts"]["truth_vehicles"] > 0


def test_threshold_procedure_writes_a_loadable_config(tmp_path, labelled):
    rep = choose_thresholds(str(labelled["db"]))
    b = rep["best"]
    assert rep["radar_format"] in ("img-music", "img-fft")
    assert 0.0 <= b["auc_threshold"] <= 1.0 and 0.0 <= b["min_score"] <= 1.0 and 0 <= b["weight_geometric"] <= 1
    assert 0.0 < b["f1"] <= 1.0 and b["tp"] > 0
    for f in rep["formats"].values():      # the chosen cut is at least as good as no filter or the AUC alone
        assert f["best"]["f1"] >= max(f["no_filter"]["f1"], f["auc_only"]["f1"]) - 1e-12
    cfg_copy = tmp_path / "config.yaml"
    shutil.copy(DEFAULT_CONFIG_PATH, cfg_copy)
    write_thresholds(rep, cfg_copy, command="test")
    cfg = load_autolabel_config(cfg_copy)
    assert cfg.radar_filter.auc_threshold == pytest.approx(round(b["auc_threshold"], 5))
    assert cfg.pipeline.min_score == pytest.approx(round(b["min_score"], 4))
    assert cfg.pipeline.weight_geometric == pytest.approx(b["weight_geometric"])
    assert cfg.pipeline.radar_format == rep["radar_format"]
    assert "chosen by `test`" in cfg_copy.read_text()


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                stat = (p / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(p.name))
    return out


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def test_killed_run_leaves_no_orphan_workers(tmp_path, labelled):
    d = copy_built(labelled, tmp_path / "kill")
    proc = subprocess.Popen([str(REPO / ".venv/bin/radarlabel"), "autolabel", "--db", str(d["db"]), "--workers", "2",
                             "--batch", "1", "--redo"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        kids: list[int] = []
        while time.time() < deadline and len(kids) < 2:
            kids = [k for k in _children(proc.pid) if b"spawn_main" in _cmdline(k)]
            time.sleep(0.2)
        assert len(kids) >= 2, "workers did not start"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.time() + 20
        while time.time() < deadline and any(_alive(k) for k in kids):
            time.sleep(0.2)
        assert not any(_alive(k) for k in kids)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_detector_scores_and_label_score():
    car = np.array([[10.0, 0.0, 4.5, 1.8, 0.0, 0.9]])
    other = np.array([[30.0, 5.0, 4.5, 1.8, 0.0, 0.6]])
    bev_car = np.c_[car[:, :5] + [0.1, 0, 0, 0, 0], [[0.8]]]
    sets = {"geometric": [car] * 8, "bev": [bev_car] * 6 + [other] * 2}
    f = fuse_detections(sets)
    i_car = int(np.argmin(np.abs(f.boxes[:, 0] - 10.0)))
    i_other = 1 - i_car
    assert f.detector_score[i_car] == pytest.approx([0.9, 0.8 * 6 / 8])
    assert f.detector_score[i_other] == pytest.approx([0.0, 0.6 * 2 / 8])
    assert f.score[i_car] == pytest.approx((0.9 * 8 + 0.8 * 6) / 14 * 14 / 16)
    p = PipelineConfig(weight_geometric=0.2, weight_bev=1.0)
    s = p.label_score(f.detector_score, f.detectors)
    assert s[i_car] == pytest.approx(1 - (1 - 0.2 * 0.9) * (1 - 0.6))
    assert s[i_other] == pytest.approx(0.15)
    assert f.provenance(i_car)["detector_scores"]["bev"] == pytest.approx(0.6)


def test_noise_referenced_floor():
    img = np.full((160, 320), -60.0)
    img[0, 0] = 0.0
    assert RadarFilterConfig(floor_reference="noise").frame_floor_db(img) == pytest.approx(-60.0)
    assert RadarFilterConfig(floor_reference="noise", noise_offset_db=3).frame_floor_db(img) == pytest.approx(-57.0)
    assert RadarFilterConfig(floor_reference="peak", floor_db=-40).frame_floor_db(img) == -40.0
    with pytest.raises(ValueError, match="floor_reference"):
        RadarFilterConfig(floor_reference="max")
