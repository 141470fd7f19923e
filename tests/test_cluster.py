"""Build and auto-label on real Dask LocalClusters of 2 workers (no mock of Dask): the DB equals
the in-process result, a worker killed with SIGKILL mid-run still gives that result, a client
killed mid-run resumes without recomputing, and bad --cluster values give one line.

`build --cluster local:2` starts its own cluster. The auto-labelling runs go to one LocalCluster
the module starts and reaches as a running scheduler (`--cluster tcp://...`), so its workers load
the detectors once for all the tests, and the test can SIGKILL one of them (the nanny starts a new
one; Dask runs the lost task again).
"""
from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import dask
import numpy as np
import pytest
from buildup_fixtures import *  # noqa: F403 - the session drives
from buildup_fixtures import copy_built, frame_rows
from distributed import Client, LocalCluster

from autolabel.label_runner import run_autolabel
from cluster import executor
from cluster.spec import ClusterSpec, cluster_from_options, parse_cluster
from radarlabel.cli import main

REPO = Path(__file__).resolve().parent.parent
KINDS = ("data_fft", "img_fft", "data_music", "img_music", "sweep")


def _cli_json(capsys: pytest.CaptureFixture[str], *args: object, err: list[str] | None = None) -> dict:
    capsys.readouterr()
    rc = main([str(a) for a in args] + ["--json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    if err is not None:
        err.append(out.err)
    return json.loads(out.out)


def _boxes(db: Path) -> list[tuple]:
    con = sqlite3.connect(db)
    try:
        return con.execute("SELECT f.frame_index, b.cx, b.cy, b.length, b.width, b.yaw, b.score, b.review "
                           "FROM boxes b JOIN frames f ON f.id = b.frame_id "
                           "WHERE b.source = 'auto' AND b.deleted_at IS NULL "
                           "ORDER BY f.frame_index, b.cx, b.cy").fetchall()
    finally:
        con.close()


def _marks(db: Path) -> int:
    con = sqlite3.connect(db)
    try:
        return int(con.execute("SELECT count(*) FROM autolabel_frames").fetchone()[0])
    except sqlite3.OperationalError:
        return 0
    finally:
        con.close()


def _assert_same_boxes(a: list[tuple], b: list[tuple]) -> None:
    assert len(a) == len(b) > 0
    for x, y in zip(a, b, strict=True):
        assert x[0] == y[0] and x[7] == y[7]
        np.testing.assert_allclose(x[1:7], y[1:7], atol=1e-4)


def _assert_same_frames(db_a: Path, db_b: Path) -> None:
    fa, fb = frame_rows(db_a), frame_rows(db_b)
    assert [(f["frame_index"], f["radar_t"], f["lidar_t"]) for f in fa] == \
           [(f["frame_index"], f["radar_t"], f["lidar_t"]) for f in fb] and fa
    for x, y in zip(fa, fb, strict=True):
        for k in KINDS:
            assert x[f"{k}_path"] == y[f"{k}_path"]
            if x[f"{k}_sha256"] != y[f"{k}_sha256"]:   # another thread count may round differently
                pa, pb = Path(x["data_dir"]) / x[f"{k}_path"], Path(y["data_dir"]) / y[f"{k}_path"]
                load = np.load if k != "sweep" else (lambda p: np.load(p)["points"])
                np.testing.assert_allclose(load(pa), load(pb), rtol=1e-4, atol=1e-4)


@pytest.fixture(scope="module")
def scheduler() -> dict:
    """A running LocalCluster of 2 single-threaded workers: its address and a client of it."""
    with dask.config.set(executor.NANNY_CONFIG):   # as the executor starts its own local workers
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                               env=dict(executor.WORKER_ENV))
    client = Client(cluster, set_as_default=False)
    try:
        yield {"address": cluster.scheduler_address, "client": client}
    finally:
        client.close()
        cluster.close()


@pytest.fixture(scope="module")
def reference(tmp_path_factory, built_moving) -> dict:
    """The in-process result: built_moving (built in this process) auto-labelled in this process."""
    d = copy_built(built_moving, tmp_path_factory.mktemp("cluster") / "reference")
    d["report"] = run_autolabel(str(d["db"]), progress=False)
    assert d["report"]["labelled"] == d["report"]["frames"] > 0
    return d


def test_build_and_autolabel_on_dask_equal_the_in_process_result(tmp_path, capsys, moving_drive, reference,
                                                                 scheduler):
    db, data = tmp_path / "db.sqlite", tmp_path / "data"
    err: list[str] = []
    rep = _cli_json(capsys, "build", moving_drive, "--db", db, "--data", data, "--cluster", "local:2", err=err)
    assert rep["built"] == 1 and rep["workers"] == 2 and rep["cluster"] == "Dask local:2 (2 workers)"
    assert "cluster: Dask local:2 (2 workers), started in" in err[0] and "dashboard http" in err[0], err
    _assert_same_frames(reference["db"], db)
    al = _cli_json(capsys, "autolabel", "--db", db, "--cluster", scheduler["address"], "--batch", "2")
    assert al["labelled"] == al["frames"] == reference["report"]["frames"] and al["errors"] == 0
    _assert_same_boxes(_boxes(reference["db"]), _boxes(db))
    assert _cli_json(capsys, "status", "--db", db) == _cli_json(capsys, "status", "--db", reference["db"])
    again = _cli_json(capsys, "autolabel", "--db", db, "--cluster", scheduler["address"])   # nothing left
    assert again["labelled"] == 0 and again["already_labelled"] == al["frames"] and again["workers"] == 1


def _is_worker(pid: int) -> bool:
    try:
        return b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def _autolabel_proc(db: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([str(REPO / ".venv/bin/radarlabel"), "autolabel", "--db", str(db), "--batch", "1",
                             "--json", *extra], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))


def _wait_for_marks(proc: subprocess.Popen, db: Path, n: int, timeout: float = 180) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        m = _marks(db)
        if m >= n:
            return m
        time.sleep(0.05)
    raise AssertionError(f"autolabel ended or stalled before {n} frames were committed: "
                         f"{proc.stderr.read().decode() if proc.poll() is not None and proc.stderr else ''}")


def test_a_worker_killed_mid_run_gives_the_same_result(tmp_path, built_moving, reference, scheduler):
    d = copy_built(built_moving, tmp_path / "kill-worker")
    workers = sorted(scheduler["client"].run(os.getpid).values())
    assert len(workers) == 2 and all(_is_worker(w) for w in workers), workers
    proc = _autolabel_proc(d["db"], "--cluster", scheduler["address"])
    try:
        at_kill = _wait_for_marks(proc, d["db"], 1)
        os.kill(workers[0], signal.SIGKILL)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err.decode()
    n = reference["report"]["frames"]
    assert at_kill < n, "the run was over before the kill"
    rep = json.loads(out)
    assert rep["errors"] == 0 and rep["labelled"] == n
    _assert_same_boxes(_boxes(reference["db"]), _boxes(d["db"]))
    assert _marks(d["db"]) == n
    scheduler["client"].wait_for_workers(2, timeout=60)     # the nanny replaced the killed worker
    assert workers[0] not in scheduler["client"].run(os.getpid).values()


def test_a_killed_client_resumes_without_recomputing(tmp_path, built_moving, reference):
    d = copy_built(built_moving, tmp_path / "kill-client")
    proc = _autolabel_proc(d["db"])                       # in this process: the client is the worker
    try:
        _wait_for_marks(proc, d["db"], 2)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    done = _marks(d["db"])
    n = reference["report"]["frames"]
    assert 2 <= done < n
    rep = run_autolabel(str(d["db"]), progress=False)
    assert rep["already_labelled"] == done and rep["labelled"] == n - done
    _assert_same_boxes(_boxes(reference["db"]), _boxes(d["db"]))


def test_cluster_values(monkeypatch):
    assert parse_cluster("local:3") == ClusterSpec("local", 3, source="--cluster")
    assert parse_cluster("tcp://10.0.0.5:8786").address == "tcp://10.0.0.5:8786"
    assert parse_cluster(None).kind == "in-process"
    assert cluster_from_options(None, 1).kind == "in-process"
    assert cluster_from_options(None, 2) == ClusterSpec("local", 2, source="--workers")
    monkeypatch.setenv("RADARLABEL_CLUSTER", "local:2")
    assert cluster_from_options(None, None) == ClusterSpec("local", 2, source="$RADARLABEL_CLUSTER")
    monkeypatch.setenv("RADARLABEL_CLUSTER", "locl:2")
    with pytest.raises(ValueError, match=r"\$RADARLABEL_CLUSTER 'locl:2' is not a cluster"):
        cluster_from_options(None, None)


@pytest.mark.parametrize("value, message", [
    ("local:0", "--cluster 'local:0': local needs 1 to 256 workers"),
    ("10.0.0.5:8786", "--cluster '10.0.0.5:8786' is not a cluster (give the scheme: tcp://HOST:PORT)"),
    ("tcp://host:99999", "--cluster 'tcp://host:99999': port 99999 is not in 1..65535"),
    ("dask", "--cluster 'dask' is not a cluster; expected local:N"),
])
def test_bad_cluster_values_give_one_line(tmp_path, capsys, moving_drive, value, message):
    capsys.readouterr()
    rc = main(["build", str(moving_drive), "--db", str(tmp_path / "x.db"), "--data", str(tmp_path / "d"),
               "--cluster", value])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "x.db").exists()


def test_both_cluster_and_workers_is_refused(tmp_path, capsys, moving_drive):
    rc = main(["build", str(moving_drive), "--db", str(tmp_path / "x.db"), "--data", str(tmp_path / "d"),
               "--cluster", "local:2", "--workers", "2"])
    assert rc == 1 and "give --cluster or --workers, not both" in capsys.readouterr().err


def test_an_unreachable_scheduler_gives_one_line(tmp_path, capsys, moving_drive, monkeypatch):
    monkeypatch.setattr(executor, "CONNECT_TIMEOUT_S", 2.0)
    capsys.readouterr()
    rc = main(["build", str(moving_drive), "--db", str(tmp_path / "x.db"), "--data", str(tmp_path / "d"),
               "--cluster", "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1, err
    assert err[0].startswith("radarlabel: error: cannot reach the Dask scheduler at tcp://127.0.0.1:9 "
                             "(from --cluster)") and "dask scheduler" in err[0], err


def test_a_task_error_comes_back_as_from_the_call():
    with executor.InProcessExecutor() as ex:
        ex.submit(int, "7", tag="ok")
        ex.submit(int, "x", tag="bad")
        got = {t.tag: t for t in ex.completed()}
    assert got["ok"].result() == 7 and isinstance(got["bad"].error, ValueError)
    with pytest.raises(ValueError):
        got["bad"].result()


def _predictions(db: Path, run: str) -> list[tuple]:
    con = sqlite3.connect(db)
    try:
        return con.execute("SELECT f.frame_index, b.cx, b.cy, b.length, b.width, b.yaw, b.score, b.var_x, b.sigma_yaw "
                           "FROM boxes b JOIN frames f ON f.id = b.frame_id JOIN model_runs m ON m.id = b.model_run_id "
                           "WHERE b.source = 'prediction' AND m.name = ? ORDER BY f.frame_index, b.cx, b.cy",
                           (run,)).fetchall()
    finally:
        con.close()


def test_predict_on_dask_equals_in_process(tmp_path, capsys, built_moving, scheduler):
    d = copy_built(built_moving, tmp_path / "predict")
    model = REPO / "checkpoints" / "radar-cpu-small.pt"
    here = _cli_json(capsys, "predict", "--db", d["db"], "--model", model, "--name", "here", "--batch", "2",
                     "--score-threshold", "0.05")
    there = _cli_json(capsys, "predict", "--db", d["db"], "--model", model, "--name", "there", "--batch", "2",
                      "--score-threshold", "0.05", "--cluster", scheduler["address"])
    assert here["cluster"] == "in this process" and there["cluster"].startswith("Dask scheduler tcp://")
    a, b = _predictions(d["db"], "here"), _predictions(d["db"], "there")
    assert len(a) == len(b) == here["predictions"] == there["predictions"] > 0
    for x, y in zip(a, b, strict=True):
        assert x[0] == y[0]
        np.testing.assert_allclose(x[1:], y[1:], rtol=1e-4, atol=1e-5)
