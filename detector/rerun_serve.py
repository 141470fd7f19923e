"""Serve a recording in rerun's bundled web viewer on localhost, with no internet (docs/rerun.md).

How: the `rerun` binary that ships in the rerun-sdk wheel (package rerun_cli, the same version as
the SDK that wrote the file) runs as a child process:

    rerun FILE.rrd --serve-web --bind 127.0.0.1 --port GRPC_PORT --web-viewer-port WEB_PORT

It loads the file, recording and blueprint alike, into its gRPC server and hosts the web
viewer's files, which are compiled into that binary. The page at `url` loads the viewer and
connects it to the gRPC server. Both listen on the loopback interface only, and nothing is
fetched from the internet: the page's only external links are web fonts, which the viewer does
not need (it draws with its own bundled fonts). The in-process alternative
(`rr.serve_grpc` + `rr.serve_web_viewer`) was not used: it binds the web server to 0.0.0.0,
cannot be stopped before the process ends, and would replace the file's blueprint.

`python -m detector.rerun_serve FILE.rrd [--web-port P] [--grpc-port G]` prints the URL as one
line on stdout and serves until Ctrl-C. `capture_screenshot` loads a viewer URL in headless
Chromium (Debian's /usr/bin/chromium via playwright, never a downloaded browser).
"""
from __future__ import annotations

import argparse
import io
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Callable

import numpy as np
import rerun_cli
from rerun.chunk import RrdReader

from detector.rerun_view import CLASS_TP, CLASSES

__all__ = ["ViewerServer", "start_viewer", "serve", "viewer_url", "free_port", "check_port", "rerun_binary",
           "capture_screenshot", "CHROMIUM", "CHROMIUM_ARGS"]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ("--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run")
LOOPBACK = "127.0.0.1"


def free_port() -> int:
    """A TCP port on the loopback interface that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def check_port(port: int, what: str) -> int:
    """Return `port` if it is a valid TCP port that is free on the loopback interface, else raise
    ValueError naming `what` (e.g. "--web-port")."""
    if not (isinstance(port, int) and 0 < port < 65536):
        raise ValueError(f"{what} must be a TCP port number in 1..65535, got {port!r}")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((LOOPBACK, port))
        except OSError:
            raise ValueError(f"{what} {port} is already in use; pick another") from None
    return port


def _listening(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((LOOPBACK, port)) == 0


def rerun_binary() -> Path:
    """The `rerun` executable of the installed rerun-sdk (RERUN_CLI_PATH overrides it)."""
    if "RERUN_CLI_PATH" in os.environ:
        path = Path(os.environ["RERUN_CLI_PATH"])
    else:
        path = Path(rerun_cli.__file__).parent / "rerun"
    if not path.is_file():
        raise FileNotFoundError(f"rerun executable not found at {path}; reinstall rerun-sdk")
    return path


def viewer_url(web_port: int, grpc_port: int) -> str:
    """The page that opens the web viewer on `web_port` connected to the gRPC server on `grpc_port`."""
    grpc_uri = f"rerun+http://{LOOPBACK}:{grpc_port}/proxy"
    return f"http://{LOOPBACK}:{web_port}/?url={urllib.parse.quote(grpc_uri, safe='')}"


@dataclass
class ViewerServer:
    """A running viewer process; `url` is the page to open. Use as a context manager or `close()`."""

    url: str
    web_port: int
    grpc_port: int
    process: subprocess.Popen

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the server (SIGTERM, then SIGKILL after timeout_s)."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()

    def __enter__(self) -> "ViewerServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _check_recording(path: Path) -> None:
    """Fail early on a file rerun cannot read: the server would otherwise serve an empty viewer."""
    try:
        stores = RrdReader(path).recordings()
    except Exception as exc:  # noqa: BLE001 - rerun raises its own error types for damaged files
        raise ValueError(f"{path} is not a readable rerun recording: {exc}") from None
    if not stores:
        raise ValueError(f"{path} holds no recording")


def start_viewer(rrd_path: str | os.PathLike, web_port: int = 9090, grpc_port: int = 9876,
                 ready_timeout_s: float = 30.0) -> ViewerServer:
    """Start serving `rrd_path` and return once both ports accept connections."""
    path = Path(rrd_path)
    if not path.is_file():
        raise FileNotFoundError(f"recording not found: {path}")
    if path.suffix != ".rrd":
        raise ValueError(f"expected a .rrd recording, got {path}")
    check_port(web_port, "web port")
    check_port(grpc_port, "gRPC port")
    if web_port == grpc_port:
        raise ValueError(f"web port and gRPC port must differ (both {web_port})")
    _check_recording(path)
    log = tempfile.TemporaryFile()
    cmd = [str(rerun_binary()), str(path.resolve()), "--serve-web", "--bind", LOOPBACK,
           "--port", str(grpc_port), "--web-viewer-port", str(web_port)]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
    server = ViewerServer(url=viewer_url(web_port, grpc_port), web_port=web_port,
                          grpc_port=grpc_port, process=proc)
    deadline = time.monotonic() + ready_timeout_s
    while not (_listening(web_port) and _listening(grpc_port)):
        if proc.poll() is not None or time.monotonic() > deadline:
            server.close()
            log.seek(0)
            tail = log.read().decode(errors="replace").strip().splitlines()[-3:]
            what = f"exited with code {proc.returncode}" if proc.returncode is not None else "did not start in time"
            raise RuntimeError(f"rerun viewer server {what}: {' | '.join(tail)}")
        time.sleep(0.1)
    return server


def serve(rrd_path: str | os.PathLike, web_port: int = 9090, grpc_port: int = 9876,
          on_ready: Callable[[str], object] | None = print) -> str:
    """Serve `rrd_path` until Ctrl-C (or the server exits); `on_ready(url)` is called once the
    page is up. Returns the URL."""
    server = start_viewer(rrd_path, web_port, grpc_port)
    if on_ready is not None:
        on_ready(server.url)
    try:
        server.process.wait()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return server.url


# ----------------------------------------------------------------------------- screenshots


def _local_only(route: Any) -> None:
    """Let loopback requests through and refuse everything else: proves the page is offline."""
    host = urllib.parse.urlsplit(route.request.url).hostname or ""
    if host in (LOOPBACK, "localhost") or route.request.url.startswith(("data:", "blob:")):
        route.continue_()
    else:
        route.abort()


def _content_score(img: np.ndarray, colours: list[tuple[int, int, int]], tol: int = 40) -> int:
    """Number of screenshot pixels within `tol` (max channel difference) of any of `colours`."""
    rgb = img[..., :3].astype(np.int16)
    hits = np.zeros(rgb.shape[:2], dtype=bool)
    for c in colours:
        hits |= (np.abs(rgb - np.array(c, dtype=np.int16)).max(axis=-1) <= tol)
    return int(hits.sum())


def capture_screenshot(url: str, out_png: str | os.PathLike, timeout_s: float = 50.0,
                       viewport: tuple[int, int] = (1600, 900),
                       expect_colours: list[tuple[int, int, int]] | None = None, min_pixels: int = 200,
                       settle_s: float = 3.0, poll_s: float = 1.0) -> tuple[np.ndarray, dict]:
    """Load `url` in headless Chromium, wait until the viewer has drawn, save a PNG, return it.

    "Drawn" means: at least `min_pixels` pixels near one of `expect_colours` (e.g. the TP and FN
    class colours, which only the recording's boxes have), checked on a screenshot every `poll_s`; then
    `settle_s` more seconds for the rest to finish. Without expect_colours it waits for the
    screenshot to stop changing. External requests are refused. Returns (H, W, 3) uint8 and
    {"seconds": load-to-drawn time, "page_s", "canvas_s": times to the page and to its canvas,
    "drawn": bool, "console_errors": [...]}.
    """
    # Screenshots only (the docs images, tests): playwright is a test extra, not a dependency.
    from PIL import Image
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import sync_playwright

    if not Path(CHROMIUM).exists():
        raise FileNotFoundError(f"Chromium not found at {CHROMIUM} (Debian package `chromium`)")
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    errors: list[str] = []
    decode = lambda b: np.asarray(Image.open(io.BytesIO(b)).convert("RGB"))  # noqa: E731
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=list(CHROMIUM_ARGS))
        try:
            page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.route("**/*", _local_only)
            t0 = time.monotonic()
            left_ms = lambda: max(1000.0, (timeout_s - (time.monotonic() - t0)) * 1000)  # noqa: E731
            page.goto(url, wait_until="domcontentloaded", timeout=left_ms())
            t_page = time.monotonic() - t0
            page.wait_for_selector("canvas", timeout=left_ms())
            t_canvas = time.monotonic() - t0
            drawn, prev, data = False, None, None
            while time.monotonic() - t0 < timeout_s:
                page.wait_for_timeout(poll_s * 1000)
                try:
                    shot = page.screenshot(timeout=left_ms())
                except PlaywrightTimeout:   # a slow software-rendered frame: try again
                    continue
                data, img = shot, decode(shot)
                if expect_colours:
                    drawn = _content_score(img, expect_colours) >= min_pixels
                else:
                    drawn = prev is not None and img.std() > 5 and np.array_equal(img, prev)
                prev = img
                if drawn:
                    break
            seconds = time.monotonic() - t0
            if drawn and settle_s > 0:
                page.wait_for_timeout(settle_s * 1000)
                data = page.screenshot(timeout=max(left_ms(), 30_000))
            if data is None:
                data = page.screenshot(timeout=30_000)
        finally:
            browser.close()
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_bytes(data)
    tmp.replace(out)
    return decode(data), {"seconds": seconds, "page_s": t_page, "canvas_s": t_canvas, "drawn": drawn,
                 "console_errors": errors}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m detector.rerun_serve", description=__doc__.splitlines()[0])
    ap.add_argument("rrd", help="recording to serve (.rrd)")
    ap.add_argument("--web-port", type=int, default=9090)
    ap.add_argument("--grpc-port", type=int, default=9876)
    ap.add_argument("--screenshot", help="instead of serving until Ctrl-C: save a headless-Chromium "
                    "screenshot of the recording here (.png) and stop (the docs images)")
    args = ap.parse_args(argv)
    if args.screenshot:
        try:
            with start_viewer(args.rrd, free_port(), free_port()) as server:
                _, info = capture_screenshot(server.url, args.screenshot, timeout_s=120, settle_s=8.0,
                                             expect_colours=[CLASSES[CLASS_TP][1][:3]])
        except (ValueError, FileNotFoundError, RuntimeError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(args.screenshot if info["drawn"] else f"{args.screenshot} (warning: the recording was not drawn yet)")
        return 0

    # SIGTERM ends the server like Ctrl-C, so the child is reaped
    def _stop(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _stop)
    try:
        serve(args.rrd, args.web_port, args.grpc_port, on_ready=lambda u: print(u, flush=True))
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
