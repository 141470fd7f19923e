"""What a reviewer does to the open frame's boxes: select, accept, reject, delete, edit, rotate,
move, add, copy the previous frame's labels, fit to the LiDAR points. Each action is written once
against labeltool.box_ops and runs wherever the session's mode puts it (the DB, or a gold review's
private copy)."""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from db import queries as q
from db.engine import session_scope
from db.errors import InvalidEditError
from db.validation import finite, validate_human_box
from geometry.angles import wrap_half_pi
from geometry.boxes import rotated_iou
from labeltool.box_ops import BoxOps
from labeltool.config import NEIGHBOUR_RADIUS_M, OVERLAP_IOU, VEHICLE_LENGTH_M, VEHICLE_WIDTH_M
from labeltool.history import Added, AutoEdit, DeletedHuman, Entry, HumanEdit, Multi, ReviewChange
from labeltool.session_base import Outcome, SessionBase
from labeltool.views import BOX_FIELDS, BoxView, Result, item_at, review_order, step_id
from review import queries as lq
from review.fit import FitError, GroundModel, fit_box, ground_model, pi_periodic_mean
from store.frame_files import FrameDataError, load_sweep


class BoxActions(SessionBase):
    # ------------------------------------------------------------------ selection
    def select(self, bid: int | None) -> Result:
        with self.lock:
            if bid is not None and self.box(bid) is None:
                return self.record(Result(False, f"box {bid} is not in this frame", "warning"))
            self.selected = bid
            if bid is not None:
                self.selected_prediction = None
            return self.record(Result(True, "" if bid is None else f"box {bid} selected"))

    def select_step(self, step: int) -> Result:
        """Select the next / previous box in review order (views.review_order)."""
        with self.lock:
            if not self.boxes:
                return self.record(Result(False, "no boxes in this frame", "info"))
            return self.select(step_id([b.id for b in review_order(self.boxes)], self.selected, step))

    def select_first_pending(self) -> Result:
        """Select the nearest pending box in the radar's field of view, else the nearest pending
        one outside it (none left: keep the selection)."""
        with self.lock:
            first = review_order(self.boxes)
            if first and first[0].review == "pending":
                self.selected = first[0].id
            return Result(True, "")

    def box_at(self, x: float, y: float, margin_m: float = 0.5) -> BoxView | None:
        """The box under a ground point (grown by margin_m), nearest centre first."""
        return item_at(self.boxes, x, y, margin_m)

    def _need_selected(self) -> BoxView | Result:
        b = self.selected_box
        if b is None:
            return self.record(Result(False, "select a box first (click it, or J / K)", "info"))
        return b

    # ------------------------------------------------------------------ verdicts
    def accept(self) -> Result:
        b = self._need_selected()
        if isinstance(b, Result):
            return b

        def fn(ops: BoxOps) -> Outcome:
            if b.source == "human" or b.review == "accepted":
                return None, b.id, None
            nb = ops.accept(b.id, b.version)
            return ReviewChange("accept", nb, b.review, "accepted"), b.id, f"accepted box {b.id}"

        r = self.act("accept", fn)
        if r.ok and not r.changed:
            r = self.record(Result(True, f"box {b.id} is already a label"))
        return r

    def reject(self) -> Result:
        b = self._need_selected()
        if isinstance(b, Result):
            return b
        return self._remove(b, "reject")

    def delete(self) -> Result:
        b = self._need_selected()
        if isinstance(b, Result):
            return b
        return self._remove(b, "delete")

    def _remove(self, b: BoxView, verb: str) -> Result:
        def fn(ops: BoxOps) -> Outcome:
            if b.source == "auto":
                if b.review == "rejected":
                    return None, b.id, None
                nb = ops.reject(b.id, b.version) if verb == "reject" else ops.delete(b.id, b.version)
                return ReviewChange(verb, nb, b.review, "rejected"), b.id, f"rejected box {b.id}"
            nb = ops.delete(b.id, b.version)
            return DeletedHuman(verb, nb), None, f"deleted box {b.id}"

        return self.act(verb, fn)

    def accept_all(self) -> Result:
        with self.lock:
            seen = {b.id: b.version for b in self.boxes}
            before = {b.id: b for b in self.boxes}

            def fn(ops: BoxOps) -> Outcome:
                done = ops.accept_all(seen)
                if not done:
                    return None, self.selected, None
                parts: list[Entry] = [
                    ReviewChange("accept", nb, before[nb.id].review if nb.id in before else "pending", "accepted")
                    for nb in done]
                return Multi("accept all", parts), self.selected, f"accepted {len(done)} box(es)"

            r = self.act("accept all", fn)
            if r.ok and not r.changed:
                r = self.record(Result(True, "no pending boxes left to accept"))
            return r

    # ------------------------------------------------------------------ edits
    def edit(self, **vals: float) -> Result:
        """Set some of cx, cy, length, width, yaw (radians) of the selected box."""
        b = self._need_selected()
        if isinstance(b, Result):
            return b
        return self._edit(b, vals, "edit")

    def _edit(self, b: BoxView, vals: dict[str, Any], label: str) -> Result:
        bad = set(vals) - set(BOX_FIELDS)
        if bad:
            return self.record(Result(False, f"cannot edit {', '.join(sorted(bad))}", "warning"))
        try:
            merged = b.values
            merged.update({k: finite(k, v) for k, v in vals.items()})   # any type: refused with the field named
            validate_human_box(**merged)
        except (InvalidEditError, TypeError, ValueError) as exc:
            return self.record(Result(False, f"Invalid: {exc}", "warning"))
        if all(abs(merged[k] - getattr(b, k)) < 1e-9 for k in merged):
            return self.record(Result(True, "no change"))

        def fn(ops: BoxOps) -> Outcome:
            nb = ops.edit(b.id, b.version, **merged)
            # a gold review's history keeps snapshots instead, so the entry only matters in the DB
            entry = HumanEdit(label, nb, b.values, nb.values) if b.source == "human" \
                else AutoEdit(label, b, nb, nb.values)
            return entry, nb.id, f"{label}: box {nb.id} now {nb.length:.2f} x {nb.width:.2f} m, " \
                                 f"yaw {math.degrees(nb.yaw):.1f} deg"

        return self.act(label, fn)

    def rotate90(self) -> Result:
        """Turn the selected box by 90 deg about its centre: its length now lies where its width
        was (the numbers stay canonical, so this shows as length and width swapping axes)."""
        b = self._need_selected()
        if isinstance(b, Result):
            return b
        return self._edit(b, {"yaw": wrap_half_pi(b.yaw + math.pi / 2)}, "rotate 90")

    def move_to(self, cx: float, cy: float, yaw: float) -> Result:
        """A drag of the transform controls ended here."""
        b = self._need_selected()
        if isinstance(b, Result):
            return b
        return self._edit(b, {"cx": cx, "cy": cy, "yaw": wrap_half_pi(yaw)}, "move")

    def add_box(self, x: float, y: float) -> Result:
        """A vehicle-sized box at (x, y), oriented like the boxes around it."""
        with self.lock:
            labels = [b for b in self.boxes if b.is_label]
            if labels:
                arr = np.array([b.params for b in labels])
                d = np.hypot(arr[:, 0] - x, arr[:, 1] - y)
                near = d < NEIGHBOUR_RADIUS_M
                yaw = (pi_periodic_mean(arr[near, 4], 1.0 / (1.0 + d[near])) if near.any()
                       else pi_periodic_mean(arr[:, 4]))
            else:
                yaw = self.c.config.default_yaw
            vals = {"cx": float(x), "cy": float(y), "length": VEHICLE_LENGTH_M, "width": VEHICLE_WIDTH_M,
                    "yaw": wrap_half_pi(yaw)}

            def fn(ops: BoxOps) -> Outcome:
                nb = ops.add(**vals)
                return Added("add", nb), nb.id, f"added box {nb.id} at ({x:.1f}, {y:.1f}) m"

            return self.act("add", fn)

    def copy_previous(self) -> Result:
        """Copy the labels of the drive's previous frame as added boxes, skipping any that overlap
        a box already here."""
        with self.lock:
            if self.frame is None:
                return self.record(Result(False, "no frame is open", "warning"))
            with session_scope(self.c.engine) as s:
                prev = q.frame_by_index(s, self.frame.drive_id, self.frame.index - 1)
                if prev is None:
                    return self.record(Result(False, "this is the first frame of its drive", "info"))
                src = [BoxView.of(b) for b in lq.current_labels(s, prev.id)]
                prev_index = prev.index
            here = np.array([b.params for b in self.boxes if b.is_label]).reshape(-1, 5)
            take = []
            for b in src:
                if len(here) and rotated_iou(np.array([b.params]), here).max() > OVERLAP_IOU:
                    continue
                take.append(b)
            if not take:
                return self.record(Result(True, f"frame {prev_index} has no box that is not here already"))

            def fn(ops: BoxOps) -> Outcome:
                parts: list[Entry] = []
                for b in take:
                    nb = ops.add(**b.values, z=b.z, height=b.height)
                    parts.append(Added("copy", nb))
                return (Multi("copy previous frame", parts), None,
                        f"copied {len(take)} box(es) from frame {prev_index}; skipped {len(src) - len(take)}")

            return self.act("copy previous frame", fn)

    # ------------------------------------------------------------------ fitting to the LiDAR
    def ground(self, points: np.ndarray) -> GroundModel:
        """The fitter's ground model of the open frame's sweep (cached per frame)."""
        fid = self.frame.id if self.frame else -1
        if self._ground_cache is None or self._ground_cache[0] != fid:
            self._ground_cache = (fid, ground_model(points))
        return self._ground_cache[1]

    def cached_ground(self) -> GroundModel | None:
        """The open frame's ground model if ground() has computed it, else None (never computes)."""
        hit = self._ground_cache
        fid = self.frame.id if self.frame else None
        return hit[1] if hit is not None and hit[0] == fid else None

    def fit_to_lidar(self, points: np.ndarray | None = None) -> Result:
        """Re-fit the selected box to the LiDAR points around it (the auto-labeller's fitter)."""
        b = self._need_selected()
        if isinstance(b, Result):
            return b
        assert self.frame is not None   # a box is selected
        try:
            if points is None:
                points = load_sweep(self.frame.files)
            new = fit_box(points, b.params, self.ground(points), self.frame.lidar_xy)
        except (FitError, FrameDataError) as exc:
            return self.record(Result(False, f"fit to LiDAR: {exc}", "warning"))
        return self._edit(b, dict(zip(BOX_FIELDS, map(float, new), strict=True)), "fit to LiDAR")
