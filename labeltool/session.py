"""ReviewSession: what one browser sees and does, independent of viser.

A session holds one client's annotator name, the open frame, the selected box and an undo / redo
history that lives within the frame. Every action is one DB transaction at the moment it happens
(db.actions through db.engine.run_write): there is no save button, and the transaction also
renews the session's lease on the frame, so the lease check and the write are atomic. A refused
action (someone else's newer row version, a lease held by another annotator, an invalid value)
comes back as a Result with ok=False and a message that says why; the frame is then re-read so
the client sees the current state. Nothing raises to the caller except programming errors.

The session is put together from one module per job: session_base (state and the mode an action
runs in), navigation, box_actions, prediction_actions, history (undo / redo), gold (the blind
gold review as a mode). Finishing a frame, scene tags, undo / redo and clicks are here.
"""
from __future__ import annotations

from db import queries as q
from db.engine import session_scope
from db.models import SCENES
from labeltool.box_actions import BoxActions
from labeltool.box_ops import DBOps
from labeltool.config import MARK_STATES
from labeltool.gold import GoldMode, GoldState
from labeltool.history import SceneChange
from labeltool.navigation import Navigation
from labeltool.prediction_actions import PredictionActions
from labeltool.session_base import Outcome
from labeltool.views import Result, scene_label


class ReviewSession(Navigation, BoxActions, PredictionActions):
    """One client's review state and actions. Thread-safe: viser runs callbacks on a pool."""

    @property
    def gold(self) -> GoldState | None:
        """The private copy of the gold review open now, or None."""
        return self.mode.state if isinstance(self.mode, GoldMode) else None

    # ------------------------------------------------------------------ finishing a frame
    def mark(self, state: str, note: str | None = None) -> Result:
        """verified / skipped / flagged (needs a note); then the next unverified frame when
        advance_after_finish is on. A gold review ends its own way (labeltool.gold)."""
        if state not in MARK_STATES:
            return self.record(Result(False, f"unknown frame state {state!r}", "warning"))
        with self.lock:
            if self.frame is None:
                return self.record(Result(False, "no frame is open", "warning"))
            return self.mode.finish(self, state, note)

    def set_scene(self, scene: str | None, n_next: int = 0) -> Result:
        """Tag this frame (and the next n_next frames of its drive) with a scene."""
        if scene is not None and scene not in SCENES:
            return self.record(Result(False, f"scene {scene!r} is not one of {', '.join(SCENES)}", "warning"))
        with self.lock:
            blocked = self.blocked("scene")
            if blocked is not None:
                return blocked
            try:
                n_next = int(n_next)
            except (TypeError, ValueError, OverflowError):   # OverflowError: int(inf)
                return self.record(Result(False, f"N must be a whole number, got {n_next!r}", "warning"))
            if not 0 <= n_next <= 10_000:
                return self.record(Result(False, f"N = {n_next} is outside 0..10000", "warning"))
            f = self.frame
            assert f is not None   # blocked() answers when no frame is open
            with session_scope(self.c.engine) as s:
                frames = [q.get_frame(s, f.id)] + q.next_frames_of_drive(s, f.id, n_next)
                before = {x.id: x.scene for x in frames}
                versions = {x.id: x.version for x in frames}
            versions[f.id] = f.version

            def fn(ops: DBOps) -> Outcome:
                ver = ops.set_scene(list(before), scene, versions)
                extra = f" and the next {len(before) - 1} frame(s)" if len(before) > 1 else ""
                label = f"scene {scene_label(scene)}"
                return SceneChange(label, before, scene, ver), self.selected, f"{label}{extra}"

            return self.act("scene", fn)

    # ------------------------------------------------------------------ undo / redo
    def undo(self) -> Result:
        return self._history("undo")

    def redo(self) -> Result:
        return self._history("redo")

    def _history(self, verb: str) -> Result:
        with self.lock:
            if not self.history.stacks(verb)[0]:
                return self.record(Result(False, f"nothing to {verb} in this frame", "info"))
            return self.mode.step_history(self, verb)

    # ------------------------------------------------------------------ clicks
    def click(self, x: float, y: float, add: bool = False) -> Result:
        """A click on the ground at (x, y): select the box there; with add, a new box when there
        is none; else clear the selection."""
        with self.lock:
            b = self.box_at(x, y)
            if b is not None:
                return self.select(b.id)
            if not add and self.show_predictions:
                p = self.prediction_at(x, y)
                if p is not None:
                    return self.select_prediction(p.id)
            if add:
                return self.add_box(x, y)
            self.selected_prediction = None
            return self.select(None)

    # ------------------------------------------------------------------ for the view
    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for b in self.boxes:
            out[b.review or "?"] = out.get(b.review or "?", 0) + 1
        return out
