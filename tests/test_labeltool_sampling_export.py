"""`radarlabel sample` (stratified, non-adjacent, doubtful first, stable on re-runs), `radarlabel
export` round trips, and `radarlabel serve`'s refusal of a taken port."""
from __future__ import annotations

import json
import math
import shutil
import socket

import numpy as np
import pytest
from db_fixtures import add_drive, auto_box
from labeltool_fixtures import *  # noqa: F403  (the project fixture)
from labeltool_fixtures import make_controller
from sqlalchemy import select

from autolabel.config import load_autolabel_config
from db import queries as q
from db.engine import open_db, run_write, session_scope
from db.models import Frame
from radarlabel.cli import main
from review.export import kitti_line, parse_kitti_line
from review.sampling import AUC_MARGIN, SCORE_MARGIN, Cuts, sample_subset


@pytest.fixture(scope="session")
def many_template(tmp_path_factory):
    path = tmp_path_factory.mktemp("sampling") / "s.db"
    eng = open_db(path, create=True)
    ids = {name: add_drive(eng, name, n, boxes_per_frame=2) for name, n in (("a", 40), ("b", 40), ("c", 20))}
    eng.dispose()
    return path, ids


@pytest.fixture
def many(many_template, tmp_path):
    """3 drives of 40, 40 and 20 frames, 2 pending auto boxes each (a private copy)."""
    path, ids = many_template
    shutil.copy(path, tmp_path / "s.db")
    eng = open_db(tmp_path / "s.db")
    yield eng, ids
    eng.dispose()


def subset(eng):
    with session_scope(eng) as s:
        return [(f.id, f.drive_id, f.index) for f in s.scalars(select(Frame).where(Frame.in_subset.is_(True))
                                                                .order_by(Frame.subset_order))]


def test_sample_is_stratified_over_drives_and_time_without_adjacent_frames(many):
    eng, ids = many
    rep = sample_subset(eng, 0.25, seed=1)
    assert rep.added == 25 and rep.after == 25 and rep.adjacent_pairs == 0 and not rep.warnings
    sub = subset(eng)
    per_drive = {}
    for _fid, d, i in sub:
        per_drive.setdefault(d, []).append(i)
    assert sorted(len(v) for v in per_drive.values()) == [5, 10, 10]
    for idx in per_drive.values():            # one frame per equal time bin of each drive
        n = 40 if len(idx) == 10 else 20
        s = sorted(idx)
        assert all(k * n // len(s) <= i < (k + 1) * n // len(s) for k, i in enumerate(s))
        assert all(b - a > 1 for a, b in zip(s, s[1:], strict=False))


def test_rerun_never_reshuffles_and_larger_fraction_appends(many):
    eng, _ = many
    sample_subset(eng, 0.25, seed=1)
    first = subset(eng)
    again = sample_subset(eng, 0.25, seed=99)
    assert again.added == 0 and subset(eng) == first
    more = sample_subset(eng, 0.4, seed=2)
    after = subset(eng)
    assert more.added == 15 and after[:len(first)] == first and len(after) == 40
    smaller = sample_subset(eng, 0.1)
    assert smaller.added == 0 and smaller.warnings and subset(eng) == after


def test_same_seed_gives_same_subset(tmp_path):
    out = []
    for k in range(2):
        eng = open_db(tmp_path / f"{k}.db", create=True)
        add_drive(eng, "a", 30)
        sample_subset(eng, 0.3, seed=7)
        out.append([i for _f, _d, i in subset(eng)])
        eng.dispose()
    assert out[0] == out[1]


def test_large_fraction_relaxes_adjacency_with_a_warning(many):
    eng, _ = many
    rep = sample_subset(eng, 0.8, seed=0)
    assert rep.after == 80 and rep.adjacent_pairs > 0
    assert any("adjacent" in w for w in rep.warnings)
    rep = sample_subset(eng, 1.0)
    assert rep.after == 100


def test_doubtful_frames_come_first(many):
    eng, ids = many
    doubtful = {ids["a"][6]: "score", ids["b"][20]: "auc", ids["c"][11]: "disagree"}
    cuts = Cuts.of_config(load_autolabel_config())   # boxes without a run: autolabel/config.yaml's cuts

    def plant(s):
        for fid, why in doubtful.items():
            b = auto_box(provenance={"detectors": ["geometric", "bev"], "variants": {"geometric": 8, "bev": 8},
                                     "fused_score": 0.9})
            if why == "score":     # a label score just above the auto-labeller's cut
                b["score"] = cuts.min_score + 0.5 * SCORE_MARGIN
            elif why == "auc":
                b["auc"] = cuts.auc_threshold + 0.5 * AUC_MARGIN
            else:
                b["provenance"]["variants"]["bev"] = 0
            q.replace_pending_auto_boxes(s, fid, [b])

    run_write(eng, plant)
    rep = sample_subset(eng, 1.0, seed=3, doubtful_first=True)
    order = [fid for fid, _d, _i in subset(eng)]
    assert set(order[:3]) == set(doubtful) and rep.doubtful_added == 3
    with session_scope(eng) as s:
        assert s.get(Frame, order[0]).subset_priority >= 1.0
        assert s.get(Frame, order[-1]).subset_priority < 1.0


def test_sample_cli(many, tmp_path, capsys):
    eng, _ = many
    url = str(eng.url)
    assert main(["sample", "--db", url, "--fraction", "0.25", "--seed", "4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["added"] == 25 and out["adjacent_pairs"] == 0
    assert main(["sample", "--db", url, "--fraction", "1.5"]) == 1
    assert "fraction" in capsys.readouterr().err


@pytest.mark.parametrize("box", [(12.3, -4.5, 4.6, 1.9, -0.7), (30.0, 10.0, 5.2, 2.0, 1.5),
                                 (5.0, 0.0, 3.9, 1.7, -1.5707)])
def test_kitti_line_round_trip(box):
    line = kitti_line(*box, z=0.25, height=1.5, bev_box=(1, 2, 3, 4))
    back = parse_kitti_line(line)
    assert (back["cx"], back["cy"], back["length"], back["width"]) == pytest.approx(box[:4], abs=1e-6)
    assert abs(math.remainder(back["yaw"] - box[4], math.pi)) < 1e-5
    assert back["z"] == pytest.approx(0.25, abs=1e-6) and back["height"] == pytest.approx(1.5)


def test_export_round_trip_json_and_kitti(project, tmp_path):
    c = make_controller(project)
    s = c.session("ana")
    s.open_first()
    b = s.boxes[0]
    s.select(b.id)
    s.edit(length=5.1, yaw=0.4)
    s.select(s.boxes[1].id)
    s.reject()
    s.add_box(33.0, 21.0)
    s.accept_all()
    s.mark("verified")
    s.accept_all()
    s.mark("verified")
    with session_scope(c.engine) as db:
        truth = {(f.drive_id, f.index): sorted((x.cx, x.cy, x.length, x.width, x.yaw) for x in bs)
                 for f, bs in q.training_set(db, labels="verified", split=None)}
        names = {d.id: d.name for d in db.scalars(select(q.Drive))}
    assert len(truth) == 2 and sum(map(len, truth.values())) == 6
    url = str(project)
    assert main(["export", "--db", url, "--format", "json", "--out", str(tmp_path / "j")]) == 0
    rows = [json.loads(line) for line in (tmp_path / "j" / "labels.jsonl").read_text().splitlines()]
    assert len(rows) == 2
    got = {}
    for r in rows:
        did = next(k for k, v in names.items() if v == r["drive"])
        got[(did, r["frame_index"])] = sorted((x["cx"], x["cy"], x["length"], x["width"], x["yaw"]) for x in r["boxes"])
        corr = [x for x in r["boxes"] if x["auto_box"] is not None]
        for x in corr:
            assert x["review"] == "edited" and x["auto_box"]["length"] == pytest.approx(b.length)
    assert got == truth
    manifest = json.loads((tmp_path / "j" / "manifest.json").read_text())
    assert manifest["frames"] == 2 and manifest["boxes"] == 6
    assert main(["export", "--db", url, "--format", "kitti-bev", "--out", str(tmp_path / "k")]) == 0
    got = {}
    for did, name in names.items():
        folder = tmp_path / "k" / name / "label_bev"
        for fpath in sorted(folder.glob("*.txt")) if folder.exists() else []:
            boxes = [parse_kitti_line(line) for line in fpath.read_text().splitlines() if line.strip()]
            got[(did, int(fpath.stem))] = sorted((x["cx"], x["cy"], x["length"], x["width"], x["yaw"]) for x in boxes)
    assert got.keys() == truth.keys()
    for k in truth:
        assert np.allclose(np.array(got[k]), np.array(truth[k]), atol=1e-5)
    assert not list((tmp_path / "k").rglob(".tmp-*"))
    c.engine.dispose()


def test_serve_refuses_a_taken_port(project, capsys):
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen(1)
        port = sock.getsockname()[1]
        rc = main(["serve", "--db", str(project), "--port", str(port), "--annotator", "ana"])
    assert rc == 1
    err = capsys.readouterr().err
    assert f"port {port}" in err and "already in use" in err
