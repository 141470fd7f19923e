"""Checks on values before they reach a row, with messages that name the field and the limit.

Human edits get the strict limits (a vehicle-sized box, inside the sensor's reach); auto labels and
predictions only have to be finite with positive sizes. Boxes are stored in DESIGN.md's canonical
form: length >= width and yaw in [-pi/2, pi/2). Turning (l, w, yaw) into (w, l, yaw + pi/2) is
the same rectangle, so canonicalising never moves a box.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

from db.errors import InvalidEditError
from geometry.angles import wrap_half_pi

MIN_SIZE_M = 0.3      # a human box's length and width lie strictly between these
MAX_SIZE_M = 30.0
MAX_ABS_POS_M = 200.0  # beyond the radar's 153.6 m maximum range with margin
MAX_HEIGHT_M = 10.0
MAX_ABS_Z_M = 20.0
MAX_ANNOTATOR_LEN = 64
MAX_NOTE_LEN = 2000

BOX_FIELDS = ("cx", "cy", "length", "width", "yaw")
AUTO_BOX_OPTIONAL = ("z", "height", "score", "auc", "provenance", "lidar_points", "model_run_id")
PREDICTION_FIELDS = ("var_x", "cov_xy", "var_y", "sigma_length", "sigma_width", "sigma_yaw",
                     "sigma_x_o", "sigma_y_o", "sigma_w_o", "sigma_h_o", "sigma_cos", "sigma_sin")


def _short(value: Any) -> str:
    """repr(value) cut to 60 characters, for messages (a 400-digit int stays readable)."""
    try:
        r = repr(value)
    except ValueError:   # an int past Python's 4300-digit str limit
        return f"an {type(value).__name__} too large to print"
    return r if len(r) <= 60 else r[:57] + "..."


def finite(name: str, value: Any) -> float:
    """value as a float, or InvalidEditError when it is not a finite real number."""
    if isinstance(value, bool) or value is None:
        raise InvalidEditError(f"{name} must be a finite number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):   # OverflowError: an int beyond float range
        raise InvalidEditError(f"{name} must be a finite number, got {_short(value)}") from None
    if not math.isfinite(v):
        raise InvalidEditError(f"{name} must be a finite number, got {v}")
    return v


def canonical_box(cx: float, cy: float, length: float, width: float,
                  yaw: float) -> tuple[float, float, float, float, float]:
    """The same rectangle with length >= width and yaw in [-pi/2, pi/2)."""
    if width > length:
        length, width, yaw = width, length, yaw + math.pi / 2
    return cx, cy, length, width, float(wrap_half_pi(yaw))


def validate_human_box(cx: Any, cy: Any, length: Any, width: Any, yaw: Any,
                       z: Any = None, height: Any = None) -> dict[str, float | None]:
    """Strict checks for a box a person drew or edited; returns the canonical values."""
    vals = {k: finite(k, v) for k, v in zip(BOX_FIELDS, (cx, cy, length, width, yaw), strict=True)}
    for k in ("cx", "cy"):
        if abs(vals[k]) > MAX_ABS_POS_M:
            raise InvalidEditError(f"{k} = {vals[k]:.2f} m is outside +-{MAX_ABS_POS_M:.0f} m of the radar")
    for k in ("length", "width"):
        if not MIN_SIZE_M < vals[k] < MAX_SIZE_M:
            raise InvalidEditError(f"{k} = {vals[k]:.3g} m is outside the allowed {MIN_SIZE_M}..{MAX_SIZE_M:.0f} m")
    out: dict[str, float | None] = dict(zip(BOX_FIELDS, canonical_box(*(vals[k] for k in BOX_FIELDS)), strict=True))
    out["z"] = None if z is None else finite("z", z)
    if out["z"] is not None and abs(out["z"]) > MAX_ABS_Z_M:
        raise InvalidEditError(f"z = {out['z']:.2f} m is outside +-{MAX_ABS_Z_M:.0f} m")
    out["height"] = None if height is None else finite("height", height)
    if out["height"] is not None and not MIN_SIZE_M < out["height"] < MAX_HEIGHT_M:
        raise InvalidEditError(f"height = {out['height']:.3g} m is outside {MIN_SIZE_M}..{MAX_HEIGHT_M:.0f} m")
    return out


def validate_machine_box(box: Mapping[str, Any], *, prediction: bool = False) -> dict[str, Any]:
    """Checks for an auto label or prediction (finite, positive sizes); returns column values."""
    allowed = set(BOX_FIELDS) | set(AUTO_BOX_OPTIONAL) | (set(PREDICTION_FIELDS) if prediction else set())
    unknown = set(box) - allowed
    if unknown:
        raise ValueError(f"unknown box field(s) {', '.join(sorted(unknown))}")
    missing = [k for k in BOX_FIELDS if k not in box]
    if missing:
        raise ValueError(f"box lacks {', '.join(missing)}")
    vals = {k: finite(k, box[k]) for k in BOX_FIELDS}
    for k in ("length", "width"):
        if vals[k] <= 0:
            raise InvalidEditError(f"{k} = {vals[k]} m must be positive")
    out: dict[str, Any] = dict(zip(BOX_FIELDS, canonical_box(*(vals[k] for k in BOX_FIELDS)), strict=True))
    for k in ("z", "height", "score", "auc", *(PREDICTION_FIELDS if prediction else ())):
        if box.get(k) is not None:
            out[k] = finite(k, box[k])
    if box.get("provenance") is not None:
        out["provenance"] = box["provenance"]
    for k in ("lidar_points", "model_run_id"):
        if box.get(k) is not None:
            v = box[k]
            if isinstance(v, bool) or not hasattr(v, "__index__"):
                raise InvalidEditError(f"{k} must be an integer, got {v!r}")
            out[k] = int(v)
    return out


def annotator_name(name: Any) -> str:
    """A clean annotator name: non-empty, printable, at most 64 characters."""
    if not isinstance(name, str) or not name.strip():
        raise InvalidEditError(f"annotator name must be a non-empty string, got {name!r}")
    name = name.strip()
    if len(name) > MAX_ANNOTATOR_LEN or not name.isprintable():
        raise InvalidEditError(f"annotator name {name[:80]!r} must be printable and at most "
                               f"{MAX_ANNOTATOR_LEN} characters")
    return name


def note_text(note: Any) -> str | None:
    if note is None:
        return None
    if not isinstance(note, str):
        raise InvalidEditError(f"note must be text, got {type(note).__name__}")
    note = note.strip()
    if len(note) > MAX_NOTE_LEN:
        raise InvalidEditError(f"note is {len(note)} characters; at most {MAX_NOTE_LEN} are allowed")
    return note or None
