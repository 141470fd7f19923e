"""The calibration sequence: the ego parked in an open lot facing trihedral corner reflectors.

Reflectors stand on thin plastic poles at about the radar's height, 3..25 m from the radar,
spread over +-60 deg of azimuth in the (true) radar frame and aimed at it, so both sensors see
them well: the radar as strong isolated peaks (peak RCS 4 pi a^4 / (3 lambda^2)), the LiDAR as
small bright clusters. Their positions are drawn per drive and only the truth holds them. The
lot has little else: a far building and two lamp posts, outside the reflectors' region.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from geometry.frames import apply, invert
from sim.radar_model import RadarConfig, trihedral_peak_rcs
from sim.rig import Rig
from sim.world import BUILDING, METAL_POLE, PLASTIC, POLE, REFLECTOR, TRIHEDRAL, WALL, ObjectTable, StaticWorld

REFLECTOR_SIZE = 0.14   # the cuboid the LiDAR sees (edge 0.10 m trihedral in its housing)


@dataclass
class Reflector:
    obj_id: int
    world: np.ndarray   # (3,) centre, world frame (= ego frame: the ego is parked at the origin)
    radar: np.ndarray   # (3,) centre in the true radar frame
    lidar: np.ndarray   # (3,) centre in the true LiDAR frame
    aim_error_deg: float
    peak_rcs_dbsm: float

    def as_dict(self) -> dict:
        return {"id": self.obj_id, "world": self.world.tolist(), "ego": self.world.tolist(),
                "radar": self.radar.tolist(), "lidar": self.lidar.tolist(),
                "aim_error_deg": self.aim_error_deg, "peak_rcs_dbsm": self.peak_rcs_dbsm}


def build_calibration(rig: Rig, seed: int, config: RadarConfig = RadarConfig(),
                      n_reflectors: int | None = None) -> tuple[StaticWorld, list[Reflector]]:
    """A static world with 6..10 reflectors placed in the true radar frame of `rig`."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xCA1B]))
    n = int(rng.integers(6, 11)) if n_reflectors is None else int(n_reflectors)
    T_er = rig.T_ego_radar
    z_radar = T_er[2, 3]
    placed: list[np.ndarray] = []
    for i in range(n):
        for _ in range(200):
            az = math.radians(-60.0 + (i + rng.uniform(0.15, 0.85)) * 120.0 / n)
            r = float(rng.uniform(3.0, 25.0))
            p = np.array([r * math.cos(az), r * math.sin(az)])
            ok = all(np.hypot(*(p - q)) >= 2.0 for q in placed)
            # Not behind another reflector (within 4 deg and farther).
            for q in placed:
                aq = math.atan2(q[1], q[0])
                if abs(aq - az) < math.radians(4.0) and np.hypot(*q) < r:
                    ok = False
            if ok:
                placed.append(p)
                break
    tab = ObjectTable()
    refl_rows = []
    for p in placed:
        z_c = z_radar + float(rng.uniform(0.0, 0.1))
        pr = np.array([[p[0], p[1], z_c - z_radar]])
        pe = apply(T_er, pr)[0]
        to_radar = math.atan2(T_er[1, 3] - pe[1], T_er[0, 3] - pe[0])
        err = float(rng.normal(0.0, 5.0))
        half = 0.5 * REFLECTOR_SIZE
        tab.add(pe[0], pe[1], REFLECTOR_SIZE, REFLECTOR_SIZE, to_radar + math.radians(err),
                z_c - half, z_c + half, REFLECTOR, 0.95, TRIHEDRAL)
        refl_rows.append((len(tab), pe.copy(), err))
        tab.add(pe[0], pe[1], 0.04, 0.04, 0.0, 0.0, z_c - half - 0.005, POLE, 0.3, PLASTIC)
    # Little else: a building far out and two lamp posts beside the reflector field.
    wall_d = float(rng.uniform(45.0, 60.0))
    h = float(rng.uniform(-0.3, 0.3))
    cx, cy = wall_d * math.cos(math.radians(45) + h), wall_d * math.sin(math.radians(45) + h)
    tab.add(cx, cy, 40.0, 0.4, math.radians(45) + h + math.pi / 2, 0.0, 8.0, WALL, 0.4, BUILDING)
    for ang in (math.radians(-75.0), math.radians(150.0)):
        d = float(rng.uniform(28.0, 36.0))
        tab.add(d * math.cos(ang), d * math.sin(ang), 0.25, 0.25, 0.0, 0.0, 9.0, POLE, 0.4, METAL_POLE)
    world = StaticWorld(tab, ego_pose=(0.0, 0.0, 0.0), first_id=1, scene="calibration")
    T_le = invert(rig.T_ego_lidar)
    T_re = invert(T_er)
    peak = 10 * math.log10(trihedral_peak_rcs(config.reflector_edge_m, config.wavelength))
    refl = [Reflector(obj_id=i, world=pe, radar=apply(T_re, pe[None])[0], lidar=apply(T_le, pe[None])[0],
                      aim_error_deg=err, peak_rcs_dbsm=peak) for i, pe, err in refl_rows]
    return world, refl
