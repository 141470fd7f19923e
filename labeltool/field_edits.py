"""Typed number-field edits of the selected box, committed as one edit after a pause in typing.

viser's number fields send every keystroke. Committing each would write a row version per digit
and make undo step through half-typed numbers, so the values are collected per box and committed
together EDIT_DEBOUNCE_S after the last keystroke, or at once when any other action comes first
(ClientUI._do flushes before it acts). A value set by the server (a new selection) is ignored.
"""
from __future__ import annotations

import math
import threading
from typing import Any, Callable

from labeltool.controller import ReviewSession
from labeltool.views import Result

EDIT_DEBOUNCE_S = 0.4
FIELD_KEYS = ("cx", "cy", "length", "width", "yaw_deg")


class FieldEdits:
    """The pending typed values of one browser; `render` shows the result of a commit."""

    def __init__(self, session: ReviewSession, render: Callable[[Result], None],
                 guard: Callable[[Callable[[], Any]], None]) -> None:
        self.session = session
        self._render = render
        self._guard = guard
        self._pending: dict[str, float] = {}
        self._box: int | None = None
        self._timer: threading.Timer | None = None

    def callback(self, key: str, handle: Any) -> Callable[[Any], None]:
        """The on_update callback of the field for `key` (one of FIELD_KEYS)."""
        def cb(event: Any) -> None:
            if event.client is None:   # set by the server (a new selection), not typed
                return
            with self.session.lock:
                b = self.session.selected_box
                if b is None:
                    return
                if self._box not in (None, b.id):
                    self.flush()
                self._box = b.id
                self._pending[key] = float(handle.value)
                self.cancel()
                self._timer = threading.Timer(EDIT_DEBOUNCE_S, lambda: self._guard(self._commit))
                self._timer.daemon = True
                self._timer.start()
        return cb

    def cancel(self) -> None:
        """Stop the pause timer (the values stay pending)."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _commit(self) -> None:
        with self.session.lock:
            self.flush()   # renders the result itself

    def flush(self) -> Result | None:
        """Commit the typed values as one edit of the box they were typed for, if it is still selected."""
        self.cancel()
        if not self._pending:
            return None
        vals, bid = dict(self._pending), self._box
        self._pending.clear()
        self._box = None
        if bid is None or self.session.selected != bid:
            return None
        if "yaw_deg" in vals:
            vals["yaw"] = math.radians(vals.pop("yaw_deg"))
        r = self.session.edit(**vals)
        self._render(r)
        return r
