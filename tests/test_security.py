"""`radarlabel serve` security (docs/security.md), on a real server in a subprocess with real HTTP,
websocket and browser clients:

- a non-loopback --host needs --public, and --token needs --public (one-line errors);
- with --public every HTTP request and websocket upgrade without the token is refused (401, 403
  for a wrong one, 403 for a websocket from another origin) and logged; with the token the page
  loads, the websocket connects and the viser client gets its scene, and actions are recorded
  under the annotator's name;
- the token in the URL is traded for an HttpOnly SameSite=Strict cookie (in Chromium too);
- no path, however encoded, reaches a file outside viser's client build: 404 through the proxy
  and directly from viser.
"""
from __future__ import annotations

import re
import socket

import pytest
import viser
from playwright.sync_api import sync_playwright
from serve_fixtures import served
from sqlalchemy import select
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect
from wsclient import HeadlessClient

from db.engine import open_db, session_scope
from db.models import Annotator, AuditLog
from detector.rerun_serve import free_port
from labeltool.synthetic import write_fixture
from radarlabel.cli import main

CHROMIUM = "/usr/bin/chromium"
TOKEN = "test-token-" + "k3Yq9_x-Lm2.w~Zr"
TRAVERSALS = ["/../../etc/passwd", "/%2e%2e/%2e%2e/etc/passwd", "/..%2f..%2f..%2fetc%2fpasswd",
              "/%2E%2E%5C%2E%2E%5Cetc%5Cpasswd", "/..\\..\\etc\\passwd", "//etc/passwd",
              "/index.html/../../../../etc/passwd", "/%252e%252e/%252e%252e/etc/passwd", "/etc/passwd",
              "/../../../../../../proc/self/environ", "/./.././../etc/passwd"]


def raw_get(port: int, target: str, headers: dict[str, str] | None = None, method: str = "GET"):
    """Send the request target byte for byte (no client-side normalisation); (status, headers, body)."""
    head = f"{method} {target} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n"
    head += "".join(f"{k}: {v}\r\n" for k, v in (headers or {}).items())
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall((head + "\r\n").encode("latin-1"))
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    top, _, body = data.partition(b"\r\n\r\n")
    lines = top.decode("latin-1").split("\r\n")
    hdrs: dict[str, list[str]] = {}
    for line in lines[1:]:
        k, _, v = line.partition(":")
        hdrs.setdefault(k.strip().lower(), []).append(v.strip())
    return int(lines[0].split(" ")[1]), hdrs, body


@pytest.fixture(scope="module")
def review_db(tmp_path_factory):
    root = tmp_path_factory.mktemp("security")
    return write_fixture(root / "r.db", root / "data", n_frames=3, n_points=800).db_url


@pytest.fixture(scope="module")
def public_server(review_db, tmp_path_factory):
    """One --public server for the module (token from $RADARLABEL_TOKEN); (url, port, internal port, stderr)."""
    port = free_port()
    with served(review_db, tmp_path_factory.mktemp("public"), "--public", "--host", "127.0.0.1", "--port",
                str(port), env={"RADARLABEL_TOKEN": TOKEN}) as srv:
        m = re.search(r"viser itself on 127\.0\.0\.1:(\d+)", srv.stderr())
        assert m, srv.stderr()
        yield srv.url, port, int(m.group(1)), srv.err
        assert srv.proc.poll() is None, "the server died during the tests"


def test_bad_serve_options_are_one_clear_line(review_db, capsys, monkeypatch):
    port = str(free_port())
    cases = [(["--host", "0.0.0.0"], "needs --public"),
             (["--host", "192.0.2.7"], "not a loopback address"),
             (["--token", "abcdefghijklmnopqrstuvwxyz"], "--token only applies with --public"),
             (["--public", "--token", "short"], "16 to 256 characters"),
             (["--public", "--token", "has space in it, and; more"], "may only hold")]
    for extra, message in cases:
        assert main(["serve", "--db", review_db, "--port", port, *extra]) == 1
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err, (extra, err)
    monkeypatch.setenv("RADARLABEL_TOKEN", "bad token")
    assert main(["serve", "--db", review_db, "--port", port, "--public"]) == 1
    err = capsys.readouterr().err.strip()
    assert "$RADARLABEL_TOKEN" in err and "\n" not in err


def test_http_needs_the_token_and_trades_it_for_a_cookie(public_server):
    url, port, _internal, err = public_server
    assert url == f"http://127.0.0.1:{port}/?token={TOKEN}"
    status, _h, body = raw_get(port, "/")
    assert status == 401 and b"access token" in body and b"<html" not in body.lower()
    assert raw_get(port, "/?token=" + TOKEN[:-1] + "x")[0] == 403
    assert raw_get(port, "/", {"Cookie": f"radarlabel_token_{port}=wrong-but-long-enough-token"})[0] == 403
    assert raw_get(port, "/", {"Cookie": f"radarlabel_token_{port + 1}={TOKEN}"})[0] == 401  # another server's
    assert raw_get(port, "/", method="POST")[0] == 401
    # the token in the query: a redirect to the same URL without it, with the cookie
    status, h, body = raw_get(port, f"/?token={TOKEN}&lang=en")
    assert status == 303 and h["location"] == ["/?lang=en"] and body == b""
    [cookie] = h["set-cookie"]
    attrs = [a.strip() for a in cookie.split(";")]
    assert attrs[0] == f"radarlabel_token_{port}={TOKEN}" and "HttpOnly" in attrs and "SameSite=Strict" in attrs
    # with the cookie: viser's page
    status, h, body = raw_get(port, "/", {"Cookie": f"other=1; radarlabel_token_{port}={TOKEN}"})
    assert status == 200 and body.lstrip().lower().startswith(b"<!doctype html") and b"Viser" in body
    assert raw_get(port, "/", {"Cookie": f"radarlabel_token_{port}={TOKEN}"}, method="POST")[0] == 405
    log = err.read_text()
    assert "auth: refused GET / from 127.0.0.1: no access token (401)" in log
    assert "auth: refused GET / from 127.0.0.1: wrong access token (403)" in log
    assert "auth: refused POST / from 127.0.0.1: no access token (401)" in log
    assert TOKEN not in log  # refusals never log the token (nor the query string)


def test_websocket_needs_the_token_and_then_gets_the_scene(public_server, review_db):
    url, port, _internal, err = public_server
    proto = [f"viser-v{viser.__version__}"]
    ws_url = f"ws://127.0.0.1:{port}/"
    for headers, status in [(None, 401), ({"Cookie": f"radarlabel_token_{port}=not-the-token-at-all"}, 403),
                            ({"Cookie": f"radarlabel_token_{port}={TOKEN}", "Origin": "http://evil.example"}, 403),
                            ({"Cookie": f"radarlabel_token_{port}={TOKEN}", "Origin": "null"}, 403)]:
        with pytest.raises(InvalidStatus) as exc:
            connect(ws_url, subprotocols=proto, additional_headers=headers, open_timeout=10)
        assert exc.value.response.status_code == status
    with pytest.raises(InvalidStatus) as exc:
        connect(ws_url + "?token=nope-nope-nope-nope", subprotocols=proto, open_timeout=10)
    assert exc.value.response.status_code == 403
    assert "websocket from another origin (http://evil.example)" in err.read_text()

    # the cookie alone (what the browser sends on its websocket): the server speaks
    with connect(ws_url, subprotocols=proto, open_timeout=10, max_size=None,
                 additional_headers={"Cookie": f"radarlabel_token_{port}={TOKEN}",
                                     "Origin": f"http://127.0.0.1:{port}"}) as ws:
        assert isinstance(ws.recv(timeout=20), bytes)

    # the printed URL (token in the query): a whole viser session, scene and panel
    client = HeadlessClient(url)
    try:
        client.wait_for_text("saved actions: 0", after=0.0, timeout=30)
        kinds = {m.get("type", "") for b in client.batches for m in b.messages}
        assert {"GuiButtonMessage", "RegisterCommandMessage"} <= kinds
        assert any("PointCloud" in k for k in kinds) and any("Image" in k for k in kinds), sorted(kinds)
        t0 = client.trigger("Accept all")
        client.wait_for_text("accepted 3 box(es)", after=t0, timeout=15)
    finally:
        client.close()
    # the action is recorded under the annotator's name
    eng = open_db(review_db)
    try:
        with session_scope(eng) as s:
            rows = s.execute(select(Annotator.name, AuditLog.action)
                             .join(Annotator, Annotator.id == AuditLog.annotator_id)).all()
        assert ("ana", "accept_all") in rows and {r[0] for r in rows} == {"ana"}
    finally:
        eng.dispose()


@pytest.mark.parametrize("via", ["proxy", "viser"])
def test_no_path_reaches_a_file_outside_the_client_build(public_server, via):
    _url, port, internal, _err = public_server
    target_port, headers = (port, {"Cookie": f"radarlabel_token_{port}={TOKEN}"}) if via == "proxy" else (internal, {})
    assert raw_get(target_port, "/", headers)[0] == 200
    for target in TRAVERSALS:
        status, _h, body = raw_get(target_port, target, headers)
        assert status == 404, (via, target, status)
        assert b"root:" not in body and b"PATH=" not in body
    if via == "proxy":  # and without the cookie nothing is even looked up
        assert all(raw_get(port, t)[0] == 401 for t in TRAVERSALS[:3])


def test_browser_opens_the_printed_url_and_keeps_the_token_out_of_the_page(public_server):
    url, port, _internal, _err = public_server
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu",
                                                                    "--disable-background-networking"])
        try:
            ctx = browser.new_context(viewport={"width": 960, "height": 640})
            page = ctx.new_page()
            page.goto(url)
            page.get_by_text("saved actions:").wait_for(timeout=45_000)  # the websocket is up: the panel is drawn
            assert page.url == f"http://127.0.0.1:{port}/"                 # the token left the address bar
            assert page.evaluate("document.cookie") == ""                   # and the page's scripts cannot read it
            [c] = ctx.cookies()
            assert (c["name"], c["value"], c["httpOnly"], c["sameSite"]) == (f"radarlabel_token_{port}", TOKEN,
                                                                            True, "Strict")
            other = browser.new_context()                                   # a browser without the token
            resp = other.new_page().goto(f"http://127.0.0.1:{port}/")
            assert resp.status == 401
            other.close()
            ctx.close()
        finally:
            browser.close()

