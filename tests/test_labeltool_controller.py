"""The label tool's controller on a real SQLite file: every action, undo/redo, conflicts, leases,
invalid edits, gold frames and agreement, progress figures, and bad frame files."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from labeltool_fixtures import *  # noqa: F403 - the fixtures
from labeltool_fixtures import Clock, make_controller
from sqlalchemy import func, select

from db import queries as q
from db.engine import session_scope
from db.models import Annotator, AuditLog, Box, Frame, GoldReview
from geometry.boxes import rotated_iou
from labeltool import panels
from review import queries as lq
from store.frame_files import FrameDataError, FrameFiles, clear_cache, load_image, load_sweep


def row(c, bid):
    with session_scope(c.engine) as s:
        return s.get(Box, bid)


def live(c, frame_id):
    with session_scope(c.engine) as s:
        return q.frame_with_boxes(s, frame_id).boxes


def audit_count(c, name=None):
    with session_scope(c.engine) as s:
        stmt = select(func.count()).select_from(AuditLog)
        if name is not None:
            stmt = stmt.join(Annotator, Annotator.id == AuditLog.annotator_id).where(Annotator.name == name)
        return s.scalar(stmt)


@pytest.fixture
def ctl(project):
    c = make_controller(project)
    yield c
    c.engine.dispose()


def opened(c, name="ana"):
    s = c.session(name)
    r = s.open_first()
    assert r.ok and r.frame_changed, r
    return s


def test_opens_first_unverified_subset_frame_with_pending_boxes_and_leases_it(ctl):
    s = opened(ctl)
    with session_scope(ctl.engine) as db:
        first = q.next_unverified_frame(db)
        assert s.frame.id == first.id
        assert q.lease_holder(db, s.frame.id, now=ctl.clock()).annotator == "ana"
    assert len(s.boxes) == 3 and all(b.review == "pending" for b in s.boxes)


def test_accept_reject_and_their_undo_redo_are_db_transactions(ctl):
    s = opened(ctl)
    a, b = s.boxes[0], s.boxes[1]
    n0 = audit_count(ctl)
    s.select(a.id)
    assert s.accept().ok and row(ctl, a.id).review == "accepted"
    assert audit_count(ctl, "ana") == n0 + 1
    assert s.undo().ok and row(ctl, a.id).review == "pending"
    assert s.redo().ok and row(ctl, a.id).review == "accepted"
    s.select(b.id)
    assert s.reject().ok and row(ctl, b.id).review == "rejected"
    assert s.undo().ok and row(ctl, b.id).review == "pending"
    assert s.undo().ok and row(ctl, a.id).review == "pending"      # the earlier accept
    assert not s.undo().ok                                          # history is empty
    assert s.saved_actions == 6


def test_result_changed_says_whether_an_action_stored_something(ctl):
    s = opened(ctl)
    a = s.boxes[0]
    r = s.select(a.id)
    assert r.ok and not r.changed                       # a selection stores nothing
    n0 = audit_count(ctl)
    r = s.accept()
    assert r.ok and r.changed and audit_count(ctl) == n0 + 1
    r = s.accept()                                      # already a label: nothing to do, nothing written
    assert r.ok and not r.changed and r.message == f"box {a.id} is already a label"
    assert audit_count(ctl) == n0 + 1
    assert s.accept_all().changed
    r = s.accept_all()
    assert r.ok and not r.changed and r.message == "no pending boxes left to accept"
    assert s.undo().changed
    r = s.set_scene("nowhere")
    assert not r.ok and not r.changed


def test_accept_all_and_undo(ctl):
    s = opened(ctl)
    assert s.accept_all().ok
    assert {b.review for b in live(ctl, s.frame.id)} == {"accepted"}
    assert s.undo().ok
    assert {b.review for b in live(ctl, s.frame.id)} == {"pending"}
    assert s.redo().ok
    assert {b.review for b in live(ctl, s.frame.id)} == {"accepted"}


def test_edit_of_auto_box_keeps_link_and_undo_restores_it(ctl):
    s = opened(ctl)
    auto = s.boxes[0]
    s.select(auto.id)
    assert s.edit(length=5.3).ok
    h = s.selected_box
    assert h.source == "human" and h.corrects_box_id == auto.id and h.length == pytest.approx(5.3)
    orig = row(ctl, auto.id)
    assert orig.deleted_reason == "superseded" and orig.length == pytest.approx(auto.length)
    assert s.undo().ok
    assert s.selected == auto.id and row(ctl, auto.id).review == "pending" and row(ctl, h.id).deleted_at is not None
    assert s.redo().ok
    h2 = s.selected_box
    assert h2.corrects_box_id == auto.id and h2.length == pytest.approx(5.3)
    # an edit of the correction changes it in place; undo puts the old numbers back
    assert s.edit(width=2.2, yaw=0.3).ok
    assert s.selected == h2.id and row(ctl, h2.id).width == pytest.approx(2.2)
    assert s.undo().ok and row(ctl, h2.id).width == pytest.approx(h2.width)


def test_edit_of_accepted_box_undo_restores_the_verdict(ctl):
    s = opened(ctl)
    a = s.boxes[0]
    s.select(a.id)
    s.accept()
    assert s.edit(cx=a.cx + 1.0).ok
    assert s.undo().ok
    assert row(ctl, a.id).review == "accepted" and row(ctl, a.id).cx == pytest.approx(a.cx)


def test_rotate_90_turns_the_box_about_its_centre(ctl):
    s = opened(ctl)
    b = s.boxes[0]
    s.select(b.id)
    assert s.rotate90().ok
    n = s.selected_box
    assert (n.cx, n.cy, n.length, n.width) == pytest.approx((b.cx, b.cy, b.length, b.width))
    d = (n.yaw - b.yaw) % math.pi
    assert d == pytest.approx(math.pi / 2)
    iou = rotated_iou(np.array([b.params]), np.array([n.params]))[0, 0]
    assert iou < 0.6  # a different footprint, not the same rectangle renamed


def test_drag_end_moves_and_turns_the_box(ctl):
    s = opened(ctl)
    b = s.boxes[0]
    s.select(b.id)
    assert s.move_to(b.cx + 1.5, b.cy - 0.5, b.yaw + math.pi + 0.1).ok      # yaw is pi-periodic
    n = s.selected_box
    assert (n.cx, n.cy, n.length, n.width) == pytest.approx((b.cx + 1.5, b.cy - 0.5, b.length, b.width))
    assert abs(math.remainder(n.yaw - (b.yaw + 0.1), math.pi)) < 1e-9 and -math.pi / 2 <= n.yaw < math.pi / 2
    assert row(ctl, b.id).deleted_reason == "superseded" and n.corrects_box_id == b.id


def test_add_box_is_vehicle_sized_and_oriented_like_neighbours(ctl):
    s = opened(ctl)
    yaws = [b.yaw for b in s.boxes]
    assert s.add_box(30.0, -12.0).ok
    n = s.selected_box
    assert n.source == "human" and n.review == "added"
    assert (n.length, n.width) == pytest.approx((4.5, 1.85))
    assert min(abs(math.remainder(n.yaw - y, math.pi)) for y in yaws) < math.radians(10)
    assert s.undo().ok and row(ctl, n.id).deleted_at is not None
    assert s.redo().ok and row(ctl, n.id).deleted_at is None


def test_click_selects_box_or_adds_one(ctl):
    s = opened(ctl)
    b = s.boxes[1]
    assert s.click(b.cx + 0.2, b.cy - 0.1).ok and s.selected == b.id
    assert s.click(35.0, 30.0).ok and s.selected is None
    assert s.click(35.0, 30.0, add=True).ok and s.selected_box.review == "added"


def test_delete_human_box_and_undo(ctl):
    s = opened(ctl)
    s.add_box(30.0, 10.0)
    h = s.selected_box
    assert s.delete().ok and row(ctl, h.id).deleted_reason == "deleted"
    assert h.id not in [b.id for b in s.boxes]
    assert s.undo().ok and row(ctl, h.id).deleted_at is None
    # deleting an auto box rejects it (it is kept)
    a = s.boxes[0]
    s.select(a.id)
    assert s.delete().ok and row(ctl, a.id).review == "rejected"


@pytest.mark.parametrize("vals, field", [({"length": float("nan")}, "length"), ({"width": -1.0}, "width"),
                                         ({"length": 80.0}, "length"), ({"cx": float("inf")}, "cx"),
                                         ({"width": 0.0}, "width"), ({"cy": 1e6}, "cy")])
def test_invalid_edits_are_refused_with_a_message(ctl, vals, field):
    s = opened(ctl)
    b = s.boxes[0]
    s.select(b.id)
    n0 = audit_count(ctl)
    r = s.edit(**vals)
    assert not r.ok and field in r.message
    assert audit_count(ctl) == n0
    assert row(ctl, b.id).params == pytest.approx(b.params) and row(ctl, b.id).review == "pending"


def test_mark_verified_needs_decided_boxes_then_advances(ctl):
    s = opened(ctl)
    fid = s.frame.id
    r = s.mark("verified")
    assert not r.ok and "pending" in r.message
    s.accept_all()
    r = s.mark("verified")
    assert r.ok and r.frame_changed and s.frame.id != fid
    with session_scope(ctl.engine) as db:
        f = db.get(Frame, fid)
        assert f.verification == "verified"
        assert db.get(Annotator, f.verified_by_id).name == "ana"
        assert q.lease_holder(db, fid) is None        # released when the next frame opened


def test_skip_and_flag_needs_a_note(ctl):
    s = opened(ctl)
    fid = s.frame.id
    assert s.mark("skipped").ok
    with session_scope(ctl.engine) as db:
        assert db.get(Frame, fid).verification == "skipped"
    fid2 = s.frame.id
    r = s.mark("flagged")
    assert not r.ok and "note" in r.message
    assert s.mark("flagged", "radar image saturated").ok
    with session_scope(ctl.engine) as db:
        f = db.get(Frame, fid2)
        assert (f.verification, f.verification_note) == ("flagged", "radar image saturated")


def test_scene_tag_for_next_n_frames_and_undo(ctl):
    s = opened(ctl)
    with session_scope(ctl.engine) as db:
        ids = [s.frame.id] + [f.id for f in q.next_frames_of_drive(db, s.frame.id, 3)]
        nxt = q.next_frames_of_drive(db, s.frame.id, 5)[4].id
    r = s.set_scene("crossing", 3)
    assert r.ok
    with session_scope(ctl.engine) as db:
        assert [db.get(Frame, i).scene for i in ids] == ["crossing"] * 4
        assert db.get(Frame, nxt).scene is None
    assert s.undo().ok
    with session_scope(ctl.engine) as db:
        assert [db.get(Frame, i).scene for i in ids] == [None] * 4
    assert not s.set_scene("motorway").ok


def test_copy_previous_frame_skips_overlapping_boxes(ctl):
    s = opened(ctl)
    s.add_box(35.0, 25.0)                  # a box only frame 0 has
    first = s.frame
    assert s.step_frame(1).ok and s.frame.index == first.index + 1
    n_before = len(s.boxes)
    r = s.copy_previous()
    assert r.ok and "copied 1" in r.message     # the 3 auto boxes overlap this frame's own
    assert len(s.boxes) == n_before + 1
    assert any(b.review == "added" and abs(b.cx - 35.0) < 1e-6 for b in s.boxes)
    assert s.undo().ok and len(s.boxes) == n_before


def test_fit_to_lidar_recovers_the_vehicle(ctl):
    s = opened(ctl)
    b = s.boxes[1]
    s.select(b.id)
    s.edit(cx=b.cx + 0.8, cy=b.cy - 0.5, yaw=b.yaw + 0.25)
    moved = s.selected_box
    r = s.fit_to_lidar()
    assert r.ok, r
    fitted = s.selected_box
    iou_before = rotated_iou(np.array([b.params]), np.array([moved.params]))[0, 0]
    iou_after = rotated_iou(np.array([b.params]), np.array([fitted.params]))[0, 0]
    assert iou_after > 0.85 > iou_before
    s.add_box(38.0, 30.0)                   # nothing there
    r = s.fit_to_lidar()
    assert not r.ok and "points" in r.message


def test_two_windows_same_box_second_write_is_refused(ctl):
    s1, s2 = opened(ctl), opened(ctl)
    assert s1.frame.id == s2.frame.id          # the same annotator may hold the lease twice
    b = s1.boxes[0]
    s1.select(b.id)
    s2.select(b.id)
    assert s1.edit(length=5.0).ok
    r = s2.edit(length=6.0)
    assert not r.ok and r.level == "error" and "changed since you read it" in r.message and "ana" in r.message
    corr = [x for x in live(ctl, s1.frame.id) if x.corrects_box_id == b.id]
    assert len(corr) == 1 and corr[0].length == pytest.approx(5.0)
    # the refused window now shows the current state and can act on it
    assert any(x.id == corr[0].id for x in s2.boxes)
    s2.select(corr[0].id)
    assert s2.edit(length=6.0).ok


def test_lease_blocks_other_annotators_until_it_expires(project):
    clock = Clock()
    c = make_controller(project, clock, lease_ttl_s=60)
    ana = opened(c, "ana")
    bob = c.session("bob")
    r = bob.open_frame(ana.frame.id)
    assert r.ok and bob.read_only and "ana" in r.message
    bob.select(bob.boxes[0].id)
    r = bob.accept()
    assert not r.ok and "ana" in r.message and row(c, bob.boxes[0].id).review == "pending"
    # next unverified frame for bob skips ana's frame
    bob2 = opened(c, "bob")
    assert bob2.frame.id != ana.frame.id
    # the lease expires; bob takes over, and ana's stale action is refused
    clock.advance(61)
    b = bob.boxes[1]
    bob.select(b.id)
    assert bob.accept().ok and not bob.read_only
    ana.select(b.id)
    r = ana.reject()
    assert not r.ok and "bob" in r.message
    assert row(c, b.id).review == "accepted"
    c.engine.dispose()


def test_a_frame_taken_between_query_and_lease_moves_on_to_the_next(project):
    """Reviewers in step race for the same next frame: the loser takes the one after it instead
    of opening the winner's frame read-only."""
    clock = Clock()
    c = make_controller(project, clock, lease_ttl_s=60)
    ana = opened(c, "ana")
    bob = c.session("bob")
    claimed = bob._claim_from(ana.frame.id, clock())   # bob's query still saw ana's frame as free
    assert claimed != ana.frame.id
    r = bob.open_frame(claimed)
    assert r.ok and not bob.read_only
    with session_scope(c.engine) as db:
        assert q.lease_holder(db, claimed, now=clock()).annotator == "bob"
        assert q.lease_holder(db, ana.frame.id, now=clock()).annotator == "ana"
    c.engine.dispose()


def test_undo_of_a_change_someone_else_overwrote_is_refused(ctl):
    s1, s2 = opened(ctl), opened(ctl)
    b = s1.boxes[0]
    s1.select(b.id)
    s1.accept()
    s2.reload()
    s2.select(b.id)
    assert s2.reject().ok
    r = s1.undo()
    assert not r.ok and "changed" in r.message
    assert row(ctl, b.id).review == "rejected"


def test_new_annotator_created_on_first_action_and_recorded(ctl):
    s = opened(ctl, "carla")
    with session_scope(ctl.engine) as db:
        assert q.find_annotator_id(db, "carla") is not None   # the lease creates her
    s.select(s.boxes[0].id)
    s.accept()
    assert audit_count(ctl, "carla") == 1
    assert not s.set_annotator("   ").ok
    assert s.set_annotator("dora").ok and s.annotator == "dora"
    s.select(s.boxes[1].id)
    s.reject()
    assert audit_count(ctl, "dora") == 1


def test_gold_frame_is_served_blind_to_another_annotator_and_agreement_reported(project):
    c = make_controller(project, gold_share=0.5)
    ana = opened(c, "ana")
    gold_frame = ana.frame.id
    edited = ana.boxes[0]
    ana.select(edited.id)
    ana.edit(cx=edited.cx + 0.3)               # ana's verified labels: 1 corrected, 2 accepted
    ana.accept_all()
    assert ana.mark("verified").ok
    bob = opened(c, "bob")
    assert bob.gold is None                    # bob has verified nothing yet: no gold due
    for _ in range(2):
        bob.accept_all()
        assert bob.mark("verified").ok
    # after 2 verified frames bob is due 0.5 * 2 = 1 gold frame: ana's frame, blind
    assert bob.gold is not None and bob.frame.id == gold_frame
    assert [b.review for b in bob.boxes] == ["pending"] * 3
    with session_scope(c.engine) as db:
        autos = sorted(b.id for b in db.scalars(select(Box).where(Box.frame_id == gold_frame, Box.source == "auto")))
    assert sorted(b.id for b in bob.boxes) == autos
    assert any(b.id == edited.id and b.cx == pytest.approx(edited.cx) for b in bob.boxes)  # the auto numbers
    n_audit = audit_count(c)
    other = [b for b in bob.boxes if b.id != edited.id]
    bob.select(other[0].id)
    bob.reject()                               # bob misses one of ana's boxes
    assert audit_count(c) == n_audit            # gold work does not touch the labels
    bob.accept_all()
    r = bob.mark("verified")
    assert r.ok and "gold review saved" in r.message and bob.gold is None
    with session_scope(c.engine) as db:
        g = db.scalars(select(GoldReview)).one()
        assert g.state == "done" and g.result["matched"] == 2 and g.result["missed"] == 1
        assert g.result["extra"] == 0
        rep = lq.agreement_report(db)
        f = db.get(Frame, gold_frame)
        assert f.verification == "verified"       # the original labels are unchanged
    assert rep["original"]["ana"]["frames"] == 1 and rep["original"]["ana"]["missed"] == 1
    assert 0.8 < rep["original"]["ana"]["mean_iou"] <= 1.0
    assert rep["gold"]["bob"]["matched"] == 2
    c.engine.dispose()


def test_gold_review_rules_live_in_its_mode(project):
    c = make_controller(project, gold_share=0.5)
    ana = opened(c, "ana")
    ana.accept_all()
    assert ana.mark("verified").ok
    bob = opened(c, "bob")
    for _ in range(2):
        bob.accept_all()
        assert bob.mark("verified").ok
    assert bob.gold is not None and not bob.read_only
    assert "GOLD re-review (blind)" in panels.frame_text(bob)
    n_audit = audit_count(c)
    r = bob.set_scene("highway")
    assert not r.ok and not r.changed and r.message == "scene tags are not part of a gold review"
    assert bob.prediction_layer().note == "predictions are hidden during a blind gold review"
    r = bob.adopt_prediction()
    assert not r.ok and r.message == "predictions are not part of a blind gold review"
    b = bob.boxes[0]
    bob.select(b.id)
    assert bob.reject().changed and bob.box(b.id).review == "rejected"
    assert bob.undo().changed and bob.box(b.id).review == "pending"      # the private copy's snapshot
    assert bob.redo().changed and bob.box(b.id).review == "rejected"
    assert not bob.mark("flagged", "unclear").ok
    review_id = bob.gold.review_id
    r = bob.mark("skipped")
    assert r.ok and "gold review left for later" in r.message and bob.gold is None
    assert review_id in bob.skipped_gold
    assert audit_count(c) == n_audit            # nothing of the gold work touched the labels
    c.engine.dispose()


def test_progress_figures(project):
    clock = Clock()
    c = make_controller(project, clock)
    s = opened(c)
    b0, b1, b2 = s.boxes
    s.select(b0.id)
    s.edit(cx=b0.cx + 0.6, cy=b0.cy + 0.8, yaw=b0.yaw + math.radians(10))
    s.select(b1.id)
    s.reject()
    s.add_box(35.0, 20.0)
    s.accept_all()
    clock.advance(120)
    s.mark("verified")
    s.set_scene("highway")
    clock.advance(60)
    s.accept_all()
    s.mark("verified")
    p = c.progress("ana", max_age_s=0)
    cs = p["corrections"]
    assert cs["mean_position_change_m"] == pytest.approx(1.0)
    assert cs["mean_yaw_change_deg"] == pytest.approx(10.0)
    # reviewed auto boxes: frame 1 has 1 corrected, 1 rejected, 1 accepted; frame 2 has 3 accepted
    assert cs["share_rejected"] == pytest.approx(1 / 6) and cs["share_corrected"] == pytest.approx(1 / 6)
    assert cs["share_added"] == pytest.approx(1 / 6)          # 1 added of 6 final labels
    assert p["subset_verified"] == 2 and p["target"] == 16
    assert p["scenes"]["counts"]["highway"] == 1 and p["scenes"]["untagged"] == 1
    assert p["rate"]["verified"] == 2 and p["rate"]["frames_per_hour"] == pytest.approx(2 / (180 / 3600))
    c.engine.dispose()


def test_missing_and_corrupt_frame_files_are_reported_not_raised(project, project_template, tmp_path):
    c = make_controller(project)
    s = opened(c)
    files = s.frame.files
    assert load_image(files, "img-music").image.shape == (160, 320)
    assert load_sweep(files).shape[1] == 3
    # a copy of the frame's image with one byte changed, and a path that does not exist
    bad = tmp_path / "bad.npz"
    raw = bytearray(files.paths["img-music"].read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    bad.write_bytes(bytes(raw))
    corrupt = FrameFiles(files.frame_id, files.data_dir, {**files.paths, "img-music": bad,
                                                          "sweep": tmp_path / "nope.npy"}, files.sha256)
    clear_cache()
    with pytest.raises(FrameDataError, match="corrupt or was replaced"):
        load_image(corrupt, "img-music")
    with pytest.raises(FrameDataError, match="missing"):
        load_sweep(corrupt)
    s.frame = dataclasses.replace(s.frame, files=corrupt)
    s.select(s.boxes[0].id)
    r = s.fit_to_lidar()
    assert not r.ok and "missing" in r.message
    assert s.accept().ok                       # the rest of the tool keeps working
    c.engine.dispose()


def test_random_edits_are_stored_canonical_or_refused(project):
    c = make_controller(project)
    s = opened(c)
    target = s.boxes[0].id
    anything = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-50, 50))

    @settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
    @given(st.dictionaries(st.sampled_from(["cx", "cy", "length", "width", "yaw"]), anything, min_size=1))
    def check(vals):
        live_ids = [b.id for b in s.boxes]
        s.select(target if target in live_ids else live_ids[0])
        before = s.selected_box
        n0 = audit_count(c)
        r = s.edit(**vals)
        if not r.ok:
            assert r.message.startswith("Invalid") and any(k in r.message for k in vals)
            assert audit_count(c) == n0
            return
        b = s.selected_box
        assert all(math.isfinite(v) for v in b.params)
        assert 0.3 < b.width <= b.length < 30 and -math.pi / 2 <= b.yaw < math.pi / 2
        assert abs(b.cx) <= 200 and abs(b.cy) <= 200
        assert r.message == "no change" or audit_count(c) == n0 + 1
        assert b.corrects_box_id in (None, before.id, before.corrects_box_id)

    check()
    c.engine.dispose()
