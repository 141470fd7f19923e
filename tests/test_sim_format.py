"""The drive format: atomic writing (a killed writer), and a validator that lists every problem."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sim.simulate import SimOptions, simulate_drive
from store.drive import DriveWriter, open_drive, validate_drive, write_npz


@pytest.fixture(scope="session")
def clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("fmt") / "clean"
    simulate_drive(out, SimOptions(seconds=1.2, scene="local", seed=3, calib_seconds=0.3, progress=False))
    return out


@pytest.fixture
def copy(clean, tmp_path):
    dst = tmp_path / "drive"
    shutil.copytree(clean, dst)
    return dst


def codes(problems):
    return {(p.code, p.path) for p in problems}


def test_clean_drive_has_no_problems(clean):
    assert validate_drive(clean) == []
    d = open_drive(clean)
    assert d.n_radar_frames == 60 and len(d.lidar_sweeps()) == 12


def test_partial_temp_file_is_ignored_by_reader_and_flagged(copy):
    # What a writer killed inside np.savez leaves behind: a half-written temporary file.
    good = (copy / "radar" / "chunk_000001.npz").read_bytes()
    (copy / "radar" / "chunk_000002.npz.tmp").write_bytes(good[: len(good) // 3])
    d = open_drive(copy)
    assert d.n_radar_frames == 60
    probs = validate_drive(copy)
    assert codes(probs) == {("temp_file", "radar/chunk_000002.npz.tmp")}
    assert not probs[0].fatal


def test_writer_killed_mid_drive_leaves_nothing_that_reads_as_valid(tmp_path):
    out = tmp_path / "killed"
    script = (
        "import numpy as np, sys\n"
        "from store.drive import DriveWriter\n"
        f"w = DriveWriter({str(out)!r})\n"
        "adc = np.zeros((50, 1, 1, 32, 1024, 2), np.int16)\n"
        "for c in range(100000):\n"
        "    w.write_radar_chunk('drive', c, adc, 100.0 + c + np.arange(50) * 0.02)\n")
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).resolve().parents[1],
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        deadline = time.time() + 60
        while time.time() < deadline and not (out / "radar" / "chunk_000003.npz").exists():
            time.sleep(0.02)
        assert (out / "radar" / "chunk_000003.npz").exists()
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    with pytest.raises(FileNotFoundError, match="incomplete"):
        open_drive(out)
    probs = validate_drive(out)
    assert ("missing_metadata", "drive.json") in codes(probs)
    # Every chunk that exists under its final name is complete and readable.
    assert not any(p.code in ("corrupt_file", "truncated_file", "bad_shape") for p in probs)
    for f in (out / "radar").glob("chunk_*.npz"):
        with np.load(f) as z:
            assert z["adc"].shape == (50, 1, 1, 32, 1024, 2)


def test_validator_lists_every_problem_at_once(copy):
    # 1. a truncated radar chunk
    f = copy / "radar" / "chunk_000000.npz"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    # 2. a corrupt (bit-flipped, same size) calibration chunk
    g = copy / "calib" / "radar" / "chunk_000000.npz"
    b = bytearray(g.read_bytes())
    for k in range(len(b) // 2, len(b) // 2 + 64):
        b[k] ^= 0xFF
    g.write_bytes(bytes(b))
    # 3. a missing LiDAR sweep (a gap)
    (copy / "lidar" / "sweep_000005.npz").unlink()
    # 4. non-monotonic radar timestamps
    h = copy / "radar" / "chunk_000001.npz"
    with np.load(h) as z:
        adc, t = z["adc"], z["t"]
    t = t.copy()
    t[3], t[4] = t[4], t[3]
    write_npz(h, {"adc": adc, "t": t})
    # 5. inconsistent shapes in a sweep
    s = copy / "lidar" / "sweep_000008.npz"
    with np.load(s) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["ring"] = arrays["ring"][:-5]
    write_npz(s, arrays)
    probs = validate_drive(copy)
    got = codes(probs)
    assert ("truncated_file", "radar/chunk_000000.npz") in got
    assert ("corrupt_file", "calib/radar/chunk_000000.npz") in got
    assert ("missing_file", "lidar/sweep_000005.npz") in got
    assert ("non_monotonic", "radar/chunk_000001.npz") in got
    assert ("bad_shape", "lidar/sweep_000008.npz") in got
    assert any(p.code == "lidar_gap" and p.lidar_sweeps == [5] for p in probs)
    nm = [p for p in probs if p.code == "non_monotonic"][0]
    assert nm.radar_frames == [54] and not nm.fatal
    # Each is reported once, with a one-line message.
    assert ("corrupt_file", "lidar/sweep_000008.npz") in got          # rewritten: size differs
    assert len(probs) == len({(p.code, p.path) for p in probs})
    assert all("\n" not in str(p) for p in probs)


def test_missing_metadata_and_lidar_time_gap(copy):
    (copy / "drive.json").unlink()
    s = copy / "lidar" / "sweep_000006.npz"
    with np.load(s) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["t"] = arrays["t"] + 0.35
    arrays["t_start"] = np.float64(arrays["t_start"] + 0.35)
    write_npz(s, arrays)
    probs = validate_drive(copy)
    got = codes(probs)
    assert ("missing_metadata", "drive.json") in got
    assert any(p.code == "lidar_gap" and p.lidar_sweeps == [6] for p in probs)
    assert any(p.code == "non_monotonic" and p.lidar_sweeps == [7] for p in probs)
    with pytest.raises(FileNotFoundError):
        open_drive(copy)


def test_cli_validate_reports_problems_with_exit_code_1(copy, capsys):
    from radarlabel.cli import main

    (copy / "lidar" / "sweep_000003.npz").unlink()
    assert main(["validate", str(copy), "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] is False and any(p["code"] == "missing_file" for p in out["problems"])
    assert main(["validate", str(copy)]) == 1
    assert "sweep_000003.npz" in capsys.readouterr().out
    assert main(["validate", str(copy / "nope")]) == 1


def test_writer_refuses_to_clobber_and_overwrites_on_request(copy):
    with pytest.raises(ValueError, match="--overwrite"):
        DriveWriter(copy)
    w = DriveWriter(copy, overwrite=True)
    assert not (copy / "drive.json").exists() and not any(copy.iterdir())
    w.write_radar_chunk("drive", 0, np.zeros((2, 1, 1, 32, 1024, 2), np.int16), np.array([1.0, 1.02]))
    with pytest.raises(ValueError, match="int16"):
        w.write_radar_chunk("drive", 1, np.zeros((2, 1024, 31, 2), np.int16), np.array([1.0, 1.02]))
    with pytest.raises(ValueError, match="earlier chunks"):
        w.write_radar_chunk("drive", 1, np.zeros((2, 1, 1, 31, 1024, 2), np.int16), np.array([1.0, 1.02]))


def test_version_1_drives_read_as_the_paper_profile(copy):
    """A drive written before every chirp was stored (format version 1: adc (F, 1024, 32, 2), no
    radar profile) reads frame for frame as the version 2 drive it was converted from."""
    v2 = open_drive(copy)
    want = [v2.read_radar(i) for i in (0, 57)]
    for f in sorted((copy / "radar").glob("chunk_*.npz")) + sorted((copy / "calib" / "radar").glob("chunk_*.npz")):
        with np.load(f) as z:
            adc, t = z["adc"], z["t"]
        write_npz(f, {"adc": adc[:, 0, 0].transpose(0, 2, 1, 3), "t": t})   # (F, samples, rx, I/Q)
    meta = json.loads((copy / "drive.json").read_text())
    meta["version"] = 1
    meta.pop("parts")
    meta["radar"].pop("profile")
    meta["files"] = {}
    (copy / "drive.json").write_text(json.dumps(meta))
    assert validate_drive(copy) == []
    v1 = open_drive(copy)
    assert v1.radar_profile.name == "paper" and v1.read_radar_counts(0).shape == (1, 1, 32, 1024, 2)
    for i, x in zip((0, 57), want, strict=True):
        np.testing.assert_array_equal(v1.read_radar(i), x)
    # A version 1 chunk of the wrong shape is still named.
    with np.load(copy / "radar" / "chunk_000000.npz") as z:
        write_npz(copy / "radar" / "chunk_000000.npz", {"adc": z["adc"][:, :512], "t": z["t"]})
    bad = [p for p in validate_drive(copy) if p.code == "bad_shape"]
    assert bad and "radar profile wants" in bad[0].message
