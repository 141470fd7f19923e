"""Evaluation support: the simulator's truth boxes at each built frame, into the truth table.

Only for simulated drives (a drive folder with truth/). The buildup's outputs never depend on it:
`radarlabel build` calls this after a drive is built, and it writes nothing but truth_boxes rows
(db.eval_truth), which only evaluation and oracle code read.

Each frame is paired with one radar frame, and the radar clock is true time in the simulator, so
the truth rows of exactly that radar frame (sim.truth radar table) are the boxes at the frame's
radar timestamp: no interpolation is needed.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from sqlalchemy import select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from db.engine import run_write, session_scope
from db.eval_truth import replace_truth_boxes
from db.models import Frame
from sim.truth import Truth, open_truth
from sim.world import VEHICLE_CLASSES


def truth_rows_at(truth: Truth, radar_t: float) -> list[dict]:
    """Truth boxes (radar frame, canonical) of the radar frame recorded at `radar_t`."""
    frames_t = truth.ego["radar_t_true"]
    k = int(np.argmin(np.abs(frames_t - radar_t)))
    if abs(frames_t[k] - radar_t) > 1e-6:
        raise ValueError(f"no simulated radar frame at {radar_t:.6f} s (nearest {frames_t[k]:.6f} s)")
    rows = truth.radar_frame(int(truth.ego["radar_frame"][k]))
    out = []
    for i in range(len(rows.get("id", []))):
        b = rows["radar_box"][i]
        z0, z1 = (float(v) for v in rows["radar_z"][i])
        out.append({"object_id": int(rows["id"][i]), "category": VEHICLE_CLASSES.get(int(rows["cls"][i]), "vehicle"),
                    "cx": float(b[0]), "cy": float(b[1]), "length": float(b[2]), "width": float(b[3]),
                    "yaw": float(b[4]), "z": 0.5 * (z0 + z1), "height": z1 - z0,
                    "radar_visible": bool(rows["radar_visible"][i]), "in_grid": bool(rows["in_bev"][i]),
                    "lidar_points": max(int(rows["lidar_points"][i]), 0)})
    return out


def import_truth(engine: Engine, drive_id: int, drive_path: str | Path) -> int:
    """Replace the truth of every frame of the drive; returns the number of truth boxes stored."""

    truth = open_truth(drive_path)
    with session_scope(engine) as s:
        frames = s.execute(select(Frame.id, Frame.radar_t).where(Frame.drive_id == drive_id)
                           .order_by(Frame.index)).all()
    batch = [(fid, truth_rows_at(truth, float(t))) for fid, t in frames]

    def write(session: Session) -> int:
        return sum(replace_truth_boxes(session, fid, rows) for fid, rows in batch)

    return run_write(engine, write)


__all__ = ["import_truth", "truth_rows_at"]
