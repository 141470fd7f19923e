"""Issue 14, rough edges 8, 11 and 12 in headless Chromium, against the label tool served in this
process (labeltool.app.LabelApp on real viser), so the tests can read the client's camera too:

- Enter leaves a number field after the edit and Escape leaves one, the box stays selected and
  the hotkeys work again;
- the top-down view fits the area left of the side panel, a folder keeps its state when the panel
  is collapsed and opened again, and "?" shows the hotkey table;
- N / P follow the chosen order (subset or time), which the panel names with the frame's place in it.
"""
# ruff: noqa: F811 - the tests take the imported `browser` fixture as their argument
from __future__ import annotations

import math
from contextlib import contextmanager

import pytest
from labeltool_fixtures import *  # noqa: F403 - the fixtures
from sqlalchemy import select, update
from test_labeltool_browser import browser, first_frame, frame_boxes, free_port, open_page, until  # noqa: F401

from db import queries as q
from db.engine import open_db, run_write, session_scope
from db.models import Drive, Frame
from labeltool import panels
from labeltool.app import LabelApp
from radar.grid import X_MAX, Y_HALF

pytestmark = pytest.mark.parametrize("project_template", ["sqlite"], indirect=True)


@contextmanager
def app_page(browser, db, width: int = 960, height: int = 640):
    """(app, page, the page's ClientUI): the label tool in this process, one page open on it."""
    app = LabelApp(open_db(db), port=free_port(), annotator="ana")
    page = browser.new_page(viewport={"width": width, "height": height})
    try:
        page.set_default_timeout(20_000)
        page.goto(f"http://127.0.0.1:{app.port}/")
        page.get_by_text("saved actions: 0").wait_for(timeout=30_000)
        [ui] = until(lambda: list(app.clients.values()))
        yield app, page, ui
    finally:
        page.close()
        app.stop()


def saved(page, n: int) -> None:
    page.get_by_text(f"saved actions: {n}").wait_for(timeout=15_000)


def shows(page, text: str, exact: bool = False) -> None:
    page.get_by_text(text, exact=exact).first.wait_for(state="visible")


def focused_tag(page) -> str:
    return page.evaluate("document.activeElement ? document.activeElement.tagName : ''")


def _pixel(ui, x: float, y: float) -> tuple[float, float]:
    """Where the ground point (x, y) lies on the canvas, from the camera the browser reported:
    straight down, forward (+x) up, left (+y) left."""
    cam = ui.client.camera
    px, py, h = cam.position
    m_per_px = 2 * h * math.tan(cam.fov / 2) / cam.image_height
    return cam.image_width / 2 - (y - py) / m_per_px, cam.image_height / 2 - (x - px) / m_per_px


def test_the_view_clears_the_panel_folders_keep_their_state_and_question_mark_shows_the_hotkeys(
        browser, project, tmp_path):
    with app_page(browser, project, 1280, 800) as (_app, page, ui):
        panel = page.locator("[data-dock-group]").first.bounding_box()
        until(lambda: _pixel(ui, X_MAX, -Y_HALF)[0] <= panel["x"], timeout=10)   # the fit may follow the load
        (left, top), (right, bottom) = _pixel(ui, X_MAX, Y_HALF), _pixel(ui, 0.0, -Y_HALF)
        assert 0 <= left < right <= panel["x"] and 0 <= top < bottom <= ui.client.camera.image_height
        assert right - left > 0.9 * panel["x"]       # and it uses that area
        page.screenshot(path=tmp_path / "layout.png")

        page.get_by_text("Predictions", exact=True).click()       # open a folder closed by default
        show = page.get_by_text("Show predictions", exact=True)
        show.wait_for(state="visible")
        page.get_by_label("Minimize panel").click()
        show.wait_for(state="hidden")
        page.get_by_label("Expand panel").click()
        page.get_by_text("Box", exact=True).first.wait_for(state="visible")
        until(lambda: show.is_visible(), timeout=5)               # still open

        assert page.get_by_text("Press ? for the hotkeys", exact=False).is_visible()
        table = page.get_by_role("dialog", name="Hotkeys")
        assert not table.is_visible()
        page.keyboard.press("?")
        table.get_by_text("Mark verified", exact=True).wait_for(state="visible", timeout=5_000)
        page.screenshot(path=tmp_path / "hotkeys.png")
        page.keyboard.press("Escape")
        table.wait_for(state="hidden", timeout=5_000)


def test_leaving_a_field_with_enter_or_escape_and_n_in_subset_or_time_order(browser, project):
    """Item 8: Enter and Escape leave a number field, the box stays selected, the hotkeys work
    again. Item 12: N / P follow the chosen order, and the panel names it and the frame's place."""
    eng = open_db(project)
    fid = first_frame(eng)
    with session_scope(eng) as s:
        d0 = s.scalar(select(Drive.id).where(Drive.name == "drive-00"))
        order = dict(s.execute(select(Frame.index, Frame.subset_order).where(Frame.drive_id == d0)).all())
        n_subset = len(s.scalars(select(Frame.id).where(Frame.in_subset.is_(True))).all())
    # the subset's second frame is frame 5 of drive-00, as a seeded shuffle would have it
    swap = {1: order[5], 5: order[1]}

    def reorder(s) -> None:
        for i in swap:
            s.execute(update(Frame).where(Frame.drive_id == d0, Frame.index == i).values(subset_order=-i))
        for i, o in swap.items():
            s.execute(update(Frame).where(Frame.drive_id == d0, Frame.index == i).values(subset_order=o))
    run_write(eng, reorder)
    with app_page(browser, project) as (_app, page, ui):
        first = ui.session.selected
        page.get_by_label("Width (m)").fill("2.2")
        page.keyboard.press("Enter")                  # commits the edit and leaves the field
        until(lambda: focused_tag(page) != "INPUT", timeout=5)
        saved(page, 1)
        [human] = [b for b in frame_boxes(eng, fid) if b.source == "human"]
        assert human.corrects_box_id == first and human.width == pytest.approx(2.2)
        assert ui.session.selected == human.id       # the edited box is still the selection
        page.keyboard.press("j")                      # a hotkey works at once: the next box
        nxt = until(lambda: ui.session.selected if ui.session.selected != human.id else None)
        page.get_by_label("Length (m)").fill("4.9")
        page.keyboard.press("Escape")                 # leaves the field too
        until(lambda: focused_tag(page) != "INPUT", timeout=5)
        saved(page, 2)                                # the typed length is kept
        [edited] = [b for b in frame_boxes(eng, fid) if b.corrects_box_id == nxt]
        assert edited.length == pytest.approx(4.9) and ui.session.selected == edited.id
        page.keyboard.press("j")                      # and the hotkeys work again
        until(lambda: ui.session.selected not in (nxt, edited.id))
        shows(page, f"1 of {n_subset} in the subset")   # frame 0 of drive-00 is still open
        shows(page, "subset order", exact=True)
        page.keyboard.press("n")
        shows(page, "frame 5 of drive-00")
        shows(page, f"2 of {n_subset} in the subset")
        page.keyboard.press("Shift+N")                # now in time
        shows(page, "time order", exact=True)
        shows(page, "6 of 8 in drive-00 by time")
        assert page.get_by_label("N / P order").input_value() == "time"
        page.keyboard.press("n")
        shows(page, "frame 6 of drive-00")
        shows(page, "7 of 8 in drive-00 by time")
        page.keyboard.press("p")
        page.keyboard.press("p")
        shows(page, "frame 4 of drive-00")
    eng.dispose()


def test_a_frame_outside_the_subset_walks_time_and_says_why(project):
    """No browser: the order text of a frame outside the subset, and frame_place's counts."""
    eng = open_db(project)
    with session_scope(eng) as s:
        d0 = s.scalar(select(Drive.id).where(Drive.name == "drive-00"))
        fid = s.scalar(select(Frame.id).where(Frame.drive_id == d0, Frame.index == 3))
    run_write(eng, lambda s: s.execute(update(Frame).where(Frame.id == fid).values(in_subset=False,
                                                                                   subset_order=None)))
    with session_scope(eng) as s:
        assert q.frame_place(s, fid, subset_only=True) is None
        assert q.frame_place(s, fid) == (4, 8)
    sess = make_controller(project).session("ana")  # noqa: F405 - from labeltool_fixtures
    sess.open_frame(fid)
    assert sess.active_order == "time"
    assert panels.order_text(sess) == ("N / P: **time order** (this frame is not in the subset) · "
                                       "4 of 8 in drive-00 by time · Shift+N: subset order")
    assert sess.step_frame(1).ok and sess.frame.index == 4     # the next frame in time
    assert panels.order_text(sess).startswith("N / P: **subset order** · ")
    eng.dispose()
