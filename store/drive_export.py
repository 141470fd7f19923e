"""A drive exported to the vendors' formats (docs/import.md "Round trip"): the radar as a TI
DCA1000 capture with its mmWave SDK `.cfg` and a board file, the LiDAR as a ROS 2 bag of
Velodyne-style PointCloud2 messages or as a KITTI folder, and the rig as `rig.yaml`.

It exists so that a simulated drive can go out in the real formats and come back through
`radarlabel import`, which tests the importers on data whose truth is known. The writers follow
the layout documents (TI SWRA581 for the 2-lane stream, the mmWave SDK user guide for the `.cfg`
fields, sensor_msgs/PointCloud2 and the Velodyne driver's point fields), not our readers' code.

What a KITTI export loses: KITTI `.bin` files carry x, y, z, reflectance and nothing else, so the
per-point firing times and the rings are gone. The importer then derives each point's time from
its azimuth (one rotation per sweep period from the first point) and the rings from elevation
clusters (docs/import.md bounds the time error).
"""
from __future__ import annotations

import contextlib
import math
import shutil
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import yaml
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_typestore

from radar.profile import RadarProfile
from store.atomic import atomic_replace
from store.drive_layout import TMP_SUFFIX
from store.drive_reader import Drive

__all__ = ["cfg_text", "board_yaml", "rig_yaml", "export_dca1000", "export_rosbag2", "export_kitti", "EXPORTS",
           "VELODYNE_FIELDS"]

ADC_START_S = 6e-6          # the mmWave SDK demos' adcStartTime
RAMP_MARGIN_S = 4e-6        # ramp time after the last sample
# The Velodyne ROS driver's point fields: ring 0 is its LOWEST beam, time is float32 seconds
# relative to the message stamp.
VELODYNE_FIELDS = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"),
                            ("time", "<f4")])
_POINTFIELD_TYPES = {"<f4": 7, "<u2": 4}   # sensor_msgs/PointField FLOAT32, UINT16


@contextlib.contextmanager
def _removing_dir(path: Path) -> Iterator[None]:
    """A folder written in place of a file (a ROS 2 bag) is removed when its writing fails."""
    try:
        yield
    except BaseException:
        shutil.rmtree(path, ignore_errors=True)
        raise


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + TMP_SUFFIX)
    with atomic_replace(tmp, path):
        tmp.write_text(text)


def cfg_text(profile: RadarProfile, n_frames: int) -> str:
    """A mmWave SDK `.cfg` that configures this profile's chirps (one profileCfg, one chirpCfg per
    chirp slot with its TX, frameCfg over the slots). RX 0..n_rx-1 are enabled. The start
    frequency is moved back by the ADC start time, so that the sampled band is the profile's."""
    if profile.n_rx > 4:
        raise ValueError(f"profile {profile.name!r} has {profile.n_rx} RX; a TI device captured by a DCA1000 has at "
                         "most 4 (simulate with --radar-profile awr1843boost to export a capture)")
    if profile.samples_per_chirp % 2:
        raise ValueError(f"profile {profile.name!r}: a DCA1000 2-lane capture needs an even sample count")
    sampling = profile.samples_per_chirp / profile.sample_rate_hz
    ramp = ADC_START_S + sampling + RAMP_MARGIN_S
    idle = profile.chirp_period_s - ramp
    if idle <= 0:
        raise ValueError(f"profile {profile.name!r}: a chirp period of {profile.chirp_period_s * 1e6:.2f} us is "
                         f"shorter than its ramp ({ramp * 1e6:.2f} us)")
    f0 = profile.start_freq_hz - profile.slope_hz_per_s * ADC_START_S
    tx_mask = sum(1 << t for t in set(profile.tx_order))
    rx_mask = (1 << profile.n_rx) - 1
    lines = [
        f"% radarlabel export-drive: radar profile {profile.name!r}",
        "sensorStop", "flushCfg", "dfeDataOutputMode 1",
        f"channelCfg {rx_mask} {tx_mask} 0",
        "adcCfg 2 1",
        "adcbufCfg -1 0 1 1 1",
        f"profileCfg 0 {f0 / 1e9!r} {idle * 1e6!r} {ADC_START_S * 1e6!r} {ramp * 1e6!r} 0 0 "
        f"{profile.slope_hz_per_s / 1e12!r} 0 {profile.samples_per_chirp} {profile.sample_rate_hz / 1e3!r} 0 0 30",
    ]
    lines += [f"chirpCfg {s} {s} 0 0 0 0 0 {1 << tx}" for s, tx in enumerate(profile.tx_order)]
    lines += [f"frameCfg 0 {len(profile.tx_order) - 1} {profile.n_loops} {n_frames} "
              f"{profile.frame_period_s * 1e3!r} 1 0", "lowPower 0 0", "sensorStart"]
    return "\n".join(lines) + "\n"


def board_yaml(profile: RadarProfile) -> str:
    """A board file (radar/boards format) with the profile's virtual elements."""
    return yaml.safe_dump({"name": profile.name, "n_tx": len(set(profile.tx_order)), "n_rx": profile.n_rx,
                           "elements": [e.as_dict() for e in profile.elements]}, sort_keys=False)


def rig_yaml(drive: Drive) -> str:
    """rig.yaml (store/rig_file.py) from drive.json's nominal mounts."""
    mounts = drive.meta["mounts"]

    def mount(m: dict[str, float]) -> dict[str, float]:
        return {"x": m["x"], "y": m["y"], "z": m["z"], "roll_deg": math.degrees(m["roll"]),
                "pitch_deg": math.degrees(m["pitch"]), "yaw_deg": math.degrees(m["yaw"])}

    return yaml.safe_dump({"rig_id": drive.rig_id or "exported",
                           "radar": {"board": drive.radar_profile.name, "mount": mount(mounts["radar"])},
                           "lidar": {"model": str(drive.meta.get("lidar", {}).get("model", "unknown")),
                                     "mount": mount(mounts["lidar"])}}, sort_keys=False)


def two_lane_words(counts: np.ndarray) -> np.ndarray:
    """int16 (F, loops, slots, rx, samples, 2) -> the DCA1000 2-lane word stream: per chirp, RX
    after RX, and each pair of complex samples a, b as I_a, I_b, Q_a, Q_b."""
    f, lo, sl, rx, n, _ = counts.shape
    pairs = counts.reshape(f * lo * sl, rx, n // 2, 2, 2)        # (..., pair member, I/Q)
    return np.ascontiguousarray(pairs.transpose(0, 1, 2, 4, 3)).reshape(-1).astype("<i2")


def export_dca1000(drive: Drive, out: Path, progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """OUT/adc_data.bin (2 lanes), OUT/capture.cfg, OUT/BOARD.yaml and OUT/rig.yaml; returns what
    `radarlabel import radar-dca1000` needs to read it back."""
    prof = drive.radar_profile
    n = drive.n_radar_frames
    cfg = cfg_text(prof, n)      # refuses a profile a DCA1000 cannot have recorded
    out.mkdir(parents=True, exist_ok=True)
    t = drive.radar_timestamps()
    period = np.diff(t)
    if n > 1 and not np.allclose(period, prof.frame_period_s, rtol=0, atol=1e-6):
        raise ValueError(f"{drive.path}: the radar frames are not evenly spaced at {prof.frame_period_s} s "
                         f"(spacing {period.min():.6f}..{period.max():.6f} s); a DCA1000 capture has no timestamps")
    binf = out / "adc_data.bin"
    tmp = binf.with_name(binf.name + TMP_SUFFIX)
    with atomic_replace(tmp, binf):
        with open(tmp, "wb") as fh:
            for i in range(n):
                fh.write(two_lane_words(drive.read_radar_counts(i)[None]).tobytes())
                if progress is not None:
                    progress(1)
    _write_text(out / "capture.cfg", cfg)
    board = out / f"{prof.name}.yaml"   # named like the board, which rig.yaml names
    _write_text(board, board_yaml(prof))
    _write_text(out / "rig.yaml", rig_yaml(drive))
    return {"bin": str(binf), "config": str(out / "capture.cfg"), "board": str(board),
            "rig": str(out / "rig.yaml"), "start_time": float(t[0]) if n else None, "frames": n}


def _cloud_msg(ts: Any, pts: np.ndarray, stamp_ns: int) -> Any:
    t = ts.types
    layout: dict[str, Any] = dict(VELODYNE_FIELDS.fields or {})
    fields = [t["sensor_msgs/msg/PointField"](name=name, offset=off, datatype=_POINTFIELD_TYPES[dt.str], count=1)
              for name, (dt, off, *_) in layout.items()]
    head = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9,
                                                                         nanosec=stamp_ns % 10**9),
                                    frame_id="velodyne")
    return t["sensor_msgs/msg/PointCloud2"](
        header=head, height=1, width=len(pts), fields=fields, is_bigendian=False, point_step=pts.dtype.itemsize,
        row_step=pts.dtype.itemsize * len(pts), data=np.frombuffer(pts.tobytes(), dtype=np.uint8), is_dense=True)


def velodyne_cloud(points: np.ndarray, t: np.ndarray, ring: np.ndarray, stamp: float, n_beams: int) -> np.ndarray:
    """One sweep as the Velodyne driver's points: ring renumbered from the lowest beam, time in
    float32 seconds after the stamp."""
    pts = np.zeros(len(points), dtype=VELODYNE_FIELDS)
    for k, name in enumerate(("x", "y", "z", "intensity")):
        pts[name] = points[:, k]
    pts["ring"] = (n_beams - 1 - ring.astype(np.int64)).astype(np.uint16)
    pts["time"] = (t - stamp).astype(np.float32)
    return pts


def export_rosbag2(drive: Drive, out: Path, topic: str = "/velodyne_points", storage: str = "sqlite3",
                   progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """OUT/lidar_bag (a ROS 2 bag, sqlite3 or mcap) of the drive's sweeps on `topic`, stamped at
    each sweep's start (LiDAR clock), and OUT/rig.yaml."""
    out.mkdir(parents=True, exist_ok=True)
    bag = out / "lidar_bag"
    if bag.exists():
        raise ValueError(f"{bag} exists; remove it or export somewhere else")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    n_beams = int(drive.meta.get("lidar", {}).get("n_beams", 64))
    sweeps = drive.lidar_sweeps()
    tmp = out / ("lidar_bag" + TMP_SUFFIX)
    shutil.rmtree(tmp, ignore_errors=True)        # a killed export's leftover
    try:
        w = Ros2Writer(tmp, version=8, storage_plugin=StoragePlugin[storage.upper()])
    except Exception as exc:  # noqa: BLE001 - rosbags raises its own errors for a bad storage name
        raise ValueError(f"{bag}: cannot write a ROS 2 bag with storage {storage!r} ({exc})") from None
    with atomic_replace(tmp, bag), _removing_dir(tmp):
        with w:
            conn = w.add_connection(topic, "sensor_msgs/msg/PointCloud2", typestore=ts)
            for j in range(len(sweeps)):
                s = sweeps[j]
                stamp_ns = int(round(s.t_start * 1e9))
                cloud = velodyne_cloud(s.points, s.t, s.ring, stamp_ns * 1e-9, n_beams)
                msg = _cloud_msg(ts, cloud, stamp_ns)
                w.write(conn, stamp_ns, ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
                if progress is not None:
                    progress(1)
    _write_text(out / "rig.yaml", rig_yaml(drive))
    return {"bag": str(bag), "topic": topic, "storage": storage, "sweeps": len(sweeps), "rig": str(out / "rig.yaml")}


def export_kitti(drive: Drive, out: Path, progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """OUT/velodyne/NNNNNN.bin (float32 x, y, z, reflectance), OUT/timestamps.txt (each sweep's
    start, LiDAR clock, seconds) and OUT/rig.yaml. Per-point times and rings are lost."""
    folder = out / "velodyne"
    folder.mkdir(parents=True, exist_ok=True)
    sweeps = drive.lidar_sweeps()
    stamps = []
    for j in range(len(sweeps)):
        s = sweeps[j]
        f = folder / f"{j:06d}.bin"
        tmp = f.with_name(f.name + TMP_SUFFIX)
        with atomic_replace(tmp, f):
            tmp.write_bytes(np.ascontiguousarray(s.points, dtype="<f4").tobytes())
        stamps.append(f"{s.t_start:.9f}")
        if progress is not None:
            progress(1)
    _write_text(out / "timestamps.txt", "\n".join(stamps) + "\n")
    _write_text(out / "rig.yaml", rig_yaml(drive))
    return {"dir": str(folder), "timestamps": str(out / "timestamps.txt"), "sweeps": len(sweeps),
            "rig": str(out / "rig.yaml")}


EXPORTS = {"dca1000": export_dca1000, "rosbag2": export_rosbag2, "kitti": export_kitti}
