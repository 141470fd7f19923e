"""Label tool: frame-switch latency on the server and hotkey-to-image latency in headless Chromium,
for frames with a 100k-point LiDAR sweep, against a naive redraw measured in the same run.

- Server side: a headless websocket client (tests/wsclient.py, viser's wire protocol) fires the
  "Next frame" command; the time is taken from sending it until the batch holding the new
  frame's status line arrives. The status line is the last message of a frame switch and the
  client's messages are sent in order, so by then every scene update (image, 100k points,
  boxes, selection) has been sent and received on loopback. Warm: the frame's files were read
  before (the app prefetches the next frames in the background); cold: file cache cleared and
  prefetching off, so the files are read and their sha256 checked in the measured path.
- Browser: Debian's chromium (software WebGL) shows the app; a script samples the WebGL canvas
  (64 x 48, the map left of the panel) every animation frame and records the time from the
  keydown of N to the first paint that is nearer a capture of the new frame (taken earlier, when
  the view had settled) than the view before the key, and at least half the frames' difference
  away from that view.
- Baseline: the same switch with a naive redraw that removes every scene node and adds it again
  (ClientUI.naive_redraw), instead of assigning new data to the existing nodes.

Run alone: .venv/bin/python -m benchmarks.run --only bench_labeltool --out /tmp/bench_labeltool.md
"""
from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from playwright.sync_api import sync_playwright
from sqlalchemy import select

from benchmarks.common import row, tests_module
from db.engine import open_db, session_scope
from db.models import Frame
from detector.rerun_serve import CHROMIUM, CHROMIUM_ARGS, free_port
from labeltool.app import LabelApp
from labeltool.synthetic import write_fixture
from store import frame_files

N_POINTS = 100_000
TARGET_MS = 100.0

SAMPLER_JS = """
() => {
  window.__rlSample = () => {
    const gl = document.querySelector('canvas[data-engine]');
    if (!window.__rlc) {
      window.__rlc = document.createElement('canvas'); window.__rlc.width = 64; window.__rlc.height = 48;
    }
    const ctx = window.__rlc.getContext('2d', {willReadFrequently: true});
    ctx.drawImage(gl, 0, 0, gl.width * 0.6, gl.height, 0, 0, 64, 48);   // the map, left of the panel
    return ctx.getImageData(0, 0, 64, 48).data;
  };
  const diff = (a, b) => {
    let d = 0; for (let i = 0; i < a.length; i++) d += Math.abs(a[i] - b[i]); return d / a.length;
  };
  // Resolves with the ms from the next keydown to the first painted frame that is nearer the new
  // frame's capture than the view before the key, and clearly away from that view.
  window.__rlMeasure = (target, timeoutMs) => new Promise(resolve => {
    const prev = window.__rlSample().slice();
    const dpn = diff(prev, target);
    let tKey = null;
    window.addEventListener('keydown', (e) => { tKey = e.timeStamp; }, {capture: true, once: true});
    const t0 = performance.now();
    const step = () => {
      const s = window.__rlSample();
      const dt = diff(s, target), dp = diff(s, prev);
      const now = performance.now();
      if (tKey !== null && dt < 0.5 * dpn && dp > 0.5 * dpn) { resolve({ms: now - tKey, dpn: dpn, dt: dt}); return; }
      if (now - t0 > timeoutMs) { resolve({ms: null, dpn: dpn, dt: dt}); return; }
      requestAnimationFrame(step);
    };
    requestAnimationFrame(step);
  });
}
"""


def _setup(tmp: Path, n_frames: int):
    fx = write_fixture(tmp / "bench.db", tmp / "data", n_drives=1, n_frames=n_frames, boxes_per_frame=5,
                       n_points=N_POINTS, seed=11)
    engine = open_db(fx.db_url)
    port = free_port()
    app = LabelApp(engine, port=port, annotator="bench")
    return fx, engine, app, f"http://127.0.0.1:{port}/"


def _marker(engine, frame_index: int) -> str:
    with session_scope(engine) as s:
        t = s.scalar(select(Frame.radar_t).where(Frame.index == frame_index))
    return f"t = {t:.2f} s"


def _server_side(app, engine, url: str, n_frames: int, rounds: int) -> dict:
    """Median ms from the Next/Previous frame command to the new frame's last update, per mode."""
    HeadlessClient = tests_module("wsclient").HeadlessClient

    client = HeadlessClient(url)
    client.wait_until(lambda: app.clients, timeout=20)
    ui = next(iter(app.clients.values()))
    client.wait_for_text(_marker(engine, 0), after=0.0, timeout=20)
    ui.t_ground.value = True      # draw every return, ground included: all 100k points are sent
    markers = {i: _marker(engine, i) for i in range(n_frames)}
    pos = 0
    out: dict[str, list[float]] = {"warm": [], "cold": [], "naive": []}
    nbytes: list[int] = []
    real_prefetch = app.prefetch

    def switch(step: int, mode: str) -> None:
        nonlocal pos
        target = pos + step
        time.sleep(0.3)                      # let the previous switch's background work finish
        if mode == "cold":
            frame_files.clear_cache()        # after any prefetch: the files are read in the measured path
        t0 = client.trigger("Next frame" if step > 0 else "Previous frame")
        b = client.wait_for_text(markers[target], after=t0, timeout=30)
        out[mode].append(1e3 * (b.t - t0))
        if mode == "warm":
            nbytes.append(client.bytes_between(t0, b.t))
        pos = target

    modes = ("warm", "cold", "naive")   # interleaved, so a change of machine load hits all three alike
    k = 0
    for _ in range(3 * rounds):
        for step in [+1] * (n_frames - 1) + [-1] * (n_frames - 1):
            mode = modes[k % 3]
            k += 1
            ui.naive_redraw = mode == "naive"
            app.prefetch = (lambda *a, **kw: None) if mode == "cold" else real_prefetch
            switch(step, mode)
    ui.naive_redraw = False
    app.prefetch = real_prefetch
    client.close()
    return {k: statistics.median(v) for k, v in out.items()} | {
        "n": {k: len(v) for k, v in out.items()}, "p95_warm": sorted(out["warm"])[int(0.95 * (len(out["warm"]) - 1))],
        "mbytes": statistics.median(nbytes) / 2**20}


def _browser(app, url: str, n_frames: int) -> dict:
    """Median ms from the N keydown to the canvas showing the next frame, incremental and naive."""
    res: dict[str, list[float]] = {"incremental": [], "naive": []}
    skipped = 0
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=list(CHROMIUM_ARGS))
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(url)
        page.get_by_text("saved actions: 0").wait_for(timeout=60_000)
        page.evaluate(SAMPLER_JS)
        time.sleep(2.0)
        uis = [u for u in app.clients.values()]
        for u in uis:
            u.t_ground.value = True   # every return drawn, as on the server side
        time.sleep(2.0)
        # pass 1: capture each frame's settled view
        shots = [page.evaluate("Array.from(window.__rlSample())")]
        for _ in range(n_frames - 1):
            page.keyboard.press("n")
            time.sleep(2.5)
            shots.append(page.evaluate("Array.from(window.__rlSample())"))
        for mode in ("incremental", "naive"):
            for u in uis:
                u.naive_redraw = mode == "naive"
            for _ in range(n_frames - 1):        # back to the first frame
                page.keyboard.press("p")
                time.sleep(1.5)
            time.sleep(1.0)
            for i in range(1, n_frames):
                page.evaluate("(t) => { window.__rlP = window.__rlMeasure(t, 20000); }", shots[i])
                page.keyboard.press("n")
                r = page.evaluate("window.__rlP")
                if r["ms"] is not None and r["dpn"] >= 4.0:   # frames that look alike prove nothing
                    res[mode].append(float(r["ms"]))
                else:
                    skipped += 1
                time.sleep(1.5)
        for u in uis:
            u.naive_redraw = False
        browser.close()
    return {k: (statistics.median(v) if v else None) for k, v in res.items()} | {
        "n": {k: len(v) for k, v in res.items()}, "skipped": skipped}


def run(quick: bool = False) -> dict:
    n_frames = 4 if quick else 6
    rounds = 1 if quick else 2
    load0 = os.getloadavg()[0]
    tmp = Path(tempfile.mkdtemp(prefix="bench-labeltool-"))
    fx, engine, app, url = _setup(tmp, n_frames)
    try:
        srv = _server_side(app, engine, url, n_frames, rounds)
        try:
            web = _browser(app, url, n_frames)
        except Exception as exc:  # noqa: BLE001 - report the server figures even without a browser
            print(f"bench_labeltool: browser part failed: {exc}", file=sys.stderr)
            web = {"incremental": None, "naive": None, "n": {}, "error": str(exc)}
    finally:
        app.stop()
        engine.dispose()
    rows = [
        row("server: next frame -> all scene updates sent (files cached, prefetched)", srv["warm"], "ms",
            srv["naive"], "naive redraw (remove + re-add every node)"),
        row("server: same, p95", srv["p95_warm"], "ms"),
        row("server: next frame, cold (files read + sha256 checked in the path)", srv["cold"], "ms",
            srv["naive"], "naive redraw"),
        row("server: data sent per frame switch", srv["mbytes"], "MiB"),
    ]
    if web.get("incremental") is not None:
        rows.append(row("browser (headless Chromium, software WebGL): hotkey N -> new frame drawn",
                        web["incremental"], "ms", web["naive"], "naive redraw"))
    notes = (f"Frames with a {N_POINTS:,}-point sweep (float32, all drawn: ground returns shown), a 160 x 320 "
             "img-music image (JPEG) and 5 boxes; "
             f"{srv['n']['warm']} warm, {srv['n']['cold']} cold and {srv['n']['naive']} naive switches over "
             f"{n_frames} frames, {web.get('n', {}).get('incremental', 0)} + {web.get('n', {}).get('naive', 0)} "
             f"browser switches ({web.get('skipped', 0)} not detected). "
             f"Target: at most {TARGET_MS:.0f} ms on the server "
             f"({'met' if srv['warm'] <= TARGET_MS else 'NOT met'} warm, "
             f"{'met' if srv['cold'] <= TARGET_MS else 'not met'} cold). Server figures are loopback "
             "websocket round trips (command sent -> last update received) from a headless viser client. "
             "The browser renders in software here, so its figure is far slower than on a user's GPU. "
             f"Load average at start / end: {load0:.1f} / {os.getloadavg()[0]:.1f} "
             f"on {os.cpu_count()} cores (other jobs running raise every figure)."
             + (f" Browser part failed: {web['error']}" if web.get("error") else ""))
    return {"title": "Label tool: frame switch latency", "command":
            ".venv/bin/python -m benchmarks.run --only bench_labeltool", "rows": rows, "notes": notes}


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
