"""Issue 14, defects 1, 3 and 4 in headless Chromium (the fixtures of tests/test_labeltool_browser):
J, a typed width, R, Z, Z undoes both of the reviewer's own edits; the box selected on opening
lies inside the radar's field of view; the Scene dropdown shows "untagged" on an untagged frame."""
# ruff: noqa: F811 - the tests take the imported `browser` fixture as their argument
from __future__ import annotations

import pytest
from labeltool_fixtures import *  # noqa: F403 - the fixtures
from sqlalchemy import update
from test_labeltool_browser import browser, first_frame, frame_boxes, open_page, served, until  # noqa: F401

from db.engine import open_db, run_write
from db.models import Box

# What the browser shows does not depend on the backend (tests/test_labeltool_defects.py runs the
# same actions on SQLite and PostgreSQL): the browser tests run on SQLite only, to keep the suite short.
pytestmark = pytest.mark.parametrize("project_template", ["sqlite"], indirect=True)


def saved(page, n: int) -> None:
    page.get_by_text(f"saved actions: {n}").wait_for(timeout=15_000)   # acknowledged on screen


def test_undo_of_ones_own_width_edit_and_rotation(browser, project, tmp_path):
    eng = open_db(project)
    fid = first_frame(eng)
    auto = sorted(frame_boxes(eng, fid), key=lambda b: b.cx ** 2 + b.cy ** 2)[1]
    with served(project) as (_proc, url):
        page = open_page(browser, url)
        page.keyboard.press("j")                               # the second nearest pending box
        page.get_by_text(f"Box {auto.id}", exact=True).wait_for(timeout=15_000)
        page.get_by_label("Width (m)").fill("2.2")
        saved(page, 1)
        page.evaluate("document.activeElement.blur()")     # out of the field: the hotkeys work again
        [human] = [b for b in frame_boxes(eng, fid) if b.source == "human"]
        assert human.corrects_box_id == auto.id
        for n, key in enumerate("rzz", start=2):
            page.keyboard.press(key)
            saved(page, n)
        page.screenshot(path=tmp_path / "undo.png")
        assert page.get_by_text("Refused", exact=True).count() == 0
        boxes = frame_boxes(eng, fid)
        assert not [b for b in boxes if b.source == "human"]
        back = next(b for b in boxes if b.id == auto.id)
        assert back.review == "pending" and back.width == pytest.approx(auto.width)
        page.close()
    eng.dispose()


def test_the_box_selected_on_opening_lies_in_the_radars_view(browser, project, tmp_path):
    """The nearest pending box moved behind the sensor (x = -0.61 m, azimuth 97 deg): Y accepts
    the nearest one in view instead."""
    eng = open_db(project)
    fid = first_frame(eng)
    by_range = sorted(frame_boxes(eng, fid), key=lambda b: b.cx ** 2 + b.cy ** 2)
    behind, first_in_view = by_range[0].id, by_range[1].id
    run_write(eng, lambda s: s.execute(update(Box).where(Box.id == behind).values(cx=-0.61, cy=5.0)))
    with served(project) as (_proc, url):
        page = open_page(browser, url)
        page.keyboard.press("y")
        saved(page, 1)
        page.screenshot(path=tmp_path / "first-box.png")
        page.close()
    accepted = [b.id for b in frame_boxes(eng, fid) if b.review == "accepted"]
    assert accepted == [first_in_view]
    eng.dispose()


def test_the_scene_dropdown_shows_an_untagged_frame_as_untagged(browser, project, tmp_path):
    with served(project) as (_proc, url):
        page = open_page(browser, url)
        page.get_by_text("untagged", exact=True).first.wait_for(timeout=15_000)   # the status line says so
        scene = page.get_by_label("Scene", exact=True)
        until(lambda: scene.input_value() == "untagged", timeout=10)
        scene.scroll_into_view_if_needed()
        page.screenshot(path=tmp_path / "scene.png")
        page.keyboard.press("1")                                  # the hotkey for the first scene
        saved(page, 1)
        until(lambda: scene.input_value() == "highway", timeout=10)
        page.close()
