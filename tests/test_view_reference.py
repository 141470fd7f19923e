"""`radarlabel view` and an existing recording (issue 14, items 6 and 13).

The walk-through's case: `make demo` wrote predictions.rrd scored against the simulator's truth
(nothing verified); two frames were then verified in the label tool; `view ... --out
predictions.rrd --serve` silently rewrote the file against the labels of those two frames. Here a
1 s simulated drive (tests/detector_fixtures) with predictions on its truth boxes plays the demo,
with real rerun files and a real `view --serve` process.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from detector_fixtures import build_sim_db

from db import queries as q
from db.engine import open_db, run_write
from db.eval_truth import truth_for_frame
from detector.rerun_serve import free_port
from radarlabel.cli import main
from store.checksum import sha256_file

RL = str(Path(sys.executable).with_name("radarlabel"))


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The simulated DB with a model run, and its recording written as demo.sh writes it."""
    root = tmp_path_factory.mktemp("view-reference")
    sim = build_sim_db(root, seconds=1.0)
    ids = [i for v in sim.frame_ids.values() for i in v]
    engine = open_db(sim.db)

    def predict(s):
        run = q.upsert_model_run(s, "demo-run", kind="radar_detector", data_format="img-music")
        for fid in ids:
            rows = [t for t in truth_for_frame(s, fid) if t.radar_visible and t.in_grid]
            q.replace_predictions(s, run.id, fid, [dict(cx=t.cx + 0.05, cy=t.cy, length=t.length, width=t.width,
                                                        yaw=t.yaw, score=0.9) for t in rows])

    run_write(engine, predict)
    engine.dispose()
    out = root / "predictions.rrd"
    assert main(["view", "--db", sim.db, "--run", "demo-run", "--out", str(out), "--overwrite"]) == 0
    return {"db": sim.db, "ids": ids, "out": out, "root": root}


def _verify(db: str, frame_ids: list[int]) -> None:
    engine = open_db(db)

    def review(s):
        for fid in frame_ids:
            q.accept_all(s, fid, annotator="tester")
            q.mark_frame(s, fid, "verified", annotator="tester")

    run_write(engine, review)
    engine.dispose()


def _view(capsys, *args) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(["view", *map(str, args)])
    out, err = capsys.readouterr()
    return rc, out, err


def _serve(args: list[str], err_path: Path) -> tuple[str, str]:
    """Run `view --serve --json` until the viewer is up; its JSON report and its stderr."""
    web, grpc = free_port(), free_port()
    with open(err_path, "w") as err_fh:
        proc = subprocess.Popen([RL, "view", *args, "--serve", "--json", "--web-port", str(web),
                                 "--grpc-port", str(grpc)], stdout=subprocess.PIPE, stderr=err_fh, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
    finally:
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=30)
    assert rc == 0, err_path.read_text()[-2000:]
    return line, err_path.read_text()


def test_view_says_which_reference_and_why(demo, capsys, tmp_path):
    rc, out, err = _view(capsys, "--db", demo["db"], "--out", tmp_path / "a.rrd")
    assert rc == 0, err
    assert out.splitlines()[0].endswith("; reference: simulator truth (--truth auto: none of the 10 selected "
                                        "frames is verified, and 10 have simulator truth)")
    web = out.splitlines()[-1]
    assert "--truth sim" in web and f"--out {tmp_path / 'a.rrd'} --serve" in web   # the printed command pins it
    rc, out, err = _view(capsys, "--db", demo["db"], "--truth", "sim", "--out", tmp_path / "b.rrd")
    assert rc == 0 and out.splitlines()[0].endswith("; reference: simulator truth (--truth sim)")


def test_view_never_replaces_a_recording_without_overwrite(demo, capsys, tmp_path):
    out = tmp_path / "v.rrd"
    assert _view(capsys, "--db", demo["db"], "--out", out)[0] == 0
    before = sha256_file(out)
    rc, _, err = _view(capsys, "--db", demo["db"], "--out", out)
    assert rc == 1 and err.splitlines()[-1].startswith("radarlabel: error: ") and "Traceback" not in err
    assert f"{out} exists (model run demo-run, 10 frames, scored against simulator truth" in err
    assert "--overwrite" in err and "--serve to serve it as it is" in err
    rc, _, err = _view(capsys, "--db", demo["db"], "--frames", "0:3", "--out", out)
    assert rc == 1 and f"{out} exists" in err
    assert sha256_file(out) == before
    rc, out_text, err = _view(capsys, "--db", demo["db"], "--frames", "0:3", "--out", out, "--overwrite")
    assert rc == 0, err
    assert sha256_file(out) != before and out_text.startswith(f"wrote {out}: 3 of the 10 frames")


def test_view_serve_after_verifying_serves_the_demo_file_as_it_is(demo, capsys, tmp_path):
    """The walk-through, step by step, on a copy of the demo's DB and recording."""
    db, rrd = tmp_path / "demo.db", tmp_path / "predictions.rrd"
    db.write_bytes(Path(demo["db"]).read_bytes())
    rrd.write_bytes(demo["out"].read_bytes())
    before = sha256_file(rrd)
    _verify(str(db), demo["ids"][:2])

    # The command the walk-through ran (no --truth): the file is served as it is, with a note.
    line, err = _serve(["--db", str(db), "--run", "demo-run", "--out", str(rrd)], tmp_path / "e1.txt")
    rep = json.loads(line)
    assert rep["served_as_is"] is True and rep["reference"] == "sim" and rep["scored_frames"] == 10
    assert rep["url"].startswith("http://127.0.0.1:")
    assert f"serving {rrd} as it is" in err
    assert "note: the reference would now be verified labels (--truth auto: 2 of the 10 selected frames are " \
           "verified" in err
    assert sha256_file(rrd) == before

    # The command the demo prints (reference pinned): the same file, no note.
    assert "--truth sim" in rep["open"]["web"]
    line, err = _serve(["--db", str(db), "--run", "demo-run", "--truth", "sim", "--out", str(rrd)],
                       tmp_path / "e2.txt")
    assert json.loads(line)["served_as_is"] is True and "note:" not in err
    assert sha256_file(rrd) == before

    # Asking for the labels explicitly is a change: refused without --overwrite ...
    rc, _, err = _view(capsys, "--db", db, "--truth", "labels", "--out", rrd, "--serve")
    assert rc == 1 and "--truth: the reference would now be verified labels" in err
    assert "the file is scored against simulator truth" in err
    assert sha256_file(rrd) == before
    # ... and with it, view says the reference changes.
    rc, out, err = _view(capsys, "--db", db, "--truth", "labels", "--out", rrd, "--overwrite")
    assert rc == 0, err
    assert f"reference changes: {rrd} was scored against simulator truth" in err
    assert "the new recording is scored against verified labels" in err
    assert "2 scored against verified labels" in out
    assert sha256_file(rrd) != before


def test_demo_script_overwrites_its_own_recording():
    script = (Path(__file__).resolve().parent.parent / "scripts" / "demo.sh").read_text()
    view_lines = [ln for ln in script.splitlines() if ln.lstrip().startswith("$RL view")]
    assert view_lines and all("--overwrite" in ln for ln in view_lines)


def test_settings_stored_in_the_recording(demo):
    from detector.view_data import read_settings

    st = read_settings(demo["out"])
    assert st is not None
    assert st["run"]["name"] == "demo-run" and st["reference"] == "sim" and st["truth"] == "auto"
    assert st["positions"] == list(range(10)) and st["iou"] == 0.5 and st["tp"] > 0
    assert read_settings(demo["root"] / "missing.rrd") is None
    bogus = demo["root"] / "bogus.rrd"
    bogus.write_bytes(np.arange(100, dtype=np.uint8).tobytes())
    assert read_settings(bogus) is None
