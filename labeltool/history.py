"""The undo / redo history of one open frame. Undo and redo are DB actions too. The history keeps
the version each row had after this session's own last write of it (History.versions, whichever
action, undo or redo wrote it): an undo expects those, so undoing a run of one's own edits of a
box goes through, while undoing a change someone else has since overwritten is refused like any
stale edit. The versions an entry keeps are what it saw, used for rows the session never wrote."""
from __future__ import annotations

from labeltool.box_ops import DBOps, RowVersions
from labeltool.views import BoxView


class Entry:
    """One undoable action: undo(ops) / redo(ops) run inside one transaction and return the box
    id to select afterwards."""

    label = "action"

    def undo(self, ops: DBOps) -> int | None:  # pragma: no cover - interface
        raise NotImplementedError

    def redo(self, ops: DBOps) -> int | None:  # pragma: no cover - interface
        raise NotImplementedError


class History:
    """Two stacks of entries; a new action clears the redo stack. A refused undo or redo stays
    where it was (it applies again once the other change is undone, or never)."""

    def __init__(self) -> None:
        self.undo: list[Entry] = []
        self.redo: list[Entry] = []
        self.versions = RowVersions()   # row -> version this session's own last write left

    def push(self, entry: Entry) -> None:
        self.undo.append(entry)
        self.redo.clear()

    def clear(self) -> None:
        self.undo.clear()
        self.redo.clear()
        self.versions.clear()

    def stacks(self, verb: str) -> tuple[list[Entry], list[Entry]]:
        """(the stack an undo / redo takes its entry from, the stack it goes to)."""
        return (self.undo, self.redo) if verb == "undo" else (self.redo, self.undo)


class ReviewChange(Entry):
    def __init__(self, label: str, box: BoxView, before: str | None, after: str) -> None:
        self.label, self.bid, self.before, self.after, self.v = label, box.id, before, after, box.version

    def undo(self, ops: DBOps) -> int | None:
        nb = ops.set_review(self.bid, self.before, self.v)
        self.v = nb.version
        return nb.id

    def redo(self, ops: DBOps) -> int | None:
        nb = ops.set_review(self.bid, self.after, self.v)
        self.v = nb.version
        return nb.id


class HumanEdit(Entry):
    def __init__(self, label: str, box: BoxView, before: dict[str, float], after: dict[str, float]) -> None:
        self.label, self.bid, self.before, self.after, self.v = label, box.id, before, after, box.version

    def undo(self, ops: DBOps) -> int | None:
        nb = ops.edit(self.bid, self.v, **self.before)
        self.v = nb.version
        return nb.id

    def redo(self, ops: DBOps) -> int | None:
        nb = ops.edit(self.bid, self.v, **self.after)
        self.v = nb.version
        return nb.id


class AutoEdit(Entry):
    """An edit of an auto box: the auto box is superseded by a new human correction."""

    def __init__(self, label: str, auto: BoxView, human: BoxView, after: dict[str, float]) -> None:
        self.label, self.aid, self.before_review = label, auto.id, auto.review
        self.hid, self.hv, self.after = human.id, human.version, after
        self.av: int | None = None     # the auto box's version after the last undo

    def undo(self, ops: DBOps) -> int | None:
        auto = ops.revert(self.hid, self.hv)
        if self.before_review != "pending":
            auto = ops.set_review(self.aid, self.before_review, auto.version)
        self.av = auto.version
        return self.aid

    def redo(self, ops: DBOps) -> int | None:
        assert self.av is not None, "redo follows an undo"
        h = ops.edit(self.aid, self.av, **self.after)
        ops.written.moved[self.hid] = h.id    # later entries that name the old correction act on this one
        self.hid, self.hv = h.id, h.version
        return self.hid


class Added(Entry):
    def __init__(self, label: str, box: BoxView) -> None:
        self.label, self.bid, self.v = label, box.id, box.version

    def undo(self, ops: DBOps) -> int | None:
        self.v = ops.delete(self.bid, self.v).version
        return None

    def redo(self, ops: DBOps) -> int | None:
        nb = ops.restore(self.bid, self.v)
        self.v = nb.version
        return nb.id


class DeletedHuman(Added):
    """A deleted human box: Added the other way round (undo restores it, redo deletes it)."""

    undo = Added.redo
    redo = Added.undo


class Multi(Entry):
    def __init__(self, label: str, parts: list[Entry]) -> None:
        self.label, self.parts = label, parts

    def undo(self, ops: DBOps) -> int | None:
        for p in reversed(self.parts):
            p.undo(ops)
        return None

    def redo(self, ops: DBOps) -> int | None:
        for p in self.parts:
            p.redo(ops)
        return None


class MarkChange(Entry):
    def __init__(self, label: str, before: tuple[str, str | None], after: tuple[str, str | None], v: int) -> None:
        self.label, self.before, self.after, self.v = label, before, after, v

    def undo(self, ops: DBOps) -> int | None:
        self.v = ops.mark(self.before[0], self.before[1], self.v)
        return None

    def redo(self, ops: DBOps) -> int | None:
        self.v = ops.mark(self.after[0], self.after[1], self.v)
        return None


class SceneChange(Entry):
    def __init__(self, label: str, before: dict[int, str | None], after: str | None, versions: dict[int, int]) -> None:
        self.label, self.before, self.after, self.ver = label, before, after, versions

    def undo(self, ops: DBOps) -> int | None:
        groups: dict[str | None, list[int]] = {}
        for fid, sc in self.before.items():
            groups.setdefault(sc, []).append(fid)
        for sc, ids in groups.items():
            self.ver.update(ops.set_scene(ids, sc, {i: self.ver[i] for i in ids}))
        return None

    def redo(self, ops: DBOps) -> int | None:
        ids = list(self.before)
        self.ver.update(ops.set_scene(ids, self.after, {i: self.ver[i] for i in ids}))
        return None
