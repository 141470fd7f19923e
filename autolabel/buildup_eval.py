"""Oracle: the buildup's accuracy against simulator truth (`radarlabel buildup-report`).

This is evaluation code: it reads sim.truth, which the pipeline never does. Per built drive:

* calibration: the effective T_radar_lidar (ground plane) against the true one: translation error
  (m) and yaw error (deg);
* clock sync: the effective offset (t_radar = t_lidar + offset) against the simulator's clock
  (its lidar_offset_s is t_lidar - t_radar, so the true offset is minus that), with the stored
  confidence;
* re-packing: fast movers at the old seam. For every boundary between raw sweeps k-1 and k and
  every vehicle with a relative speed above `min_speed` whose centre is within `seam_deg` of the
  raw start azimuth (the old seam) at that moment and inside the radar's BEV area, its LiDAR points
  are found in the raw sweeps and in the re-packed sweep: a point belongs to the vehicle when it lies
  in the vehicle's true box at the point's own firing time (boxes interpolated linearly between the
  two sweep starts, in the LiDAR frame, grown by 0.25 m). The apparent length is the points' extent
  along the vehicle's heading; the error is apparent minus true length. 'Before' is the raw sweep
  whose points of that vehicle span the most time (the one the seam cuts), 'after' the re-packed
  sweep k-1 (raw k-1 after the new cut + raw k before it). Re-packing removes the seam; what it
  cannot remove is the rolling shutter across the vehicle's own scan (a car passing close by
  spans tens of degrees, so the beam needs several ms to cross it, during which it moves). The
  report therefore also gives the error after re-packing for the vehicles the beam crossed
  within SHORT_SCAN_MS, where that residual is small.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from sqlalchemy import select
from sqlalchemy.engine import Engine

from autolabel.repack import RawSweep, ScanGeometry, repack_pair
from db.engine import session_scope
from db.models import Drive
from geometry.frames import Pose2D, apply, invert
from radar.grid import BEVGrid
from sim.truth import Truth, open_truth
from store.drive import open_drive

SHORT_SCAN_MS = 8.0   # vehicles the beam crosses within this time (< ~29 deg of the turn)


def calibration_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error m, yaw error deg) of two T_radar_lidar in the ground plane."""
    a, b = Pose2D.from_matrix(np.asarray(T_est)), Pose2D.from_matrix(np.asarray(T_true))
    return math.hypot(a.x - b.x, a.y - b.y), math.degrees(math.remainder(a.yaw - b.yaw, 2 * math.pi))


def true_offset_s(truth: Truth) -> float:
    """The true offset in the DB's convention t_radar = t_lidar + offset."""
    return -float(truth.clock_offset)


def _apparent_length(xy: np.ndarray, heading: float) -> float:
    u = np.array([math.cos(heading), math.sin(heading)])
    s = xy @ u
    return float(s.max() - s.min())


def _lidar_boxes(truth: Truth, t_radar: float, T_lidar_ego: np.ndarray) -> dict[int, np.ndarray]:
    """Vehicle boxes (cx, cy, l, w, heading) in the LiDAR frame at radar time t, by id."""
    b = truth.boxes_at(t_radar, clock="radar")
    out = {}
    yaw_f = math.atan2(T_lidar_ego[1, 0], T_lidar_ego[0, 0])
    for i, eb in zip(b["id"], b["ego_box"], strict=True):
        c = apply(T_lidar_ego, np.array([[eb[0], eb[1], 0.0]]))[0]
        out[int(i)] = np.array([c[0], c[1], eb[2], eb[3], eb[4] + yaw_f])
    return out


def _points_of(pts: np.ndarray, t: np.ndarray, ta: float, tb: float, box_a: np.ndarray, box_b: np.ndarray,
               ground_z: float, grow: float = 0.25) -> np.ndarray:
    """Mask of points inside the box interpolated to each point's time (LiDAR clock ta..tb)."""
    f = np.clip((t - ta) / (tb - ta), -1.0, 2.0)[:, None]
    c = box_a[:2] + f * (box_b[:2] - box_a[:2])
    h = box_a[4]
    d = pts[:, :2] - c
    u = d[:, 0] * math.cos(h) + d[:, 1] * math.sin(h)
    v = -d[:, 0] * math.sin(h) + d[:, 1] * math.cos(h)
    return (np.abs(u) <= box_a[2] / 2 + grow) & (np.abs(v) <= box_a[3] / 2 + grow) & (pts[:, 2] > ground_z + 0.2)


def seam_events(drive_path: str | Path, meta: dict, min_speed: float = 10.0, seam_deg: float = 20.0,
                min_points: int = 30, max_events: int = 200) -> list[dict]:
    """Length errors of fast movers at the old seam, before and after re-packing (see module doc)."""
    truth = open_truth(drive_path)
    d = open_drive(drive_path)
    scan = meta["scan"]
    geom = ScanGeometry(int(scan["n_columns"]), float(scan["start_azimuth"]), int(scan["spin"]))
    cut, ref = float(meta["cut_azimuth"]), float(meta["ref_azimuth"])
    T_el = truth.T_ego_lidar
    T_le = invert(T_el)
    T_rl = truth.T_radar_lidar
    ground_z = -float(T_el[2, 3])
    grid = BEVGrid()
    off = truth.clock_offset          # t_lidar - t_radar
    sweeps = d.lidar_sweeps()
    t0 = sweeps.t_start
    events = []
    cache: dict[int, RawSweep] = {}

    def raw(j: int) -> RawSweep:
        if j not in cache:
            if len(cache) > 4:
                cache.pop(min(cache))
            cache[j] = RawSweep.from_recorded(sweeps[j])
        return cache[j]

    for k in range(1, len(sweeps) - 1):
        ta, tb = t0[k - 1], t0[k + 1]
        tk = t0[k]
        bk = _lidar_boxes(truth, tk - off, T_le)
        ba = _lidar_boxes(truth, ta - off, T_le)
        bb = _lidar_boxes(truth, tb - off, T_le)
        for vid, box in bk.items():
            if vid not in ba or vid not in bb:
                continue
            vel = (bb[vid][:2] - ba[vid][:2]) / (tb - ta)
            if np.hypot(*vel) < min_speed:
                continue
            az = math.atan2(box[1], box[0])
            if abs(math.degrees(math.remainder(az - geom.start_azimuth, 2 * math.pi))) > seam_deg:
                continue
            cr = apply(T_rl, np.array([[box[0], box[1], 0.0]]))[0]
            if not grid.contains(cr[0], cr[1]):
                continue
            true_len = float(box[2])
            before = []
            for j in (k - 1, k):
                s = raw(j)
                m = _points_of(s.points, s.t, ta, tb, ba[vid], bb[vid], ground_z)
                if m.sum() >= min_points:
                    before.append((float(np.ptp(s.t[m])), _apparent_length(s.points[m, :2], box[4]) - true_len))
            rp = repack_pair(raw(k - 1), raw(k), geom, cut, ref, (k - 1, k))
            m = _points_of(rp.points, rp.t, ta, tb, ba[vid], bb[vid], ground_z)
            if not before or m.sum() < min_points:
                continue
            span, err_before = max(before)
            if span < 0.05:      # no raw sweep holds both ends of the seam: the seam did not cut it
                continue
            events.append({"sweep": k, "vehicle": vid, "speed_m_s": float(np.hypot(*vel)), "true_length_m": true_len,
                           "error_before_m": err_before,
                           "error_after_m": _apparent_length(rp.points[m, :2], box[4]) - true_len,
                           "points_after": int(m.sum()), "own_scan_ms": float(np.ptp(rp.t[m])) * 1e3})
            if len(events) >= max_events:
                return events
    return events


def drive_report(engine: Engine, drive: Drive, min_speed: float = 10.0) -> dict | None:
    """The oracle figures of one built drive (None when it has no truth)."""
    src = Path(drive.source_path or "")
    if not (src / "truth" / "meta.json").is_file():
        return None
    truth = open_truth(src)
    meta = drive.meta or {}
    gen = truth.meta.get("generator", {})
    out = {"drive": drive.name, "scene": gen.get("scene"), "seed": gen.get("seed"), "seconds": gen.get("seconds")}
    T = meta.get("T_radar_lidar")
    if T is not None:
        tr, yaw = calibration_error(np.asarray(T), truth.T_radar_lidar)
        nom = (meta.get("calibration") or {}).get("nominal")
        if nom:
            ntr, nyaw = calibration_error(Pose2D(nom["x"], nom["y"], nom["yaw"]).matrix(), truth.T_radar_lidar)
            out.update({"nominal_translation_m": ntr, "nominal_yaw_deg": nyaw})
        out.update({"calib_translation_m": tr, "calib_yaw_deg": yaw,
                    "calib_manual": drive.override_calib_x is not None,
                    "calib_rms_m": (drive.calib_residuals or {}).get("rms_m")})
    off = drive.effective_clock_offset_s
    if off is not None:
        manual = drive.override_clock_offset_s is not None
        out.update({"sync_error_ms": (off - true_offset_s(truth)) * 1e3,
                    "sync_confidence": drive.clock_offset_confidence,
                    "sync_confident": bool(meta.get("sync", {}).get("confident", manual)),
                    "sync_manual": drive.override_clock_offset_s is not None})
    if "scan" in meta:
        ev = seam_events(src, meta, min_speed=min_speed)
        out["seam_events"] = len(ev)
        if ev:
            b = np.array([e["error_before_m"] for e in ev])
            a = np.array([e["error_after_m"] for e in ev])
            scan = np.array([e["own_scan_ms"] for e in ev])
            short = scan <= SHORT_SCAN_MS
            out.update({"seam_abs_error_before_m": float(np.mean(np.abs(b))),
                        "seam_abs_error_after_m": float(np.mean(np.abs(a))),
                        "seam_max_abs_error_after_m": float(np.max(np.abs(a))),
                        "seam_events_short_scan": int(short.sum()),
                        "seam_abs_error_after_short_scan_m": float(np.mean(np.abs(a[short]))) if short.any() else None,
                        "seam_mean_speed_m_s": float(np.mean([e["speed_m_s"] for e in ev]))})
    return out


def buildup_report(engine: Engine, min_speed: float = 10.0) -> dict:
    """Per drive and per scene type (the simulator's scene argument)."""

    with session_scope(engine) as s:
        drives = list(s.scalars(select(Drive).where(Drive.build_state == "built").order_by(Drive.name)))
    rows = [r for r in (drive_report(engine, d, min_speed) for d in drives) if r is not None]
    scenes: dict[str, dict] = {}
    for r in rows:
        g = scenes.setdefault(r["scene"], {"drives": 0, "calib_translation_m": [], "calib_yaw_deg": [],
                                           "sync_error_ms": [], "seam_before": [], "seam_after": [], "seam_events": 0,
                                           "short_after": [], "short_events": 0})
        g["drives"] += 1
        for k in ("calib_translation_m", "calib_yaw_deg", "sync_error_ms"):
            if k in r:
                g[k].append(abs(r[k]))
        if r.get("seam_events"):
            g["seam_events"] += r["seam_events"]
            g["seam_before"].append(r["seam_abs_error_before_m"] * r["seam_events"])
            g["seam_after"].append(r["seam_abs_error_after_m"] * r["seam_events"])
            if r.get("seam_events_short_scan"):
                g["short_events"] += r["seam_events_short_scan"]
                g["short_after"].append(r["seam_abs_error_after_short_scan_m"] * r["seam_events_short_scan"])
    agg = {}
    for sc, g in scenes.items():
        n = g["seam_events"]
        agg[sc] = {"drives": g["drives"],
                   "max_calib_translation_m": max(g["calib_translation_m"], default=None),
                   "max_calib_yaw_deg": max(g["calib_yaw_deg"], default=None),
                   "max_abs_sync_error_ms": max(g["sync_error_ms"], default=None),
                   "seam_events": n, "seam_abs_error_before_m": sum(g["seam_before"]) / n if n else None,
                   "seam_abs_error_after_m": sum(g["seam_after"]) / n if n else None,
                   "seam_events_short_scan": g["short_events"],
                   "seam_abs_error_after_short_scan_m": (sum(g["short_after"]) / g["short_events"]
                                                         if g["short_events"] else None)}
    return {"drives": rows, "scenes": agg, "min_speed_m_s": min_speed}


__all__ = ["calibration_error", "true_offset_s", "seam_events", "drive_report", "buildup_report"]
