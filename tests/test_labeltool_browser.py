"""End to end: `radarlabel serve` in a subprocess, driven from headless Chromium (Debian's
/usr/bin/chromium through Playwright; no browser is downloaded). Each step is checked in the DB.

- the review flow: accept hotkey, `Accept all`, a length typed into its number field,
  `Mark verified`, then Ctrl-C stops the server cleanly and gives the lease back;
- two browsers editing the same box: the second write is refused with a notification;
- kill -9 of the server mid-review: every action the page acknowledged is in the DB;
- the predictions layer: Shift+B shows it, B selects a prediction, T adopts it as a label.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
from labeltool_fixtures import *  # noqa: F403
from playwright.sync_api import sync_playwright
from sqlalchemy import func, select

from db import queries as q
from db.engine import open_db, run_write, session_scope
from db.models import Annotator, AuditLog, Box, Frame

RADARLABEL = str(Path(sys.executable).with_name("radarlabel"))
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def served(db, annotator: str = "ana"):
    port = free_port()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([RADARLABEL, "serve", "--db", str(db), "--port", str(port), "--annotator", annotator],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        assert f"http://127.0.0.1:{port}/" in line, (line, proc.stderr.read() if proc.poll() is not None else "")
        yield proc, f"http://127.0.0.1:{port}/"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def open_page(browser, url):
    page = browser.new_page(viewport={"width": 960, "height": 640})
    page.goto(url)
    page.get_by_role("button", name="Accept all", exact=True).wait_for(timeout=30_000)
    page.get_by_role("button", name="Mark verified", exact=True).wait_for(timeout=5_000)
    page.get_by_text("saved actions: 0").wait_for(timeout=30_000)
    return page


def until(fn, timeout: float = 15.0):
    t0 = time.monotonic()
    while True:
        v = fn()
        if v:
            return v
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"condition not met within {timeout} s (last value {v!r})")
        time.sleep(0.1)


def frame_boxes(eng, fid):
    with session_scope(eng) as s:
        return q.frame_with_boxes(s, fid).boxes


def frame_state(eng, fid):
    with session_scope(eng) as s:   # a new read transaction each time: it sees the latest commit
        return s.get(Frame, fid).verification


def first_frame(eng):
    with session_scope(eng) as s:
        return q.next_unverified_frame(s).id


def test_review_flow_in_the_browser(browser, project):
    eng = open_db(project)
    fid = first_frame(eng)
    with served(project) as (proc, url):
        page = open_page(browser, url)
        # the accept hotkey accepts the selected (nearest pending) box
        page.keyboard.press("y")
        until(lambda: sum(b.review == "accepted" for b in frame_boxes(eng, fid)) == 1)
        assert sum(b.review == "pending" for b in frame_boxes(eng, fid)) == 2
        page.get_by_role("button", name="Accept all", exact=True).click()
        until(lambda: all(b.review == "accepted" for b in frame_boxes(eng, fid)))
        # type a length into the selected box's number field
        field = page.get_by_label("Length (m)")
        field.fill("5.25")
        corr = until(lambda: [b for b in frame_boxes(eng, fid) if b.source == "human"])
        assert len(corr) == 1 and corr[0].length == pytest.approx(5.25) and corr[0].corrects_box_id is not None
        page.get_by_role("button", name="Mark verified", exact=True).click()
        until(lambda: frame_state(eng, fid) == "verified")
        with session_scope(eng) as s:
            assert s.get(Annotator, s.get(Frame, fid).verified_by_id).name == "ana"
        page.close()
        proc.send_signal(signal.SIGINT)              # Ctrl-C: a clean stop
        assert proc.wait(20) == 0
    with session_scope(eng) as s:
        assert s.scalar(select(func.count()).select_from(Frame).where(Frame.lease_annotator_id.is_not(None))) == 0
        acts = [a.action for a in s.scalars(select(AuditLog).order_by(AuditLog.id))]
    assert acts == ["accept_box", "accept_all", "edit_box", "mark_frame"]
    eng.dispose()


def test_a_frame_is_verified_with_the_keyboard_alone(browser, project):
    """What a new user does in `make demo`: no mouse at all. J/K walk the boxes, Y accepts, X
    rejects, G accepts the rest, V marks verified, U moves on to the next unverified frame."""
    eng = open_db(project)
    fid = first_frame(eng)
    with served(project) as (proc, url):
        page = open_page(browser, url)
        page.keyboard.press("j")                 # next box
        page.keyboard.press("x")                 # reject it
        until(lambda: sum(b.review == "rejected" for b in frame_boxes(eng, fid)) == 1)
        page.keyboard.press("g")                 # accept all remaining
        until(lambda: all(b.review in ("accepted", "rejected") for b in frame_boxes(eng, fid)))
        page.keyboard.press("v")                 # mark verified
        until(lambda: frame_state(eng, fid) == "verified")
        page.keyboard.press("u")                 # the next unverified frame of the subset
        nxt = until(lambda: first_frame(eng) != fid and page.get_by_text("saved actions: 3").count() > 0)
        assert nxt
        page.close()
    with session_scope(eng) as s:
        acts = [a.action for a in s.scalars(select(AuditLog).order_by(AuditLog.id))]
    assert acts[:3] == ["reject_box", "accept_all", "mark_frame"]
    reviews = sorted(b.review for b in frame_boxes(eng, fid))
    assert reviews.count("rejected") == 1 and reviews.count("accepted") == len(reviews) - 1
    eng.dispose()


def test_two_browsers_editing_one_box(browser, project):
    eng = open_db(project)
    fid = first_frame(eng)
    with served(project) as (_proc, url):
        p1, p2 = open_page(browser, url), open_page(browser, url)
        p1.get_by_label("Length (m)").fill("5")
        corr = until(lambda: [b for b in frame_boxes(eng, fid) if b.source == "human"])
        p2.get_by_label("Length (m)").fill("6")
        p2.get_by_text("changed since you read it").first.wait_for(timeout=15_000)
        p2.get_by_text("Refused", exact=True).first.wait_for(timeout=5_000)
        time.sleep(0.5)
        human = [b for b in frame_boxes(eng, fid) if b.source == "human"]
        assert [b.id for b in human] == [corr[0].id] and human[0].length == pytest.approx(5.0)
        p1.close()
        p2.close()
    eng.dispose()


def test_kill_9_keeps_every_acknowledged_action(browser, project):
    eng = open_db(project)
    fid = first_frame(eng)
    with served(project) as (proc, url):
        page = open_page(browser, url)
        for n, key in enumerate(["y", "x", "g", "v"], start=1):
            page.keyboard.press(key)
            page.get_by_text(f"saved actions: {n}").wait_for(timeout=15_000)   # acknowledged on screen
        page.keyboard.press("y")                   # one more, possibly not acknowledged before the kill
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        page.close()
    with session_scope(eng) as s:
        if eng.dialect.name == "sqlite":  # the file survived the kill intact (PostgreSQL ran on untouched)
            assert s.connection().exec_driver_sql("PRAGMA integrity_check").scalar() == "ok"
        acts = [a.action for a in s.scalars(select(AuditLog).where(AuditLog.frame_id == fid).order_by(AuditLog.id))]
        assert acts == ["accept_box", "reject_box", "accept_all", "mark_frame"]
        f = s.get(Frame, fid)
        assert f.verification == "verified"
        reviews = sorted(b.review for b in s.scalars(select(Box).where(Box.frame_id == fid)))
        assert reviews == ["accepted", "accepted", "rejected"]
    eng.dispose()


def test_adopt_a_prediction_with_the_hotkeys(browser, project):
    eng = open_db(project)
    fid = first_frame(eng)

    def predict(s):
        run = q.upsert_model_run(s, "net-browser", kind="radar_detector")
        q.replace_predictions(s, run.id, fid, [
            dict(cx=33.0, cy=20.0, length=4.4, width=1.9, yaw=0.2, score=0.8, var_x=0.2, cov_xy=0.05, var_y=0.3),
            dict(cx=30.0, cy=-20.0, length=4.6, width=1.8, yaw=-0.4, score=0.6, var_x=0.1, cov_xy=0.0, var_y=0.1)])
        return [b.id for b in q.frame_with_boxes(s, fid, ("prediction",)).boxes]

    pids = run_write(eng, predict)
    with served(project) as (_proc, url):
        page = open_page(browser, url)
        page.get_by_text("Predictions", exact=True).click()     # open the folder (collapsed by default)
        page.keyboard.press("Shift+B")                          # show the layer
        page.get_by_text("2 predictions: 0 TP, 2 FP, 3 FN").wait_for(timeout=15_000)
        page.keyboard.press("b")                                # the highest score first
        page.get_by_text("score 0.80").first.wait_for(timeout=15_000)
        page.keyboard.press("t")                                # adopt it
        page.get_by_text("saved actions: 1").wait_for(timeout=15_000)
        [new] = until(lambda: [b for b in frame_boxes(eng, fid) if b.source == "human"])
        assert (new.derived_from_box_id, new.review, new.cx) == (pids[0], "added", pytest.approx(33.0))
        page.get_by_text("1 TP, 1 FP, 3 FN").wait_for(timeout=15_000)
        page.close()
    with session_scope(eng) as s:
        acts = [a.action for a in s.scalars(select(AuditLog).where(AuditLog.frame_id == fid))]
    assert acts == ["adopt_prediction"]
    eng.dispose()
