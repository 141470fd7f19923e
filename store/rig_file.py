"""A rig file (`rig.yaml`): the sensors of a recording vehicle and their nominal (CAD) mounts, for
drives imported from real recordings (docs/drive-format.md, docs/import.md).

    rig_id: my-van-1
    radar: {board: awr1843boost, mount: {x: 3.6, y: 0.8, z: 0.5, roll_deg: 0, pitch_deg: 0, yaw_deg: 45}}
    lidar: {model: velodyne-hdl64e, mount: {x: 1.2, y: 0.0, z: 1.9, roll_deg: 0, pitch_deg: 0, yaw_deg: 0}}

Mounts are in the ego frame (x forward, y left, z up; metres), angles in degrees at this edge
and radians inside. `rig_mounts` gives drive.json's `mounts` section: each mount with radians and
`yaw_deg`, plus `T_ego_radar` and `T_ego_lidar` as 4x4 lists, the form calibration reads.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import yaml

from geometry.frames import pose_matrix

__all__ = ["RigError", "read_rig", "rig_mounts"]

_MOUNT_KEYS = ("x", "y", "z", "roll_deg", "pitch_deg", "yaw_deg")


class RigError(ValueError):
    """A rig file that cannot describe a rig (the message names the file and the field)."""


def _mount(d: Any, where: str) -> dict[str, float]:
    if not isinstance(d, dict):
        raise RigError(f"{where}: a mount is a mapping of {', '.join(_MOUNT_KEYS)}")
    missing = [k for k in _MOUNT_KEYS if k not in d]
    if missing:
        raise RigError(f"{where}: the mount lacks {', '.join(missing)}")
    out = {}
    for k in _MOUNT_KEYS:
        try:
            v = float(d[k])
        except (TypeError, ValueError):
            raise RigError(f"{where}.{k}: {d[k]!r} is not a number") from None
        if not math.isfinite(v):
            raise RigError(f"{where}.{k}: {v} is not finite")
        out[k] = v
    return out


def read_rig(path: str | Path) -> dict[str, Any]:
    """The checked rig: `rig_id`, `radar` {board, mount}, `lidar` {model, mount} (mounts in degrees)."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise RigError(f"{p}: cannot read the rig file ({exc})") from None
    if not isinstance(data, dict):
        raise RigError(f"{p}: a rig file is a mapping with rig_id, radar and lidar")
    for key in ("rig_id", "radar", "lidar"):
        if key not in data:
            raise RigError(f"{p}: no `{key}`")
    radar, lidar = data["radar"], data["lidar"]
    if not isinstance(radar, dict) or "board" not in radar:
        raise RigError(f"{p}: radar needs `board` and `mount`")
    if not isinstance(lidar, dict) or "model" not in lidar:
        raise RigError(f"{p}: lidar needs `model` and `mount`")
    return {"rig_id": str(data["rig_id"]),
            "radar": {"board": str(radar["board"]), "mount": _mount(radar.get("mount"), f"{p}: radar.mount")},
            "lidar": {"model": str(lidar["model"]), "mount": _mount(lidar.get("mount"), f"{p}: lidar.mount")}}


def _as_radians(m: dict[str, float]) -> dict[str, float]:
    return {"x": m["x"], "y": m["y"], "z": m["z"], "roll": math.radians(m["roll_deg"]),
            "pitch": math.radians(m["pitch_deg"]), "yaw": math.radians(m["yaw_deg"]), "yaw_deg": m["yaw_deg"]}


def rig_mounts(rig: dict[str, Any]) -> dict[str, Any]:
    """drive.json's `mounts` section of a rig read by read_rig."""
    out: dict[str, Any] = {}
    for sensor in ("radar", "lidar"):
        m = _as_radians(rig[sensor]["mount"])
        out[sensor] = m
        out[f"T_ego_{sensor}"] = pose_matrix(m["x"], m["y"], m["z"], m["roll"], m["pitch"], m["yaw"]).tolist()
    return out
