"""The predictions layer of a session: a model run's predictions of the open frame (never labels:
they cannot be selected as boxes or reviewed), matched to the frame's current labels (TP / FP /
FN, labeltool.predictions.match_layer). A selected prediction can be adopted as a label
(db.actions.adopt_prediction), undone like an added box."""
from __future__ import annotations

from db.engine import session_scope
from db.models import ModelRun
from labeltool.box_ops import DBOps
from labeltool.history import Added
from labeltool.predictions import match_layer
from labeltool.session_base import Outcome, SessionBase
from labeltool.views import PredictionLayer, PredictionView, Result, item_at, step_id


class PredictionActions(SessionBase):
    @property
    def selected_prediction_view(self) -> PredictionView | None:
        return self.prediction(self.selected_prediction)

    def set_run(self, run_id: int) -> Result:
        """Show the predictions of another model run (radar_detector runs with predictions)."""
        with self.lock:
            try:
                run_id = int(run_id)
            except (TypeError, ValueError):
                return self.record(Result(False, f"model run must be a number, got {run_id!r}", "warning"))
            with session_scope(self.c.engine) as s:
                run = s.get(ModelRun, run_id)
                if run is None:
                    return self.record(Result(False, f"no model run with id {run_id}", "warning"))
                name = run.name
                self.run_id = run_id
                if self.frame is not None:
                    self.read_predictions(s)
            self.selected_prediction = None
            return self.record(Result(True, f"predictions of run {name}: {len(self.predictions)} on this frame"))

    def set_show_predictions(self, show: bool) -> Result:
        with self.lock:
            self.show_predictions = bool(show)
            if not self.show_predictions:
                self.selected_prediction = None
            if self.show_predictions and self.run_id is None:
                return self.record(Result(True, "no model run with predictions in this database"))
            return self.record(Result(True, ""))

    def prediction_layer(self) -> PredictionLayer:
        """TP / FP of each prediction and the FN labels, against the frame's current labels (its
        non-rejected auto and human boxes, as shown), with detector.metrics.match_frame."""
        thr = self.c.config.prediction_iou
        hidden = self.mode.refusal("predictions")
        if hidden is not None:
            return PredictionLayer(self.run_id, iou_threshold=thr, note=hidden)
        if self.run_id is None:
            return PredictionLayer(None, iou_threshold=thr, note="no model run with predictions in this database")
        return match_layer(self.run_id, self.boxes, self.predictions, thr)

    def prediction_at(self, x: float, y: float, margin_m: float = 0.5) -> PredictionView | None:
        """The prediction under a ground point (grown by margin_m), nearest centre first."""
        return item_at(self.predictions, x, y, margin_m)

    def select_prediction(self, pid: int | None) -> Result:
        """Select a prediction (for its numbers and for Adopt); clears the label selection, so the
        label hotkeys never act on it by accident."""
        with self.lock:
            if pid is None:
                self.selected_prediction = None
                return self.record(Result(True, ""))
            p = self.prediction(pid)
            if p is None:
                return self.record(Result(False, f"prediction {pid} is not one of this frame's predictions of the "
                                          "chosen run", "warning"))
            self.selected_prediction = p.id
            self.selected = None
            score = f", score {p.score:.2f}" if p.score is not None else ""
            return self.record(Result(True, f"prediction {p.id} selected{score}"))

    def select_prediction_step(self, step: int) -> Result:
        """Select the next / previous prediction, highest score first (the layer is shown)."""
        with self.lock:
            self.show_predictions = True
            if not self.predictions:
                why = "no model run with predictions" if self.run_id is None else "no predictions on this frame"
                return self.record(Result(False, why, "info"))
            order = sorted(self.predictions, key=lambda p: (-(p.score or 0.0), p.id))
            return self.select_prediction(step_id([p.id for p in order], self.selected_prediction, step))

    def adopt_prediction(self) -> Result:
        """Turn the selected prediction into a human box on this frame (db.actions.adopt_prediction:
        audited, provenance kept); undo deletes it, redo restores it. The new box is selected."""
        with self.lock:
            blocked = self.blocked("adopt")
            if blocked is not None:
                return blocked
            p = self.selected_prediction_view
            if p is None:
                return self.record(Result(False, "select a prediction first (show the predictions layer, then "
                                          "click one or press B)", "info"))
            item = self.prediction_layer().item(p.id)
            if item is not None and item.adopted_as is not None:
                return self.record(Result(False, f"prediction {p.id} was already adopted as box {item.adopted_as}",
                                          "warning"))

            def fn(ops: DBOps) -> Outcome:
                nb = ops.adopt(p.id)
                return Added("adopt prediction", nb), nb.id, \
                    f"adopted prediction {p.id} as box {nb.id} ({nb.length:.2f} x {nb.width:.2f} m)"

            r = self.act("adopt prediction", fn)
            if r.ok:
                self.selected_prediction = None
            return r
