"""The label tool's predictions layer, review queue and "Adopt as label", on real SQLite files:
TP / FP / FN against the frame's current labels, the drawn 1- and 2-sigma ellipses against the
stored covariance, the queue's order, and adopt with provenance, audit, undo / redo and refusals."""
from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pytest
from db_fixtures import db_url  # noqa: F401
from labeltool_fixtures import *  # noqa: F403 - the fixtures
from labeltool_fixtures import make_controller
from sqlalchemy import MetaData, select

from db import queries as q
from db.engine import head_revision, make_engine, open_db, run_write, session_scope, upgrade
from db.errors import InvalidEditError
from db.models import Annotator, AuditLog, Box
from detector.metrics import match_frame
from geometry.uncertainty_shapes import MIN_ELLIPSE_SEMI_AXIS_M
from labeltool import panels
from labeltool.view import PREDICTION_COLORS, prediction_drawing
from review import queries as lq

COV = {"var_x": 0.09, "cov_xy": 0.05, "var_y": 0.16}   # an oblique ellipse (correlated x, y)


def pred_row(params, score: float, **extra):
    cx, cy, length, width, yaw = params
    row = dict(cx=cx, cy=cy, length=length, width=width, yaw=yaw, score=score, sigma_length=0.3,
               sigma_width=0.1, sigma_yaw=0.05)
    row.update(COV)
    row.update(extra)
    return row


def add_run(engine, name: str, per_frame: dict[int, list[dict]], frame_ids=None) -> int:
    """A radar-detector run with the given predictions; frame_ids: its coverage (None: no coverage)."""
    def write(s):
        metrics = {"coverage": {"split": None, "frame_ids": list(frame_ids)}} if frame_ids is not None else None
        run = q.upsert_model_run(s, name, kind="radar_detector", metrics=metrics)
        for fid, rows in per_frame.items():
            q.replace_predictions(s, run.id, fid, rows)
        return run.id
    return run_write(engine, write)


def labels_of(engine, fid):
    with session_scope(engine) as s:
        return [b for b in q.frame_with_boxes(s, fid).boxes if b.review != "rejected"]


def preds_of(engine, fid, run_id):
    with session_scope(engine) as s:
        return lq.frame_predictions(s, fid, run_id)


@pytest.fixture
def ctl(project):
    c = make_controller(project)
    yield c
    c.engine.dispose()


@pytest.fixture
def scene(ctl):
    """The first frame with 3 pending auto boxes L0..L2 and a run on it: a TP on L0 (score 0.9), a
    duplicate on L0 (0.6, FP), a TP on L1 (0.8), a prediction where nothing is (0.7, FP); L2 is
    missed (FN)."""
    with session_scope(ctl.engine) as s:
        fid = q.next_unverified_frame(s).id
    L = labels_of(ctl.engine, fid)
    assert len(L) == 3
    shift = lambda b, dx: (b.cx + dx, b.cy, b.length, b.width, b.yaw)  # noqa: E731
    rows = [pred_row(shift(L[0], 0.10), 0.9), pred_row(shift(L[0], 0.35), 0.6),
            pred_row(shift(L[1], -0.1), 0.8), pred_row((30.0, 25.0, 4.4, 1.9, 0.3), 0.7)]
    run = add_run(ctl.engine, "net-a", {fid: rows})
    P = preds_of(ctl.engine, fid, run)
    s = ctl.session("ana")
    assert s.open_first().ok and s.frame.id == fid
    return s, fid, run, L, P


def test_layer_is_tp_fp_fn_against_the_current_labels(scene):
    s, fid, run, L, P = scene
    assert s.run_id == run and [p.id for p in s.predictions] == [p.id for p in P]
    layer = s.prediction_layer()
    status = {it.pred.id: (it.status, it.label_id) for it in layer.items}
    assert status == {P[0].id: ("TP", L[0].id), P[1].id: ("FP", None), P[2].id: ("TP", L[1].id),
                      P[3].id: ("FP", None)}
    assert [b.id for b in layer.fn_labels] == [L[2].id]
    assert layer.counts == {"TP": 2, "FP": 2, "FN": 1}
    # a rejected auto box is no label any more: its prediction turns FP, and it is not a miss
    s.select(L[1].id)
    assert s.reject().ok
    layer = s.prediction_layer()
    assert {it.pred.id: it.status for it in layer.items}[P[2].id] == "FP"
    assert layer.counts == {"TP": 1, "FP": 3, "FN": 1}
    text = panels.prediction_text(layer, None, "net-a")
    assert "1 TP, 3 FP, 1 FN (IoU 0.5)" in text and "net-a" in text


def test_drawn_ellipses_are_the_1_and_2_sigma_contours_of_the_covariance(scene):
    s, fid, run, L, P = scene
    s.show_predictions = True
    layer = s.prediction_layer()
    one = type(layer)(layer.run_id, tuple(it for it in layer.items if it.pred.id == P[3].id), ())
    d = prediction_drawing(one)
    seg, col = d.ellipses
    assert len(seg) > 64 and (col == np.array(PREDICTION_COLORS["FP"], np.uint8)).all()
    cov = np.array([[COV["var_x"], COV["cov_xy"]], [COV["cov_xy"], COV["var_y"]]])
    lam, vec = np.linalg.eigh(cov)   # the minor axis (0.26 m) is drawn at the display minimum
    shown = vec @ np.diag(np.maximum(np.sqrt(lam), MIN_ELLIPSE_SEMI_AXIS_M) ** 2) @ vec.T
    rel = seg[:, :, :2].reshape(-1, 2).astype(np.float64) - [P[3].cx, P[3].cy]
    d2 = np.einsum("ni,ij,nj->n", rel, np.linalg.inv(shown), rel)
    near1, near4 = np.abs(d2 - 1.0) < 0.01, np.abs(d2 - 4.0) < 0.04
    assert (near1 | near4).all() and near1.sum() > 50 and near4.sum() > 50
    # the 2-sigma contour reaches 2 sqrt(largest eigenvalue) along the major axis
    lam, vec = np.linalg.eigh(cov)
    reach = np.abs(rel[near4] @ vec[:, 1]).max()
    assert reach == pytest.approx(2.0 * math.sqrt(lam[1]), rel=0.01)
    # outlines are dashed: the pieces cover part of the perimeter only
    out, _ = d.outlines
    length = np.linalg.norm(out[:, 1, :2] - out[:, 0, :2], axis=1).sum()
    perimeter = 2 * (P[3].length + P[3].width)
    assert 0.4 * perimeter < length < 0.8 * perimeter
    # the selected prediction is drawn solid, with its ellipses, and its score is in the panel
    assert s.select_prediction(P[3].id).ok
    d = prediction_drawing(s.prediction_layer(), s.selected_prediction)
    sel, _ = d.selected
    edges = np.sort(np.linalg.norm(sel[:, 1, :2] - sel[:, 0, :2], axis=1))[-4:]    # four whole edges
    assert edges == pytest.approx(sorted([P[3].width] * 2 + [P[3].length] * 2))
    item = s.prediction_layer().item(P[3].id)
    text = panels.prediction_text(s.prediction_layer(), item, "net-a")
    major = math.sqrt(lam[1])
    assert "score **0.70**" in text and f"{major:.2f} x {math.sqrt(lam[0]):.2f} m" in text


def test_predictions_are_not_labels_and_clicks_pick_them_only_when_shown(scene):
    s, fid, run, L, P = scene
    assert not s.select(P[3].id).ok                       # not selectable as a label
    s.click(30.0, 25.0)
    assert s.selected_prediction is None                  # the layer is hidden
    s.set_show_predictions(True)
    assert s.click(30.0, 25.0).ok and s.selected_prediction == P[3].id and s.selected is None
    r = s.accept()                                        # label verdicts never act on a prediction
    assert not r.ok and "select a box first" in r.message
    assert s.click(L[0].cx, L[0].cy).ok and s.selected == L[0].id and s.selected_prediction is None
    assert s.select_prediction_step(1).ok and s.selected_prediction == P[0].id    # highest score first
    assert s.select_prediction_step(1).ok and s.selected_prediction == P[2].id


def test_adopt_makes_a_human_box_with_provenance_audited_and_undoable(scene):
    s, fid, run, L, P = scene
    s.set_show_predictions(True)
    p = P[3]
    assert s.select_prediction(p.id).ok
    r = s.adopt_prediction()
    assert r.ok, r
    eng = s.c.engine
    with session_scope(eng) as db:
        [new] = db.scalars(select(Box).where(Box.derived_from_box_id == p.id)).all()
        assert (new.source, new.review, new.model_run_id, new.frame_id) == ("human", "added", run, fid)
        assert new.params == pytest.approx(p.params) and new.score is None and new.var_x is None
        prov = new.provenance["adopted_from"]
        assert prov["box_id"] == p.id and prov["model_run"] == "net-a" and prov["score"] == pytest.approx(0.7)
        assert prov["var_x"] == pytest.approx(COV["var_x"])
        assert db.get(Box, p.id).version == p.version and db.get(Box, p.id).source == "prediction"
        audit = db.scalars(select(AuditLog).order_by(AuditLog.id.desc()).limit(1)).one()
        who = db.get(Annotator, audit.annotator_id).name
        new_id = new.id
    assert (audit.action, audit.frame_id, audit.box_id, who) == ("adopt_prediction", fid, new_id, "ana")
    assert audit.before["boxes"] == [] and audit.before["prediction"]["id"] == p.id
    assert audit.after["boxes"][0]["derived_from_box_id"] == p.id and audit.after["boxes"][0]["model_run_id"] == run
    assert s.selected == new_id and s.selected_prediction is None
    it = s.prediction_layer().item(p.id)
    assert (it.status, it.label_id, it.adopted_as) == ("TP", new_id, new_id)
    assert s.saved_actions == 1

    assert s.undo().ok
    with session_scope(eng) as db:
        assert db.get(Box, new_id).deleted_reason == "deleted"
    assert s.prediction_layer().item(p.id).status == "FP"
    assert s.redo().ok
    with session_scope(eng) as db:
        assert db.get(Box, new_id).deleted_at is None
        acts = [a.action for a in db.scalars(select(AuditLog).where(AuditLog.frame_id == fid).order_by(AuditLog.id))]
    assert acts == ["adopt_prediction", "delete_box", "restore_box"]
    # undone here, adopted again in another window: redo here must not make a second copy
    assert s.undo().ok
    other = s.c.session("ana")
    other.open_frame(fid)
    other.set_show_predictions(True)
    other.select_prediction(p.id)
    assert other.adopt_prediction().ok
    r = s.redo()
    assert not r.ok and f"prediction {p.id} was adopted again as box {other.selected}" in r.message
    with session_scope(eng) as db:
        live = db.scalars(select(Box.id).where(Box.derived_from_box_id == p.id, Box.deleted_at.is_(None))).all()
    assert live == [other.selected]


def test_adopting_twice_or_without_a_valid_selection_says_why(scene):
    s, fid, run, L, P = scene
    r = s.adopt_prediction()
    assert not r.ok and "select a prediction first" in r.message
    r = s.select_prediction(L[0].id)
    assert not r.ok and "not one of this frame's predictions" in r.message
    s.set_show_predictions(True)
    s.select_prediction(P[1].id)
    assert s.adopt_prediction().ok
    new_id = s.selected
    s.select_prediction(P[1].id)
    r = s.adopt_prediction()
    assert not r.ok and f"already adopted as box {new_id}" in r.message
    # the DB refuses it too (another window, a stale view), and non-predictions
    with pytest.raises(InvalidEditError, match=f"prediction {P[1].id} was already adopted as box {new_id}"):
        run_write(s.c.engine, q.adopt_prediction, P[1].id, annotator="ana")
    with pytest.raises(InvalidEditError, match="is an auto label, not a model prediction"):
        run_write(s.c.engine, q.adopt_prediction, L[2].id, annotator="ana")
    with session_scope(s.c.engine) as db:
        other = next(f.id for f in q.iter_frames(db) if f.id != fid)
    with pytest.raises(InvalidEditError, match="belongs to frame"):
        run_write(s.c.engine, q.adopt_prediction, P[0].id, annotator="ana", frame_id=other)
    # a prediction too small to be a vehicle label is refused with the limit, and nothing is written
    run_write(s.c.engine, q.replace_predictions, run, other, [pred_row((12.0, 3.0, 0.9, 0.2, 0.0), 0.8)])
    s.open_frame(other)
    s.set_show_predictions(True)
    assert s.select_prediction_step(1).ok
    r = s.adopt_prediction()
    assert not r.ok and "width = 0.2 m is outside the allowed 0.3..30 m" in r.message
    assert all(b.source == "auto" for b in labels_of(s.c.engine, other))


def test_adopt_is_refused_on_a_frame_leased_to_someone_else(scene):
    s, fid, run, L, P = scene
    other = s.c.session("bo")
    assert other.open_frame(fid).ok and other.read_only
    other.set_show_predictions(True)
    other.select_prediction(P[3].id)
    r = other.adopt_prediction()
    assert not r.ok and "being reviewed by ana" in r.message
    with session_scope(s.c.engine) as db:
        assert db.scalar(select(Box.id).where(Box.derived_from_box_id == P[3].id)) is None


def test_default_run_is_the_newest_with_predictions_and_can_be_changed(ctl, scene):
    s, fid, run, L, P = scene
    newer = add_run(ctl.engine, "net-b", {fid: [pred_row((20.0, -5.0, 4.5, 1.8, 0.0), 0.95)]})
    add_run(ctl.engine, "net-empty", {})                          # no predictions: not offered
    assert [name for _id, name in ctl.prediction_runs()] == ["net-b", "net-a"]
    fresh = ctl.session("cy")
    fresh.open_frame(fid)
    assert fresh.run_id == newer and len(fresh.predictions) == 1
    assert fresh.set_run(run).ok and len(fresh.predictions) == 4
    assert not fresh.set_run(99999).ok


def test_review_queue_order_and_limit(ctl):
    with session_scope(ctl.engine) as s:
        ids = [f.id for f in q.iter_frames(s)][:6]
    L = {fid: labels_of(ctl.engine, fid) for fid in ids}
    exact = lambda fid: [b.params for b in L[fid]]  # noqa: E731
    far = [(35.0, 30.0 - 4.0 * k, 4.5, 1.8, 0.0) for k in range(6)]

    def rows(params, var):
        return [pred_row(p, 0.9 - 0.01 * i, var_x=var, var_y=var, cov_xy=0.0) for i, p in enumerate(params)]

    per_frame = {ids[0]: rows(exact(ids[0]), 0.2),                       # agrees: left out
                 ids[1]: rows(exact(ids[1])[:1] + far[:2], 0.5),         # 2 FP + 2 FN = 4
                 # ids[2]: no detection at all, but covered: its 3 labels are misses (3)
                 ids[3]: rows(exact(ids[3]) + far[:1], 0.1),             # 1 FP
                 ids[4]: rows(exact(ids[4]) + far[:5], 0.3)}             # 5 FP
    run = add_run(ctl.engine, "net-q", per_frame, frame_ids=ids[:5])
    q_dis = ctl.review_queue(run, "disagreement")
    assert [e["frame_id"] for e in q_dis] == [ids[4], ids[1], ids[2], ids[3]]
    assert [(e["fp"], e["fn"]) for e in q_dis] == [(5, 0), (2, 2), (0, 3), (1, 0)]
    assert q_dis[0]["drive"].startswith("drive-") and q_dis[0]["tp"] == 3
    q_sig = ctl.review_queue(run, "sigma")
    assert [e["frame_id"] for e in q_sig] == [ids[1], ids[4], ids[0], ids[3]]
    assert q_sig[0]["sigma"] == pytest.approx(math.sqrt(0.5))
    with session_scope(ctl.engine) as s:
        assert [e["frame_id"] for e in lq.review_queue(s, run, limit=2)] == [ids[4], ids[1]]
        with pytest.raises(ValueError, match="not one of disagreement, sigma"):
            lq.review_queue(s, run, "loudest")
    assert panels.queue_entry_label(1, q_dis[0]).endswith(": 5 (5 FP, 0 FN)")
    # the queue follows the labels: adopting frame ids[3]'s stray prediction ends its disagreement
    sess = ctl.session("ana")
    sess.open_frame(ids[3])
    sess.set_show_predictions(True)
    stray = next(it.pred.id for it in sess.prediction_layer().items if it.status == "FP")
    sess.select_prediction(stray)
    assert sess.adopt_prediction().ok
    assert ids[3] not in [e["frame_id"] for e in ctl.review_queue(run, "disagreement", max_age_s=0.0)]


def test_upgrade_to_0003_keeps_every_box_and_the_link_outlives_a_new_predict(db_url):  # noqa: F811
    engine = make_engine(db_url)
    assert upgrade(engine, "0002") == (None, "0002")
    t0 = dt.datetime(2026, 1, 5, 9, 0)
    box = dict(cx=12.0, cy=2.0, length=4.5, width=1.8, yaw=0.1, created_at=t0, updated_at=t0, version=1)
    with engine.begin() as conn:
        meta = MetaData()
        meta.reflect(bind=conn)
        T = meta.tables
        conn.execute(T["annotators"].insert(), [{"id": 1, "name": "ana", "created_at": t0}])
        conn.execute(T["drives"].insert(), [{"id": 1, "name": "d", "build_state": "built", "created_at": t0,
                                             "updated_at": t0}])
        conn.execute(T["frames"].insert(), [{"id": 1, "drive_id": 1, "frame_index": 0, "radar_t": 1.0,
                                             "verification": "in_progress", "in_subset": True, "subset_order": 1,
                                             "version": 1, "created_at": t0, "updated_at": t0}])
        conn.execute(T["model_runs"].insert(), [{"id": 1, "name": "net", "kind": "radar_detector", "created_at": t0}])
        rows = [dict(box, id=101, frame_id=1, source="auto", review="accepted", updated_by_id=1),
                dict(box, id=102, frame_id=1, source="human", review="added", created_by_id=1, cx=20.0),
                dict(box, id=103, frame_id=1, source="prediction", review=None, model_run_id=1, cx=30.0, cy=-8.0,
                     score=0.8, var_x=0.1, cov_xy=0.0, var_y=0.2)]
        keys = {k for r in rows for k in r}
        conn.execute(T["boxes"].insert(), [{k: r.get(k) for k in keys} for r in rows])   # ids clear of the
        # PostgreSQL sequence, which explicit ids do not advance
        before = [dict(r._mapping) for r in conn.execute(select(T["boxes"]).order_by(T["boxes"].c.id))]
    assert upgrade(engine) == ("0002", head_revision())
    with engine.connect() as conn:
        after = [dict(r._mapping) for r in conn.execute(select(T["boxes"]).order_by(T["boxes"].c.id))]
        assert conn.exec_driver_sql("SELECT count(*) FROM boxes WHERE derived_from_box_id IS NOT NULL").scalar() == 0
    assert after == before
    engine.dispose()

    engine = open_db(db_url)
    new = run_write(engine, q.adopt_prediction, 103, annotator="ana")
    with session_scope(engine) as s:
        assert q.progress_summary(s) == q.progress_summary(s, exact=True)   # the box counters still count
        assert q.progress_summary(s)["review"]["added"] == 2
    run_write(engine, q.replace_predictions, 1, 1, [])        # a new predict of the run replaces its boxes
    with session_scope(engine) as s:
        b = s.get(Box, new.id)
        assert b.deleted_at is None and b.derived_from_box_id is None and b.model_run_id == 1
        assert b.provenance["adopted_from"]["box_id"] == 103
        assert q.progress_summary(s) == q.progress_summary(s, exact=True)
    engine.dispose()


def test_batched_matching_equals_one_match_frame_call_per_frame():
    rng = np.random.default_rng(7)
    frames = []
    for k in range(150):   # crowded frames: duplicates, near misses, equal scores, empty sides
        n, m = rng.integers(0, 6), rng.integers(0, 8)
        g = np.c_[rng.uniform(5, 15, (n, 2)), rng.uniform(3.5, 5, n), rng.uniform(1.6, 2, n), rng.uniform(-1.5, 1.5, n)]
        src = g[rng.integers(0, n, m)] if n else np.c_[rng.uniform(5, 15, (m, 2)), np.full((m, 2), 3.0), np.zeros(m)]
        p = np.c_[src[:, :2] + rng.normal(0, 0.6, (m, 2)), src[:, 2:4] * rng.uniform(0.8, 1.2, (m, 2)),
                  src[:, 4] + rng.normal(0, 0.3, m), rng.choice([0.5, 0.7, 0.9], m)]
        frames.append((k, g.reshape(-1, 5), p.reshape(-1, 6)))
    want = []
    for _k, g, p in frames:
        mf = match_frame(g, p, 0.5)
        want.append((int(mf.tp.sum()), int(mf.fp.sum()), int(mf.fn_mask.sum())))
    got = lq.frame_disagreements(frames, 0.5)
    assert got == want
    assert sum(t for t, _, _ in want) > 50 and sum(f for _, f, _ in want) > 50   # both kinds occur


def test_a_blind_gold_review_shows_no_predictions_and_adopts_none(ctl):
    ana = ctl.session("ana")
    assert ana.open_first().ok
    fid = ana.frame.id
    add_run(ctl.engine, "net-g", {fid: [pred_row((30.0, 25.0, 4.4, 1.9, 0.3), 0.7)]})
    assert ana.accept_all().ok and ana.mark("verified").ok
    gid = run_write(ctl.engine, lambda s: q.assign_gold_review(s, fid, gold_annotator="bob").id)
    bob = ctl.session("bob")
    assert bob.open_frame(fid, gold_review_id=gid).ok and bob.gold is not None
    bob.set_show_predictions(True)
    assert bob.predictions == [] and "blind gold review" in bob.prediction_layer().note
    assert not bob.select_prediction_step(1).ok
    r = bob.adopt_prediction()
    assert not r.ok and "gold review" in r.message
