"""`radarlabel import radar-dca1000 | lidar-bag | lidar-files | rig`, through the real CLI.

The input files are written in the vendors' layouts by tests/test_import_readers.py's writers
(the DCA1000 2-lane stream word by word from TI's SWRA581, the mmWave SDK .cfg as text, bags with
rosbags' own ROS 1 / ROS 2 writers): never with our readers' code. What is checked here is what the
import adds: the drive it assembles validates, its radar images put the point targets where they
are, re-importing gives byte-identical files, a killed import leaves drive.json as it was, and
bad input ends in one line that names the file.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from test_import_readers import (
    CFG,
    RIG,
    TS1,
    TS2,
    cloud_msg,
    target_frames,
    velodyne_points,
    write_four_lane,
    write_pcd,
    write_two_lane,
)

from radar.formats import compute_format
from radarlabel.cli import main
from store.drive import open_drive, validate_drive
from store.drive_parts import staging_name

C = 299_792_458.0
TOPIC = "/velodyne_points"
START = 1_700_000_000.0
# Frames until stopped (numFrames 0), 50 ms period: ~1 s chunks are 20 frames.
CFG_RUN = CFG.replace("frameCfg 0 1 4 3 50 1 0", "frameCfg 0 1 4 0 50 1 0")
TARGETS = [(14.0, math.radians(20.0)), (30.0, math.radians(-35.0))]


def run(args: list, capsys: pytest.CaptureFixture) -> tuple[int, str, str]:
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def one_line_error(rc: int, err: str, *needles: str) -> None:
    """Bad input: a non-zero exit and exactly one line naming the problem, no traceback."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc != 0
    assert len(lines) == 1 and lines[0].startswith("radarlabel: error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def write_capture(d: Path, n_frames: int, files: int = 1) -> list[Path]:
    """A DCA1000 2-lane capture of the point targets, n_frames long, split into `files` files at
    sizes that do not fall on frame boundaries."""
    (d / "radar.cfg").write_text(CFG_RUN)
    one = d / "one_frame.bin"
    write_two_lane(one, target_frames(CFG_RUN, 1, TARGETS))      # static targets: every frame the same
    raw = one.read_bytes() * n_frames
    cuts = [0] + [len(raw) * (i + 1) // files // 2 * 2 + 6 for i in range(files - 1)] + [len(raw)]
    paths = []
    for i in range(files):
        p = d / f"adc_data_Raw_{i}.bin"
        p.write_bytes(raw[cuts[i]:cuts[i + 1]])
        paths.append(p)
    return paths


def write_bag(path: Path, kind: str, clouds: list[tuple[np.ndarray, float]], topic: str = TOPIC) -> Path:
    """(points, stamp) messages of sensor_msgs/PointCloud2 on `topic` with rosbags' own writers."""
    if kind == "ros1":
        bag = path.with_suffix(".bag")
        with Ros1Writer(bag) as w:
            conn = w.add_connection(topic, "sensor_msgs/msg/PointCloud2", typestore=TS1)
            for k, (pts, stamp) in enumerate(clouds):
                sec, nsec = int(stamp), int(round((stamp % 1) * 1e9))
                w.write(conn, int(1e9 * (START + 0.1 * k)), TS1.serialize_ros1(cloud_msg(TS1, pts, sec, nsec),
                                                                         "sensor_msgs/msg/PointCloud2"))
        return bag
    plugin = StoragePlugin.SQLITE3 if kind == "ros2-sqlite3" else StoragePlugin.MCAP
    with Ros2Writer(path, version=8, storage_plugin=plugin) as w:
        conn = w.add_connection(topic, "sensor_msgs/msg/PointCloud2", typestore=TS2)
        for k, (pts, stamp) in enumerate(clouds):
            sec, nsec = int(stamp), int(round((stamp % 1) * 1e9))
            w.write(conn, int(1e9 * (START + 0.1 * k)), TS2.serialize_cdr(cloud_msg(TS2, pts, sec, nsec),
                                                                          "sensor_msgs/msg/PointCloud2"))
    return path


def sweeps(n: int = 12, t0: float = START + 0.03) -> list[tuple[np.ndarray, float]]:
    """n Velodyne sweeps at 10 Hz, stamped at their last packet (per-point time -0.1..0 s)."""
    return [(velodyne_points(400), t0 + 0.1 * k) for k in range(n)]


def full_drive(tmp: Path, capsys: pytest.CaptureFixture, drive: Path | None = None,
               extra: tuple = ()) -> tuple[Path, dict, dict, dict]:
    """radar-dca1000 + lidar-bag (ROS 2 sqlite3) + rig into one drive; their --json reports."""
    drive = drive or tmp / "drive"
    if not (tmp / "adc_data_Raw_0.bin").exists():
        write_capture(tmp, 45, files=2)
        write_bag(tmp / "bag", "ros2-sqlite3", sweeps())
        (tmp / "rig.yaml").write_text(RIG)
    bins = sorted(tmp.glob("adc_data_Raw_*.bin"))
    rc, out, err = run(["import", "radar-dca1000", drive, *sum((["--bin", b] for b in bins), []),
                        "--config", tmp / "radar.cfg", "--board", "awr1843boost", "--start-time", START,
                        "--json", *extra], capsys)
    assert rc == 0, err
    radar = json.loads(out)
    rc, out, err = run(["import", "lidar-bag", drive, "--bag", tmp / "bag", "--topic", TOPIC, "--json", *extra],
                       capsys)
    assert rc == 0, err
    lidar = json.loads(out)
    rc, out, err = run(["import", "rig", drive, "--rig", tmp / "rig.yaml", "--json", *extra], capsys)
    assert rc == 0, err
    return drive, radar, lidar, json.loads(out)


def peak_near(img, r: float, phi: float) -> tuple[float, float]:
    """(range, azimuth) of the brightest pixel within 2 m of the target."""
    if img.polar:
        rr, aa = np.meshgrid(img.range_m, img.azimuth_rad, indexing="ij")
    else:
        xx, yy = np.meshgrid(img.x_m, img.y_m, indexing="ij")
        rr, aa = np.hypot(xx, yy), np.arctan2(yy, xx)
    near = np.hypot(rr * np.cos(aa) - r * np.cos(phi), rr * np.sin(aa) - r * np.sin(phi)) < 2.0
    k = np.argmax(np.where(near, img.image, -np.inf))
    return float(rr.flat[k]), float(aa.flat[k])


def test_a_drive_of_three_imports_validates_and_its_images_put_the_targets_right(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    drive, radar, lidar, rig = full_drive(tmp_path, capsys)
    assert (radar["frames"], radar["chunks"], radar["chunk_frames"]) == (45, 3, 20)
    assert radar["profile"] == "awr1843boost" and radar["n_azimuth"] == 8 and radar["frame_shape"] == [4, 2, 4, 256, 2]
    res = C * 10e6 / (2 * 25e12 * 256)
    assert radar["range_resolution_m"] == pytest.approx(res)
    assert radar["parts_missing"] == ["lidar", "rig"] and rig["parts_missing"] == []
    assert lidar["sweeps"] == 12 and lidar["points"] == 12 * 399 and lidar["dropped_nan"] == 12
    assert lidar["time_field"] == "time" and not lidar["time_from_azimuth"] and lidar["n_beams"] == 4
    rc, out, err = run(["validate", drive], capsys)
    assert rc == 0, out + err
    d = open_drive(drive)
    assert not d.has_calibration and d.rig_id == "van-1"
    np.testing.assert_allclose(d.radar_timestamps(), START + 0.05 * np.arange(45))
    sw = d.lidar_sweeps()
    assert len(sw) == 12 and sw[0].t_start == pytest.approx(START + 0.03 - 0.1, abs=1e-6)
    for k in (0, 44):
        x = d.read_radar(k)
        # polar: one range bin; BEV: one range bin plus half a 0.25 m pixel
        for fmt, tol_r in (("data-fft", res), ("img-fft", res + 0.125), ("img-music", res + 0.125)):
            img = compute_format(x, fmt, profile=d.radar_profile)
            for r, phi in TARGETS:
                got_r, got_phi = peak_near(img, r, phi)
                assert abs(got_r - r) <= tol_r and abs(math.degrees(got_phi - phi)) <= 3.0, (fmt, r, got_r, got_phi)


def tree(drive: Path) -> dict[str, str]:
    return {str(p.relative_to(drive)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(drive.rglob("*")) if p.is_file()}


def test_importing_the_same_files_again_gives_byte_identical_drives(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture) -> None:
    drive = full_drive(tmp_path, capsys)[0]
    first = tree(drive)
    full_drive(tmp_path, capsys, extra=("--overwrite",))            # the same drive, every part replaced
    assert tree(drive) == first
    other = tmp_path / "elsewhere" / "drive2"
    full_drive(tmp_path, capsys, drive=other)                       # another folder: the same bytes
    assert tree(other) == first
    assert not [p for p in drive.iterdir() if p.name.endswith(".tmp")]


def test_an_existing_part_needs_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    drive = full_drive(tmp_path, capsys)[0]
    before = (drive / "drive.json").read_bytes()
    rc, _, err = run(["import", "lidar-bag", drive, "--bag", tmp_path / "bag", "--topic", TOPIC], capsys)
    one_line_error(rc, err, str(drive), "already has a lidar part", "--overwrite")
    rc, _, err = run(["import", "rig", drive, "--rig", tmp_path / "rig.yaml"], capsys)
    one_line_error(rc, err, "already has a rig part")
    assert (drive / "drive.json").read_bytes() == before


def test_validate_names_the_missing_part_and_dsp_needs_only_radar(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture) -> None:
    drive = tmp_path / "d"
    bins = write_capture(tmp_path, 3)
    (tmp_path / "rig.yaml").write_text(RIG)
    assert run(["import", "radar-dca1000", drive, "--bin", bins[0], "--config", tmp_path / "radar.cfg",
                "--board", "awr1843boost", "--start-time", START], capsys)[0] == 0
    assert open_drive(drive).read_radar(2).shape == (4, 2, 4, 256)       # the radar part alone is readable
    assert run(["import", "rig", drive, "--rig", tmp_path / "rig.yaml"], capsys)[0] == 0
    rc, out, _ = run(["validate", drive, "--json"], capsys)
    rep = json.loads(out)
    assert rc == 1 and [p["code"] for p in rep["problems"]] == ["missing_part"]
    assert "no lidar part" in rep["problems"][0]["message"]
    assert "radarlabel import lidar-bag or lidar-files" in rep["problems"][0]["message"]


def test_a_four_lane_capture_imports_every_chirp(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    cfg = CFG_RUN.replace("chirpCfg 1 1 0 0 0 0 0 4\n", "").replace("frameCfg 0 1 4", "frameCfg 0 0 4")
    (tmp_path / "x.cfg").write_text(cfg)                          # an xWR14xx-style one-TX capture
    iq = target_frames(cfg, 3, [(10.0, 0.2)])
    write_four_lane(tmp_path / "c.bin", iq)
    base = ["import", "radar-dca1000", tmp_path / "d", "--bin", tmp_path / "c.bin", "--config", tmp_path / "x.cfg",
            "--board", "iwr1443boost", "--start-time", START]
    rc, _, err = run(base + ["--lanes", "3"], capsys)
    one_line_error(rc, err, "--lanes must be 2 or 4")
    rc, _, err = run(base + ["--lanes", "4"], capsys)
    assert rc == 0, err
    d = open_drive(tmp_path / "d")
    for k in range(3):
        np.testing.assert_array_equal(d.read_radar_counts(k), iq[k])


@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3", "ros2-mcap"])
def test_lidar_from_every_bag_kind(tmp_path: Path, capsys: pytest.CaptureFixture, kind: str) -> None:
    bag = write_bag(tmp_path / "b", kind, sweeps(5))
    rc, out, err = run(["import", "lidar-bag", tmp_path / "d", "--bag", bag, "--topic", TOPIC, "--model", "vlp-16",
                        "--json"], capsys)
    assert rc == 0, err
    rep = json.loads(out)
    assert (rep["sweeps"], rep["points"], rep["dropped_nan"], rep["dropped_zero"]) == (5, 5 * 399, 5, 0)
    assert rep["rate_hz"] == pytest.approx(10.0) and rep["model"] == "vlp-16"
    s = open_drive(tmp_path / "d").lidar_sweeps()[3]
    assert s.t_start == pytest.approx(START + 0.03 + 0.3 - 0.1, abs=1e-6) and np.all(np.diff(s.t) >= 0)
    top = s.points[:, 2].max()
    assert set(s.ring[np.isclose(s.points[:, 2], top, atol=1e-3)]) == {0}   # Velodyne's highest ring is ours 0
    assert [p.code for p in validate_drive(tmp_path / "d")] == ["missing_part", "missing_part"]


def kitti_folder(d: Path, n: int) -> Path:
    d.mkdir()
    az = np.radians(-np.arange(360.0))
    pts = np.stack([8 * np.cos(az), 8 * np.sin(az), np.full(360, -1.0), np.full(360, 0.5)], axis=1)
    for i in range(n):
        (d / f"{i:010d}.bin").write_bytes(pts.astype("<f4").tobytes())
    return d


def test_kitti_files_get_their_time_from_the_azimuth_and_say_so(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture) -> None:
    folder = kitti_folder(tmp_path / "velodyne_points", 4)
    (tmp_path / "times.txt").write_text("".join(f"2011-09-26 13:02:{25 + 0.1 * i:012.9f}\n" for i in range(4)))
    rc, out, err = run(["import", "lidar-files", tmp_path / "d", "--dir", folder, "--format", "kitti",
                        "--timestamps", tmp_path / "times.txt", "--json"], capsys)
    assert rc == 0, err
    rep = json.loads(out)
    assert rep["time_field"] == "azimuth" and rep["time_from_azimuth"] and rep["sweeps"] == 4
    assert "derived from the azimuth" in err
    s = open_drive(tmp_path / "d").lidar_sweeps()[1]
    assert s.t_start == pytest.approx(1317042145.1, abs=1e-6) and s.t[-1] - s.t[0] == pytest.approx(0.1 * 359 / 360)


def test_pcd_files_keep_their_time_field(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    folder = tmp_path / "pcd"
    folder.mkdir()
    for i in range(3):
        pts = velodyne_points(200)
        write_pcd(folder / f"{i:06d}.pcd", pts[np.isfinite(pts["x"])], binary=True)   # its ASCII rows are floats
    (tmp_path / "t.txt").write_text("".join(f"{START + 0.1 * i:.6f}\n" for i in range(3)))
    rc, out, err = run(["import", "lidar-files", tmp_path / "d", "--dir", folder, "--format", "pcd",
                        "--timestamps", tmp_path / "t.txt", "--json"], capsys)
    assert rc == 0, err
    rep = json.loads(out)
    assert (rep["sweeps"], rep["points"], rep["time_field"], rep["n_beams"]) == (3, 3 * 199, "time", 4)
    s = open_drive(tmp_path / "d").lidar_sweeps()[2]
    assert s.t_start == pytest.approx(START + 0.2 - 0.1, abs=1e-6) and s.t[-1] == pytest.approx(START + 0.2, abs=1e-6)


# ----------------------------------------------------------------------------- killed imports

def start_import(drive: Path, bins: list[Path], cfg: Path, *extra: str) -> subprocess.Popen:
    args = [sys.executable, "-m", "radarlabel", "import", "radar-dca1000", str(drive), "--config", str(cfg),
            "--board", "awr1843boost", "--start-time", str(START), *extra]
    for b in bins:
        args += ["--bin", str(b)]
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def kill_when_staged(proc: subprocess.Popen, drive: Path, chunks: int = 3) -> None:
    """SIGKILL the import once its staging folder holds `chunks` chunk files (mid-import)."""
    staged = drive / staging_name("radar") / "radar"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if staged.is_dir() and len([p for p in staged.iterdir() if p.suffix == ".npz"]) >= chunks:
            break
        time.sleep(0.002)
    assert proc.poll() is None, "the import ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


def test_a_killed_import_leaves_drive_json_as_it_was(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    big = tmp_path / "big"
    big.mkdir()
    big_bins = write_capture(big, 4000)                             # 128 MB, 200 chunks
    new = tmp_path / "new"
    kill_when_staged(start_import(new, big_bins, big / "radar.cfg"), new)
    assert not (new / "drive.json").exists()                        # a new folder: still no drive.json
    codes = [p.code for p in validate_drive(new)]
    assert codes[:2] == ["temp_file", "missing_metadata"] and set(codes[2:]) == {"missing_folder"}
    with pytest.raises(FileNotFoundError, match="incomplete"):
        open_drive(new)

    drive = full_drive(tmp_path, capsys)[0]                         # a complete drive, radar overwritten
    before, files = (drive / "drive.json").read_bytes(), tree(drive)
    kill_when_staged(start_import(drive, big_bins, big / "radar.cfg", "--overwrite"), drive)
    assert (drive / "drive.json").read_bytes() == before
    assert {k: v for k, v in tree(drive).items() if not k.startswith(".")} == files
    assert [(p.code, p.path) for p in validate_drive(drive)] == [("temp_file", staging_name("radar"))]
    full_drive(tmp_path, capsys, extra=("--overwrite",))            # the next import cleans up
    assert validate_drive(drive) == [] and tree(drive) == files


def test_an_import_whose_drive_json_cannot_be_written_puts_the_old_part_back(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    drive = full_drive(tmp_path, capsys)[0]
    before = tree(drive)
    other = tmp_path / "other"
    other.mkdir()
    bins = write_capture(other, 5)
    (drive / "drive.json.tmp").mkdir()                              # write_json's temporary name is taken
    rc, _, err = run(["import", "radar-dca1000", drive, "--bin", bins[0], "--config", other / "radar.cfg",
                      "--board", "awr1843boost", "--start-time", START, "--overwrite"], capsys)
    one_line_error(rc, err, str(drive / "drive.json"))
    assert tree(drive) == before and open_drive(drive).n_radar_frames == 45
    (drive / "drive.json.tmp").rmdir()
    assert validate_drive(drive) == []


# ------------------------------------------------------------------------------- bad input

def test_bad_captures_and_configs(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bins = write_capture(tmp_path, 2)
    cfg = tmp_path / "radar.cfg"
    short = tmp_path / "short.bin"
    short.write_bytes(bins[0].read_bytes()[:-8])
    base = ["import", "radar-dca1000", tmp_path / "d", "--start-time", START]
    rc, _, err = run(base + ["--bin", short, "--config", cfg, "--board", "awr1843boost"], capsys)
    one_line_error(rc, err, str(short), "not a whole number of frames")
    wrong = tmp_path / "wrong.cfg"                                 # 128 samples a chirp; the file has 256
    wrong.write_text(CFG.replace(" 256 10000 ", " 128 10000 "))
    rc, _, err = run(base + ["--bin", bins[0], "--config", wrong, "--board", "awr1843boost"], capsys)
    one_line_error(rc, err, str(bins[0]), "holds 4 frames", "configures 3")
    odd = tmp_path / "odd.cfg"
    odd.write_text(CFG_RUN.replace(" 256 10000 ", " 200 10000 "))
    rc, _, err = run(base + ["--bin", bins[0], "--config", odd, "--board", "awr1843boost"], capsys)
    one_line_error(rc, err, str(bins[0]), "not a whole number of frames", "200 samples")
    rc, _, err = run(base + ["--bin", bins[0], "--config", cfg, "--board", "awr9999"], capsys)
    one_line_error(rc, err, "unknown board 'awr9999'", "awr1843boost")
    assert not (tmp_path / "d").exists() or not (tmp_path / "d" / "drive.json").exists()


def test_bad_bags(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bag = write_bag(tmp_path / "b", "ros2-mcap", sweeps(3))
    base = ["import", "lidar-bag", tmp_path / "d", "--bag"]
    rc, _, err = run(base + [bag, "--topic", "/points"], capsys)
    one_line_error(rc, err, str(bag), "no topic '/points'", "the bag has: /velodyne_points")
    flat = np.zeros(10, dtype=[("a", "<f4"), ("b", "<f4")])
    nox = write_bag(tmp_path / "nox", "ros2-sqlite3", [(flat, START), (flat, START + 0.1)])
    rc, _, err = run(base + [nox, "--topic", TOPIC], capsys)
    one_line_error(rc, err, str(nox), "message 0", "no x/y/z field")
    back = write_bag(tmp_path / "back", "ros1", [(velodyne_points(), START + s) for s in (0.0, 0.2, 0.1)])
    rc, _, err = run(base + [back, "--topic", TOPIC], capsys)
    one_line_error(rc, err, str(back), "message 2", "not after the previous")
    assert not (tmp_path / "d" / "drive.json").exists() and not (tmp_path / "d" / staging_name("lidar")).exists()


def test_bad_lidar_files(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    folder = kitti_folder(tmp_path / "kitti", 3)
    ts = tmp_path / "times.txt"
    ts.write_text("1.0\n1.1\n")
    rc, _, err = run(["import", "lidar-files", tmp_path / "d", "--dir", folder, "--format", "kitti",
                      "--timestamps", ts], capsys)
    one_line_error(rc, err, str(ts), "2 timestamps for 3 cloud files")
    rc, _, err = run(["import", "lidar-files", tmp_path / "d", "--dir", folder, "--format", "las",
                      "--timestamps", ts], capsys)
    one_line_error(rc, err, "unknown LiDAR file format 'las'")
