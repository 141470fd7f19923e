"""`serve` on a database with nothing to review (issue 14, item 13): the terminal and the page say
what is missing and which command comes next, and the review buttons are disabled. A real
`radarlabel serve` process and a headless viser client (tests/wsclient.py)."""
from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from serve_fixtures import served
from wsclient import HeadlessClient

from db.engine import open_db
from detector.rerun_serve import free_port
from labeltool.synthetic import write_fixture

REVIEW_BUTTONS = ("Accept all", "Mark verified", "Apply scene", "Copy boxes of previous frame")
REVIEW_GROUPS = ("Verdict", "Go to", "History", "Finish")   # viser cannot disable a group: they are hidden


def _state(client: HeadlessClient, label: str, prop: str) -> bool:
    """The last value of a button's (or button group's) `prop` the page was sent."""
    uuid, state = None, None
    for batch in client.batches:
        for msg in batch.messages:
            kind = msg.get("type", "")
            if kind in ("GuiButtonMessage", "GuiButtonGroupMessage") and msg["props"].get("label") == label:
                uuid, state = msg["uuid"], bool(msg["props"].get(prop))
            elif kind == "GuiUpdateMessage" and msg.get("uuid") == uuid and prop in msg.get("updates", {}):
                state = bool(msg["updates"][prop])
    assert uuid is not None, f"no {label!r} control on the page"
    return bool(state)


def _review_locked(client: HeadlessClient) -> list[bool]:
    """Per review control: True when it cannot be used (button disabled, group hidden)."""
    return ([_state(client, b, "disabled") for b in REVIEW_BUTTONS]
            + [not _state(client, g, "visible") for g in REVIEW_GROUPS])


@contextmanager
def _serve_and_look(db: Path, tmp_path: Path, marker: str) -> Iterator[tuple[str, HeadlessClient]]:
    """A real `serve` on DB and a headless client that has seen MARKER; (serve's stderr, client).
    Leaving the block stops the server with SIGTERM and checks it exits cleanly."""
    port = free_port()
    with served(db, tmp_path, "--port", str(port), annotator="guard") as srv:
        assert srv.line.startswith("label tool:"), (srv.line, srv.stderr())
        client = HeadlessClient(f"http://127.0.0.1:{port}/")
        try:
            client.wait_for_text(marker, after=0.0, timeout=30)
            time.sleep(1.0)   # the disabling updates follow the controls' creation
            yield srv.stderr(), client
        finally:
            client.close()
        srv.proc.send_signal(signal.SIGTERM)
        assert srv.proc.wait(timeout=30) == 0


def test_serve_on_a_database_without_frames(tmp_path: Path) -> None:
    db = tmp_path / "empty.db"
    open_db(db, create=True).dispose()
    with _serve_and_look(db, tmp_path, "Nothing to review") as (err, client):
        assert "nothing to review: the database holds no frames" in err
        assert f"radarlabel build DRIVE --db {db}" in err
        assert client.wait_for_text("radarlabel sample", after=0.0)
        assert all(_review_locked(client)), _review_locked(client)


def test_serve_on_a_database_without_a_subset(tmp_path: Path) -> None:
    fx = write_fixture(tmp_path / "r.db", tmp_path / "data", n_frames=3, n_points=500, subset_every=0)
    with _serve_and_look(Path(fx.db_url), tmp_path, "Nothing to review") as (err, client):
        assert "none of the 3 frames is in the verification subset" in err
        assert f"radarlabel sample --db {fx.db_url}" in err
        assert all(_review_locked(client)), _review_locked(client)


def test_serve_with_a_subset_has_no_notice_and_live_buttons(tmp_path: Path) -> None:
    fx = write_fixture(tmp_path / "r.db", tmp_path / "data", n_frames=3, n_points=500)
    with _serve_and_look(Path(fx.db_url), tmp_path, "saved actions: 0") as (err, client):
        assert "nothing to review" not in err
        assert not any(b"Nothing to review" in b.payload for b in client.batches)
        assert not any(_review_locked(client)), _review_locked(client)
