"""Progress output in a redirected log (issue 14, item 7): plain lines, no carriage returns, and
the real total (the demo log showed "build: 0frame" while 40 frames were built)."""
from __future__ import annotations

import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

from store.progress import Progress

RL = [sys.executable, "-m", "radarlabel"]


def _run(args: list[str], log: Path, cwd: Path) -> str:
    env = {**os.environ, "RADARLABEL_PROGRESS_S": "0.5", "OMP_NUM_THREADS": "1"}
    with open(log, "w") as err:
        res = subprocess.run(RL + args, stdout=subprocess.PIPE, stderr=err, text=True, cwd=cwd, env=env,
                             timeout=300)
    assert res.returncode == 0, log.read_text()[-2000:]
    return res.stdout


def test_simulate_and_build_logs_are_plain_lines_with_the_frame_counts(tmp_path: Path) -> None:
    _run(["simulate", "--out", "d1", "--seconds", "2", "--scene", "mixed", "--seed", "1"], tmp_path / "sim.log",
         tmp_path)
    sim_log = (tmp_path / "sim.log").read_bytes()
    assert b"\r" not in sim_log
    sim_lines = re.findall(r"^simulate: (\d+)/(\d+) frames", sim_log.decode(), re.M)
    assert sim_lines, sim_log.decode()
    done, total = map(int, sim_lines[-1])
    assert done == total > 0

    report = json.loads(_run(["build", "d1", "--db", "b.db", "--data", "data", "--json"], tmp_path / "build.log",
                             tmp_path))
    log = (tmp_path / "build.log").read_bytes()
    assert b"\r" not in log
    text = log.decode()
    assert "0frame" not in text
    built = re.findall(r"^build: (\d+)/(\d+) frames", text, re.M)
    assert built, text
    n = report["frames"]
    assert n > 0
    assert built[-1] == (str(n), str(n))


def test_plain_lines_every_interval_and_a_growing_total() -> None:
    out = io.StringIO()          # not a terminal
    p = Progress("build", "frame", interval_s=0.0, file=out)
    p.update(0)
    p.add_total(3)
    p.update(2)
    p.add_total(2)
    p.update(3)
    p.close()
    p.close()                    # idempotent, and no second line for the same count
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert lines[0].startswith("build: 0 frames")            # total not known yet
    assert lines[1].startswith("build: 2/3 frames (67 %)")
    assert lines[-1].startswith("build: 5/5 frames (100 %)")
    assert len(lines) == 3       # the update to 5/5 printed it; close does not repeat it


def test_set_done_from_absolute_counts_and_disabled_is_silent() -> None:
    out = io.StringIO()
    p = Progress("lidar", "sweep", interval_s=3600.0, file=out)
    p.set_done(4, 10)
    p.set_done(10, 10)
    assert out.getvalue() == ""  # within the interval: no line yet
    p.close()
    assert out.getvalue().startswith("lidar: 10/10 sweeps (100 %)")
    quiet = io.StringIO()
    q = Progress("x", total=3, enabled=False, file=quiet)
    q.update(3)
    q.close()
    assert quiet.getvalue() == ""


def test_no_last_line_when_the_command_fails() -> None:
    out = io.StringIO()
    try:
        p = Progress("lidar", "sweep", total=5, interval_s=3600.0, file=out)
        try:
            p.update(2)
            raise ValueError("the bag has no such topic")
        finally:
            p.close()
    except ValueError:
        pass
    assert out.getvalue() == ""     # the error message stays the last line
