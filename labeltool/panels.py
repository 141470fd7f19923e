"""Text of the label tool's side panel: the hotkey table, the selected box's numbers, the frame
line, the progress panel, the predictions layer and the review queue (markdown strings; no
viser import, so they are easy to test)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from db.models import SCENES
from geometry.uncertainty_shapes import ellipse_axes
from labeltool.views import scene_label


@dataclass(frozen=True)
class Hotkey:
    action: str
    label: str
    key: str
    modifier: str | None = None

    @property
    def shown(self) -> str:
        k = {"delete": "Del", "home": "Home", "backspace": "Backspace"}.get(self.key, self.key.upper())
        return f"Shift+{k}" if self.modifier == "shift" else k


# Every review action, its command-palette label and its key. W/A/S/D/Q/E and the arrows belong to
# the camera, and Ctrl/Cmd+K opens viser's command palette, so none of them is used here.
HOTKEYS: tuple[Hotkey, ...] = (
    Hotkey("next_frame", "Next frame", "N"),
    Hotkey("prev_frame", "Previous frame", "P"),
    Hotkey("frame_order", "Switch N / P between subset and time order", "N", "shift"),
    Hotkey("next_unverified", "Next unverified frame", "U"),
    Hotkey("next_box", "Select next box", "J"),
    Hotkey("prev_box", "Select previous box", "K"),
    Hotkey("accept", "Accept box", "Y"),
    Hotkey("reject", "Reject box", "X"),
    Hotkey("accept_all", "Accept all", "G"),
    Hotkey("verify", "Mark verified", "V"),
    Hotkey("skip", "Skip frame", "O"),
    Hotkey("flag", "Flag frame (with the note)", "L"),
    Hotkey("rotate", "Rotate box 90 deg", "R"),
    Hotkey("fit", "Fit box to LiDAR", "F"),
    Hotkey("delete", "Delete box", "delete"),
    Hotkey("add_mode", "Add box on next click", "I"),
    Hotkey("copy_prev", "Copy boxes of previous frame", "C"),
    Hotkey("undo", "Undo", "Z"),
    Hotkey("redo", "Redo", "Z", "shift"),
    Hotkey("reload", "Reload frame", "R", "shift"),
    Hotkey("format", "Switch img-music / img-fft", "M"),
    Hotkey("lidar", "Show / hide LiDAR", "H"),
    Hotkey("next_prediction", "Select next prediction", "B"),
    Hotkey("predictions", "Show / hide predictions", "B", "shift"),
    Hotkey("adopt", "Adopt prediction as label", "T"),
    Hotkey("camera", "Reset top-down camera", "home"),
    *(Hotkey(f"scene_{s}", f"Scene: {s}", str(i + 1)) for i, s in enumerate(SCENES)),
)
HOTKEY = {h.action: h for h in HOTKEYS}


def hotkey_rows() -> list[tuple[str, str]]:
    """(key, action) of every hotkey, for the Hotkeys folder and the "?" overlay."""
    return [(h.shown, h.label) for h in HOTKEYS] + [
        ("Shift+click", "add a box where you click"), ("W A S D Q E, arrows", "camera"),
        ("Enter / Esc", "leave a field (the hotkeys work again)"), ("?", "show / hide this table")]


def hotkey_table() -> str:
    rows = ["| key | action |", "|---|---|"]
    rows += [f"| {k} | {a} |" for k, a in hotkey_rows()]
    return "\n".join(rows)


def _f(v: float | None, fmt: str = ".2f", unit: str = "") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:{fmt}}{unit}"


def box_text(b: Any | None, lidar_points: int | None = None) -> str:
    if b is None:
        return "*No box selected.* Click a box, or press J / K."
    prov = b.provenance if isinstance(b.provenance, dict) else {}
    dets = ", ".join(prov.get("detectors", [])) if prov.get("detectors") else "-"
    stored = f" (auto-label: {b.lidar_points})" if b.lidar_points is not None else ""
    return "\n".join([
        f"**Box {b.id}** · {b.source} · **{b.review}**",
        "",
        "| | |", "|---|---|",
        f"| position | {b.cx:.2f}, {b.cy:.2f} m |",
        f"| size | {b.length:.2f} x {b.width:.2f} m |",
        f"| yaw | {math.degrees(b.yaw):.1f} deg |",
        f"| range / azimuth | {b.range_m:.1f} m / {math.degrees(b.azimuth):.1f} deg |",
        f"| score | {_f(b.score)} |",
        f"| radar AUC | {_f(b.auc)} |",
        f"| LiDAR points | {'-' if lidar_points is None else lidar_points}{stored} |",
        f"| detectors | {dets} |",
    ])


def order_text(session: Any) -> str:
    """Which order N / P follow and the open frame's place in it: "12 of 48 in the subset"."""
    f = session.frame
    active = session.active_order
    place = session.places.get(active)
    where = "in the subset" if active == "subset" else f"in {f.drive_name} by time"
    at = f"{place[0]} of {place[1]} {where}" if place else where
    other = "time" if active == "subset" else "subset"
    why = " (this frame is not in the subset)" if session.order == "subset" and not f.in_subset else ""
    return f"N / P: **{active} order**{why} · {at} · {HOTKEY['frame_order'].shown}: {other} order"


def frame_text(session: Any) -> str:
    f = session.frame
    if f is None:
        return "**No frame open.**"
    tags = [f"**{f.drive_name}** · frame {f.index} · t = {f.radar_t:.2f} s"]
    state = session.mode.title or f.verification   # a gold review shows as such
    counts = session.counts()
    boxes = ", ".join(f"{n} {k}" for k, n in sorted(counts.items())) or "no boxes"
    lines = [" ".join(tags),
             f"state **{state}** · scene **{scene_label(f.scene)}** · "
             f"{'subset #' + str(f.subset_order) if f.in_subset else 'not in the subset'}",
             f"boxes: {boxes}",
             order_text(session),
             f"annotator **{session.annotator}** · saved actions: {session.saved_actions}"]
    if session.read_only:
        lines.append(f"**Read-only:** {session.lease_note}")
    r = session.last_result
    if r.message:
        mark = "" if r.ok else "**Refused:** " if r.level == "error" else "**Note:** "
        lines.append(f"{mark}{r.message}")
    return "  \n".join(lines)


def progress_text(p: dict[str, Any]) -> str:
    target = p["target"]
    done = p["subset_verified"]
    pct = f" ({100.0 * done / target:.1f} %)" if target else ""
    sc = p["scenes"]
    head = "| " + " | ".join(s.capitalize() for s in SCENES) + " |"
    sep = "|" + "---|" * len(SCENES)
    shares = "| " + " | ".join("-" if sc["shares"][s] is None else f"{100 * sc['shares'][s]:.0f} %"
                               for s in SCENES) + " |"
    counts = "| " + " | ".join(str(sc["counts"][s]) for s in SCENES) + " |"
    rate = p["rate"]
    c = p["corrections"]
    lines = [f"**Verified:** {done} of {target} subset frames{pct}", "",
             f"**Scenes of verified frames** (paper Table 2 form; {sc['untagged']} untagged)", "",
             head, sep, shares, counts, "",
             f"**{rate['annotator']}:** {rate['verified']} frames in the last 24 h, "
             f"{_f(rate['frames_per_hour'], '.1f')} frames/h of active time ({rate['verified_total']} in all)", "",
             "**Corrections of the auto labels**", "",
             "| | |", "|---|---|",
             f"| mean position change | {_f(c['mean_position_change_m'], '.2f', ' m')} "
             f"({c['n_corrections']} corrected) |",
             f"| mean yaw change | {_f(c['mean_yaw_change_deg'], '.1f', ' deg')} |",
             f"| rejected | {_f(_pct(c['share_rejected']), '.1f', ' %')} of {c['reviewed_auto']} reviewed |",
             f"| corrected | {_f(_pct(c['share_corrected']), '.1f', ' %')} |",
             f"| added | {_f(_pct(c['share_added']), '.1f', ' %')} of final labels |"]
    ag = p["agreement"]["original"]
    if ag:
        lines += ["", "**Gold agreement** (verified frames re-reviewed blind by another annotator)", "",
                  "| annotator | frames | mean IoU | missed | extra |", "|---|---|---|---|---|"]
        lines += [f"| {who} | {d['frames']} | {_f(d['mean_iou'])} | {d['missed']} | {d['extra']} |"
                  for who, d in ag.items()]
    return "\n".join(lines)


def _pct(v: float | None) -> float | None:
    return None if v is None else 100.0 * v


QUEUE_ORDER_LABELS = {"disagreement": "FP + FN", "sigma": "mean predicted sigma"}


def prediction_text(layer: Any, item: Any | None, run_name: str | None) -> str:
    """The predictions panel: the run, the layer's TP / FP / FN counts, and the selected
    prediction's score, match and uncertainty (1-sigma ellipse semi-axes from its covariance)."""
    if layer.run_id is None or layer.note:
        return f"*{layer.note or 'no model run chosen'}*"
    c = layer.counts
    lines = [f"run **{run_name or layer.run_id}** · {len(layer.items)} predictions: "
             f"{c['TP']} TP, {c['FP']} FP, {c['FN']} FN (IoU {layer.iou_threshold:g})", ""]
    if item is None:
        lines.append("*No prediction selected.* Click one (away from a label), or press B.")
        return "\n".join(lines)
    p = item.pred
    match = (f"TP, label {item.label_id} at IoU {item.iou:.2f}" if item.status == "TP" else "FP, no label at "
             f"IoU >= {layer.iou_threshold:g}")
    lines += [f"**Prediction {p.id}** · score **{_f(p.score)}** · {match}",
              "", "| | |", "|---|---|",
              f"| position | {p.cx:.2f}, {p.cy:.2f} m |",
              f"| size | {p.length:.2f} x {p.width:.2f} m |",
              f"| yaw | {math.degrees(p.yaw):.1f} deg |"]
    cov = p.covariance
    if cov is not None:
        try:
            major, minor, angle = ellipse_axes(cov)
            lines.append(f"| 1-sigma ellipse | {major:.2f} x {minor:.2f} m at {math.degrees(angle):.0f} deg |")
        except ValueError as exc:
            lines.append(f"| covariance | invalid: {exc} |")
        lines.append(f"| sigma x / y | {_f(math.sqrt(max(p.var_x, 0.0)))} / {_f(math.sqrt(max(p.var_y, 0.0)))} m |")
    else:
        lines.append("| uncertainty | none stored (a run without the variance head) |")
    if p.sigma_length is not None:
        lines.append(f"| sigma length / width | {_f(p.sigma_length)} / {_f(p.sigma_width)} m |")
    if p.sigma_yaw is not None:
        lines.append(f"| sigma yaw | {math.degrees(p.sigma_yaw):.1f} deg |")
    if item.adopted_as is not None:
        lines += ["", f"Adopted as label: box {item.adopted_as}."]
    return "\n".join(lines)


def queue_entry_label(rank: int, e: dict[str, Any]) -> str:
    """One review-queue entry as a dropdown option (unique by rank)."""
    where = f"{rank}. {e['drive']} #{e['index']}"
    if e.get("sigma") is not None:
        return f"{where}: sigma {e['sigma']:.2f} m ({e['n_pred']} pred.)"
    return f"{where}: {e['fp'] + e['fn']} ({e['fp']} FP, {e['fn']} FN)"


def queue_text(entries: list[dict[str, Any]] | None, order: str, run_name: str | None,
               error: str | None = None) -> str:
    if error:
        return f"review queue unavailable: {error}"
    if run_name is None:
        return "*No model run with predictions in this database.*"
    if entries is None:
        return f"computing the review queue of **{run_name}** ..."
    what = QUEUE_ORDER_LABELS.get(order, order)
    if not entries:
        return f"run **{run_name}**: no frame with {what} to review"
    return f"run **{run_name}**: {len(entries)} frames, worst first by {what}. Choose one to open it."
