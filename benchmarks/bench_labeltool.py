"""Label tool: frame-switch latency on the server, and in headless Chromium the time from a hotkey
to its acknowledgement and to the new frame drawn, for frames with a 100k-point LiDAR sweep.

- Server side: a headless websocket client (tests/wsclient.py, viser's wire protocol) fires the
  "Next frame" command; the time is taken from sending it until both the batch holding the new
  frame's status line and the scene's batch (the one with the point cloud) have arrived. Warm:
  the frame's files were read before (the app prefetches the next frames in the background);
  cold: file cache cleared and prefetching off, so the files are read and their sha256 checked in
  the measured path. Baseline: a naive redraw that removes every scene node and adds it again
  (ClientUI.naive_redraw), instead of assigning new data to the existing nodes.
- Browser: Debian's chromium (software WebGL) shows the app. Acknowledgement: from the keydown of
  Y (accept) until the status line's new "saved actions" count is in the DOM and then painted
  (the next animation frame has run); Z (undo) between accepts keeps boxes pending. New frame: a
  script samples the WebGL canvas (64 x 48, the map left of the panel) every animation frame and
  records the time from the keydown of N or P to the first paint that is nearer a capture of the
  new frame (taken earlier, when the view had settled) than the view before the key, and at
  least half the frames' difference away from that view. Baseline ("before"): the same app with
  ClientUI.batched off, which sends an action's updates as the code before issue 14 did (the
  scene first, the panel after it, in whatever batches viser cuts); the two take turns sample by
  sample, so a change of machine load hits both alike. The load average is sampled beside them.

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
ACK_GOAL_MS = 300.0      # issue 14's goals for headless Chromium
SWITCH_GOAL_MS = 600.0
BROWSER_NOTE = ("The browser renders in software here (SwiftShader), so its figures are far slower than on "
                "a user's GPU, and they grow with the machine's load.")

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
  // Resolves (true) once the canvas has not changed for quietMs, sampled every 200 ms: the view
  // has settled (under load a frame switch can take seconds to draw); false after timeoutMs.
  window.__rlSettle = (quietMs, timeoutMs) => new Promise(resolve => {
    let last = window.__rlSample().slice(), since = performance.now();
    const t0 = performance.now();
    const tick = () => {
      const s = window.__rlSample().slice(), now = performance.now();
      if (diff(s, last) > 0.2) { since = now; last = s; }
      if (now - since >= quietMs) { resolve(true); return; }
      if (now - t0 > timeoutMs) { resolve(false); return; }
      setTimeout(tick, 200);
    };
    setTimeout(tick, 200);
  });
  // Resolves with the ms from the next keydown to the page's text saying "saved actions: n": in
  // the DOM (dom), and painted (painted: after the next animation frame, once it has been drawn).
  window.__rlAck = (n, timeoutMs) => new Promise(resolve => {
    const rx = new RegExp('saved actions: ' + n + '(?!\\d)');
    let tKey = null, done = false;
    window.addEventListener('keydown', (e) => { tKey = e.timeStamp; }, {capture: true, once: true});
    const finish = () => {
      if (done) return; done = true; obs.disconnect(); const tDom = performance.now();
      requestAnimationFrame(() => setTimeout(() => resolve({dom: tDom - tKey, painted: performance.now() - tKey}), 0));
    };
    const obs = new MutationObserver(() => { if (tKey !== null && rx.test(document.body.textContent)) finish(); });
    obs.observe(document.body, {subtree: true, childList: true, characterData: true});
    setTimeout(() => { if (!done) { done = true; obs.disconnect(); resolve({dom: null, painted: null}); } }, timeoutMs);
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
        panel = client.wait_for_text(markers[target], after=t0, timeout=30)
        points = client.wait_for_text("/lidar", after=t0, timeout=30)   # the scene's batch
        t1 = max(panel.t, points.t)
        out[mode].append(1e3 * (t1 - t0))
        if mode == "warm":
            nbytes.append(client.bytes_between(t0, t1))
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


def _set_mode(app, batched: bool) -> None:
    for u in app.clients.values():
        u.batched = batched


def _p(v: list[float], q: float) -> float | None:
    """The q-quantile (nearest rank) of v, None when empty."""
    return sorted(v)[round(q * (len(v) - 1))] if v else None


def _browser(app, url: str, n_frames: int, rounds: int) -> dict:
    """Browser figures, batched (ClientUI.batched) and as before, alternating sample by sample:
    Y (accept) keydown -> the status line's new "saved actions" count painted, and N / P keydown
    -> the canvas showing the other frame. Z (undo) between accepts keeps boxes pending."""
    modes = ("batched", "before")
    ack: dict[str, list[float]] = {m: [] for m in modes}
    ack_dom: dict[str, list[float]] = {m: [] for m in modes}
    switch: dict[str, list[float]] = {m: [] for m in modes}
    loads: list[float] = []
    skipped = 0
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=list(CHROMIUM_ARGS))
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(url)
        page.get_by_text("saved actions: 0").wait_for(timeout=60_000)
        page.evaluate(SAMPLER_JS)
        time.sleep(2.0)
        for u in app.clients.values():
            u.t_ground.value = True   # every return drawn, as on the server side
        time.sleep(2.0)
        settle = lambda: page.evaluate("window.__rlSettle(2000, 60000)")   # noqa: E731
        settle()
        shots = [page.evaluate("Array.from(window.__rlSample())")]   # each frame's settled view
        for i in range(1, n_frames):
            page.keyboard.press("n")
            page.get_by_text(_marker(app.controller.engine, i)).wait_for(timeout=60_000)
            settle()
            shots.append(page.evaluate("Array.from(window.__rlSample())"))
        saved, pos, k = 0, n_frames - 1, 0
        for _ in range(rounds):
            for step in [-1] * (n_frames - 1) + [+1] * (n_frames - 1):
                mode = modes[k % 2]
                k += 1
                _set_mode(app, mode == "batched")
                loads.append(os.getloadavg()[0])
                for key in ("y", "z"):          # accept (measured), then undo it
                    saved += 1
                    page.evaluate("(n) => { window.__rlA = window.__rlAck(n, 30000); }", saved)
                    page.keyboard.press(key)
                    r = page.evaluate("window.__rlA")
                    if key == "y" and r["painted"] is not None:
                        ack[mode].append(float(r["painted"]))
                        ack_dom[mode].append(float(r["dom"]))
                    settle()
                pos += step
                page.evaluate("(t) => { window.__rlP = window.__rlMeasure(t, 40000); }", shots[pos])
                page.keyboard.press("n" if step > 0 else "p")
                r = page.evaluate("window.__rlP")
                if r["ms"] is not None and r["dpn"] >= 4.0:   # frames that look alike prove nothing
                    switch[mode].append(float(r["ms"]))
                else:
                    skipped += 1
                settle()
        _set_mode(app, True)
        browser.close()
    stats = {}
    for name, d in (("ack", ack), ("ack_dom", ack_dom), ("switch", switch)):
        for m in modes:
            stats[f"{name}_{m}_p50"] = statistics.median(d[m]) if d[m] else None
            stats[f"{name}_{m}_p95"] = _p(d[m], 0.95)
    return stats | {"n_ack": {m: len(ack[m]) for m in modes}, "n_switch": {m: len(switch[m]) for m in modes},
                    "skipped": skipped, "load": statistics.median(loads) if loads else None,
                    "load_max": max(loads) if loads else None}


def run(quick: bool = False) -> dict:
    n_frames = 4 if quick else 6
    rounds = 1 if quick else 2
    load0 = os.getloadavg()[0]
    tmp = Path(tempfile.mkdtemp(prefix="bench-labeltool-"))
    fx, engine, app, url = _setup(tmp, n_frames)
    try:
        srv = _server_side(app, engine, url, n_frames, rounds)
        try:
            web = _browser(app, url, n_frames, rounds)
        except Exception as exc:  # noqa: BLE001 - report the server figures even without a browser
            print(f"bench_labeltool: browser part failed: {exc}", file=sys.stderr)
            web = {"error": str(exc)}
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
    before = "before: scene first, panel after, unbatched"
    load = f" (load {web['load']:.1f})" if web.get("load") is not None else ""
    for key, what in (("ack", "hotkey Y (accept) -> 'saved actions' painted"),
                      ("switch", "hotkey N / P -> new frame drawn")):
        for q in ("p50", "p95"):
            v = web.get(f"{key}_batched_{q}")
            if v is not None:
                rows.append(row(f"browser: {what}, {q}{load}", v, "ms", web.get(f"{key}_before_{q}"), before))
    goals = ""
    if web.get("ack_batched_p50") is not None and web.get("switch_batched_p50") is not None:
        goals = (f"Goals in this benchmark: acknowledgement p50 <= {ACK_GOAL_MS:.0f} ms "
                 f"({'met' if web['ack_batched_p50'] <= ACK_GOAL_MS else 'NOT met'}), frame switch p50 <= "
                 f"{SWITCH_GOAL_MS:.0f} ms ({'met' if web['switch_batched_p50'] <= SWITCH_GOAL_MS else 'NOT met'}), "
                 f"at a median load average of {web['load']:.1f} (max {web['load_max']:.1f}) during the browser part. "
                 f"The acknowledgement reaches the DOM after p50 {web['ack_dom_batched_p50']:.0f} ms "
                 f"(before: {web['ack_dom_before_p50']:.0f} ms); painting it waits for the next frame. ")
    n_ack, n_sw = web.get("n_ack", {}), web.get("n_switch", {})
    notes = (f"Frames with a {N_POINTS:,}-point sweep (float32, all drawn: ground returns shown), a 160 x 320 "
             "img-music image (JPEG) and 5 boxes; "
             f"{srv['n']['warm']} warm, {srv['n']['cold']} cold and {srv['n']['naive']} naive switches over "
             f"{n_frames} frames on the server; in the browser {n_ack.get('batched', 0)} + {n_ack.get('before', 0)} "
             f"accepts and {n_sw.get('batched', 0)} + {n_sw.get('before', 0)} frame switches "
             f"({web.get('skipped', 0)} not detected), batched and before taking turns sample by sample. "
             f"Target: at most {TARGET_MS:.0f} ms on the server "
             f"({'met' if srv['warm'] <= TARGET_MS else 'NOT met'} warm, "
             f"{'met' if srv['cold'] <= TARGET_MS else 'not met'} cold). Server figures are loopback "
             "websocket round trips (command sent -> last update received) from a headless viser client. "
             + goals + BROWSER_NOTE +
             f" Load average at start / end: {load0:.1f} / {os.getloadavg()[0]:.1f} "
             f"on {os.cpu_count()} cores (other jobs running raise every figure)."
             + (f" Browser part failed: {web['error']}" if web.get("error") else ""))
    return {"title": "Label tool: frame switch latency", "command":
            ".venv/bin/python -m benchmarks.run --only bench_labeltool", "rows": rows, "notes": notes}


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
