"""The viser app: one ClientUI per browser, each with its own ReviewSession (frame, selection,
undo history) and its own scene and panel (client.scene / client.gui).

Callbacks run on viser's thread pool; each client's actions are serialised by its session's
lock. Every button and hotkey goes through ClientUI._do, which commits pending number-field
edits first, runs the action (one DB transaction) and redraws what changed: the whole frame
after a frame switch, only the boxes and panels otherwise. A refused action shows a red
notification and the frame's current state. A frame whose files are missing or corrupt shows an
error panel; the server keeps running.
"""
from __future__ import annotations

import contextlib
import io
import logging
import math
import sys
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

import numpy as np
import viser

from db import queries as q
from db.engine import session_scope
from db.models import SCENES
from labeltool import panels
from labeltool.controller import Controller, ControllerConfig, ReviewSession
from labeltool.drive_scale import drive_scale_top_db
from labeltool.field_edits import FIELD_KEYS, FieldEdits
from labeltool.guard import ReviewControls, setup_notice
from labeltool.legend import Legend
from labeltool.navigation import FRAME_ORDERS
from labeltool.page_script import page_html
from labeltool.prediction_panel import PredictionPanel
from labeltool.view import SceneView, lut, top_down_camera
from labeltool.views import UNTAGGED, Result, scene_label
from radar.formats import RadarImage
from review.fit import points_in_box
from store.frame_files import IMAGE_FORMATS, FrameDataError, load_image, load_sweep

log = logging.getLogger(__name__)


class ClientUI:
    """The panel, scene and hotkeys of one browser."""

    def __init__(self, app: "LabelApp", client: Any) -> None:
        self.app = app
        self.client = client
        self.session: ReviewSession = app.controller.session(app.annotator)
        self.fmt = "img-music"
        self.dynamic_range_db = 30.0
        self.add_mode = False
        self.fields = FieldEdits(self.session, self.render, self._guard)   # typed number-field edits
        self._points: np.ndarray | None = None
        self._errors: list[str] = []
        self.frames_drawn = 0
        self.naive_redraw = False   # benchmark baseline switches
        self.batched = True
        self.closed = False
        self.view = SceneView(client.scene, on_drag_end=self._drag_end)
        self.view.build()
        self._build_gui()
        self._canvas: tuple[int, int] | None = None   # the browser's canvas size, once reported
        self._reset_camera()
        client.camera.on_update(self._camera_update)
        self.render(self.session.open_first())

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        """The side panel top to bottom, then the hotkeys and the clicks on the scene."""
        g = self.client.gui
        notice = setup_notice(self.app.controller.engine)   # nothing to review: say why, disable the buttons
        if notice is not None:
            g.add_markdown(f"**Nothing to review.** {notice}.")
        g.add_html(page_html(panels.hotkey_rows()))   # "?" overlay, Enter / Esc leave a field, folder state
        review = ReviewControls(g)
        self._build_status(review)
        self._build_box_folder(review)
        self._build_frame_folder(review)
        if notice is not None:
            review.disable()
        self._build_view_folder(g)
        self.predictions = PredictionPanel(g, self.session, self.view, self.app.controller, do=self._do,
                                           submit=self.app.submit)   # the "Predictions" and "Review queue" folders
        self._build_side_folders(g)
        self._bind_hotkeys(g)
        self._bind_clicks()

    def _build_status(self, g: Any) -> None:
        self.status = g.add_markdown("Loading ...")
        self.error_panel = g.add_markdown("", visible=False)
        b = g.add_button("Accept all", color="green", hint="Accept every pending box of this frame (G)")
        b.on_click(lambda e: self._do(self.session.accept_all))
        b = g.add_button("Mark verified", color="blue", hint="Every box decided: finish this frame (V)")
        b.on_click(lambda e: self._do(lambda: self.session.mark("verified")))

    def _build_box_folder(self, g: Any) -> None:
        with g.add_folder("Box"):
            self.box_info = g.add_markdown(panels.box_text(None))
            self.f_cx = g.add_number("X (m)", 0.0, step=0.05)
            self.f_cy = g.add_number("Y (m)", 0.0, step=0.05)
            self.f_length = g.add_number("Length (m)", 4.5, step=0.05)
            self.f_width = g.add_number("Width (m)", 1.8, step=0.05)
            self.f_yaw = g.add_number("Yaw (deg)", 0.0, step=0.5)
            for key, h in zip(FIELD_KEYS, (self.f_cx, self.f_cy, self.f_length, self.f_width, self.f_yaw),
                              strict=True):
                h.on_update(self.fields.callback(key, h))
            grp = g.add_button_group("Verdict", ("Accept", "Reject", "Delete"))
            grp.on_click(lambda e: self._do({"Accept": self.session.accept, "Reject": self.session.reject,
                                             "Delete": self.session.delete}[e.target.value], advance=True))
            for label, fn in (("Rotate 90 deg", self.session.rotate90), ("Fit to LiDAR", self._fit)):
                g.add_button(label).on_click(lambda e, fn=fn: self._do(fn))
            self.add_toggle = g.add_checkbox("Add box on next click", False,
                                             hint="Or Shift+click on the ground (I toggles)")
            self.add_toggle.on_update(lambda e: setattr(self, "add_mode", self.add_toggle.value))

    def _build_frame_folder(self, g: Any) -> None:
        with g.add_folder("Frame"):
            grp = g.add_button_group("Go to", ("Previous", "Next", "Next unverified"))
            grp.on_click(lambda e: self._do({"Previous": lambda: self.session.step_frame(-1),
                                             "Next": lambda: self.session.step_frame(1),
                                             "Next unverified": self.session.next_unverified}[e.target.value]))
            self.order_pick = g.add_dropdown("N / P order", FRAME_ORDERS, initial_value=self.session.order,
                                             hint="subset: the review order of the subset; time: the drive's "
                                                  "frames one after another (Shift+N switches)")
            self.order_pick.on_update(lambda e: self._do(lambda: self.session.set_order(self.order_pick.value))
                                      if e.client else None)
            grp = g.add_button_group("History", ("Undo", "Redo", "Reload"))
            grp.on_click(lambda e: self._do({"Undo": self.session.undo, "Redo": self.session.redo,
                                             "Reload": self.session.reload}[e.target.value]))
            g.add_button("Copy boxes of previous frame").on_click(lambda e: self._do(self.session.copy_previous))
            self.note = g.add_text("Note", "", hint="Needed to flag a frame")
            grp = g.add_button_group("Finish", ("Skip", "Flag"))
            grp.on_click(lambda e: self._do(self._skip if e.target.value == "Skip" else self._flag))
            self.scene_pick = g.add_dropdown("Scene", (UNTAGGED, *SCENES), initial_value=UNTAGGED)
            self.scene_n = g.add_number("Also the next N frames", 0, min=0, max=10000, step=1)
            g.add_button("Apply scene").on_click(lambda e: self._do(lambda: self._scene(self.scene_pick.value)))

    def _build_view_folder(self, g: Any) -> None:
        self.legend = Legend(g.add_html(""), self.dynamic_range_db)   # fixed over the canvas (labeltool.legend)
        self.view.on_scale = self.legend.update
        with g.add_folder("View"):
            self.fmt_pick = g.add_dropdown("Radar format", IMAGE_FORMATS, initial_value=self.fmt)
            self.fmt_pick.on_update(lambda e: self._set_format(self.fmt_pick.value) if e.client else None)
            self.contrast = g.add_slider("Dynamic range (dB)", 6.0, 80.0, 1.0, self.dynamic_range_db,
                                         hint="Colour scale from the drive's level (the legend's colour bar) "
                                              "down by this much")
            self.contrast.on_update(lambda e: self._set_contrast(self.contrast.value) if e.client else None)
            self.t_lidar = self._layer_checkbox(g, "LiDAR sweep", True, "lidar")
            self.t_ground = self._layer_checkbox(g, "LiDAR ground returns", False, "ground")
            self.t_3d = self._layer_checkbox(g, "LiDAR at true height", False, "points_3d")
            self.t_rings = self._layer_checkbox(g, "Range rings / azimuth lines", True, "rings")
            self.t_region = self._layer_checkbox(g, "Effective region (30 m, +-60 deg)", True, "region")
            g.add_button("Reset top-down camera").on_click(lambda e: self._reset_camera())

    def _layer_checkbox(self, g: Any, label: str, initial: bool, layer: str) -> Any:
        """A checkbox that shows or hides one layer of the scene."""
        box = g.add_checkbox(label, initial)
        box.on_update(lambda e: self._layers(**{layer: box.value}))
        return box

    def _build_side_folders(self, g: Any) -> None:
        with g.add_folder("Annotator", expand_by_default=False):
            self.name = g.add_text("Name", self.session.annotator)
            g.add_button("Use this name").on_click(
                lambda e: self._do(lambda: self.session.set_annotator(self.name.value)))
        with g.add_folder("Progress", expand_by_default=False):
            self.progress = g.add_markdown("...")
            g.add_button("Refresh progress").on_click(lambda e: self.app.submit(self._refresh_progress, True))
        with g.add_folder("Hotkeys", expand_by_default=False):
            g.add_markdown(panels.hotkey_table())

    def _hotkey_actions(self) -> dict[str, Callable[[], Any]]:
        """panels.HOTKEYS action name -> what it does."""
        s = self.session
        actions: dict[str, Callable[[], Any]] = {
            "next_frame": lambda: self._do(lambda: s.step_frame(1)),
            "prev_frame": lambda: self._do(lambda: s.step_frame(-1)),
            "frame_order": lambda: self._do(s.toggle_order),
            "next_unverified": lambda: self._do(s.next_unverified),
            "next_box": lambda: self._do(lambda: s.select_step(1)),
            "prev_box": lambda: self._do(lambda: s.select_step(-1)),
            "accept": lambda: self._do(s.accept, advance=True),
            "reject": lambda: self._do(s.reject, advance=True),
            "accept_all": lambda: self._do(s.accept_all),
            "verify": lambda: self._do(lambda: s.mark("verified")),
            "skip": lambda: self._do(self._skip),
            "flag": lambda: self._do(self._flag),
            "rotate": lambda: self._do(s.rotate90),
            "fit": lambda: self._do(self._fit),
            "delete": lambda: self._do(s.delete, advance=True),
            "add_mode": self._toggle_add,
            "copy_prev": lambda: self._do(s.copy_previous),
            "undo": lambda: self._do(s.undo),
            "redo": lambda: self._do(s.redo),
            "reload": lambda: self._do(s.reload),
            "format": lambda: self._set_format("img-fft" if self.fmt == "img-music" else "img-music"),
            "lidar": lambda: self._toggle_checkbox(self.t_lidar, "lidar"),
            "camera": self._reset_camera,
            **self.predictions.actions(),
        }
        for scene in SCENES:
            actions[f"scene_{scene}"] = self._scene_action(scene)
        return actions

    def _scene_action(self, scene: str) -> Callable[[], None]:
        return lambda: self._do(lambda: self._scene(scene))

    def _bind_hotkeys(self, g: Any) -> None:
        actions = self._hotkey_actions()
        for hk in panels.HOTKEYS:
            cmd = g.add_command(hk.label, hotkey=hk.key, modifier=hk.modifier)
            cmd.on_trigger(lambda e, fn=actions[hk.action]: self._guard(fn))

    def _bind_clicks(self) -> None:
        scene = self.client.scene
        scene.on_click()(lambda e: self._guard(lambda: self._click(e, add=self.add_mode)))
        scene.on_click(modifier="shift")(lambda e: self._guard(lambda: self._click(e, add=True)))

    # ------------------------------------------------------------------ actions
    def _guard(self, fn: Callable[[], Any]) -> None:
        try:
            fn()
        except Exception as exc:  # noqa: BLE001 - a bug in one action must not take the server down
            traceback.print_exc(file=sys.stderr)
            self._notify(Result(False, f"internal error: {type(exc).__name__}: {exc}", "error"))

    def _do(self, fn: Callable[[], Result], advance: bool = False) -> None:
        """Run one action for this browser and redraw (buttons, hotkeys, drags all come here)."""
        def run() -> None:
            with self.session.lock:
                self.fields.flush()
                r = fn()
                self.render(r, advance)
        self._guard(run)

    def _skip(self) -> Result:
        return self.session.mark("skipped")

    def _flag(self) -> Result:
        note = (self.note.value or "").strip()
        if not note:
            return Result(False, "write a note that says what is wrong, then flag", "warning")
        r = self.session.mark("flagged", note)
        if r.ok:
            self.note.value = ""
        return r

    def _scene(self, scene: str) -> Result:
        return self.session.set_scene(None if scene == UNTAGGED else scene, int(self.scene_n.value or 0))

    def _fit(self) -> Result:
        return self.session.fit_to_lidar(self._points)

    def _toggle_add(self) -> None:
        self.add_mode = not self.add_mode
        self.add_toggle.value = self.add_mode

    def _toggle_checkbox(self, box: Any, layer: str) -> None:
        box.value = not box.value
        self._layers(**{layer: box.value})

    def _click(self, e: Any, add: bool) -> None:
        o, d = np.asarray(e.ray_origin, float), np.asarray(e.ray_direction, float)
        if abs(d[2]) < 1e-9:
            return
        t = -o[2] / d[2]
        if t <= 0:
            return
        x, y = float(o[0] + t * d[0]), float(o[1] + t * d[1])
        with self.session.lock:
            self.fields.flush()
            r = self.session.click(x, y, add=add)
            if add and r.ok and self.add_mode:
                self.add_mode = False
                self.add_toggle.value = False
            self.render(r)

    def _drag_end(self, x: float, y: float, yaw: float) -> None:
        self._do(lambda: self.session.move_to(x, y, yaw))

    # ------------------------------------------------------------------ view state
    def _reset_camera(self) -> None:
        top_down_camera(self.client.camera, self._canvas)

    def _camera_update(self, camera: Any) -> None:
        """Fit the view to the canvas when the browser first reports its size, and after a resize."""
        size = (int(camera.image_width), int(camera.image_height))
        if size != self._canvas:
            self._canvas = size
            self._guard(self._reset_camera)

    def _set_format(self, fmt: str) -> None:
        with self.session.lock:
            self.fmt = fmt
            if self.fmt_pick.value != fmt:
                self.fmt_pick.value = fmt
            self._draw_image()
            self._panels()

    def _set_contrast(self, v: float) -> None:
        with self.session.lock:
            self.dynamic_range_db = float(v)
            self._draw_image()

    def _layers(self, **kw: bool) -> None:
        with self.session.lock:
            self.view.set_layers(**kw)

    # ------------------------------------------------------------------ drawing
    def render(self, r: Result, advance: bool = False) -> None:
        """Redraw after an action: everything on a frame switch, else the boxes and panels.
        advance: a verdict was given, so select the next pending box.

        The panel goes out first, in a batch of its own: the browser applies a batch of GUI
        messages at once, but holds any batch with a scene message until its next 3D frame,
        which takes hundreds of ms with software WebGL. The scene follows in one batch (one
        browser frame applies all of it)."""
        with self.session.lock:
            if self.closed:      # the browser is gone (a typed edit was still committed)
                return
            img = None
            if r.frame_changed:
                img = self._load_frame()
            elif r.ok and advance:
                self._auto_select()
            if not self.batched:   # the benchmark's baseline: scene first, panel after, as they come
                self._draw_scene(r.frame_changed, img)
                self.predictions.redraw()
                self._panels()
                self._notify(r)
                return
            with self.client.atomic():
                self._panels()
                self._notify(r)
            self._wait_sent()
            with self.client.atomic():
                self._draw_scene(r.frame_changed, img)
                self.predictions.redraw()

    def _draw_scene(self, frame_changed: bool, img: RadarImage | None) -> None:
        if frame_changed:
            self._draw_frame(img)
        else:
            self.view.set_boxes(self.session.boxes, self.session.selected_box)

    def _wait_sent(self, timeout_s: float = 0.1) -> None:
        """Wait until viser has taken the messages queued so far off this client's buffer (into
        a websocket batch), so the next ones travel in a batch of their own. Reads viser's
        per-client buffer (AsyncMessageBuffer, viser 1.x); without it, nothing waits."""
        conn = getattr(self.client, "_websock_connection", None)
        buf = conn.get_message_buffer() if conn is not None else None
        pending = getattr(buf, "message_from_id", None)
        if buf is None or pending is None:
            return
        last = buf.message_counter - 1
        self.client.flush()
        deadline = time.monotonic() + timeout_s
        while last in pending and time.monotonic() < deadline:
            time.sleep(0.001)

    def _auto_select(self) -> None:
        """After a verdict, move on to the nearest pending box (keyboard-only review)."""
        b = self.session.selected_box
        if b is None or b.review != "pending":
            self.session.select_first_pending()

    def _load_image(self) -> RadarImage | None:
        f = self.session.frame
        self._errors = [e for e in self._errors if not e.startswith("image")]
        if f is None:
            return None
        try:
            img = load_image(f.files, self.fmt)
            self.view.top_db = drive_scale_top_db(self.app.controller.engine, self.session.c.data_base_dir,
                                                  f.drive_id, self.fmt)   # one colour scale per drive
            return img
        except FrameDataError as exc:
            self._errors.append(f"image: {exc}")
            return None

    def _draw_image(self) -> None:
        img = self._load_image()
        if img is None:
            self.view.set_image(None)
        else:
            self.view.set_image(img.image, img.x_m, img.y_m, self.dynamic_range_db)

    def _load_frame(self) -> RadarImage | None:
        """Read the new frame's image and sweep (errors go to the panel) and select its first box."""
        s = self.session
        self._errors = []
        self._points = None
        img = self._load_image()
        if s.frame is not None:
            try:
                self._points = load_sweep(s.frame.files)
            except FrameDataError as exc:
                self._errors.append(f"sweep: {exc}")
        if s.selected is None:
            s.select_first_pending()
        return img

    def _draw_frame(self, img: RadarImage | None) -> None:
        s = self.session
        if self.naive_redraw:   # the benchmark's baseline: rebuild every node
            self.view.redraw_naive(None if img is None else img.image, None if img is None else img.x_m,
                                   None if img is None else img.y_m, self._points, s.boxes, s.selected_box,
                                   self.dynamic_range_db)
        else:
            if img is None:
                self.view.set_image(None)
            else:
                self.view.set_image(img.image, img.x_m, img.y_m, self.dynamic_range_db)
            self.view.set_points(self._points)
            self.view.set_boxes(s.boxes, s.selected_box)
        self.frames_drawn += 1
        if s.frame is not None:
            self.app.submit(self._after_frame, s.frame.id)

    def _after_frame(self, frame_id: int) -> None:
        """Off the latency path: the ground model for point counts, progress, prefetching."""
        s = self.session
        pts = self._points
        if pts is not None and s.frame is not None and s.frame.id == frame_id:
            s.ground(pts)
            with s.lock:
                if s.frame is not None and s.frame.id == frame_id and not self.closed:
                    self._box_panel()
        if not self.closed:
            self.predictions.refresh_runs()
        self._refresh_progress()
        if not self.closed:
            self.app.prefetch(s, self.fmt)

    def _refresh_progress(self, force: bool = False) -> None:
        if self.closed:
            return
        try:
            p = self.app.controller.progress(self.session.annotator, max_age_s=0.0 if force else 5.0)
            if not self.closed:
                self.progress.content = panels.progress_text(p)
        except Exception as exc:  # noqa: BLE001 - the panel shows the problem instead
            self.progress.content = f"progress unavailable: {exc}"

    def _box_panel(self) -> None:
        s = self.session
        b = s.selected_box
        n = None
        ground = s.cached_ground()
        if b is not None and self._points is not None and ground is not None:
            n = points_in_box(self._points, ground, b.params)
        self.box_info.content = panels.box_text(b, n)
        if b is not None:
            for h, v in ((self.f_cx, b.cx), (self.f_cy, b.cy), (self.f_length, b.length), (self.f_width, b.width),
                         (self.f_yaw, math.degrees(b.yaw))):
                h.value = round(float(v), 3)
        for h in (self.f_cx, self.f_cy, self.f_length, self.f_width, self.f_yaw):
            h.disabled = b is None

    def _panels(self) -> None:
        s = self.session
        self._box_panel()
        if self._errors:
            self.error_panel.content = "**This frame cannot be shown in full:**\n\n" + "\n\n".join(
                f"- {e}" for e in self._errors)
            self.error_panel.visible = True
        else:
            self.error_panel.visible = False
        if s.frame is not None and self.scene_pick.value != scene_label(s.frame.scene):
            self.scene_pick.value = scene_label(s.frame.scene)   # the frame's real state, untagged too
        if self.order_pick.value != s.order:
            self.order_pick.value = s.order
        self.status.content = panels.frame_text(s)

    def _notify(self, r: Result) -> None:
        if r.ok or not r.message:
            return
        color = "red" if r.level == "error" else "yellow" if r.level == "warning" else "blue"
        title = {"error": "Refused", "warning": "Not done"}.get(r.level, "Note")
        self.client.add_notification(title, r.message, auto_close_seconds=8.0, color=color)

    def close(self) -> None:
        self.closed = True
        self.fields.cancel()
        with self.session.lock:
            try:
                self.fields.flush()
            except Exception:  # noqa: BLE001 - the browser is gone; the edit is lost like unsent typing
                pass
            self.session.close()


class LabelApp:
    """The server: a viser server, the controller, and one ClientUI per connected browser."""

    def __init__(self, engine: Any, *, host: str = "127.0.0.1", port: int = 8080, annotator: str = "annotator",
                 config: ControllerConfig | None = None, verbose: bool = False) -> None:
        self.annotator = annotator
        self.controller = Controller(engine, config)
        self.notice = setup_notice(engine)   # `serve` prints it; each page shows its own
        lut("inferno")   # build the radar colour table before the first client waits
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="labeltool-bg")
        self.clients: dict[int, ClientUI] = {}
        self._lock = threading.Lock()
        # viser prints a banner on stdout whatever `verbose` says; our caller prints the URL itself
        with contextlib.redirect_stdout(sys.stderr if verbose else io.StringIO()):
            self.server = viser.ViserServer(host=host, port=port, label="radarlabel", verbose=verbose)
        self.server.gui.configure_theme(control_width="large", dark_mode=True, show_logo=False,
                                        show_share_button=False)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def port(self) -> int:
        return self.server.get_port()

    def _connect(self, client: Any) -> None:
        try:
            ui = ClientUI(self, client)
        except Exception:  # noqa: BLE001
            traceback.print_exc(file=sys.stderr)
            client.add_notification("The label tool failed to start for this page", traceback.format_exc(limit=1),
                                    color="red")
            return
        with self._lock:
            self.clients[client.client_id] = ui

    def _disconnect(self, client: Any) -> None:
        with self._lock:
            ui = self.clients.pop(client.client_id, None)
        if ui is not None:
            ui.close()

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        def run() -> None:
            try:
                fn(*args)
            except Exception:  # background work is best effort (logged)
                log.debug("background task failed", exc_info=True)
        try:
            self._pool.submit(run)
        except RuntimeError:  # shutting down
            pass

    def prefetch(self, session: ReviewSession, fmt: str) -> None:
        """Read and checksum the files of the frames this client will most likely open next."""
        f = session.frame
        if f is None:
            return
        with session_scope(self.controller.engine) as s:
            nxt = [q.next_frame(s, f.id, subset_only=f.in_subset),
                   q.next_unverified_frame(s, after_frame_id=f.id, annotator=session.annotator)]
            views = [session.frame_view(s, x) for x in nxt if x is not None]
        for v in views:
            try:
                load_image(v.files, fmt)
                load_sweep(v.files)
            except FrameDataError:
                pass

    def stop(self) -> None:
        with self._lock:
            uis = list(self.clients.values())
            self.clients.clear()
        for ui in uis:
            ui.close()
        self.server.stop()
        self._pool.shutdown(wait=False, cancel_futures=True)
