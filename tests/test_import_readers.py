"""Readers of real recordings: TI chirp configurations, DCA1000 raw captures, PointCloud2 in ROS
bags, and the normalisation of recorded clouds into the drive format's sweeps.

The files are written here in the vendors' layouts as their documents describe them, word by
word and field by field, never with our own readers' code: the DCA1000 2-lane stream of TI's
SWRA581 (I_a, I_b, Q_a, Q_b per two samples; RX blocks per chirp), the 4-lane xWR14xx stream
(I of RX0..3, then Q of RX0..3 per sample), and bags written by rosbags' own writers with
sensor_msgs/PointCloud2 messages laid out as ROS defines them (PointField datatype 7 = float32,
4 = uint16, 6 = uint32, 8 = float64).
"""
from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_typestore

from autolabel.calibration import nominal_mounts
from radar.formats import compute_format
from store.dca1000 import CaptureError, read_capture
from store.lidar_files import FileError, cloud_files, read_cloud, read_timestamps
from store.lidar_import import CloudError, normalise_sweep
from store.rig_file import RigError, read_rig, rig_mounts
from store.rosbag_lidar import BagError, bag_clouds, bag_topics
from store.ti_config import ConfigError, parse_mmwave_json, read_config

C = 299_792_458.0

CFG = """% AWR1843BOOST, TDM-MIMO TX0 + TX2, 256 complex samples
sensorStop
flushCfg
dfeDataOutputMode 1
channelCfg 15 5 0
adcCfg 2 1
adcbufCfg -1 0 1 1 1
profileCfg 0 77 7 6 40 0 0 25 1 256 10000 0 0 30
chirpCfg 0 0 0 0 0 0 0 1
chirpCfg 1 1 0 0 0 0 0 4
frameCfg 0 1 4 3 50 1 0
sensorStart
"""


def target_frames(cfg_text: str, n_frames: int, targets: list[tuple[float, float]], rx_mask: int = 0xF,
                  tx_py: dict[int, float] | None = None) -> np.ndarray:
    """int16 (frames, loops, chirps, rx, samples, 2) of static point targets (range m, azimuth rad),
    from the ADC convention and the .cfg's numbers (parsed here by hand, not by store.ti_config)."""
    lines = {ln.split()[0]: ln.split()[1:] for ln in cfg_text.splitlines() if ln and not ln.startswith("%")}
    prof = lines["profileCfg"]
    slope, n_s, fs = float(prof[7]) * 1e12, int(prof[9]), float(prof[10]) * 1e3
    fr = lines["frameCfg"]
    loops, chirps = int(fr[2]), int(fr[1]) - int(fr[0]) + 1
    tx_of_chirp = {0: 0, 1: 2} if chirps == 2 else {0: 0}
    tx_py = tx_py or {0: 0.0, 2: 4.0}
    rx = [i for i in range(4) if rx_mask >> i & 1]
    n = np.arange(n_s)
    out = np.zeros((n_frames, loops, chirps, len(rx), n_s), complex)
    for c in range(chirps):
        for j, r_i in enumerate(rx):
            p_y = tx_py[tx_of_chirp[c]] + r_i
            for rng, phi in targets:
                out[:, :, c, j] += 3000 * np.exp(2j * np.pi * (2 * slope * rng / C) * n / fs) \
                    * np.exp(1j * np.pi * p_y * math.sin(phi))
    iq = np.stack([np.rint(out.real), np.rint(out.imag)], axis=-1)
    return iq.astype(np.int16)


def write_two_lane(path: Path, iq: np.ndarray) -> None:
    """SWRA581's 2-lane layout: per chirp, RX blocks; each pair of samples as I_a I_b Q_a Q_b."""
    words = []
    f_, lo_, ch_, rx_, ns_, _ = iq.shape
    for f in range(f_):
        for lo in range(lo_):
            for ch in range(ch_):
                for r in range(rx_):
                    for s in range(0, ns_, 2):
                        words += [iq[f, lo, ch, r, s, 0], iq[f, lo, ch, r, s + 1, 0],
                                  iq[f, lo, ch, r, s, 1], iq[f, lo, ch, r, s + 1, 1]]
    path.write_bytes(struct.pack(f"<{len(words)}h", *(int(w) for w in words)))


def write_four_lane(path: Path, iq: np.ndarray) -> None:
    """The xWR14xx 4-lane layout: per sample, I of RX0..3 then Q of RX0..3."""
    words = []
    f_, lo_, ch_, rx_, ns_, _ = iq.shape
    for f in range(f_):
        for lo in range(lo_):
            for ch in range(ch_):
                for s in range(ns_):
                    words += [iq[f, lo, ch, r, s, 0] for r in range(rx_)]
                    words += [iq[f, lo, ch, r, s, 1] for r in range(rx_)]
    path.write_bytes(struct.pack(f"<{len(words)}h", *(int(w) for w in words)))


def test_cfg_gives_the_chirps_and_the_profile(tmp_path: Path) -> None:
    (tmp_path / "a.cfg").write_text(CFG)
    cap = read_config(tmp_path / "a.cfg")
    assert cap.chirp_tx == (0, 2) and cap.n_loops == 4 and cap.n_rx == 4 and cap.samples == 256
    prof = cap.profile("awr1843boost")
    assert list(prof.azimuth_positions) == list(range(8))
    assert prof.range_resolution_m == pytest.approx(C * 10e6 / (2 * 25e12 * 256))
    assert prof.chirp_period_s == pytest.approx(47e-6)
    assert prof.start_freq_hz == pytest.approx(77e9 + 25e12 * 6e-6)     # sampling starts adcStartTime in


def test_mmwave_studio_json_reads_like_the_cfg() -> None:
    js = {"mmWaveDevices": [{"rfConfig": {
        "rlChanCfg_t": {"rxChannelEn": "0xF", "txChannelEn": "0x5"},
        "rlAdcOutCfg_t": {"fmt": {"b2AdcBits": 2, "b2AdcOutFmt": 1}},
        "rlProfiles": [{"rlProfileCfg_t": {"profileId": 0, "startFreqConst_GHz": 77.0, "idleTimeConst_usec": 7.0,
                                           "adcStartTimeConst_usec": 6.0, "rampEndTime_usec": 40.0,
                                           "freqSlopeConst_MHz_usec": 25.0, "numAdcSamples": 256,
                                           "digOutSampleRate": 10000}}],
        "rlChirps": [{"rlChirpCfg_t": {"chirpStartIdx": 0, "chirpEndIdx": 0, "txEnable": "0x1"}},
                     {"rlChirpCfg_t": {"chirpStartIdx": 1, "chirpEndIdx": 1, "txEnable": "0x4"}}],
        "rlFrameCfg_t": {"chirpStartIdx": 0, "chirpEndIdx": 1, "numLoops": 4, "numFrames": 3,
                         "framePeriodicity_msec": 50.0}},
        "rawDataCaptureConfig": {"rlDevDataFmtCfg_t": {"iqSwapSel": 0, "chInterleave": 1}}}]}
    cap = parse_mmwave_json(json.loads(json.dumps(js)))
    assert cap.chirp_tx == (0, 2) and cap.n_loops == 4 and cap.frame_period_s == pytest.approx(0.05)
    js["mmWaveDevices"][0]["rawDataCaptureConfig"]["rlDevDataFmtCfg_t"]["iqSwapSel"] = 1
    with pytest.raises(ConfigError, match="sampleSwap"):
        parse_mmwave_json(js).check_decodable()


def test_two_lane_capture_decodes_and_targets_land_where_they_are(tmp_path: Path) -> None:
    (tmp_path / "a.cfg").write_text(CFG)
    targets = [(14.0, math.radians(20.0)), (30.0, math.radians(-35.0))]
    iq = target_frames(CFG, 2, targets)
    write_two_lane(tmp_path / "adc_data.bin", iq)
    cap = read_config(tmp_path / "a.cfg")
    got = read_capture([tmp_path / "adc_data.bin"], cap, lanes=2)
    np.testing.assert_array_equal(got, iq)
    prof = cap.profile("awr1843boost")
    cube = (got[0, ..., 0] + 1j * got[0, ..., 1]).astype(np.complex64)
    for fmt in ("img-fft", "img-music"):
        img = compute_format(cube, fmt, profile=prof)
        for r, phi in targets:
            x, y = r * math.cos(phi), r * math.sin(phi)
            near = img.image[np.ix_(np.abs(img.x_m - x) < 1.2, np.abs(img.y_m - y) < 1.2)]
            assert near.max() > -6.0, (fmt, r, math.degrees(phi), near.max())


def test_four_lane_capture_decodes(tmp_path: Path) -> None:
    cfg = CFG.replace("chirpCfg 1 1 0 0 0 0 0 4\n", "").replace("frameCfg 0 1 4", "frameCfg 0 0 4")
    (tmp_path / "b.cfg").write_text(cfg)
    iq = target_frames(cfg, 2, [(10.0, 0.2)])
    write_four_lane(tmp_path / "c.bin", iq)
    got = read_capture([tmp_path / "c.bin"], read_config(tmp_path / "b.cfg"), lanes=4)
    np.testing.assert_array_equal(got, iq)


def test_a_capture_split_in_two_files_is_one_stream(tmp_path: Path) -> None:
    (tmp_path / "a.cfg").write_text(CFG)
    iq = target_frames(CFG, 3, [(12.0, 0.0)])
    write_two_lane(tmp_path / "all.bin", iq)
    raw = (tmp_path / "all.bin").read_bytes()
    (tmp_path / "x_Raw_0.bin").write_bytes(raw[:len(raw) // 3 + 6])
    (tmp_path / "x_Raw_1.bin").write_bytes(raw[len(raw) // 3 + 6:])
    got = read_capture([tmp_path / "x_Raw_0.bin", tmp_path / "x_Raw_1.bin"], read_config(tmp_path / "a.cfg"))
    np.testing.assert_array_equal(got, iq)


def test_bad_captures_and_configs_name_the_problem(tmp_path: Path) -> None:
    (tmp_path / "a.cfg").write_text(CFG)
    cap = read_config(tmp_path / "a.cfg")
    iq = target_frames(CFG, 1, [(12.0, 0.0)])
    write_two_lane(tmp_path / "a.bin", iq)
    (tmp_path / "short.bin").write_bytes((tmp_path / "a.bin").read_bytes()[:-8])
    with pytest.raises(CaptureError, match=r"short.bin: .* not a whole number of frames"):
        read_capture([tmp_path / "short.bin"], cap)
    (tmp_path / "wrong.cfg").write_text(CFG.replace(" 256 10000 ", " 128 10000 "))
    (tmp_path / "a2.bin").write_bytes((tmp_path / "a.bin").read_bytes() * 3)   # 3 frames of 256 = 6 of 128
    with pytest.raises(CaptureError, match="configures 3"):
        read_capture([tmp_path / "a2.bin"], read_config(tmp_path / "wrong.cfg"))
    with pytest.raises(ConfigError, match="real"):
        read_config_text(tmp_path, CFG.replace("adcCfg 2 1", "adcCfg 2 0")).check_decodable()
    with pytest.raises(ConfigError, match="sampleSwap=0"):
        read_config_text(tmp_path, CFG.replace("adcbufCfg -1 0 1 1 1", "adcbufCfg -1 0 0 1 1")).check_decodable()
    with pytest.raises(ConfigError, match="enables 2 TX"):
        read_config_text(tmp_path, CFG.replace("chirpCfg 0 0 0 0 0 0 0 1", "chirpCfg 0 0 0 0 0 0 0 3"))
    with pytest.raises(ConfigError, match="no `profileCfg` line"):
        read_config_text(tmp_path, CFG.replace("profileCfg", "% profileCfg"))
    with pytest.raises(ConfigError, match="cannot read"):
        read_config(tmp_path / "nothere.cfg")


def read_config_text(tmp_path: Path, text: str):
    (tmp_path / "t.cfg").write_text(text)
    return read_config(tmp_path / "t.cfg")


# ---------------------------------------------------------------------------------------- bags

TS2 = get_typestore(Stores.ROS2_HUMBLE)
TS1 = get_typestore(Stores.ROS1_NOETIC)
VELODYNE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"),
                     ("time", "<f4")])
DATATYPE = {"<f4": 7, "<u2": 4, "<u4": 6, "<f8": 8}


def cloud_msg(ts, points: np.ndarray, sec: int, nsec: int):
    t = ts.types
    fields = [t["sensor_msgs/msg/PointField"](name=n, offset=points.dtype.fields[n][1],
                                              datatype=DATATYPE[points.dtype.fields[n][0].str], count=1)
              for n in points.dtype.names]
    head = {"stamp": t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), "frame_id": "lidar"}
    if "seq" in t["std_msgs/msg/Header"].__dataclass_fields__:
        head["seq"] = 0
    return t["sensor_msgs/msg/PointCloud2"](
        header=t["std_msgs/msg/Header"](**head), height=1, width=len(points), fields=fields, is_bigendian=False,
        point_step=points.dtype.itemsize, row_step=points.dtype.itemsize * len(points),
        data=np.frombuffer(points.tobytes(), dtype=np.uint8), is_dense=True)


def velodyne_points(n: int = 400) -> np.ndarray:
    pts = np.zeros(n, dtype=VELODYNE)
    az = np.linspace(0, -2 * np.pi, n, endpoint=False)        # clockwise, as a Velodyne spins
    ring = np.arange(n) % 4                                    # ring 0 = lowest beam (Velodyne)
    elev = np.radians(-10.0 + 4.0 * ring)
    pts["x"], pts["y"], pts["z"] = 10 * np.cos(az) * np.cos(elev), 10 * np.sin(az) * np.cos(elev), 10 * np.sin(elev)
    pts["intensity"] = 100.0
    pts["ring"] = ring
    pts["time"] = np.linspace(-0.1, 0.0, n)                    # stamped at the last packet
    pts[5]["x"] = np.nan                                       # a NaN return
    return pts


@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3", "ros2-mcap"])
def test_pointcloud2_from_every_bag_kind(tmp_path: Path, kind: str) -> None:
    pts = velodyne_points()
    if kind == "ros1":
        bag = tmp_path / "d.bag"
        with Ros1Writer(bag) as w:
            conn = w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=TS1)
            w.write(conn, 100_500_000_000, TS1.serialize_ros1(cloud_msg(TS1, pts, 100, 500_000_000),
                                                              "sensor_msgs/msg/PointCloud2"))
    else:
        bag = tmp_path / "d"
        plugin = StoragePlugin.SQLITE3 if kind.endswith("sqlite3") else StoragePlugin.MCAP
        with Ros2Writer(bag, version=8, storage_plugin=plugin) as w:
            conn = w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=TS2)
            w.write(conn, 100_500_000_000, TS2.serialize_cdr(cloud_msg(TS2, pts, 100, 500_000_000),
                                                             "sensor_msgs/msg/PointCloud2"))
    assert bag_topics(bag) == {"/velodyne_points": "sensor_msgs/msg/PointCloud2"}
    (cloud,) = list(bag_clouds(bag, "/velodyne_points"))
    assert cloud.stamp == pytest.approx(100.5)
    np.testing.assert_array_equal(cloud.points["ring"], pts["ring"])
    sw = normalise_sweep(cloud.points, cloud.stamp, 0.1, "test", columns=100)
    assert sw.time_field == "time" and sw.dropped_nan == 1 and len(sw.points) == len(pts) - 1
    assert sw.t_start == pytest.approx(100.4, abs=1e-6) and np.all(np.diff(sw.t) >= 0)
    # Velodyne's ring 3 is its highest beam: the drive format numbers it 0
    top = np.asarray(sw.points[:, 2]).max()
    assert set(sw.ring[np.isclose(sw.points[:, 2], top, atol=1e-3)]) == {0}
    assert sw.column.min() == 0 and sw.column.max() <= 99 and np.all(np.diff(sw.column) >= 0)
    assert 0.0 <= sw.points[:, 3].min() and sw.points[:, 3].max() <= 1.0
    with pytest.raises(BagError, match=r"no topic '/points'; the bag has: /velodyne_points"):
        list(bag_clouds(bag, "/points"))


def test_ouster_and_hesai_time_fields_and_zero_points() -> None:
    n = 200
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ouster = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<u4"), ("ring", "<u2")])
    ouster["x"], ouster["y"], ouster["z"] = 5 * np.cos(az), 5 * np.sin(az), np.where(np.arange(n) % 2, 1.0, -1.0)
    ouster["t"] = np.arange(n) * 500_000                      # ns after the stamp
    ouster["ring"] = np.arange(n) % 2                         # Ouster: ring 0 is the top beam
    ouster[::10][["x", "y", "z"]] = (0.0, 0.0, 0.0)            # organised cloud: zeros for no return
    sw = normalise_sweep(ouster, 50.0, 0.1, "ouster")
    assert sw.time_field == "t" and sw.dropped_zero == 20
    assert sw.t[0] == pytest.approx(50.0 + 0.0005) and sw.t[-1] == pytest.approx(50.0 + 199 * 0.0005)
    assert set(sw.ring[sw.points[:, 2] > 0]) == {0}
    hesai = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("timestamp", "<f8")])
    hesai["x"], hesai["y"] = 5 * np.cos(az), 5 * np.sin(az)
    hesai["timestamp"] = 1700000000.0 + np.arange(n)[::-1] * 1e-4    # stored out of firing order
    sw = normalise_sweep(hesai, 0.0, 0.1, "hesai")
    assert sw.time_field == "timestamp" and np.all(np.diff(sw.t) >= 0) and sw.t[0] == pytest.approx(1700000000.0)


def test_a_cloud_without_time_gets_it_from_the_azimuth_and_says_so() -> None:
    n = 360
    az = np.radians(np.arange(n) * -1.0)
    pts = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    pts["x"], pts["y"] = 8 * np.cos(az), 8 * np.sin(az)
    sw = normalise_sweep(pts, 10.0, 0.1, "kitti")
    assert sw.time_field == "azimuth"
    assert sw.t[0] == pytest.approx(10.0) and sw.t[-1] == pytest.approx(10.0 + 0.1 * 359 / 360, abs=1e-6)


def test_a_cloud_without_xyz_is_refused() -> None:
    with pytest.raises(CloudError, match="no x/y/z field"):
        normalise_sweep(np.zeros(3, dtype=[("a", "<f4")]), 0.0, 0.1, "bag.db3 /points")


# ------------------------------------------------------------------------------ PCD and KITTI

def write_pcd(path: Path, pts: np.ndarray, binary: bool) -> None:
    """A PCD v0.7 file as PCL documents it: the header lines, then ASCII rows or packed binary."""
    names = pts.dtype.names
    types = {"<f4": ("F", 4), "<u2": ("U", 2), "<f8": ("F", 8)}
    head = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", "FIELDS " + " ".join(names),
            "SIZE " + " ".join(str(types[pts.dtype.fields[n][0].str][1]) for n in names),
            "TYPE " + " ".join(types[pts.dtype.fields[n][0].str][0] for n in names),
            "COUNT " + " ".join("1" for _ in names), f"WIDTH {len(pts)}", "HEIGHT 1",
            "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {len(pts)}", "DATA " + ("binary" if binary else "ascii")]
    body = pts.tobytes() if binary else "".join(" ".join(repr(float(v)) for v in row) + "\n"
                                                 for row in pts.tolist()).encode()
    path.write_bytes(("\n".join(head) + "\n").encode() + body)


@pytest.mark.parametrize("binary", [False, True])
def test_pcd_files_read_as_open3d_reads_them(tmp_path: Path, binary: bool) -> None:
    pts = velodyne_points(50)[["x", "y", "z", "intensity"]].copy()
    pts = np.array(pts.tolist(), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    pts = pts[np.isfinite(pts["x"])]
    write_pcd(tmp_path / "000000.pcd", pts, binary)
    (cloud_file,) = cloud_files(tmp_path, "pcd")
    got = read_cloud(cloud_file, "pcd")
    ref = np.asarray(o3d.io.read_point_cloud(str(cloud_file)).points)
    np.testing.assert_allclose(np.stack([got[c] for c in "xyz"], axis=1), ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(got["intensity"], pts["intensity"])


def test_kitti_bins_and_their_timestamps(tmp_path: Path) -> None:
    pts = np.array([(1.0, 2.0, 0.5, 0.3), (3.0, -1.0, 0.2, 0.9)], dtype=np.float32)
    for i in range(3):
        (tmp_path / f"{i:010d}.bin").write_bytes(pts.tobytes())
    files = cloud_files(tmp_path, "kitti")
    assert [f.name for f in files] == [f"{i:010d}.bin" for i in range(3)]
    got = read_cloud(files[0], "kitti")
    np.testing.assert_array_equal(got["y"], pts[:, 1])
    ts = tmp_path / "timestamps.txt"
    ts.write_text("2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.067700000\n2011-09-26 13:02:26.170000000\n")
    t = read_timestamps(ts, 3)
    assert t[0] == pytest.approx(1317042145.964389445) and np.all(np.diff(t) > 0.1)
    with pytest.raises(FileError, match="3 timestamps for 4 cloud files"):
        read_timestamps(ts, 4)
    ts.write_text("1.0\n1.1\n1.05\n")
    with pytest.raises(FileError, match="not strictly increasing at line 3"):
        read_timestamps(ts, 3)
    (tmp_path / "0000000003.bin").write_bytes(pts.tobytes()[:-4])
    with pytest.raises(FileError, match="not a whole number of KITTI points"):
        read_cloud(tmp_path / "0000000003.bin", "kitti")
    with pytest.raises(FileError, match="no .pcd files"):
        cloud_files(tmp_path, "pcd")


# ------------------------------------------------------------------------------------- rig

RIG = """rig_id: van-1
radar: {board: awr1843boost, mount: {x: 3.6, y: 0.8, z: 0.5, roll_deg: 0, pitch_deg: 0, yaw_deg: 45}}
lidar: {model: velodyne-hdl64e, mount: {x: 1.2, y: 0.0, z: 1.9, roll_deg: 0, pitch_deg: 0, yaw_deg: 0}}
"""


def test_a_rig_file_gives_the_mounts_calibration_reads(tmp_path: Path) -> None:
    (tmp_path / "rig.yaml").write_text(RIG)
    rig = read_rig(tmp_path / "rig.yaml")
    t_er, t_el = nominal_mounts({"mounts": rig_mounts(rig)})
    # radar boresight 45 deg to the left of forward, at the front-left corner
    np.testing.assert_allclose(t_er[:3, 0], [math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0], atol=1e-12)
    np.testing.assert_allclose(t_er[:3, 3], [3.6, 0.8, 0.5])
    np.testing.assert_allclose(t_el[:3, 3], [1.2, 0.0, 1.9])
    assert rig["radar"]["board"] == "awr1843boost" and rig["rig_id"] == "van-1"


@pytest.mark.parametrize("text, message", [
    ("radar: {board: a}\nlidar: {model: b}\n", "no `rig_id`"),
    (RIG.replace("yaw_deg: 45", "yaw_deg: left"), r"radar.mount.yaw_deg: 'left' is not a number"),
    (RIG.replace(", pitch_deg: 0, yaw_deg: 0}", "}"), "lidar.mount: the mount lacks pitch_deg, yaw_deg"),
    ("rig_id: [unclosed\n", "cannot read the rig file"),
])
def test_bad_rig_files_name_the_field(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / "rig.yaml").write_text(text)
    with pytest.raises(RigError, match=message):
        read_rig(tmp_path / "rig.yaml")


def test_velodyne_rings_keep_their_numbers_when_a_beam_saw_nothing() -> None:
    """16 beams, the top one (Velodyne id 15) without a return in this sweep: the others must not
    be renumbered, and the columns come from each ring's firing period, not its point count."""
    n_cols, period = 90, 0.1
    col = np.repeat(np.arange(n_cols), 15)
    ring = np.tile(np.arange(15), n_cols)                      # ids 0..14: beam 15 returned nothing
    keep = (col * 7 + ring) % 5 != 0                           # and a fifth of the returns are missing
    col, ring = col[keep], ring[keep]
    pts = np.zeros(len(col), dtype=VELODYNE)
    az = -2 * np.pi * col / n_cols
    elev = np.radians(-15.0 + 2.0 * ring)
    pts["x"], pts["y"], pts["z"] = 20 * np.cos(az) * np.cos(elev), 20 * np.sin(az) * np.cos(elev), 20 * np.sin(elev)
    pts["ring"] = ring
    pts["time"] = (col * (period / n_cols) - period).astype(np.float32)   # stamped at the last packet
    sw = normalise_sweep(pts, 50.0, period, "test")
    assert sw.stats["columns"] == n_cols
    order = np.argsort(pts["time"], kind="stable")
    np.testing.assert_array_equal(sw.ring, 15 - ring[order])   # 0 = the (absent) top beam
    np.testing.assert_array_equal(sw.column, col[order])
