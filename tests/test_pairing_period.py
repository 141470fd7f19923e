"""A radar slower than the paper's 50 Hz still builds: the pairing tolerance follows the frame
period (half a period, as the nearest frame can be that far), and the build says how far apart a
sweep and its radar frame may then be. Real TI configurations often run at 10 to 30 Hz."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from buildup_fixtures import *  # noqa: F403 - session fixtures (moving_drive)
from buildup_fixtures import run_cli

from autolabel.buildup import pair_tolerance
from store.drive import open_drive, validate_drive, write_json, write_npz

KEEP = 3   # every third frame of the 50 Hz drive: a 16.7 Hz radar


def slower_copy(src: Path, dst: Path) -> Path:
    """The drive with every KEEP-th radar frame, its profile's frame period KEEP times longer."""
    shutil.copytree(src, dst)
    meta = json.loads((dst / "drive.json").read_text())
    for seq, sub in (("drive", dst / "radar"), ("calibration", dst / "calib" / "radar")):
        first, kept = 0, 0
        for f in sorted(sub.glob("chunk_*.npz")):
            with np.load(f) as z:
                adc, t = z["adc"], z["t"]
            sel = (first + np.arange(len(t))) % KEEP == 0
            first += len(t)
            kept += int(sel.sum())
            write_npz(f, {"adc": adc[sel], "t": t[sel]})
        meta["sequences"][seq]["radar_frames"] = kept
        meta["sequences"][seq]["radar_chunk_frames"] = 0
    meta["radar"]["profile"]["frame_period_s"] *= KEEP
    meta["files"] = {}
    write_json(dst / "drive.json", meta)
    return dst


def test_the_tolerance_is_the_paper_value_at_50_hz_and_half_a_period_beyond() -> None:
    assert pair_tolerance(0.012, 0.02) == pytest.approx(0.012)
    assert pair_tolerance(0.012, 0.06) == pytest.approx(0.032)
    assert pair_tolerance(0.012, 0.1) == pytest.approx(0.052)


def test_a_slower_radar_builds_and_says_how_far_pairs_may_be(moving_drive, tmp_path, capsys) -> None:
    slow = slower_copy(moving_drive, tmp_path / "slow")
    assert validate_drive(slow) == []
    assert open_drive(slow).radar_profile.frame_period_s == pytest.approx(0.06)
    capsys.readouterr()
    assert run_cli(["build", slow, "--db", tmp_path / "db.sqlite", "--data", tmp_path / "data", "--workers", "1",
                    "--no-truth", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)["drives"][0]
    assert rep["state"] == "built" and rep["frames_built"] >= 4
    note = next(n for n in rep["notes"] if n.startswith("radar frame period 60 ms"))
    assert "up to 32 ms apart" in note
