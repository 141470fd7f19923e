"""Issue 14, defects 1-4, at the controller: undo of one's own consecutive edits, the refused undo
that stays on its stack and says who changed the box, one frame naming in messages and panel,
the first box selected inside the radar's field of view, and a frame's real scene state."""
# ruff: noqa: F811 - the tests take the imported `ctl` fixture as their argument
from __future__ import annotations

import math

import pytest
from labeltool_fixtures import *  # noqa: F403 - the fixtures
from labeltool_fixtures import make_controller
from sqlalchemy import select, update
from test_labeltool_controller import ctl, live, opened  # noqa: F401 - ctl is a fixture

from db.engine import run_write, session_scope
from db.models import Box, Drive, Frame
from labeltool import panels


def pending(s):
    return sorted((b for b in s.boxes if b.review == "pending"), key=lambda b: b.range_m)


def test_undo_and_redo_of_ones_own_consecutive_edits_of_a_box(ctl):
    """J, a new width, R, Z, Z: both edits were this reviewer's, so both undo (and redo)."""
    s = opened(ctl)
    s.select_step(1)
    auto = s.selected_box
    assert auto is not None and auto.source == "auto"
    assert s.edit(width=2.1).ok
    human = s.selected_box
    assert human.source == "human" and human.corrects_box_id == auto.id
    assert s.rotate90().ok
    r1, r2 = s.undo(), s.undo()
    assert r1.ok and r2.ok, (r1.message, r2.message)
    back = s.box(auto.id)
    assert back is not None and back.review == "pending" and back.width == pytest.approx(auto.width)
    assert not [b for b in live(ctl, s.frame.id) if b.source == "human"]
    r3, r4 = s.redo(), s.redo()
    assert r3.ok and r4.ok, (r3.message, r4.message)
    [now] = [b for b in s.boxes if b.source == "human"]
    assert now.width == pytest.approx(2.1)
    assert math.isclose(abs(math.cos(now.yaw - human.yaw)), 0.0, abs_tol=1e-6)   # turned by 90 deg again


def test_undo_of_a_scene_tag_and_a_mark_of_the_same_frame(project):
    """Both bump the frame's version: undoing the mark, then the tag, goes through."""
    c = make_controller(project, advance_after_finish=False)
    s = opened(c)
    assert s.set_scene("highway").ok and s.mark("skipped").ok
    r1, r2 = s.undo(), s.undo()
    assert r1.ok and r2.ok, (r1.message, r2.message)
    assert (s.frame.scene, s.frame.verification) == (None, "unverified")
    c.engine.dispose()


def test_a_refused_undo_stays_on_its_stack_and_names_who_changed_the_box(ctl):
    """ana rejects box A and edits box B; bob edits B after ana's lease ran out. ana's undo is
    refused with bob's name; a second undo is refused the same way and never undoes A's reject."""
    s = opened(ctl)
    a, b = pending(s)[:2]
    assert s.select(a.id).ok and s.reject().ok
    assert s.select(b.id).ok and s.edit(length=5.1).ok
    hid = s.selected
    ctl.clock.advance(ctl.config.lease_ttl_s + 1)
    bob = ctl.session("bob")
    assert bob.open_frame(s.frame.id).ok and bob.select(hid).ok and bob.edit(length=5.6).ok
    bob.close()
    for _ in range(2):
        r = s.undo()
        assert not r.ok and "bob" in r.message and "someone else" not in r.message, r.message
        assert [e.label for e in s.history.undo] == ["reject", "edit"]
    assert s.box(a.id).review == "rejected"


def test_a_conflict_with_oneself_in_another_window_says_the_frame_changed_elsewhere(ctl):
    s1 = opened(ctl)
    b = pending(s1)[0]
    assert s1.select(b.id).ok and s1.edit(length=5.1).ok
    s2 = ctl.session("ana")                                   # the same annotator in a second window
    assert s2.open_frame(s1.frame.id).ok and s2.select(s1.selected).ok and s2.edit(length=5.4).ok
    r = s1.undo()
    assert not r.ok and "someone else" not in r.message and "elsewhere" in r.message, r.message
    assert len(s1.history.undo) == 1


def second_drive_frame(c):
    """A frame whose database id differs from its index (the first frame of the second drive)."""
    with session_scope(c.engine) as db:
        d = db.scalars(select(Drive).order_by(Drive.id)).all()[1]
        f = db.scalar(select(Frame).where(Frame.drive_id == d.id).order_by(Frame.index).limit(1))
        assert f.id != f.index
        return f.id, f"frame {f.index} of {d.name}"


def test_messages_name_a_frame_as_the_panel_does(ctl):
    fid, name = second_drive_frame(ctl)
    s = ctl.session("ana")
    assert s.open_frame(fid).message == name
    r = s.mark("verified")                                    # V with boxes pending
    assert not r.ok and f"{name} still has" in r.message, r.message
    f = s.frame
    assert f"**{f.drive_name}** · frame {f.index}" in panels.frame_text(s)
    bob = ctl.session("bob")                                  # the lease note names it the same way
    r = bob.open_frame(fid)
    assert bob.read_only and name in bob.lease_note and f"frame {fid} " not in bob.lease_note, bob.lease_note


def test_the_first_box_selected_lies_inside_the_radars_field_of_view(ctl):
    """The nearest pending box moved behind the sensor (x = -0.61 m, azimuth 97 deg): the first
    selection is the nearest pending box in view; the one behind comes after those."""
    s = opened(ctl)
    near = pending(s)[0]
    run_write(ctl.engine, lambda db: db.execute(update(Box).where(Box.id == near.id).values(cx=-0.61, cy=5.0)))
    s.reload()
    assert pending(s)[0].id == near.id                       # still the nearest, now behind the sensor
    s.select_first_pending()
    in_view = [b for b in pending(s) if b.id != near.id]     # the fixture's boxes all lie in view
    assert s.selected == in_view[0].id
    for b in in_view:
        assert s.select(b.id).ok and s.accept().ok
    s.select_first_pending()
    assert s.selected == near.id                             # the fall-back once the others are done
    s.select(None)
    assert s.select_step(1).ok and s.selected == near.id     # J: pending first, then in view


def test_an_untagged_frame_reads_untagged_and_can_be_untagged_again(ctl):
    s = opened(ctl)
    assert s.frame.scene is None and "scene **untagged**" in panels.frame_text(s)
    assert s.set_scene("highway").ok and s.frame.scene == "highway"
    r = s.set_scene(None)
    assert r.ok and r.message == "scene untagged" and s.frame.scene is None
    assert "scene **untagged**" in panels.frame_text(s)
