"""Rigid frame transforms: the one place where poses are composed, inverted and applied.

Frames (docs/conventions.md): ego (x forward, y left, z up, origin on the ground below the
rear-axle centre), radar (origin at the phase centre, x along boresight), LiDAR (origin at the
optical centre, x forward at zero azimuth). A pose `T_a_b` maps points given in frame b into
frame a: p_a = T_a_b @ p_b.

Poses are plain 4x4 float64 matrices so they interoperate with numpy, open3d and rerun; the
ground-plane part (x, y, yaw) is what the radar can observe and what calibration estimates.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from geometry.angles import wrap_angle


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_xyz(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation R = Rz(yaw) @ Ry(pitch) @ Rx(roll) (intrinsic z-y'-x'')."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]], dtype=np.float64)
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]], dtype=np.float64)
    return rot_z(yaw) @ ry @ rx


def pose_matrix(x: float = 0.0, y: float = 0.0, z: float = 0.0,
                roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """4x4 homogeneous pose from a translation and roll/pitch/yaw in radians."""
    t = np.eye(4)
    t[:3, :3] = rot_xyz(roll, pitch, yaw)
    t[:3, 3] = (x, y, z)
    return t


def invert(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 pose."""
    r = t[:3, :3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def apply(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 pose to (N, 3) points; extra columns (intensity, time) pass through."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must have shape (N, >=3), got {pts.shape}")
    out = pts.copy()
    rotated = pts[:, :3] @ t[:3, :3].T
    for k in range(3):   # column by column: numpy broadcasts over a 3-wide row several times slower
        np.add(rotated[:, k], t[k, 3], out=out[:, k])
    return out


@dataclass(frozen=True)
class Pose2D:
    """A ground-plane rigid transform (x, y, yaw): what a radar without elevation can observe."""

    x: float
    y: float
    yaw: float

    @classmethod
    def from_matrix(cls, t: np.ndarray) -> "Pose2D":
        return cls(float(t[0, 3]), float(t[1, 3]), math.atan2(t[1, 0], t[0, 0]))

    def matrix(self, z: float = 0.0, roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
        return pose_matrix(self.x, self.y, z, roll, pitch, self.yaw)

    def apply_xy(self, xy: np.ndarray) -> np.ndarray:
        """Apply to (N, 2) points (or (N, >=2), extra columns pass through)."""
        xy = np.asarray(xy, dtype=np.float64)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        out = xy.copy()
        out[:, 0] = c * xy[:, 0] - s * xy[:, 1] + self.x
        out[:, 1] = s * xy[:, 0] + c * xy[:, 1] + self.y
        return out

    def inverse(self) -> "Pose2D":
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2D(-(c * self.x + s * self.y), -(-s * self.x + c * self.y), -self.yaw)

    def compose(self, other: "Pose2D") -> "Pose2D":
        """self @ other: first apply `other`, then `self`."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2D(self.x + c * other.x - s * other.y, self.y + s * other.x + c * other.y,
                      float(wrap_angle(self.yaw + other.yaw)))


def range_azimuth(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground range and azimuth (atan2(y, x), positive left) of points in the radar frame."""
    return np.hypot(x, y), np.arctan2(y, x)
