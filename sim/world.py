"""The simulated world as the sensors see it: cuboids on a flat ground, sampled at any time.

This module is the contract between the scene generator (sim/scenes.py, sim/traffic.py) and the
sensor models (sim/radar_model.py, sim/lidar.py): a `World` answers `snapshot(t)` with every
object near the ego as an oriented cuboid in the world frame, with its velocity, so that a
sensor can extrapolate linearly within its own integration time (a LiDAR sweep, 0.1 s).

Frames: world x, y on the ground (z = 0 is the ground plane), z up. Ego frame: x forward,
y left, z up, origin on the ground below the centre of the rear axle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# Object kinds (int8), the contract's codes.
VEHICLE, BARRIER, WALL, POLE, REFLECTOR, OTHER = 0, 1, 2, 3, 4, 5
KIND_NAMES = {VEHICLE: "vehicle", BARRIER: "barrier", WALL: "wall", POLE: "pole",
              REFLECTOR: "reflector", OTHER: "other"}

# Materials (int8): what the radar model needs beyond the kind (an optional snapshot field).
MAT_UNKNOWN, CAR, VAN, TRUCK, CONCRETE, GUARDRAIL, BUILDING, METAL_POLE, TREE, TRIHEDRAL, \
    PLASTIC, CLUTTER_METAL, CLUTTER_SOFT = range(13)
MATERIAL_NAMES = {MAT_UNKNOWN: "unknown", CAR: "car", VAN: "van", TRUCK: "truck",
                  CONCRETE: "concrete", GUARDRAIL: "guardrail", BUILDING: "building",
                  METAL_POLE: "metal_pole", TREE: "tree", TRIHEDRAL: "trihedral",
                  PLASTIC: "plastic", CLUTTER_METAL: "clutter_metal", CLUTTER_SOFT: "clutter_soft"}
VEHICLE_CLASSES = {CAR: "car", VAN: "van", TRUCK: "truck"}


@dataclass
class WorldSnapshot:
    """Everything near the ego at true time t (world frame). Arrays are row-aligned.

    cuboids: (N, 7) cx, cy, length, width, yaw, z_min, z_max; velocities: (N, 3) vx, vy,
    yaw_rate. Static objects have zero velocity. `material` is optional (None when a world does
    not know it); sensors fall back to defaults by kind.
    """

    t: float
    ego_pose: np.ndarray
    ego_velocity: np.ndarray
    cuboids: np.ndarray
    velocities: np.ndarray
    kinds: np.ndarray
    ids: np.ndarray
    reflectivity: np.ndarray
    material: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.cuboids.shape[0])

    def select(self, mask: np.ndarray) -> "WorldSnapshot":
        """The same snapshot restricted to rows where mask is true."""
        return WorldSnapshot(t=self.t, ego_pose=self.ego_pose, ego_velocity=self.ego_velocity,
                             cuboids=self.cuboids[mask], velocities=self.velocities[mask],
                             kinds=self.kinds[mask], ids=self.ids[mask],
                             reflectivity=self.reflectivity[mask],
                             material=None if self.material is None else self.material[mask])


class World:
    """A world the sensors can sample. Subclasses implement `snapshot`.

    A snapshot must be a pure function of t (no hidden state advanced by queries), so sensors
    may sample in any order and a drive is reproducible.
    """

    def snapshot(self, t: float) -> WorldSnapshot:  # pragma: no cover - interface
        raise NotImplementedError

    def vehicle_class(self, ids: np.ndarray) -> np.ndarray:
        """Material code (CAR, VAN, TRUCK) of each id; MAT_UNKNOWN for non-vehicles."""
        return np.full(np.shape(ids), MAT_UNKNOWN, dtype=np.int8)

    def scene_at(self, t: float) -> str:
        """Scene type the ego is in at time t ('other' when a world has no notion of it)."""
        return "other"


@dataclass
class ObjectTable:
    """A growable table of static objects; `freeze()` gives the arrays a World serves."""

    cuboids: list = field(default_factory=list)
    kinds: list = field(default_factory=list)
    reflectivity: list = field(default_factory=list)
    material: list = field(default_factory=list)
    keep_out: list[tuple[float, float]] = field(default_factory=list)   # road stretches kept free

    def add(self, cx: float, cy: float, length: float, width: float, yaw: float,
            z_min: float, z_max: float, kind: int, reflectivity: float, material: int) -> None:
        self.cuboids.append((cx, cy, length, width, yaw, z_min, z_max))
        self.kinds.append(kind)
        self.reflectivity.append(reflectivity)
        self.material.append(material)

    def add_segmented(self, x0: float, y0: float, x1: float, y1: float, width: float,
                      z_min: float, z_max: float, kind: int, reflectivity: float, material: int,
                      max_len: float = 20.0) -> None:
        """A long thin object (barrier, wall) from (x0, y0) to (x1, y1) as pieces <= max_len."""
        length = math.hypot(x1 - x0, y1 - y0)
        if length <= 0:
            return
        n = max(1, int(math.ceil(length / max_len)))
        yaw = math.atan2(y1 - y0, x1 - x0)
        for i in range(n):
            f = (i + 0.5) / n
            self.add(x0 + f * (x1 - x0), y0 + f * (y1 - y0), length / n, width, yaw,
                     z_min, z_max, kind, reflectivity, material)

    def __len__(self) -> int:
        return len(self.cuboids)

    def freeze(self) -> dict[str, np.ndarray]:
        n = len(self.cuboids)
        return {"cuboids": np.asarray(self.cuboids, dtype=np.float64).reshape(n, 7),
                "kinds": np.asarray(self.kinds, dtype=np.int8).reshape(n),
                "reflectivity": np.asarray(self.reflectivity, dtype=np.float32).reshape(n),
                "material": np.asarray(self.material, dtype=np.int8).reshape(n)}


class StaticWorld(World):
    """A world where nothing moves (the calibration sequence, tests): fixed ego, fixed cuboids."""

    def __init__(self, table: ObjectTable | dict, ego_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 first_id: int = 1, scene: str = "other"):
        arrays = table.freeze() if isinstance(table, ObjectTable) else dict(table)
        self._cub = np.asarray(arrays["cuboids"], dtype=np.float64).reshape(-1, 7)
        n = self._cub.shape[0]
        self._kinds = np.asarray(arrays["kinds"], dtype=np.int8).reshape(n)
        self._refl = np.asarray(arrays.get("reflectivity", np.full(n, 0.5)), dtype=np.float32).reshape(n)
        self._mat = np.asarray(arrays.get("material", np.zeros(n)), dtype=np.int8).reshape(n)
        self._ids = np.asarray(arrays.get("ids", np.arange(n) + first_id), dtype=np.int64).reshape(n)
        self._ego = np.asarray(ego_pose, dtype=np.float64).reshape(3)
        self._scene = scene

    def snapshot(self, t: float) -> WorldSnapshot:
        n = self._cub.shape[0]
        return WorldSnapshot(t=float(t), ego_pose=self._ego.copy(), ego_velocity=np.zeros(3),
                             cuboids=self._cub.copy(), velocities=np.zeros((n, 3)),
                             kinds=self._kinds.copy(), ids=self._ids.copy(),
                             reflectivity=self._refl.copy(), material=self._mat.copy())

    def vehicle_class(self, ids: np.ndarray) -> np.ndarray:
        lut = dict(zip(self._ids.tolist(), self._mat.tolist(), strict=True))
        out = np.array([lut.get(int(i), MAT_UNKNOWN) for i in np.ravel(ids)], dtype=np.int8)
        out[~np.isin(out, list(VEHICLE_CLASSES))] = MAT_UNKNOWN
        return out.reshape(np.shape(ids))

    def scene_at(self, t: float) -> str:
        return self._scene


def ego_matrix(ego_pose: np.ndarray) -> np.ndarray:
    """T_world_ego (4x4) of a world-frame ego pose (x, y, yaw)."""
    c, s = math.cos(ego_pose[2]), math.sin(ego_pose[2])
    t = np.eye(4)
    t[0, 0], t[0, 1], t[1, 0], t[1, 1] = c, -s, s, c
    t[0, 3], t[1, 3] = ego_pose[0], ego_pose[1]
    return t


def cuboids_to_frame(cuboids: np.ndarray, T_frame_world: np.ndarray) -> np.ndarray:
    """World-frame cuboids (N, 7) expressed in another frame (ground-plane part of the pose;
    z is shifted by the frame's height). Yaw is wrapped to [-pi, pi)."""
    cub = np.asarray(cuboids, dtype=np.float64).reshape(-1, 7)
    r = T_frame_world
    yaw_f = math.atan2(r[1, 0], r[0, 0])
    out = cub.copy()
    out[:, 0] = r[0, 0] * cub[:, 0] + r[0, 1] * cub[:, 1] + r[0, 3]
    out[:, 1] = r[1, 0] * cub[:, 0] + r[1, 1] * cub[:, 1] + r[1, 3]
    out[:, 4] = np.mod(cub[:, 4] + yaw_f + np.pi, 2 * np.pi) - np.pi
    out[:, 5] = cub[:, 5] + r[2, 3]
    out[:, 6] = cub[:, 6] + r[2, 3]
    return out
