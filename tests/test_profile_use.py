"""The radar profile where the detector and the tools meet drives (issue 13).

- a checkpoint trained for the paper radar is refused, with one line naming both profiles, on a
  drive recorded by another radar (detect --drive; predict, eval, calibrate-scores and
  train --resume on DB drives);
- `dsp --drive D --frame K` computes a drive's frame with its profile: the peak lands at the
  point target, one format or all four in one .npz;
- `detect --drive D --frame K` on a simulated paper drive with the committed checkpoint gives the
  same boxes as the same frame saved as the paper radar's .npy snapshot;
- the build's clock sync flags an offset at the edge of a narrow --sync-window-s window, finds a
  radar clock started 0.7 s late in a +-1 s window, and the drive row keeps the drive's radar
  profile.
"""
from __future__ import annotations

import hashlib
import json
import math
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from buildup_fixtures import moving_drive  # noqa: F401 - session fixture
from sqlalchemy import select
from test_radar_profile import awr_profile, cube_of

from autolabel.sync import SyncConfig, at_window_edge
from db.engine import open_db, run_write
from db.ingest import upsert_drive, upsert_frames, upsert_model_run
from db.models import Frame
from detector.checkpoint import load_checkpoint
from detector.config import DetectorConfig
from detector.radar_match import DriveRadar, check_radar, common_radar
from radar.grid import BEVGrid
from radar.profile import RadarProfile, paper_profile
from radarlabel.cli import main
from sim.simulate import SimOptions, simulate_drive
from store.drive import DriveWriter, open_drive
from store.drive_writer import write_radar_chunk_file

REPO = Path(__file__).resolve().parent.parent
CKPT = REPO / "checkpoints" / "radar-cpu-small.pt"
TARGET = (12.0, math.radians(20.0))        # range m, azimuth rad of the AWR drive's point target


def run(args: list, capsys: pytest.CaptureFixture) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main([str(a) for a in args])
    got = capsys.readouterr()
    return rc, got.out, got.err


def write_awr_drive(path: Path, profile: RadarProfile, n_frames: int = 3) -> Path:
    """A radar-only drive of `profile` with one point target, through the drive writer."""
    cube = cube_of(profile, [(TARGET[0], TARGET[1], 0.0)], noise=0.01, seed=1)
    frames = np.stack([cube] * n_frames) * 2000.0
    counts = np.stack([frames.real, frames.imag], axis=-1).round().astype(np.int16)
    w = DriveWriter(path)
    w.write_radar_chunk("drive", 0, counts, 1000.0 + profile.frame_period_s * np.arange(n_frames))
    w.finish({"rig_id": "awr-rig", "source": {"kind": "test"}, "calibration": "none",
              "radar": {"profile": profile.as_dict(), "adc": {"volts_per_lsb": 1.0 / 2000.0}}})
    return path


@pytest.fixture(scope="module")
def awr_drive(tmp_path_factory) -> Path:
    return write_awr_drive(tmp_path_factory.mktemp("awr") / "awr-drive", awr_profile(loops=2))


@pytest.fixture(scope="module")
def paper_drive(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("paper") / "paper-drive"
    simulate_drive(out, SimOptions(seconds=0.4, scene="mixed", seed=5, calib_seconds=0.2, progress=False))
    return out


def one_line(rc: int, err: str, *needles: str) -> None:
    assert rc == 1 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err


PAPER_LINE = "paper (0.15 m range bins, 32 elements)"
AWR_LINE = "awr-test (0.2342 m range bins, 8 elements)"


# ----------------------------------------------------------------------------- refusals

def test_detect_refuses_a_paper_checkpoint_on_another_radar(awr_drive, tmp_path, capsys):
    rc, _, err = run(["detect", "--drive", awr_drive, "--frame", 1, "--model", CKPT], capsys)
    one_line(rc, err, str(CKPT), PAPER_LINE, AWR_LINE, f"{awr_drive} radar frame 1")


def test_a_npy_frame_is_the_paper_radar_and_the_profile_travels_in_the_config(tmp_path):
    ck = load_checkpoint(CKPT)
    cfg = DetectorConfig.from_dict(ck["config"])
    assert ck["config"].get("radar_profile") is None and cfg.radar().same_radar(paper_profile())
    check_radar(cfg, paper_profile(), "ckpt")                    # an old checkpoint is the paper radar's
    awr = awr_profile(loops=2)
    trained = DetectorConfig.from_dict(cfg.replace(radar_profile=awr, data_format="data-fft").to_dict())
    assert trained.radar_profile is not None and trained.radar_profile.same_radar(awr)
    assert trained.polar_grid().range_resolution == pytest.approx(awr.range_resolution_m)
    assert trained.input_shape == (1, 244, 512)                   # ceil(56.57 m / 0.2342 m) + 2 bins
    with pytest.raises(ValueError, match="trained for the radar awr-test"):
        check_radar(trained, paper_profile(), "awr.pt", "x.npy")
    # the grid: a BEV detector on drives built at another resolution, both grids named
    with pytest.raises(ValueError, match=r"BEV 0.25 m/px .* built on the BEV 0.125 m/px"):
        check_radar(cfg, DriveRadar("d", paper_profile(), 0.125, "drive row"), "ckpt")
    check_radar(cfg, DriveRadar("d", paper_profile(), 0.25, "drive row"), "ckpt")
    # a polar detector does not care about the BEV resolution the drive was built at
    check_radar(trained, DriveRadar("d", awr, 0.125, "drive row"), "ckpt")
    with pytest.raises(ValueError, match="mixes radars"):
        common_radar([DriveRadar("a", paper_profile(), 0.25, "x"), DriveRadar("b", awr, 0.25, "x")], "train")


def _db_with_awr_drive(tmp_path: Path, awr_drive: Path) -> tuple[str, list[int]]:
    """A DB holding the AWR drive's row (its profile in meta, as the build stores it) and two
    frames with img-music arrays of the paper grid's shape."""
    db = str(tmp_path / "db.sqlite")
    data = tmp_path / "data"
    rows = []
    for i in range(2):
        rel = f"frames/{i:06d}/img_music.npy"
        (data / rel).parent.mkdir(parents=True)
        np.save(data / rel, np.full(BEVGrid(0.25).shape, -60.0, np.float32))
        rows.append({"index": i, "radar_t": 1000.0 + i, "lidar_t": 1000.0 + i, "img_music_path": rel,
                     "img_music_sha256": hashlib.sha256((data / rel).read_bytes()).hexdigest()})
    engine = open_db(db, create=True)
    try:
        def work(s):
            d = upsert_drive(s, "awr-drive", source_path=str(awr_drive), data_dir=str(data), build_state="built",
                             meta={"radar_profile": awr_profile(loops=2).as_dict(),
                                   "build_options": {"resolution_m": 0.25}})
            upsert_frames(s, d.id, rows)
            return list(s.scalars(select(Frame.id).where(Frame.drive_id == d.id).order_by(Frame.id)))
        ids = run_write(engine, work)
    finally:
        engine.dispose()
    return db, ids


def test_predict_eval_and_calibrate_refuse_a_paper_checkpoint_on_another_radars_drive(awr_drive, tmp_path, capsys):
    db, ids = _db_with_awr_drive(tmp_path, awr_drive)
    rc, _, err = run(["predict", "--db", db, "--model", CKPT], capsys)
    one_line(rc, err, str(CKPT), PAPER_LINE, AWR_LINE, "drive awr-drive")
    assert sqlite3.connect(db).execute("SELECT COUNT(*) FROM model_runs").fetchone()[0] == 0   # nothing written
    cfg = DetectorConfig.from_dict(load_checkpoint(CKPT)["config"])
    engine = open_db(db)
    try:
        run_write(engine, lambda s: upsert_model_run(
            s, "paper-run", kind="radar_detector", config=cfg.to_dict(), checkpoint_path=str(CKPT),
            data_format=cfg.data_format, metrics={"coverage": {"split": None, "frames": 2, "max_frame_id": max(ids)}}))
    finally:
        engine.dispose()
    rc, _, err = run(["eval", "--db", db, "--run", "paper-run", "--truth"], capsys)
    one_line(rc, err, "model run paper-run", PAPER_LINE, AWR_LINE)
    con = sqlite3.connect(db)
    con.execute("UPDATE frames SET split = 'val'")
    con.commit()
    con.close()
    copy = tmp_path / "copy.pt"
    copy.write_bytes(CKPT.read_bytes())
    rc, _, err = run(["calibrate-scores", "--db", db, "--model", copy, "--truth"], capsys)
    one_line(rc, err, str(copy), PAPER_LINE, AWR_LINE)
    assert copy.read_bytes() == CKPT.read_bytes()


# ----------------------------------------------------------------------------- dsp --drive

def _polar_peak_ok(img: np.ndarray, range_m: np.ndarray, azimuth_rad: np.ndarray, bin_m: float) -> None:
    r, c = np.unravel_index(int(np.argmax(img)), img.shape)
    assert abs(range_m[r] - TARGET[0]) <= bin_m
    assert abs(math.degrees(azimuth_rad[c] - TARGET[1])) < 3.0


def test_dsp_drive_frame_one_format_lands_on_the_target(awr_drive, tmp_path, capsys):
    out = tmp_path / "fft.npz"
    rc, stdout, err = run(["dsp", "--drive", awr_drive, "--frame", 2, "--format", "data-fft", "--out", out,
                           "--json"], capsys)
    assert rc == 0, err
    rep = json.loads(stdout)
    assert rep["radar_profile"] == "awr-test" and rep["frame"] == 2 and rep["t"] == pytest.approx(1000.1)
    bin_m = awr_profile().range_resolution_m
    with np.load(out) as z:
        assert str(z["format"]) == "data-fft" and z["image"].shape == (244, 512)
        assert z["range_m"][1] == pytest.approx(bin_m)
        _polar_peak_ok(z["image"], z["range_m"], z["azimuth_rad"], bin_m)
    assert rep["peak"]["range_m"] == pytest.approx(TARGET[0], abs=bin_m)


def test_dsp_drive_frame_all_formats_in_one_npz(awr_drive, tmp_path, capsys):
    out = tmp_path / "all.npz"
    rc, stdout, err = run(["dsp", "--drive", awr_drive, "--frame", 0, "--format", "all", "--out", out], capsys)
    assert rc == 0, err
    assert len(stdout.strip().splitlines()) == 4
    bin_m = awr_profile().range_resolution_m
    with np.load(out) as z:
        assert list(z["formats"]) == ["data-fft", "data-music", "img-fft", "img-music"]
        for fmt in ("data-fft", "data-music"):
            _polar_peak_ok(z[f"{fmt}/image"], z[f"{fmt}/range_m"], z[f"{fmt}/azimuth_rad"], bin_m)
        for fmt in ("img-fft", "img-music"):
            img = z[f"{fmt}/image"]
            assert img.shape == (160, 320)
            r, c = np.unravel_index(int(np.argmax(img)), img.shape)
            x, y = z[f"{fmt}/x_m"][r], z[f"{fmt}/y_m"][c]
            assert math.hypot(x, y) == pytest.approx(TARGET[0], abs=bin_m + 0.25)
            assert math.degrees(math.atan2(y, x) - TARGET[1]) == pytest.approx(0.0, abs=3.0)


def test_dsp_drive_bad_input_is_one_line(awr_drive, tmp_path, capsys):
    out = tmp_path / "x.npz"
    one_line(*run(["dsp", "--drive", awr_drive, "--frame", 3, "--format", "img-fft", "--out", out], capsys)[::2],
             "--frame 3 is out of range", "3 radar frames")
    one_line(*run(["dsp", "--drive", awr_drive, "--format", "img-fft", "--out", out], capsys)[::2], "needs --frame")
    one_line(*run(["dsp", "--drive", awr_drive, "--frame", 0, "--format", "img-fft", "--out", out,
                   "--conjugate"], capsys)[::2], "adapt a .npy")
    one_line(*run(["dsp", "--format", "img-fft", "--out", out], capsys)[::2], "--drive DRIVE --frame K")
    assert not out.exists()


# ----------------------------------------------------------------------------- detect --drive

def test_detect_drive_frame_matches_the_npy_snapshot_on_a_paper_drive(paper_drive, tmp_path, capsys):
    rc, stdout, err = run(["detect", "--drive", paper_drive, "--frame", 7, "--model", CKPT, "--json"], capsys)
    assert rc == 0, err
    by_drive = json.loads(stdout)
    assert by_drive["radar_profile"] == "paper" and by_drive["data_format"] == "img-music"
    npy = tmp_path / "frame.npy"
    np.save(npy, open_drive(paper_drive).read_radar(7)[0, 0].T)   # the paper radar's (1024, 32) snapshot
    rc, stdout, err = run(["detect", npy, "--model", CKPT, "--json"], capsys)
    assert rc == 0, err
    by_npy = json.loads(stdout)
    assert len(by_drive["boxes"]) == len(by_npy["boxes"])
    for a, b in zip(by_drive["boxes"], by_npy["boxes"], strict=True):
        assert [a[k] for k in ("cx", "cy", "score")] == pytest.approx([b[k] for k in ("cx", "cy", "score")], abs=1e-4)
    n = open_drive(paper_drive).n_radar_frames
    one_line(*run(["detect", "--drive", paper_drive, "--frame", n, "--model", CKPT], capsys)[::2], "out of range")


# ----------------------------------------------------------------------------- sync window

def test_at_window_edge():
    cfg = SyncConfig(window_s=0.05)
    assert at_window_edge(0.049, cfg) and at_window_edge(-0.05, cfg) and not at_window_edge(0.03, cfg)


def test_build_flags_an_offset_at_the_edge_of_a_narrow_sync_window(moving_drive, tmp_path, capsys):  # noqa: F811
    truth = json.loads((moving_drive / "truth" / "meta.json").read_text())
    true_offset = -truth["clock"]["lidar_offset_s"]          # t_radar = t_lidar + offset
    window = 0.01
    assert abs(true_offset) > 2 * window                      # the truth lies outside the window
    db, data = tmp_path / "db.sqlite", tmp_path / "data"
    rc, stdout, err = run(["build", moving_drive, "--db", db, "--data", data, "--workers", 1,
                           "--sync-window-s", window, "--no-truth", "--json"], capsys)
    assert rc == 0, err
    msg = "at the edge of the +-0.01 s search window: widen it with --sync-window-s"
    assert msg in err                                         # the stage-1 message
    rep = json.loads(stdout)
    drive = rep["drives"][0]
    assert any(msg in n for n in drive["notes"])              # and the build report's notes
    assert drive["sync"]["at_edge"] is True and drive["sync"]["confident"] is False
    assert abs(drive["sync"]["offset_s"]) >= window - SyncConfig().coarse_step_s
    assert math.copysign(1.0, drive["sync"]["offset_s"]) == math.copysign(1.0, true_offset)
    meta = json.loads(sqlite3.connect(db).execute("SELECT meta FROM drives").fetchone()[0])
    assert RadarProfile.from_dict(meta["radar_profile"]).same_radar(paper_profile())
    assert meta["build_options"]["sync_window_s"] == window
    one_line(*run(["build", moving_drive, "--db", db, "--data", data, "--sync-window-s", 0], capsys)[::2],
             "--sync-window-s must be in (0, 60]")



def shifted_copy(src: Path, dst: Path, shift_s: float) -> Path:
    """A copy of a drive whose radar clock starts `shift_s` late, as when a DCA1000 capture's
    --start-time is off: every radar timestamp (drive and calibration) moves by shift_s."""
    shutil.copytree(src, dst)
    for f in sorted([*dst.glob("radar/chunk_*.npz"), *dst.glob("calib/radar/chunk_*.npz")]):
        with np.load(f) as z:
            adc, t = z["adc"], z["t"]
        f.unlink()   # the copy's own file: the source stays intact
        write_radar_chunk_file(f.parent, int(f.stem.split("_")[1]), adc, t + shift_s)
    return dst


def test_a_wide_sync_window_finds_an_approximate_start_time(moving_drive, tmp_path, capsys):  # noqa: F811
    shift = 0.7
    drive = shifted_copy(moving_drive, tmp_path / "shifted", shift)
    truth = json.loads((drive / "truth" / "meta.json").read_text())
    true_offset = -truth["clock"]["lidar_offset_s"] + shift   # about +0.64 s: far outside the default +-0.15 s
    rc, stdout, err = run(["build", drive, "--db", tmp_path / "db.sqlite", "--data", tmp_path / "data",
                           "--workers", 1, "--sync-window-s", 1.0, "--no-truth", "--json"], capsys)
    assert rc == 0, err
    sync = json.loads(stdout)["drives"][0]["sync"]
    assert sync["offset_s"] == pytest.approx(true_offset, abs=0.003)
    assert sync["confident"] is True and sync["at_edge"] is False and "search window" not in err


def test_train_resume_refuses_a_checkpoint_of_another_radar(awr_drive, tmp_path, capsys):
    db, _ = _db_with_awr_drive(tmp_path, awr_drive)
    con = sqlite3.connect(db)
    con.execute("UPDATE frames SET split = 'train', verification = 'verified'")
    con.commit()
    con.close()
    out = tmp_path / "run"
    out.mkdir()
    (out / "checkpoint.pt").write_bytes(CKPT.read_bytes())    # the paper radar's checkpoint (--labels verified)
    rc, _, err = run(["train", "--db", db, "--out", out, "--resume", "--iterations", 6001,
                      "--set", "cosine_period=6000"], capsys)
    one_line(rc, err, str(out / "checkpoint.pt"), PAPER_LINE, AWR_LINE, "drive awr-drive")
    assert (out / "checkpoint.pt").read_bytes() == CKPT.read_bytes() and not (out / "model.pt").exists()
