"""Simulate a whole drive folder: calibration sequence, drive, truth (docs/sim.md).

`simulate_drive` is what `radarlabel simulate` runs. It is a pure function of its arguments:
the same seed gives byte-identical files (on one machine and BLAS build).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geometry.boxes import normalize_boxes
from geometry.frames import invert
from radar.grid import BEVGrid
from radar.params import BANDWIDTH_HZ, CARRIER_HZ, N_CHANNELS, N_SAMPLES, RANGE_RESOLUTION
from radar.profile import RadarProfile
from sim.calibration import Reflector, build_calibration
from sim.lidar import LidarConfig, cast_sweep, count_points_per_object
from sim.radar_model import RadarConfig, RadarModel, Visibility
from sim.radar_profiles import radar_config
from sim.rig import NOMINAL_LIDAR_MOUNT, NOMINAL_RADAR_MOUNT, Clocks, Rig
from sim.scenes import SCENE_CODES, DriveLayout, build_drive
from sim.traffic import DYNAMIC_ID0
from sim.world import VEHICLE, World, WorldSnapshot, cuboids_to_frame, ego_matrix
from store.drive import ADC_LAYOUT, DriveWriter
from store.progress import Progress

DRIVE_T0 = 100.0          # true time of the drive's first radar frame (s)
CALIB_T0 = 10.0           # true time of the calibration sequence's first frame
CHUNK_SECONDS = 1.0       # radar frames per chunk file: one second's (50 at the paper's 50 Hz)
TRUTH_RADIUS_M = 80.0     # truth lists vehicles within this distance of the ego
DEFAULT_LIDAR_START_DEG = 45.0   # front-left, inside the radar's field of view


@dataclass
class SimOptions:
    seconds: float
    scene: str
    seed: int
    rig_id: str | None = None
    lidar_start_azimuth: float = math.radians(DEFAULT_LIDAR_START_DEG)
    calib_seconds: float = 2.5
    overwrite: bool = False
    progress: bool = True
    radar_profile: str = "paper"      # sim.radar_profiles.SIM_PROFILES


def _truth_rows(world: World, snap: WorldSnapshot, T_ego_radar: np.ndarray, vis: Visibility, frame: int,
                t_true: float, t_sensor: float, lidar_counts: dict | None) -> dict[str, np.ndarray]:
    """Truth table rows for the vehicles of one snapshot within TRUTH_RADIUS_M of the ego."""
    m = snap.kinds == VEHICLE
    cub = snap.cuboids[m]
    ids = snap.ids[m]
    vel = snap.velocities[m]
    T_world_ego = ego_matrix(snap.ego_pose)
    T_ego_world = invert(T_world_ego)
    ego = cuboids_to_frame(cub, T_ego_world)
    near = np.hypot(ego[:, 0], ego[:, 1]) < TRUTH_RADIUS_M
    cub, ids, vel, ego = cub[near], ids[near], vel[near], ego[near]
    rad = cuboids_to_frame(cub, invert(T_ego_radar) @ T_ego_world)
    rbox = normalize_boxes(rad[:, :5]) if len(rad) else np.zeros((0, 5))
    c, s = math.cos(snap.ego_pose[2]), math.sin(snap.ego_pose[2])
    v_ego = np.stack([c * vel[:, 0] + s * vel[:, 1], -s * vel[:, 0] + c * vel[:, 1]], axis=1)
    n = ids.size
    lut = {int(i): k for k, i in enumerate(vis.ids)}
    pos = np.array([lut.get(int(i), -1) for i in ids], dtype=np.int64)
    have = pos >= 0
    snr = np.full(n, -np.inf)
    snr0 = np.full(n, -np.inf)
    occf = np.ones(n)
    full = np.ones(n, dtype=bool)
    snr[have] = vis.snr_db[pos[have]]
    snr0[have] = vis.unoccluded_snr_db[pos[have]]
    occf[have] = vis.occluded_fraction[pos[have]]
    full[have] = vis.fully_occluded[pos[have]]
    in_bev = BEVGrid().contains(rbox[:, 0], rbox[:, 1]) if n else np.zeros(0, bool)
    visible = in_bev & ~full & (snr >= RadarConfig().visible_snr_db)
    lp = np.array([lidar_counts.get(int(i), 0) for i in ids], dtype=np.int32) if lidar_counts is not None \
        else np.full(n, -1, dtype=np.int32)
    return {"frame": np.full(n, frame, np.int32), "t_true": np.full(n, t_true), "t_sensor": np.full(n, t_sensor),
            "id": ids.astype(np.int64), "cls": world.vehicle_class(ids).astype(np.int8),
            "parked": ids < DYNAMIC_ID0, "ego_box": ego.astype(np.float64), "radar_box": rbox.astype(np.float64),
            "radar_z": rad[:, 5:7].astype(np.float64), "v_ego": v_ego.astype(np.float32),
            "yaw_rate": vel[:, 2].astype(np.float32), "radar_snr_db": snr.astype(np.float32),
            "radar_unoccluded_snr_db": snr0.astype(np.float32), "radar_occluded_fraction": occf.astype(np.float32),
            "fully_occluded": full, "in_bev": in_bev, "radar_visible": visible, "lidar_points": lp}


def _concat_rows(rows: list[dict]) -> dict[str, np.ndarray]:
    if not rows:
        return {}
    return {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}


def _sequence(writer: DriveWriter, seq: str, world: World, rig: Rig, model: RadarModel, clocks: Clocks,
              t0: float, n_frames: int, n_sweeps: int, seed_stream: list[int], start_az: float,
              truth: bool, bar: Progress | None, stats: dict[str, float]) -> dict:
    """Radar frames and LiDAR sweeps of one sequence, chunk by chunk, with truth tables."""
    lcfg = LidarConfig()
    prof = model.config.profile
    period = prof.frame_period_s
    chunk_frames = max(1, int(round(CHUNK_SECONDS / period)))
    t_frames = t0 + np.arange(n_frames) * period
    t_sweeps = t0 + clocks.lidar_phase_s + np.arange(n_sweeps) / lcfg.rate_hz
    ego_rows: list[tuple] = []
    sweep_rows = []
    last_counts: tuple[float, dict] | None = None
    j = 0
    n_chunks = int(math.ceil(n_frames / chunk_frames))
    for c in range(n_chunks):
        a, b = c * chunk_frames, min(n_frames, (c + 1) * chunk_frames)
        t_hi = t_frames[b] if b < n_frames else t0 + n_frames * period + 1.0
        # LiDAR sweeps that start in this chunk (they are needed for the radar truth's counts).
        chunk_sweeps = []
        while j < n_sweeps and (t_sweeps[j] < t_hi or c == n_chunks - 1):
            rng_l = np.random.default_rng(np.random.SeedSequence(seed_stream + [2, j]))
            tl = time.perf_counter()
            sw = cast_sweep(world, float(t_sweeps[j]), rig.T_ego_lidar, start_az, lcfg, rng_l)
            stats["lidar_s"] += time.perf_counter() - tl
            writer.write_lidar_sweep(seq, j, sw.points, clocks.lidar_clock(sw.t), sw.ring, sw.column,
                                     float(clocks.lidar_clock(sw.t0)))
            counts = count_points_per_object(sw)
            chunk_sweeps.append((float(sw.t0), counts))
            if truth:
                snap = world.snapshot(float(sw.t0))
                tv = time.perf_counter()
                vis = model.visibility(snap)
                stats["truth_s"] += time.perf_counter() - tv
                sweep_rows.append(_truth_rows(world, snap, rig.T_ego_radar, vis, j, float(sw.t0),
                                              float(clocks.lidar_clock(sw.t0)), counts))
                ego_rows.append(("lidar", j, float(sw.t0), snap.ego_pose, snap.ego_velocity))
                if len(sweep_rows) == 10:      # truth/lidar/chunk_K holds sweeps 10K..10K+9
                    writer.write_truth(f"lidar/chunk_{j // 10:06d}.npz", arrays=_concat_rows(sweep_rows))
                    sweep_rows = []
            j += 1
        rng_r = np.random.default_rng(np.random.SeedSequence(seed_stream + [1, c]))
        frames = np.empty((b - a, prof.n_loops, len(prof.tx_order), prof.n_rx, prof.samples_per_chirp, 2),
                          dtype=np.int16)
        radar_rows = []
        for i in range(a, b):
            t = float(t_frames[i])
            snap = world.snapshot(t)
            tr = time.perf_counter()
            fr = model.frame(snap, rng_r)
            stats["radar_s"] += time.perf_counter() - tr
            frames[i - a] = fr.counts
            stats["clipped"] += fr.clipped
            stats["scatterers"] += len(fr.scatterers)
            if truth:
                cover = None
                for ts, cnt in ([last_counts] if last_counts else []) + chunk_sweeps:
                    if ts <= t < ts + 1.0 / lcfg.rate_hz:
                        cover = cnt
                radar_rows.append(_truth_rows(world, snap, rig.T_ego_radar, fr.visibility, i, t,
                                              float(clocks.radar_clock(t)), cover))
                ego_rows.append(("radar", i, t, snap.ego_pose, snap.ego_velocity, world.scene_at(t)))
            if bar is not None:
                bar.update(1)
        if chunk_sweeps:
            last_counts = chunk_sweeps[-1]
        writer.write_radar_chunk(seq, c, frames, clocks.radar_clock(t_frames[a:b]))
        if truth and seq == "drive":
            writer.write_truth(f"radar/chunk_{c:06d}.npz", arrays=_concat_rows(radar_rows))
    if truth and sweep_rows:
        writer.write_truth(f"lidar/chunk_{(j - 1) // 10:06d}.npz", arrays=_concat_rows(sweep_rows))
    return {"ego_rows": ego_rows, "t_frames": t_frames, "t_sweeps": t_sweeps}


@dataclass(frozen=True)
class _Lengths:
    """Radar frames and LiDAR sweeps of the drive and of the calibration sequence."""

    frames: int
    sweeps: int
    calib_frames: int
    calib_sweeps: int

    @classmethod
    def of(cls, opts: SimOptions, frame_period_s: float) -> "_Lengths":
        rate = 1.0 / frame_period_s          # 50.0 exactly for the paper radar's 20 ms
        return cls(int(round(opts.seconds * rate)), int(round(opts.seconds * 10.0)),
                   int(round(opts.calib_seconds * rate)), int(round(opts.calib_seconds * 10.0)))


def _check_seconds(seconds: float) -> None:
    if not (seconds > 0 and math.isfinite(seconds)):
        raise ValueError(f"--seconds must be a positive number, got {seconds}")
    if seconds > 3600:
        raise ValueError(f"--seconds {seconds} is more than an hour; simulate drives in pieces")


def _record(writer: DriveWriter, drive_world: World, calib_world: World, rig: Rig, model: RadarModel,
            clocks: Clocks, n: _Lengths, opts: SimOptions, stats: dict[str, float]) -> tuple[dict, int]:
    """The calibration sequence, then the drive (with truth), under one progress bar. Returns the
    drive's sequence result and the samples clipped in the calibration sequence."""
    bar = None
    if opts.progress:
        bar = Progress("simulate", "frame", n.frames + n.calib_frames)
    try:
        # The calibration sequence writes no truth (its ego stands still at the origin), so its
        # result is not needed; the truth meta gives its time span.
        _sequence(writer, "calibration", calib_world, rig, model, clocks, CALIB_T0, n.calib_frames, n.calib_sweeps,
                  [opts.seed, 7], opts.lidar_start_azimuth, False, bar, stats)
        clip_calib = int(stats["clipped"])
        drv = _sequence(writer, "drive", drive_world, rig, model, clocks, DRIVE_T0, n.frames, n.sweeps,
                        [opts.seed, 8], opts.lidar_start_azimuth, True, bar, stats)
    finally:
        if bar is not None:
            bar.close()
    return drv, clip_calib


def _write_ego_truth(writer: DriveWriter, ego_rows: list[tuple]) -> None:
    """truth/ego.npz: the ego's pose and velocity at every radar frame and LiDAR sweep."""
    er = [r for r in ego_rows if r[0] == "radar"]
    el = [r for r in ego_rows if r[0] == "lidar"]
    writer.write_truth("ego.npz", arrays={
        "radar_frame": np.array([r[1] for r in er], np.int32), "radar_t_true": np.array([r[2] for r in er]),
        "radar_ego_pose": np.array([r[3] for r in er]).reshape(-1, 3),
        "radar_ego_velocity": np.array([r[4] for r in er]).reshape(-1, 3),
        "radar_scene": np.array([SCENE_CODES[r[5]] for r in er], np.int8),
        "lidar_sweep": np.array([r[1] for r in el], np.int32), "lidar_t_true": np.array([r[2] for r in el]),
        "lidar_ego_pose": np.array([r[3] for r in el]).reshape(-1, 3),
        "lidar_ego_velocity": np.array([r[4] for r in el]).reshape(-1, 3)})


def _truth_meta(opts: SimOptions, rig_id: str, rig: Rig, clocks: Clocks, layout: DriveLayout,
                reflectors: list[Reflector], cfg: RadarConfig, calib_frames: int) -> dict:
    """truth/meta.json: generator, clock offset, extrinsics, scene segments, reflectors."""
    t_end = DRIVE_T0 + opts.seconds
    segments = [{"scene": s.scene, "t_start": max(s.t0, DRIVE_T0), "t_end": min(s.t1, t_end)}
                for s in layout.segments if min(s.t1, t_end) > max(s.t0, DRIVE_T0)]
    T_er, T_el = rig.T_ego_radar, rig.T_ego_lidar
    return {
        "generator": {"seed": opts.seed, "scene": opts.scene, "seconds": opts.seconds, "rig_id": rig_id,
                      "lidar_start_azimuth_deg": math.degrees(opts.lidar_start_azimuth),
                      "calib_seconds": opts.calib_seconds},
        "clock": {"lidar_offset_s": clocks.lidar_offset_s, "lidar_phase_s": clocks.lidar_phase_s,
                  "relation": "lidar_clock = radar_clock + lidar_offset_s; radar_clock = true time"},
        "extrinsics": {"T_ego_radar": T_er.tolist(), "T_ego_lidar": T_el.tolist(),
                       "T_radar_lidar": (invert(T_er) @ T_el).tolist(),
                       "radar_mount": rig.radar_mount.as_dict(), "lidar_mount": rig.lidar_mount.as_dict()},
        "scene_codes": SCENE_CODES,
        "segments": segments,
        "calibration": {"reflectors": [r.as_dict() for r in reflectors], "ego_pose": [0.0, 0.0, 0.0],
                        "t_true": [CALIB_T0, CALIB_T0 + calib_frames / (1.0 / cfg.profile.frame_period_s)]},
        "radar_visible": {"snr_threshold_db": cfg.visible_snr_db,
                          "definition": "centre inside radar.grid.BEVGrid() (radar frame), not fully occluded "
                                        "(at least one scattering centre with transmission >= 0.1), and the summed "
                                        "expected processed SNR of its direct returns (" + _gain_words(cfg.profile)
                                        + ", no window loss, after occlusion) >= snr_threshold_db"},
        "truth_radius_m": TRUTH_RADIUS_M,
        "tables": {"radar": "truth/radar/chunk_NNNNNN.npz, one row per (radar frame, vehicle)",
                   "lidar": "truth/lidar/chunk_NNNNNN.npz, one row per (sweep, vehicle) at the sweep start"},
    }


def simulate_drive(out: str | Path, opts: SimOptions) -> dict:
    """Write a complete drive folder and return a summary (no truth in it)."""
    _check_seconds(opts.seconds)
    wall0 = time.perf_counter()
    rig_id = opts.rig_id if opts.rig_id else f"sim-rig-{opts.seed}"
    cfg = radar_config(opts.radar_profile)
    rig = Rig.from_id(rig_id, cfg)
    clocks = Clocks.draw(opts.seed)
    layout = build_drive(opts.scene, opts.seconds, opts.seed, t_start=DRIVE_T0)
    calib_world, reflectors = build_calibration(rig, opts.seed, cfg)
    model = RadarModel(rig.T_ego_radar, rig.artefacts, cfg)
    writer = DriveWriter(out, overwrite=opts.overwrite)
    n = _Lengths.of(opts, cfg.profile.frame_period_s)
    if n.frames < 1 or n.sweeps < 1:
        raise ValueError(f"--seconds {opts.seconds} is too short: need at least one LiDAR sweep (0.1 s)")
    stats: dict[str, float] = {"radar_s": 0.0, "lidar_s": 0.0, "truth_s": 0.0, "clipped": 0, "scatterers": 0}
    drv, clip_calib = _record(writer, layout.world, calib_world, rig, model, clocks, n, opts, stats)
    _write_ego_truth(writer, drv["ego_rows"])
    writer.write_truth("meta.json", obj=_truth_meta(opts, rig_id, rig, clocks, layout, reflectors, cfg,
                                                    n.calib_frames))
    writer.finish(drive_metadata(rig_id, cfg, int(stats["clipped"]) - clip_calib, clip_calib))
    wall = time.perf_counter() - wall0
    return {"drive": str(Path(out)), "seconds": opts.seconds, "scene": opts.scene, "seed": opts.seed,
            "rig_id": rig_id, "radar_profile": cfg.profile.name, "radar_frames": n.frames, "lidar_sweeps": n.sweeps,
            "calibration": {"radar_frames": n.calib_frames, "lidar_sweeps": n.calib_sweeps},
            "clipped_samples": stats["clipped"],
            "mean_scatterers": stats["scatterers"] / max(1, n.frames + n.calib_frames),
            "wall_s": wall, "radar_s": stats["radar_s"], "lidar_s": stats["lidar_s"],
            "sim_seconds_per_wall_second": (opts.seconds + opts.calib_seconds) / wall}


def _gain_words(p: RadarProfile) -> str:
    """The processing gain behind the truth's processed SNR, in words."""
    if p.n_loops == 1 and len(p.tx_order) == 1:
        return f"range FFT x {p.n_azimuth}-channel gain"
    return f"range FFT x {p.n_azimuth}-element beamformer x {p.n_loops}-loop Doppler integration"


def radar_metadata(cfg: RadarConfig) -> dict:
    """drive.json's radar section for the radar simulated: its profile, and the paper radar's
    summary keys derived from that profile (the paper radar's as they always were)."""
    p = cfg.profile
    if p.name == "paper":
        head = {"n_samples": N_SAMPLES, "n_channels": N_CHANNELS, "range_resolution_m": RANGE_RESOLUTION,
                "carrier_hz": CARRIER_HZ, "bandwidth_hz": BANDWIDTH_HZ}
        conv = ("one chirp, RX k at y = k lambda/2 (k to the left); a scatterer at range r, azimuth phi adds "
                "exp(j2pi (r/0.15) n/1024) exp(j pi k sin phi) (radar/params.py)")
    else:
        head = {"n_samples": p.samples_per_chirp, "n_rx": p.n_rx, "n_virtual": len(p.elements),
                "n_chirps": p.n_chirps, "range_resolution_m": p.range_resolution_m, "carrier_hz": p.carrier_hz,
                "bandwidth_hz": p.sampled_bandwidth_hz}
        conv = (f"TDM-MIMO: {p.n_loops} loops of TX {list(p.tx_order)}, {p.n_rx} RX; virtual element (tx, rx) at "
                "p_y half-wavelengths (to the left) in radar.profile; a scatterer at range r, azimuth phi adds "
                "exp(j2pi (2 S r / c) n / fs) exp(j pi p_y sin phi) on each chirp (docs/radar-profile.md)")
    return {"profile": p.as_dict(), **head, "sample_rate_hz": cfg.sample_rate_hz,
            "chirp_sampling_s": cfg.chirp_sampling_s, "chirp_slope_hz_per_s": cfg.slope_hz_per_s,
            "frame_rate_hz": 1.0 / p.frame_period_s, "clock": "radar",
            "convention": conv}


def drive_metadata(rig_id: str, cfg: RadarConfig, clipped: int, clipped_calib: int) -> dict:
    """drive.json content a recorder would know: sensors, ADC scale, nominal mounts."""
    lc = LidarConfig()
    return {
        "rig_id": rig_id,
        "source": {"kind": "sim", "generator": "radarlabel sim"},
        "radar": {**radar_metadata(cfg),
                  "adc": {"dtype": "int16", "layout": ADC_LAYOUT,
                          "volts_per_lsb": cfg.volts_per_lsb, "full_scale_v": cfg.full_scale_v,
                          "noise_std_lsb": cfg.noise_std_lsb, "noise_power_v2": cfg.noise_power_v2,
                          "clipped_samples": {"drive": clipped, "calibration": clipped_calib}}},
        "lidar": {"model": "HDL-64E class", "n_beams": lc.n_beams, "rate_hz": lc.rate_hz,
                  "columns_per_sweep": lc.n_columns, "azimuth_step_deg": lc.azimuth_step_deg,
                  "elevation_deg": np.degrees(lc.beam_elevations()).round(4).tolist(),
                  "min_range_m": lc.min_range_m, "max_range_m": lc.max_range_m, "clock": "lidar",
                  "points": "x, y, z in metres in the LiDAR frame at each point's own firing time (no motion "
                            "compensation); intensity in [0, 1]"},
        "mounts": {"note": "nominal (CAD) mounts in the ego frame; the true extrinsics are not part of a recording",
                   "radar": NOMINAL_RADAR_MOUNT.as_dict(), "lidar": NOMINAL_LIDAR_MOUNT.as_dict(),
                   "T_ego_radar": NOMINAL_RADAR_MOUNT.matrix().tolist(),
                   "T_ego_lidar": NOMINAL_LIDAR_MOUNT.matrix().tolist()},
        "clocks": {"radar": "seconds, the radar's clock", "lidar": "seconds, the LiDAR's own clock: a constant "
                   "offset to the radar clock, unknown to the recording"},
    }
