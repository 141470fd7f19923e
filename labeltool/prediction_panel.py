"""The predictions layer and review queue of one browser: their panel folders, hotkey actions and
drawing (a part of app.ClientUI, kept apart so the app's own panel code stays as it was).

- "Predictions": show / hide the layer, choose the model run (default: the newest
  radar-detector run with predictions), the selected prediction's numbers, "Adopt as label".
- "Review queue": frames sorted by FP + FN against the labels, or by mean predicted sigma,
  computed off the request path (review.queries.review_queue via Controller.review_queue,
  cached); choosing an entry opens that frame.

Every action goes through the `do` callable the app passes in (ClientUI._do), so it runs under
the session's lock and is redrawn like every other action. The panel is handed what it uses
(the GUI, the session, the scene, the controller, `do` and `submit`) and never imports the app.
"""
from __future__ import annotations

from typing import Any, Callable

from labeltool import panels
from labeltool.controller import Controller
from labeltool.session import ReviewSession
from labeltool.view import SceneView
from labeltool.views import Result

NO_RUN = "(no model run)"
HIDDEN = "*Show the layer to see the predictions of this frame.*"
CHOOSE = "(choose a frame)"
ORDERS = {"FP + FN": "disagreement", "mean predicted sigma": "sigma"}

Do = Callable[[Callable[[], Result]], None]              # run one action for this browser and redraw
Submit = Callable[[Callable[[], None]], None]            # run work off the request path


class PredictionPanel:
    def __init__(self, gui: Any, session: ReviewSession, view: SceneView, controller: Controller, *,
                 do: Do, submit: Submit) -> None:
        self.session, self.view, self.controller = session, view, controller
        self._do, self._submit = do, submit
        self._runs: dict[str, int] = {}
        self._queue: dict[str, int] = {}
        g = gui
        with g.add_folder("Predictions", expand_by_default=False):
            self.toggle = g.add_checkbox("Show predictions", False,
                                         hint="A model run's predictions with 1- and 2-sigma position ellipses, "
                                              "TP blue / FP red, missed labels (FN) ringed orange (Shift+B)")
            self.toggle.on_update(lambda e: self._do(lambda: self._set_show(bool(self.toggle.value)))
                                  if e.client is not None else None)
            self.run_pick = g.add_dropdown("Model run", (NO_RUN,), initial_value=NO_RUN, disabled=True)
            self.run_pick.on_update(lambda e: self._run_chosen() if e.client is not None else None)
            self.info = g.add_markdown(HIDDEN)
            grp = g.add_button_group("Prediction", ("Previous", "Next"))
            grp.on_click(lambda e: self._do(
                lambda: self.session.select_prediction_step(1 if e.target.value == "Next" else -1)))
            self.adopt_button = g.add_button("Adopt as label", color="violet", disabled=True,
                                             hint="Turn the selected prediction into a human box on this frame (T)")
            self.adopt_button.on_click(lambda e: self._do(self.session.adopt_prediction))
        with g.add_folder("Review queue", expand_by_default=False):
            self.order_pick = g.add_dropdown("Sort by", tuple(ORDERS), initial_value="FP + FN")
            self.order_pick.on_update(lambda e: self.refresh_queue() if e.client is not None else None)
            self.queue_info = g.add_markdown("Frames where the chosen run and the labels disagree most. "
                                             "Press Refresh to list them.")
            self.queue_pick = g.add_dropdown("Frame", (CHOOSE,), initial_value=CHOOSE)
            self.queue_pick.on_update(lambda e: self._queue_chosen() if e.client is not None else None)
            g.add_button("Refresh queue").on_click(lambda e: self.refresh_queue(force=True))

    def actions(self) -> dict[str, Callable[[], Any]]:
        """The hotkey actions of this panel (panels.HOTKEYS names)."""
        s = self.session
        return {"next_prediction": lambda: self._do(lambda: s.select_prediction_step(1)),
                "predictions": lambda: self._do(lambda: self._set_show(not s.show_predictions)),
                "adopt": lambda: self._do(s.adopt_prediction)}

    # ------------------------------------------------------------------ layer
    def _set_show(self, show: bool) -> Result:
        return self.session.set_show_predictions(show)

    def _run_name(self) -> str | None:
        rid = self.session.run_id
        return next((n for n, i in self._runs.items() if i == rid), None if rid is None else str(rid))

    def redraw(self) -> None:
        """Scene and panel of the layer after any action (called by ClientUI.render, under the lock)."""
        s = self.session
        if bool(self.toggle.value) != s.show_predictions:
            self.toggle.value = s.show_predictions
        self.view.layers.predictions = s.show_predictions
        if not s.show_predictions:
            self.view.set_predictions(None)
            self._set(self.info, "content", HIDDEN)
            self._set(self.adopt_button, "disabled", True)
            return
        layer = s.prediction_layer()
        self.view.set_predictions(layer, s.selected_prediction)
        self._set(self.info, "content",
                  panels.prediction_text(layer, layer.item(s.selected_prediction), self._run_name()))
        self._set(self.adopt_button, "disabled", s.selected_prediction is None)

    @staticmethod
    def _set(handle: Any, prop: str, value: Any) -> None:
        """Assign a GUI property only when it changes (every action redraws this panel)."""
        if getattr(handle, prop) != value:
            setattr(handle, prop, value)

    def refresh_runs(self) -> None:
        """The run dropdown's choices (off the frame-switch path: after each frame is drawn)."""
        runs = self.controller.prediction_runs()
        self._runs = {name: rid for rid, name in runs}
        names = tuple(self._runs) or (NO_RUN,)
        if tuple(self.run_pick.options) != names:
            self.run_pick.options = names
        self._set(self.run_pick, "disabled", not self._runs)
        current = self._run_name()
        if current in self._runs and self.run_pick.value != current:
            self.run_pick.value = current

    def _run_chosen(self) -> None:
        rid = self._runs.get(self.run_pick.value)
        if rid is None:
            return
        self._do(lambda: self.session.set_run(rid))
        self.refresh_queue()

    # ------------------------------------------------------------------ queue
    def refresh_queue(self, force: bool = False) -> None:
        """Fill the Frame dropdown from the review queue, computed in the background: afresh with
        force (the Refresh button), else a list of the last queue_max_age_s seconds may serve."""
        s = self.session
        order = ORDERS.get(self.order_pick.value, "disagreement")
        run, name = s.run_id, self._run_name()
        if run is None:
            self.queue_info.content = panels.queue_text(None, order, None)
            return
        self.queue_info.content = panels.queue_text(None, order, name)

        def work() -> None:
            try:
                entries = self.controller.review_queue(run, order, max_age_s=0.0 if force else None)
            except Exception as exc:  # noqa: BLE001 - the panel says what went wrong
                self.queue_info.content = panels.queue_text(None, order, name, f"{type(exc).__name__}: {exc}")
                return
            labels = [panels.queue_entry_label(i + 1, e) for i, e in enumerate(entries)]
            self._queue = dict(zip(labels, (e["frame_id"] for e in entries), strict=True))
            self.queue_pick.options = (CHOOSE, *labels)
            self.queue_pick.value = CHOOSE
            self.queue_info.content = panels.queue_text(entries, order, name)

        self._submit(work)

    def _queue_chosen(self) -> None:
        fid = self._queue.get(self.queue_pick.value)
        if fid is None:
            return
        self._do(lambda: self.session.open_frame(fid))
