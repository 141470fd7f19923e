"""`radarlabel serve` on loopback (the default, no token) refuses cross-site websockets and DNS
rebinding (issue 14, item 15; docs/security.md), on a real server in a subprocess:

- a websocket upgrade from another origin (another site, another local port, `Origin: null`) gets
  403 and is logged; one from the printed URL's own origin, or from a headless client that sends
  no Origin, gets the viser scene;
- a request whose Host header names another server gets 403, the page and the websocket alike
  (a rebound name has a matching Origin, so only the Host check stops it);
- in headless Chromium the printed URL opens the label tool in one step, and a page served from
  another local port cannot open a websocket to it.
"""
from __future__ import annotations

import http.server
import socket
import threading
import time
from contextlib import contextmanager

import pytest
import viser
from playwright.sync_api import sync_playwright
from serve_fixtures import served
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect
from wsclient import HeadlessClient

from detector.rerun_serve import free_port
from labeltool.synthetic import write_fixture

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run"]
PROTO = [f"viser-v{viser.__version__}"]


def raw(port: int, head_lines: list[str]) -> int:
    """Send a request head byte for byte (Host and Origin exactly as given); the response status."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(("\r\n".join(head_lines) + "\r\n\r\n").encode("latin-1"))
        data = b""
        while b"\r\n" not in data and (chunk := s.recv(4096)):
            data += chunk
    return int(data.split(b" ")[1])


def upgrade(host: str, origin: str | None) -> list[str]:
    """A websocket upgrade request head as a browser sends it."""
    head = ["GET / HTTP/1.1", f"Host: {host}", "Upgrade: websocket", "Connection: Upgrade",
            "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Version: 13",
            f"Sec-WebSocket-Protocol: {PROTO[0]}"]
    return head + ([f"Origin: {origin}"] if origin is not None else [])


@pytest.fixture(scope="module")
def loopback_server(tmp_path_factory):
    """One default `radarlabel serve` (loopback, no token); (printed url, port, stderr file)."""
    root = tmp_path_factory.mktemp("loopback")
    db = write_fixture(root / "r.db", root / "data", n_frames=3, n_points=800).db_url
    port = free_port()
    with served(db, root, "--port", str(port)) as srv:
        yield srv.url, port, srv.err
        assert srv.proc.poll() is None, "the server died during the tests"


def test_the_printed_url_is_the_plain_loopback_address(loopback_server):
    url, port, err = loopback_server
    assert url == f"http://127.0.0.1:{port}/"   # nothing to copy along: one click opens it
    assert "viser itself" not in err.read_text()  # the internal port is only logged under --public


def test_a_foreign_origin_is_refused_and_the_right_one_accepted(loopback_server):
    url, port, err = loopback_server
    ws_url = f"ws://127.0.0.1:{port}/"
    foreign = ["http://evil.example", "null", f"http://127.0.0.1:{free_port()}", f"http://localhost:{port}",
               "https://127.0.0.1.evil.example"]
    for origin in foreign:
        with pytest.raises(InvalidStatus) as exc:
            connect(ws_url, subprotocols=PROTO, additional_headers={"Origin": origin}, open_timeout=10)
        assert exc.value.response.status_code == 403, origin
    log = err.read_text()
    assert "auth: refused GET / from 127.0.0.1: websocket from another origin (http://evil.example) (403)" in log
    assert "websocket from another origin (null)" in log

    for headers in ({"Origin": f"http://127.0.0.1:{port}"}, None):   # the page's own origin; a headless client
        with connect(ws_url, subprotocols=PROTO, open_timeout=10, max_size=None, additional_headers=headers) as ws:
            assert isinstance(ws.recv(timeout=20), bytes)
    client = HeadlessClient(url)   # the whole viser session through the proxy
    try:
        client.wait_for_text("saved actions: 0", after=0.0, timeout=30)
    finally:
        client.close()


def test_a_wrong_host_is_refused(loopback_server):
    _url, port, err = loopback_server
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}", f"LOCALHOST:{port}"):
        assert raw(port, ["GET / HTTP/1.1", f"Host: {host}", "Connection: close"]) == 200, host
    for host in (f"evil.example:{port}", "127.0.0.1", f"127.0.0.1:{port + 1}", f"127.0.0.1.evil.example:{port}", ""):
        assert raw(port, ["GET / HTTP/1.1", f"Host: {host}", "Connection: close"]) == 403, host
    assert raw(port, ["GET / HTTP/1.1", "Connection: close"]) == 403   # no Host at all
    # DNS rebinding: evil.example now resolves to 127.0.0.1, so its page's Origin matches its Host
    assert raw(port, upgrade(f"evil.example:{port}", f"http://evil.example:{port}")) == 403
    assert raw(port, upgrade(f"evil.example:{port}", None)) == 403
    assert raw(port, upgrade(f"127.0.0.1:{port}", f"http://127.0.0.1:{port}")) == 101
    assert f"Host header names another server (evil.example:{port})" in err.read_text()


@contextmanager
def foreign_site(target_port: int):
    """Another web site on this machine (another loopback port) whose page tries the label tool's websocket."""
    page = (f"<!doctype html><title>other site</title><script>window.result = new Promise(done => {{"
            f"const ws = new WebSocket('ws://127.0.0.1:{target_port}/', '{PROTO[0]}');"
            "ws.onopen = () => done('open'); ws.onerror = () => done('error');"
            "setTimeout(() => done('timeout'), 15000);});</script>").encode()

    class Page(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - the http.server API
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(page)))
            self.end_headers()
            self.wfile.write(page)

        def log_message(self, *args) -> None:  # noqa: ANN002
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Page)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()


def test_chromium_opens_the_printed_url_in_one_step_and_another_site_cannot_connect(loopback_server):
    url, port, err = loopback_server
    with sync_playwright() as p, foreign_site(port) as other_url:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 960, "height": 640})
            page.goto(url)   # the printed URL as it is, nothing else
            page.get_by_text("saved actions: 0").wait_for(timeout=45_000)   # the websocket is up
            assert page.url == url
            t0 = time.monotonic()
            evil = browser.new_page()   # same browser, another site
            evil.goto(other_url)
            assert evil.evaluate("window.result") == "error"
            assert time.monotonic() - t0 < 15
        finally:
            browser.close()
    other_origin = other_url.rstrip("/")
    assert f"websocket from another origin ({other_origin}) (403)" in err.read_text()
