"""The link-budget tables of docs/sim.md: `python -m sim.snr_table [--radar-profile NAME]`
prints them as Markdown.

Processed SNR = received power per channel / thermal noise per sample x the processing gain
(range FFT x azimuth beamformer x loops: 1024 x 32 for the paper radar, 256 x 8 x 16 for the
awr1843boost profile; no window loss), from the same RadarConfig the simulator uses; the car
rows sum the expected power of the car model's scattering centres (no occlusion, no
fluctuation), i.e. exactly what the truth's radar_snr_db reports.
"""
from __future__ import annotations

import argparse
import math

import numpy as np

from sim.radar_model import RadarConfig, RadarModel
from sim.radar_profiles import SIM_PROFILES, radar_config
from sim.world import CAR, TRUCK, VEHICLE, WorldSnapshot


def _car_snr_db(model: RadarModel, cls: int, size: tuple[float, float, float], r: float, az: float,
                aspect_deg: float) -> float:
    L, W, H = size
    cx, cy = r * math.cos(az), r * math.sin(az)
    yaw = az + math.pi - math.radians(aspect_deg)      # aspect 0: the car's front faces the radar
    snap = WorldSnapshot(0.0, np.zeros(3), np.zeros(3), np.array([[cx, cy, L, W, yaw, -0.5, H - 0.5]]),
                         np.zeros((1, 3)), np.array([VEHICLE], np.int8), np.array([7], np.int64),
                         np.ones(1, np.float32), np.array([cls], np.int8))
    return float(model.scatterers(snap, ghosts=False)[1].snr_db[0])


def tables(cfg: RadarConfig = RadarConfig()) -> str:
    model = RadarModel(np.eye(4), None, RadarConfig(**{**cfg.__dict__, "prune_snr_db": -300.0}))
    db = lambda x: 10 * math.log10(x)  # noqa: E731
    p = cfg.profile
    gain_words = " x ".join(str(v) for v in (p.samples_per_chirp, p.n_azimuth, p.n_loops) if v > 1)
    lines = ["Link budget: "
             f"Pt {cfg.tx_power_dbm:g} dBm, element gain {cfg.element_gain_dbi:g} dBi (Tx and Rx) x cos(az)^"
             f"{cfg.pattern_exponent:g} each way, system loss {cfg.system_loss_db:g} dB, lambda "
             f"{cfg.wavelength * 1e3:.3f} mm; noise k T0 B F = {db(cfg.noise_power_w * 1e3):.1f} dBm per complex "
             f"sample (B = {cfg.sample_rate_hz / 1e6:g} MHz, F = {cfg.noise_figure_db:g} dB); processing gain "
             f"{db(cfg.processing_gain):.1f} dB ({gain_words}).", "",
             "| target | 10 m | 20 m | 30 m | 40 m |", "|---|---|---|---|---|"]
    lines.append("| point target, 10 dBsm, boresight | " + " | ".join(
        f"{db(cfg.snr_point(10.0, r)):.1f} dB" for r in (10, 20, 30, 40)) + " |")
    car = (4.6, 1.85, 1.45)
    for asp, name in ((0, "front"), (45, "front quarter"), (90, "broadside")):
        lines.append(f"| car model ({name}), boresight | " + " | ".join(
            f"{_car_snr_db(model, CAR, car, r, 0.0, asp):.1f} dB" for r in (10, 20, 30, 40)) + " |")
    lines += ["", "| target at 20 m | 0 deg | 30 deg | 60 deg | 75 deg |", "|---|---|---|---|---|"]
    lines.append("| point target, 10 dBsm | " + " | ".join(
        f"{db(cfg.snr_point(10.0, 20.0, math.radians(a))):.1f} dB" for a in (0, 30, 60, 75)) + " |")
    lines.append("| car model (front quarter) | " + " | ".join(
        f"{_car_snr_db(model, CAR, car, 20.0, math.radians(a), 45):.1f} dB" for a in (0, 30, 60, 75)) + " |")
    res = p.azimuth_resolution_rad
    lines += ["", f"| cross-range resolution r x (2/{p.n_azimuth}) / cos(az) | 10 m | 20 m | 30 m | 40 m |",
              "|---|---|---|---|---|"]
    for a in (0, 60, 75):
        lines.append(f"| azimuth {a} deg | " + " | ".join(
            f"{r * res / math.cos(math.radians(a)):.2f} m" for r in (10, 20, 30, 40)) + " |")
    car_rcs = [_car_snr_db(model, CAR, car, 20.0, 0.0, a) - db(cfg.snr_point(1.0, 20.0)) for a in range(0, 181, 5)]
    truck_rcs = [_car_snr_db(model, TRUCK, (10.0, 2.5, 3.5), 20.0, 0.0, a) - db(cfg.snr_point(1.0, 20.0))
                 for a in range(0, 181, 5)]
    lin = lambda v: db(np.mean(10 ** (np.array(v) / 10)))  # noqa: E731
    lines += ["", f"Car model RCS over aspect 0..180 deg: {min(car_rcs):.1f} .. {max(car_rcs):.1f} dBsm, "
              f"mean {lin(car_rcs):.1f} dBsm; truck (10 x 2.5 x 3.5 m): {min(truck_rcs):.1f} .. "
              f"{max(truck_rcs):.1f} dBsm, mean {lin(truck_rcs):.1f} dBsm."]
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="Link-budget tables of a simulated radar (docs/sim.md)")
    ap.add_argument("--radar-profile", default="paper", choices=SIM_PROFILES)
    print(tables(radar_config(ap.parse_args().radar_profile)))
