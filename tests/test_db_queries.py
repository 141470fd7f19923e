"""Reads and machine writes: idempotent ingest, replacing auto labels, summaries, training sets,
navigation, and the truth table staying out of every label query."""
from __future__ import annotations

import db_fixtures
import pytest
from db_fixtures import add_drive, auto_box
from sqlalchemy import func, select

from db import eval_truth
from db import queries as q
from db.engine import run_write, session_scope
from db.models import Box, Drive, Frame

# The fixtures of tests/db_fixtures.py this module uses (by parameter name): the engine on each backend.
pg_schema_template = db_fixtures.pg_schema_template
db_url = db_fixtures.db_url
engine = db_fixtures.engine


def _count(engine, model) -> int:
    with session_scope(engine) as s:
        return s.scalar(select(func.count()).select_from(model))


def test_ingest_twice_creates_no_duplicates_and_keeps_human_columns(engine):
    ids = add_drive(engine, "d1", 5, 2)
    run_write(engine, q.add_to_subset, ids[:2])
    run_write(engine, q.set_scene, [ids[0]], "crossing", annotator="ann")
    with session_scope(engine) as s:
        version_before = q.get_frame(s, ids[0]).version

    def rebuild(session):
        drive = q.upsert_drive(session, "d1", build_state="built", clock_offset_s=0.012)
        q.upsert_frames(session, drive.id, [{"index": i, "radar_t": 100.0 + 0.5 * i, "img_music_sha256": "f" * 64}
                                            for i in range(5)])
        return drive.id

    drive_id = run_write(engine, rebuild)
    assert run_write(engine, rebuild) == drive_id
    assert (_count(engine, Drive), _count(engine, Frame)) == (1, 5)
    with session_scope(engine) as s:
        f0 = q.get_frame(s, ids[0])
        assert f0.img_music_sha256 == "f" * 64                 # build fields are refreshed
        assert f0.img_music_path == "d1/000000_img_music.npy"  # fields a re-run leaves out are kept
        assert (f0.scene, f0.in_subset, f0.subset_order, f0.version) == ("crossing", True, 1, version_before)
        assert q.get_drive(s, drive_id).clock_offset_s == 0.012
    with pytest.raises(ValueError, match="human-owned or unknown"):
        run_write(engine, q.upsert_frames, drive_id, [{"index": 0, "radar_t": 1.0, "scene": "local"}])
    with pytest.raises(ValueError, match="overrides"):
        run_write(engine, q.upsert_drive, "d1", override_clock_offset_s=1.0)
    # Adding the same frames to the subset again never reshuffles it.
    assert run_write(engine, q.add_to_subset, [ids[1], ids[0], ids[2]]) == 1
    with session_scope(engine) as s:
        assert [q.get_frame(s, i).subset_order for i in ids[:3]] == [1, 2, 3]


def test_manual_override_wins(engine):
    add_drive(engine, "d", 1)
    with session_scope(engine) as s:
        did = q.get_drive(s, "d").id
    run_write(engine, q.upsert_drive, "d", clock_offset_s=0.03, clock_offset_confidence=0.2,
              calib_x=1.0, calib_y=2.0, calib_yaw=0.1)
    run_write(engine, q.set_drive_override, did, clock_offset_s=0.025, calibration=(1.1, 2.1, 0.12), note="by hand")
    run_write(engine, q.upsert_drive, "d", clock_offset_s=0.04)  # a re-run's estimate does not undo it
    with session_scope(engine) as s:
        d = q.get_drive(s, did)
        assert d.effective_clock_offset_s == 0.025 and d.effective_calibration == (1.1, 2.1, 0.12)
    run_write(engine, q.set_drive_override, did, clock_offset_s=None, calibration=None)
    with session_scope(engine) as s:
        d = q.get_drive(s, did)
        assert d.effective_clock_offset_s == 0.04 and d.effective_calibration == (1.0, 2.0, 0.1)


def _box_state(engine, frame_id):
    with session_scope(engine) as s:
        cols = [c.key for c in Box.__table__.columns]
        return {b.id: {c: getattr(b, c) for c in cols}
                for b in q.frame_with_boxes(s, frame_id, include_deleted=True).boxes}


def test_replace_pending_auto_boxes_never_touches_reviewed_boxes(engine):
    [fid, fid_verified] = add_drive(engine, "d", 2, 5)
    with session_scope(engine) as s:
        b = [x.id for x in q.frame_with_boxes(s, fid).boxes]
    run_write(engine, q.accept_box, b[0], annotator="ann", expected_version=1)
    run_write(engine, q.reject_box, b[1], annotator="ann", expected_version=1)
    run_write(engine, q.edit_box, b[2], annotator="ann", expected_version=1, length=5.0)
    run_write(engine, q.accept_box, b[3], annotator="ann", expected_version=1)
    run_write(engine, q.revert_box, b[3], annotator="ann", expected_version=2)  # pending again, human-touched
    run_write(engine, q.add_box, fid, annotator="ann", cx=25.0, cy=3.0, length=4.0, width=1.8, yaw=0.0)
    before = _box_state(engine, fid)

    res = run_write(engine, q.replace_pending_auto_boxes, fid, [auto_box(cx=7.0), auto_box(cx=9.0, cy=2.0)])
    assert (res.removed, res.retired, res.added, res.kept_reviewed, res.skipped_verified) == (1, 1, 2, 3, False)
    after = _box_state(engine, fid)
    assert b[4] not in after                       # untouched pending box: gone
    assert after[b[3]]["deleted_reason"] == "replaced" and after[b[3]]["version"] == before[b[3]]["version"] + 1
    for bid, row in before.items():                # every reviewed box and every human box: unchanged
        if bid not in (b[3], b[4]):
            assert after[bid] == row, f"box {bid} was modified"
    new = [row for bid, row in after.items() if bid not in before]
    assert sorted(r["cx"] for r in new) == [7.0, 9.0] and all(r["review"] == "pending" for r in new)

    # Running it again with the same boxes is idempotent.
    res2 = run_write(engine, q.replace_pending_auto_boxes, fid, [auto_box(cx=7.0), auto_box(cx=9.0, cy=2.0)])
    assert (res2.removed, res2.added) == (2, 2)
    pending = [r for r in _box_state(engine, fid).values() if r["review"] == "pending" and r["deleted_at"] is None]
    assert len(pending) == 2

    # A verified frame's labels are final: a re-run changes nothing there.
    run_write(engine, q.accept_all, fid_verified, annotator="ann")
    run_write(engine, q.mark_frame, fid_verified, "verified", annotator="ann")
    snap = _box_state(engine, fid_verified)
    res3 = run_write(engine, q.replace_pending_auto_boxes, fid_verified, [auto_box()])
    assert res3.skipped_verified and res3.added == 0 and _box_state(engine, fid_verified) == snap


def _hand_built(engine):
    """3 drives; known states. Returns the frame ids per drive."""
    a = add_drive(engine, "a", 4, 2, split="train")   # 8 auto boxes
    b = add_drive(engine, "b", 3, 1, split="val")     # 3 auto boxes
    c = add_drive(engine, "c", 2, 0, split="test")    # no boxes
    run_write(engine, q.add_to_subset, [a[0], a[1], a[2], b[0], c[0]])
    with session_scope(engine) as s:
        a0 = [x.id for x in q.frame_with_boxes(s, a[0]).boxes]
        a1 = [x.id for x in q.frame_with_boxes(s, a[1]).boxes]
        b0 = [x.id for x in q.frame_with_boxes(s, b[0]).boxes]
    run_write(engine, q.accept_box, a0[0], annotator="x", expected_version=1)
    run_write(engine, q.edit_box, a0[1], annotator="x", expected_version=1, yaw=0.2)   # auto superseded + human
    run_write(engine, q.add_box, a[0], annotator="x", cx=30, cy=1, length=4, width=2, yaw=0)
    run_write(engine, q.mark_frame, a[0], "verified", annotator="x")
    run_write(engine, q.reject_box, a1[0], annotator="y", expected_version=1)           # a[1] in progress
    run_write(engine, q.accept_box, b0[0], annotator="y", expected_version=1)
    run_write(engine, q.mark_frame, b[0], "verified", annotator="y")
    run_write(engine, q.mark_frame, c[0], "skipped", annotator="y")
    run_write(engine, q.mark_frame, a[3], "flagged", annotator="y", note="LiDAR gap")
    run_write(engine, q.set_scene, [a[0], a[1]], "highway", annotator="x")
    run_write(engine, q.set_scene, [b[0]], "parking-lot", annotator="y")
    run_id = run_write(engine, lambda s: q.upsert_model_run(s, "net", kind="radar_detector").id)
    run_write(engine, q.replace_predictions, run_id, c[1], [auto_box(var_x=0.2, cov_xy=0.0, var_y=0.3)] * 2)
    return a, b, c


def test_progress_summary_on_a_hand_built_db(engine):
    _hand_built(engine)
    with session_scope(engine) as s:
        got = q.progress_summary(s)
        assert got == q.progress_summary(s, exact=True)
    expected = {
        "drives": 3, "frames": 9,
        # auto: 11 made, 1 superseded by its edit -> 10 live; human: the edit + the added box
        "boxes": {"auto": 10, "human": 2, "prediction": 2},
        # pending: a[1] 1 (one rejected), a[2] 2, a[3] 2 (flagged, undecided), b[1] 1, b[2] 1
        "review": {"pending": 7, "accepted": 2, "rejected": 1, "edited": 1, "added": 1},
        "verification": {"subset": 5, "verified": 2, "skipped": 1, "flagged": 1, "in_progress": 1,
                         "subset_verified": 2},
        "scenes": {"highway": 2, "local": 0, "crossing": 0, "parking-lot": 1, "other": 0},
    }
    assert got == expected
    with session_scope(engine) as s:
        verified_scenes = {r["scene"]: r["n"] for r in q.frame_state_counts(s) if r["verification"] == "verified"}
    assert verified_scenes == {"highway": 1, "parking-lot": 1}


def test_training_set_selection(engine):
    a, b, c = _hand_built(engine)

    def collect(labels, split, batch_size=512):
        with session_scope(engine) as s:
            return {f.id: sorted((bx.source, bx.review) for bx in boxes)
                    for f, boxes in q.training_set(s, labels, split, batch_size=batch_size)}

    verified = collect("verified", None)
    assert set(verified) == {a[0], b[0]}
    assert verified[a[0]] == [("auto", "accepted"), ("human", "added"), ("human", "edited")]
    assert verified[b[0]] == [("auto", "accepted")]
    auto_train = collect("auto", "train")
    assert set(auto_train) == {a[1], a[2]}                        # a[3] is flagged, a[0] verified
    assert auto_train[a[1]] == [("auto", "pending")]               # the rejected box is left out
    assert auto_train[a[2]] == [("auto", "pending"), ("auto", "pending")]
    both = collect("both", None)
    assert set(both) == set(verified) | set(collect("auto", None))
    assert both[a[0]] == verified[a[0]]
    assert c[0] in both and both[c[0]] == []                       # skipped frame, no boxes: still a frame
    assert collect("both", None, batch_size=2) == both             # paging does not change the result
    assert set(collect("verified", "val")) == {b[0]}
    with pytest.raises(ValueError, match="labels must be one of"):
        collect("gold", None)


def test_navigation_and_next_unverified(engine):
    a = add_drive(engine, "a", 4, 1)
    b = add_drive(engine, "b", 3, 0)
    order = [a[2], b[1], a[0], b[0]]
    run_write(engine, q.add_to_subset, order)
    with session_scope(engine) as s:
        assert q.next_unverified_frame(s).id == a[2]                  # first in subset order with pending boxes
        assert q.next_unverified_frame(s, after_frame_id=a[2]).id == a[0]   # b[1] has no pending boxes
        assert q.next_unverified_frame(s, after_frame_id=a[2], prefer_pending=False).id == b[1]
        assert q.next_unverified_frame(s, drive_id=q.get_drive(s, "b").id).id == b[1]
        # plain navigation: by (drive, index) across drives, and by subset order
        assert q.next_frame(s, a[3]).id == b[0] and q.prev_frame(s, b[0]).id == a[3]
        assert q.next_frame(s, b[2]) is None and q.prev_frame(s, a[0]) is None
        assert q.next_frame(s, a[2], subset_only=True).id == b[1]
        assert q.prev_frame(s, a[0], subset_only=True).id == b[1]
        assert [f.id for f in q.next_frames_of_drive(s, a[1], 5)] == [a[2], a[3]]
    # Finish the pending frames: then frames without pending boxes are served.
    for fid in (a[2], a[0]):
        run_write(engine, q.accept_all, fid, annotator="ann")
        run_write(engine, q.mark_frame, fid, "verified", annotator="ann")
    with session_scope(engine) as s:
        assert q.next_unverified_frame(s).id == b[1]
    # A frame leased to someone else is skipped for another annotator, not for the holder.
    run_write(engine, q.acquire_lease, b[1], annotator="bob")
    with session_scope(engine) as s:
        assert q.next_unverified_frame(s, annotator="alice").id == b[0]
        assert q.next_unverified_frame(s, annotator="bob").id == b[1]
    # A verified frame whose geometry moved is served again for a second look.
    with session_scope(engine) as s:
        drive_a = q.get_drive(s, "a").id
    assert run_write(engine, q.flag_geometry_changed, drive_a) == 2
    with session_scope(engine) as s:
        assert q.next_unverified_frame(s, annotator="alice").id == a[2]
    run_write(engine, q.mark_frame, a[2], "verified", annotator="alice")
    with session_scope(engine) as s:
        assert q.get_frame(s, a[2]).geometry_changed is False


def test_frame_with_boxes_and_iter_frames(engine):
    ids = add_drive(engine, "d", 7, 2)
    run_id = run_write(engine, lambda s: q.upsert_model_run(s, "net").id)
    run_write(engine, q.replace_predictions, run_id, ids[0], [auto_box(var_x=0.1, cov_xy=0.01, var_y=0.2,
                                                                     sigma_yaw=0.05)])
    with session_scope(engine) as s:
        fb = q.frame_with_boxes(s, ids[0])
        assert fb.frame.id == ids[0] and [b.source for b in fb.boxes] == ["auto", "auto"]
        preds = q.frame_with_boxes(s, ids[0], sources=("prediction",)).boxes
        assert len(preds) == 1 and preds[0].var_x == 0.1 and preds[0].review is None
        assert [f.id for f in q.iter_frames(s, batch_size=3)] == ids
        with pytest.raises(ValueError, match="unknown box source"):
            q.frame_with_boxes(s, ids[0], sources=("truth",))
        with pytest.raises(LookupError, match="no frame"):
            q.frame_with_boxes(s, 10**9)


def test_truth_lives_apart_from_labels(engine):
    [fid] = add_drive(engine, "sim", 1, 1)
    run_write(engine, eval_truth.replace_truth_boxes, fid, [
        dict(object_id=1, cx=12.0, cy=2.0, length=1.8, width=4.6, yaw=0.0, radar_visible=True, in_grid=True,
             lidar_points=120, category="car"),
        dict(object_id=2, cx=60.0, cy=2.0, length=4.6, width=1.8, yaw=0.0, radar_visible=False, in_grid=False)])
    run_write(engine, eval_truth.replace_truth_boxes, fid, [  # idempotent re-ingest
        dict(object_id=1, cx=12.0, cy=2.0, length=1.8, width=4.6, yaw=0.0, radar_visible=True, in_grid=True,
             lidar_points=120, category="car"),
        dict(object_id=2, cx=60.0, cy=2.0, length=4.6, width=1.8, yaw=0.0, radar_visible=False, in_grid=False)])
    with session_scope(engine) as s:
        truth = eval_truth.truth_for_frame(s, fid)
        assert len(truth) == 2
        assert truth[0].length == pytest.approx(4.6) and truth[0].width == pytest.approx(1.8)  # canonical form
        assert [t.object_id for t in eval_truth.truth_for_frame(s, fid, radar_visible_only=True)] == [1]
        assert len(q.frame_with_boxes(s, fid, sources=("auto", "human", "prediction")).boxes) == 1
        assert [len(b) for _, b in q.training_set(s, "both", None)] == [1]
        assert q.progress_summary(s)["boxes"] == {"auto": 1, "human": 0, "prediction": 0}
