"""Reading a simulated drive's truth/ folder: the oracle for evaluation code only.

The pipeline (autolabel/, labeltool/, detector training on labels) must never import this
module; evaluation and oracle code use it to score calibration, clock sync, re-packing and
detection against what really happened. Layout and columns: docs/drive-format.md.
"""
from __future__ import annotations

import json
import math
from functools import cached_property
from pathlib import Path

import numpy as np

from geometry.boxes import transform_boxes
from geometry.frames import invert
from store.drive import CHUNK_RE, TRUTH_DIR, numbered_files


def _load_tables(folder: Path) -> dict[str, np.ndarray]:
    parts = []
    for f in numbered_files(folder, CHUNK_RE):
        with np.load(f, allow_pickle=False) as z:
            if z.files:
                parts.append({k: z[k] for k in z.files})
    if not parts:
        return {}
    keys = [k for k in parts[0]]
    return {k: np.concatenate([p[k] for p in parts if k in p]) for k in keys}


class Truth:
    """Truth of one simulated drive (radar clock = true time; see meta['clock'])."""

    def __init__(self, drive_path: str | Path):
        self.path = Path(drive_path) / TRUTH_DIR
        f = self.path / "meta.json"
        if not f.is_file():
            raise FileNotFoundError(f"{drive_path} has no truth/meta.json (not a simulated drive, or incomplete)")
        self.meta = json.loads(f.read_text())

    # -------------------------------------------------------------- calibration and clocks
    @property
    def T_ego_radar(self) -> np.ndarray:
        return np.array(self.meta["extrinsics"]["T_ego_radar"])

    @property
    def T_ego_lidar(self) -> np.ndarray:
        return np.array(self.meta["extrinsics"]["T_ego_lidar"])

    @property
    def T_radar_lidar(self) -> np.ndarray:
        return np.array(self.meta["extrinsics"]["T_radar_lidar"])

    @property
    def clock_offset(self) -> float:
        """LiDAR clock minus radar clock (s): t_radar = t_lidar - clock_offset."""
        return float(self.meta["clock"]["lidar_offset_s"])

    def reflectors(self, frame: str = "radar") -> np.ndarray:
        """(N, 3) centres of the calibration reflectors in 'radar', 'lidar' or 'ego' frame."""
        return np.array([r[frame] for r in self.meta["calibration"]["reflectors"]]).reshape(-1, 3)

    # -------------------------------------------------------------- scenes and ego
    @property
    def segments(self) -> list[dict]:
        return list(self.meta["segments"])

    def scene_at(self, t_radar: float) -> str:
        for s in self.segments:
            if s["t_start"] <= t_radar < s["t_end"]:
                return s["scene"]
        return self.segments[-1]["scene"] if self.segments else "other"

    @cached_property
    def ego(self) -> dict[str, np.ndarray]:
        with np.load(self.path / "ego.npz", allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    # -------------------------------------------------------------- object tables
    @cached_property
    def radar_table(self) -> dict[str, np.ndarray]:
        """One row per (radar frame, vehicle within 80 m of the ego)."""
        return _load_tables(self.path / "radar")

    @cached_property
    def lidar_table(self) -> dict[str, np.ndarray]:
        """One row per (LiDAR sweep, vehicle), at the sweep's start time."""
        return _load_tables(self.path / "lidar")

    @staticmethod
    def _rows(table: dict, mask: np.ndarray) -> dict[str, np.ndarray]:
        return {k: v[mask] for k, v in table.items()}

    def radar_frame(self, i: int) -> dict[str, np.ndarray]:
        """Truth rows of radar frame i."""
        t = self.radar_table
        return self._rows(t, t["frame"] == i) if t else {}

    def lidar_sweep(self, j: int) -> dict[str, np.ndarray]:
        t = self.lidar_table
        return self._rows(t, t["frame"] == j) if t else {}

    def boxes_at(self, t: float, clock: str = "radar") -> dict[str, np.ndarray]:
        """Vehicle boxes at any time, linearly interpolated between the two radar frames that
        bracket it (20 ms apart). `clock`: 'radar' (= true time) or 'lidar'. Returns ids, ego
        boxes (cx, cy, l, w, heading), radar boxes (normalised, DESIGN.md), cls, parked."""
        if clock == "lidar":
            t = t - self.clock_offset
        elif clock != "radar":
            raise ValueError(f"clock must be 'radar' or 'lidar', got {clock!r}")
        tab = self.radar_table
        frames_t = self.ego["radar_t_true"]
        k = int(np.clip(np.searchsorted(frames_t, t, side="right") - 1, 0, max(frames_t.size - 2, 0)))
        f = (t - frames_t[k]) / max(frames_t[min(k + 1, frames_t.size - 1)] - frames_t[k], 1e-9)
        a = tab["frame"] == self.ego["radar_frame"][k]
        b = tab["frame"] == self.ego["radar_frame"][min(k + 1, frames_t.size - 1)]
        ia, ib = np.flatnonzero(a), np.flatnonzero(b)
        common, xa, xb = np.intersect1d(tab["id"][ia], tab["id"][ib], return_indices=True)
        ra, rb = ia[xa], ib[xb]
        ea, eb = tab["ego_box"][ra], tab["ego_box"][rb]
        box = ea[:, :5] + f * (eb[:, :5] - ea[:, :5])
        dyaw = np.mod(eb[:, 4] - ea[:, 4] + math.pi, 2 * math.pi) - math.pi
        box[:, 4] = ea[:, 4] + f * dyaw
        radar = transform_boxes(box, invert(self.T_ego_radar)) if len(box) else np.zeros((0, 5))
        return {"id": common, "ego_box": box, "radar_box": radar, "cls": tab["cls"][ra],
                "parked": tab["parked"][ra], "radar_visible": tab["radar_visible"][ra] & tab["radar_visible"][rb]}


def open_truth(drive_path: str | Path) -> Truth:
    return Truth(drive_path)
