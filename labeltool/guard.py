"""Guard rails of the label tool (issue 14, item 13): a database with nothing to review.

A database with no frames (build not run, or every drive failed), or with frames but no
verification subset (sample not run), gives a page where every review action can only be
refused. `setup_notice` says what is missing and which command comes next; `serve` prints it
in the terminal, the page shows it at the top of the panel, and `ReviewControls` disables the
review buttons it recorded
(and hides the button groups, which viser cannot disable).
"""
from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.engine import Engine
from viser import GuiButtonGroupHandle

from db.engine import session_scope
from db.models import Frame

__all__ = ["setup_notice", "ReviewControls"]


def setup_notice(engine: Engine) -> str | None:
    """What the database lacks for review, with the command to run next; None when it has a subset."""
    with session_scope(engine) as s:
        n_frames = s.scalar(select(func.count()).select_from(Frame)) or 0
        n_subset = s.scalar(select(func.count()).select_from(Frame).where(Frame.in_subset.is_(True))) or 0
    if n_frames == 0:
        return ("the database holds no frames: run `radarlabel build DRIVE --db DB`, then `radarlabel autolabel "
                "--db DB` and `radarlabel sample --db DB`, and start `radarlabel serve` again")
    if n_subset == 0:
        return (f"none of the {n_frames} frames is in the verification subset: run `radarlabel sample --db DB` "
                "(after `radarlabel autolabel --db DB`), and start `radarlabel serve` again")
    return None


class ReviewControls:
    """A stand-in for viser's GUI API that records the buttons it adds, so that they can all be
    disabled when there is nothing to review. Everything else passes through."""

    def __init__(self, gui: Any) -> None:
        self._gui = gui
        self.handles: list[Any] = []

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._gui, name)
        if not name.startswith("add_button"):
            return attr

        def add(*args: Any, **kwargs: Any) -> Any:
            handle = attr(*args, **kwargs)
            self.handles.append(handle)
            return handle
        return add

    def disable(self) -> None:
        """Disable every recorded button; hide the button groups (viser cannot disable a group)."""
        for handle in self.handles:
            if isinstance(handle, GuiButtonGroupHandle):
                handle.visible = False
            else:
                handle.disabled = True
