"""A simulated AWR1843BOOST drive goes out in the vendors' formats and comes back through
`radarlabel import` (issue "Real recordings in"): the DCA1000 capture with its mmWave SDK .cfg,
the LiDAR as a ROS 2 bag (MCAP) of Velodyne-style PointCloud2, the rig as rig.yaml. The
re-imported drive must build the same dataset as the native one: the same frames, the same
radar images to float tolerance, the same re-packed sweeps, and the auto-labeller's boxes
within 1 cm. A KITTI export carries no per-point times: what differs is bounded below.

The exporter writes the layouts from the vendors' documents (store/drive_export.py); the
importers' own tests (tests/test_import_readers.py, tests/test_import_cli.py) write their inputs
independently of it, so this test checks the two against each other, not one against itself.
"""
from __future__ import annotations

import json
import math
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from radarlabel.cli import main
from store.data_folder import load_sweep_arrays
from store.drive import open_drive, validate_drive

SIM = ["--seconds", "2", "--scene", "local", "--seed", "5", "--calib-seconds", "1", "--radar-profile", "awr1843boost"]


def cli_json(capsys: pytest.CaptureFixture[str], *args: object) -> dict:
    capsys.readouterr()
    rc = main([str(a) for a in args] + ["--json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    return json.loads(out.out)


@pytest.fixture(scope="module")
def trip(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("roundtrip")
    native = root / "native" / "drive"
    assert main(["simulate", "--out", str(native), *SIM]) == 0
    exp = root / "exported"
    assert main(["export-drive", str(native), "--to", "dca1000", str(exp / "radar")]) == 0
    assert main(["export-drive", str(native), "--to", "rosbag2", str(exp / "lidar"), "--storage", "mcap"]) == 0
    assert main(["export-drive", str(native), "--to", "kitti", str(exp / "kitti")]) == 0
    back = root / "imported" / "drive"
    t0 = open_drive(native).radar_timestamps()[0]
    assert main(["import", "radar-dca1000", str(back), "--bin", str(exp / "radar" / "adc_data.bin"),
                 "--config", str(exp / "radar" / "capture.cfg"), "--board", str(exp / "radar" / "awr1843boost.yaml"),
                 "--start-time", repr(float(t0))]) == 0
    assert main(["import", "lidar-bag", str(back), "--bag", str(exp / "lidar" / "lidar_bag"),
                 "--topic", "/velodyne_points"]) == 0
    assert main(["import", "rig", str(back), "--rig", str(exp / "radar" / "rig.yaml")]) == 0
    kitti = root / "kitti" / "drive"
    assert main(["import", "lidar-files", str(kitti), "--dir", str(exp / "kitti" / "velodyne"), "--format", "kitti",
                 "--timestamps", str(exp / "kitti" / "timestamps.txt")]) == 0
    return {"root": root, "native": native, "back": back, "kitti": kitti}


def test_the_imported_drive_holds_the_native_recording(trip: dict[str, Path]) -> None:
    assert validate_drive(trip["back"]) == []
    a, b = open_drive(trip["native"]), open_drive(trip["back"])
    assert b.radar_profile.same_radar(a.radar_profile) and not b.has_calibration
    np.testing.assert_allclose(b.radar_timestamps(), a.radar_timestamps(), rtol=0, atol=1e-9)
    for i in range(a.n_radar_frames):
        np.testing.assert_array_equal(b.read_radar_counts(i), a.read_radar_counts(i))
    sa, sb = a.lidar_sweeps(), b.lidar_sweeps()
    assert len(sa) == len(sb)
    for j in range(len(sa)):
        x, y = sa[j], sb[j]
        np.testing.assert_array_equal(y.points, x.points)
        np.testing.assert_allclose(y.t, x.t, rtol=0, atol=1e-8)   # float32 seconds after the stamp
        np.testing.assert_array_equal(y.ring, x.ring)
        np.testing.assert_array_equal(y.column, x.column)
        assert y.t_start == pytest.approx(x.t_start, abs=1e-9)
    for m in ("T_ego_radar", "T_ego_lidar"):
        np.testing.assert_allclose(b.meta["mounts"][m], a.meta["mounts"][m], rtol=0, atol=1e-9)


def test_kitti_loses_the_point_times_by_a_bounded_amount(trip: dict[str, Path]) -> None:
    """Without per-point times the importer spreads each sweep over one rotation by azimuth. The
    simulated LiDAR fires one column at a time over its period, so the derived times differ from
    the true ones by at most a few column periods (the first point is not always in column 0);
    the points and rings are the same, in firing order."""
    a, k = open_drive(trip["native"]), open_drive(trip["kitti"])
    sa, sk = a.lidar_sweeps(), k.lidar_sweeps()
    column_s = 0.1 / float(a.meta["lidar"]["columns_per_sweep"])
    worst = 0.0
    for j in range(len(sa)):
        x, y = sa[j], sk[j]
        assert len(y.points) == len(x.points)
        key = lambda p: np.lexsort((p[:, 2], p[:, 1], p[:, 0]))   # noqa: E731 - same points, maybe reordered
        ix, iy = key(x.points), key(y.points)
        np.testing.assert_array_equal(y.points[iy], x.points[ix])
        worst = max(worst, float(np.abs(y.t[iy] - x.t[ix]).max()))
    assert worst <= 3 * column_s, f"derived point times off by {worst * 1e6:.1f} us ({worst / column_s:.1f} columns)"


def _frames(db: Path) -> list[dict]:
    con = sqlite3.connect(str(db))
    con.row_factory = sqlite3.Row
    try:
        return [dict(r) for r in con.execute("SELECT * FROM frames ORDER BY frame_index")]
    finally:
        con.close()


def _boxes(db: Path) -> dict[int, np.ndarray]:
    con = sqlite3.connect(str(db))
    try:
        rows = con.execute("SELECT frames.frame_index, cx, cy, length, width, yaw FROM boxes JOIN frames ON "
                           "frames.id = boxes.frame_id WHERE boxes.source = 'auto' AND boxes.deleted_at IS NULL")
        out: dict[int, list] = {}
        for r in rows:
            out.setdefault(int(r[0]), []).append(r[1:])
        return {k: np.array(sorted(v)) for k, v in out.items()}
    finally:
        con.close()


def test_the_imported_drive_builds_the_native_dataset(trip: dict[str, Path], capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    dbs = {}
    for name in ("native", "back"):
        base = trip[name].parent
        db, data = base / "db.sqlite", base / "data"
        rep = cli_json(capsys, "build", trip[name], "--db", db, "--data", data, "--workers", "1", "--no-truth")
        dbs[name] = (db, data, rep)
    native_rep = dbs["native"][2]
    cal = native_rep["drives"][0]["calibration"]
    assert cal["source"] == "estimate" and dbs["back"][2]["drives"][0]["calibration"]["source"] == "nominal"
    # The imported drive has no calibration sequence: give it the native build's estimate.
    db_b = dbs["back"][0]
    cli_json(capsys, "drive", "set-calibration", "drive", "--db", db_b, "--x", cal["x"], "--y", cal["y"],
             "--yaw-deg", math.degrees(cal["yaw"]))
    fa, fb = _frames(dbs["native"][0]), _frames(db_b)
    assert [f["radar_t"] for f in fb] == pytest.approx([f["radar_t"] for f in fa], abs=1e-9)
    assert len(fa) >= 4
    for x, y in zip(fa, fb, strict=True):
        for kind in ("img_music", "img_fft", "data_fft", "data_music"):
            ax = np.load(dbs["native"][1] / "drive" / x[f"{kind}_path"])
            ay = np.load(dbs["back"][1] / "drive" / y[f"{kind}_path"])
            np.testing.assert_allclose(ay, ax, rtol=1e-5, atol=1e-4, err_msg=f"frame {x['frame_index']} {kind}")
        sx = load_sweep_arrays(dbs["native"][1] / "drive" / x["sweep_path"])
        sy = load_sweep_arrays(dbs["back"][1] / "drive" / y["sweep_path"])
        assert sx.keys() == sy.keys()
        for key in sx:
            np.testing.assert_allclose(sy[key], sx[key], rtol=1e-6, atol=1e-5, err_msg=f"sweep {key}")
    for name in ("native", "back"):
        assert main(["autolabel", "--db", str(dbs[name][0])]) == 0
    ba, bb = _boxes(dbs["native"][0]), _boxes(db_b)
    assert ba.keys() == bb.keys() and ba
    for k in ba:
        assert ba[k].shape == bb[k].shape
        np.testing.assert_allclose(bb[k][:, :4], ba[k][:, :4], atol=0.01)
