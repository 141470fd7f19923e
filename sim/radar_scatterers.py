"""What the radar model sees of a scene: scattering-centre sets, the vehicles' visibility (truth),
and the RCS numbers of each object class (docs/sim.md, "Scattering centres")."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from radar.params import WAVELENGTH
from sim.world import (
    BUILDING,
    CAR,
    CLUTTER_METAL,
    CLUTTER_SOFT,
    CONCRETE,
    GUARDRAIL,
    METAL_POLE,
    PLASTIC,
    TREE,
    TRUCK,
    VAN,
    WorldSnapshot,
)

__all__ = ["DIRECT", "GHOST_DOUBLE", "GHOST_SINGLE", "ARTEFACT", "VehicleRcs", "VEHICLE_RCS", "SURFACES",
           "POINT_RCS", "TRANSMISSION", "trihedral_peak_rcs", "Scatterers", "Visibility", "hash_jitter",
           "range_rate", "vehicle_visibility"]

# Path types of a scattering centre.
DIRECT, GHOST_DOUBLE, GHOST_SINGLE, ARTEFACT = 0, 1, 2, 3


@dataclass(frozen=True)
class VehicleRcs:
    """Scattering-centre RCS of a vehicle class (m^2); face values scale with the face area."""

    side_peak_per_m2: float       # specular side lobe per m^2 of side face
    end_peak_per_m2: float        # front/rear
    side_exponent: float
    end_exponent: float
    diffuse_per_m2: float
    corner: float
    wheel: float
    height: float                 # height of the centres (m above ground)


VEHICLE_RCS = {
    CAR: VehicleRcs(6.0, 3.5, 30.0, 12.0, 0.12, 0.5, 1.0, 0.55),
    VAN: VehicleRcs(6.0, 4.0, 30.0, 14.0, 0.15, 0.7, 1.3, 0.65),
    TRUCK: VehicleRcs(14.0, 14.0, 40.0, 24.0, 0.4, 6.0, 3.0, 0.9),
}

# Surfaces: (specular per metre at normal incidence, lobe width deg, diffuse per metre,
# point scatterer every `period` m (posts, joints), its RCS, power reflection coeff |Gamma|^2).
SURFACES = {
    GUARDRAIL: (3.0, 12.0, 0.12, 2.0, 0.5, 0.5),
    CONCRETE: (2.0, 10.0, 0.06, 6.0, 0.15, 0.3),
    BUILDING: (6.0, 8.0, 0.3, 0.0, 0.0, 0.4),
    CLUTTER_SOFT: (0.3, 15.0, 0.03, 2.5, 0.05, 0.05),   # fences
}
POINT_RCS = {METAL_POLE: 2.0, TREE: 0.3, PLASTIC: 0.005, CLUTTER_METAL: 1.5, CLUTTER_SOFT: 0.1}
# Power transmission through an occluder, by material (kind fallback in _transmission).
TRANSMISSION = {CAR: 0.01, VAN: 0.01, TRUCK: 0.005, CONCRETE: 1e-3, GUARDRAIL: 0.25,
                BUILDING: 1e-4, CLUTTER_METAL: 0.05, CLUTTER_SOFT: 0.3}


def trihedral_peak_rcs(edge: float, wavelength: float = WAVELENGTH) -> float:
    """Peak RCS of a triangular trihedral corner reflector of edge length a: 4 pi a^4 / (3 lambda^2)."""
    return 4.0 * math.pi * edge ** 4 / (3.0 * wavelength ** 2)


@dataclass
class Scatterers:
    """Scattering centres of one frame in the radar frame (expected power before fluctuation)."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    power_w: np.ndarray       # expected received power per channel (W), incl. occlusion
    obj: np.ndarray           # object id (0 for artefacts)
    path: np.ndarray          # DIRECT, GHOST_DOUBLE, GHOST_SINGLE
    rng_m: np.ndarray         # apparent range (slant; half the path length for ghosts)
    u: np.ndarray             # array direction cosine y / r of the arrival direction
    fluct: np.ndarray         # fluctuation group: >= 0 shares one Swerling draw; -1 steady
    transmission: np.ndarray  # occlusion factor already applied to power_w
    rdot: np.ndarray | None = None   # range rate (m/s) relative to the radar

    _FIELDS = ("x", "y", "z", "power_w", "obj", "path", "rng_m", "u", "fluct", "transmission", "rdot")

    def __post_init__(self):
        if self.rdot is None:
            self.rdot = np.zeros(np.shape(self.x))

    def __len__(self) -> int:
        return int(self.x.size)

    @staticmethod
    def concat(parts: list["Scatterers | None"]) -> "Scatterers":
        parts = [p for p in parts if p is not None and len(p)]
        if not parts:
            z = np.zeros(0)
            return Scatterers(z, z, z, z, np.zeros(0, np.int64), np.zeros(0, np.int8), z, z,
                              np.zeros(0, np.int64), z)
        return Scatterers(*(np.concatenate([getattr(p, f) for p in parts]) for f in Scatterers._FIELDS))

    def select(self, m: np.ndarray) -> "Scatterers":
        return Scatterers(*(getattr(self, f)[m] for f in Scatterers._FIELDS))


@dataclass
class Visibility:
    """Radar visibility of each vehicle of a snapshot (truth)."""

    ids: np.ndarray
    snr_db: np.ndarray           # processed SNR of its direct returns (expected, after occlusion)
    unoccluded_snr_db: np.ndarray
    occluded_fraction: np.ndarray  # share of its expected power lost to shadowing
    fully_occluded: np.ndarray     # every centre shadowed (transmission < 0.1)



def hash_jitter(ids: np.ndarray, idx: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic pseudo-random numbers in [0, 1) from (object id, index): fixed scatterer
    positions on an object without storing them."""
    h = (ids.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
         + idx.astype(np.uint64) * np.uint64(0xBF58476D1CE4E5B9) + np.uint64(salt))
    h ^= h >> np.uint64(31)
    h *= np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(29)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def range_rate(snap: WorldSnapshot, T_ego_radar: np.ndarray, sc: Scatterers) -> np.ndarray:
    """Range rate of each centre: its object's velocity minus the radar's own (the ego's
    velocity at the mount point, yaw rate included), along the line of sight."""
    if len(sc) == 0:
        return np.zeros(0)
    ex, ey, eyaw = snap.ego_pose
    vx, vy, w = snap.ego_velocity
    mx, my = T_ego_radar[0, 3], T_ego_radar[1, 3]
    c, s_ = math.cos(eyaw), math.sin(eyaw)
    rmx, rmy = c * mx - s_ * my, s_ * mx + c * my
    v_radar = np.array([vx - w * rmy, vy + w * rmx])
    yaw_r = eyaw + math.atan2(T_ego_radar[1, 0], T_ego_radar[0, 0])
    cr, sr = math.cos(yaw_r), math.sin(yaw_r)
    all_ids = np.asarray(snap.ids, dtype=np.int64)
    order = np.argsort(all_ids)
    pos = np.searchsorted(all_ids[order], sc.obj)
    pos = np.minimum(pos, all_ids.size - 1)
    hit = all_ids[order][pos] == sc.obj
    vel = np.zeros((len(sc), 2))
    vel[hit] = np.asarray(snap.velocities)[order[pos[hit]], :2]
    rel = vel - v_radar[None, :]
    rx = cr * rel[:, 0] + sr * rel[:, 1]
    ry = -sr * rel[:, 0] + cr * rel[:, 1]
    r = np.maximum(np.hypot(sc.x, sc.y), 1e-6)
    return (sc.x * rx + sc.y * ry) / r


def vehicle_visibility(vids: np.ndarray, sc: Scatterers, unocc: np.ndarray, scale: float) -> Visibility:
    """Visibility of vehicles `vids` from their direct centres; `unocc` the centres' power before
    occlusion, `scale` the factor from received power to processed SNR."""
    n = vids.size
    if n == 0 or len(sc) == 0:
        e = np.zeros(n)
        return Visibility(vids, np.full(n, -np.inf), np.full(n, -np.inf), e, np.ones(n, bool))
    pos = np.searchsorted(np.sort(vids), sc.obj)
    order = np.argsort(vids)
    sv = np.sort(vids)
    ok = (pos < n) & (sv[np.minimum(pos, n - 1)] == sc.obj) & (sc.path == DIRECT)
    idx = order[np.minimum(pos, n - 1)][ok]
    tot = np.bincount(idx, weights=sc.power_w[ok], minlength=n) * scale
    tot0 = np.bincount(idx, weights=unocc[ok], minlength=n) * scale
    lit = np.bincount(idx, weights=(sc.transmission[ok] >= 0.1).astype(float), minlength=n)
    with np.errstate(divide="ignore", invalid="ignore"):
        snr = 10 * np.log10(tot)
        snr0 = 10 * np.log10(tot0)
        frac = np.where(tot0 > 0, 1.0 - tot / tot0, 1.0)
    return Visibility(vids, snr, snr0, np.clip(frac, 0.0, 1.0), lit == 0)
