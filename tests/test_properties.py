"""Property tests (hypothesis) of bad input: each property says what any input must give.

- radar ADC frames (radar/validate.py): wrong shapes, dtypes, NaN/Inf, empty, too large; and
  damaged .npy files -> a one-line ValueError naming the problem (and the file), the same one
  from every radar entry point; good frames come back as complex64 (1024, 32), unchanged;
- box edits as the web app sends them (labeltool.controller.ReviewSession: number fields, drags,
  clicks, scene tags) and as the DB action API takes them (db.actions): non-finite, negative,
  absurd, wrong types -> refused with a message that names the field, the DB unchanged (every
  box's values and row version, frames, the audit log, the annotators); accepted ones stored
  canonically;
- the CLI (radarlabel.cli.main) with random option values for several commands -> exit 0, or 1
  with exactly one `radarlabel: error:` line, or 2 (a usage error); never a traceback;
- a drive folder with one file truncated, bit-flipped or replaced by junk -> validate_drive
  names that file or the damage changed nothing; open_drive and the readers give the original
  data or a ValueError naming the file; nothing raises a raw numpy / zipfile / json error.

The number of cases tried per property (and how they came out) goes to the JSON file named by
RADARLABEL_PROPERTY_COUNTS, if set; RADARLABEL_PROPERTY_SCALE multiplies every max_examples
(benchmarks/bench_properties.py runs this file with a larger scale).
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import shutil
import string
import tempfile
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from labeltool_fixtures import *  # noqa: F403
from sqlalchemy import text

from db import queries as q
from db.engine import open_db, run_write, session_scope
from db.errors import InvalidEditError
from radar.formats import FORMATS, compute_format
from radar.validate import check_adc, load_adc
from radarlabel.cli import main
from sim.simulate import SimOptions, simulate_drive
from store.drive import open_drive, validate_drive

SCALE = float(os.environ.get("RADARLABEL_PROPERTY_SCALE", "1"))
COUNTS: dict[str, Counter] = defaultdict(Counter)
SQLITE_PROJECT = pytest.mark.parametrize("project_template", ["sqlite"], indirect=True)


def _settings(n: int):
    return settings(max_examples=max(1, int(round(n * SCALE))), deadline=None, derandomize=False,
                    suppress_health_check=list(HealthCheck))


TEST_OF: dict[str, str] = {}          # property -> the test function that tries it
_CURRENT: dict[str, str] = {}


def _tally(prop: str, outcome: str) -> None:
    COUNTS[prop]["cases"] += 1
    COUNTS[prop][outcome] += 1
    TEST_OF[prop] = _CURRENT.get("test", "")


@pytest.fixture(autouse=True)
def _current_test(request):
    _CURRENT["test"] = request.node.originalname
    yield


@pytest.fixture(scope="module", autouse=True)
def _write_counts():
    """{property: {"test": test function, "cases": n, <outcome>: n, ...}} into RADARLABEL_PROPERTY_COUNTS."""
    yield
    path = os.environ.get("RADARLABEL_PROPERTY_COUNTS")
    if path:
        old = json.loads(Path(path).read_text()) if Path(path).is_file() else {}
        old.update({k: {"test": TEST_OF.get(k, ""), **v} for k, v in COUNTS.items()})
        tmp = Path(path).with_name(Path(path).name + ".tmp")
        tmp.write_text(json.dumps(old, indent=1, sort_keys=True))
        os.replace(tmp, path)


def _one_line(msg: str) -> str:
    assert msg and "\n" not in msg, repr(msg)
    return msg


# ----------------------------------------------------------------------------- radar ADC arrays
SHAPES = [(1024, 32), (32, 1024), (1024, 31), (1023, 32), (1024,), (32768,), (0, 32), (0,), (1024, 32, 1),
          (2, 1024, 32), ()]
DTYPES = ["complex64", "complex128", "float32", "float64", "int16", "int32", "bool", "U3", "object"]


@st.composite
def adc_inputs(draw):
    """(array or list, expected message pattern or None for a good frame)."""
    if draw(st.integers(0, 19)) == 0:   # a ragged nested list
        return [[1.0, 2.0], [3.0]], r"not an array"
    shape = draw(st.one_of(st.just((1024, 32)), st.sampled_from(SHAPES)))     # half the right shape,
    dtype = draw(st.one_of(st.sampled_from(DTYPES[:2]), st.sampled_from(DTYPES)))  # half complex
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    scale = 10.0 ** draw(st.integers(-30, 30))
    if dtype.startswith("complex"):
        arr = ((rng.normal(size=shape) + 1j * rng.normal(size=shape)) * scale).astype(dtype)
    elif dtype.startswith("float"):
        arr = (rng.normal(size=shape) * scale).astype(dtype)
    elif dtype.startswith("int"):
        arr = rng.integers(-2000, 2000, size=shape).astype(dtype)
    elif dtype == "bool":
        arr = rng.integers(0, 2, size=shape).astype(bool)
    elif dtype == "U3":
        arr = np.full(shape, "abc")
    else:
        arr = np.empty(shape, dtype=object)
        arr[...] = 1.0
    bad = draw(st.sampled_from(["none", "none", "nan", "inf", "nan_imag", "huge"]))
    n_nan = n_inf = 0
    huge = False
    if arr.size and bad != "none" and arr.dtype.kind in "fc":
        idx = rng.choice(arr.size, size=min(arr.size, draw(st.integers(1, 40))), replace=False)
        flat = arr.reshape(-1)
        if bad == "nan":
            flat[idx], n_nan = np.nan, len(idx)
        elif bad == "inf":
            flat[idx], n_inf = -np.inf, len(idx)
        elif bad == "nan_imag" and arr.dtype.kind == "c":
            flat[idx], n_nan = complex(1.0, np.nan), len(idx)
        elif bad == "huge" and arr.dtype in (np.float64, np.complex128):
            flat[idx], huge = 1e300, True
    if dtype in ("U3", "object"):
        return arr, r"not numbers"
    if arr.size == 0:
        return arr, r"empty"
    if shape != (1024, 32):
        return arr, re.escape(f"shape {shape}")
    if arr.dtype.kind != "c":
        return arr, r"real-valued"
    if n_nan or n_inf:
        return arr, rf"contains {n_nan} NaN and {n_inf} Inf values"
    if huge:
        return arr, r"too large for complex64"
    return arr, None


def test_adc_frames_are_checked_with_one_clear_error():
    @_settings(120)
    @given(adc_inputs(), st.sampled_from(FORMATS))
    def prop(case, fmt):
        arr, expected = case
        if expected is None:
            out = check_adc(arr)
            assert out.dtype == np.complex64 and out.shape == (1024, 32) and np.isfinite(out).all()
            np.testing.assert_array_equal(out, np.asarray(arr).astype(np.complex64))
            _tally("adc_arrays", "accepted")
            return
        with pytest.raises(ValueError) as err:
            check_adc(arr)
        msg = _one_line(str(err.value))
        assert msg.startswith("ADC frame") and re.search(expected, msg), (expected, msg)
        with pytest.raises(ValueError) as err2:       # every format refuses it with the same words
            compute_format(arr, fmt)
        assert str(err2.value) == msg
        _tally("adc_arrays", "refused: " + next(w for w in ("not an array", "not numbers", "empty", "shape",
                                                            "real-valued", "NaN", "too large") if w in msg))

    prop()


@st.composite
def damaged_npy(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    adc = (rng.normal(size=(1024, 32)) + 1j * rng.normal(size=(1024, 32))).astype(np.complex64)
    buf = io.BytesIO()
    np.save(buf, adc)
    data = bytearray(buf.getvalue())
    how = draw(st.sampled_from(["truncate", "flip", "flip_header", "junk", "empty", "npz", "pickle", "object"]))
    if how == "truncate":
        data = data[:draw(st.integers(0, len(data) - 1))]
    elif how in ("flip", "flip_header"):
        hi = 128 if how == "flip_header" else len(data)
        for _ in range(draw(st.integers(1, 8))):
            data[draw(st.integers(0, hi - 1))] ^= 1 << draw(st.integers(0, 7))
    elif how == "junk":
        data = bytearray(draw(st.binary(min_size=1, max_size=300)))
    elif how == "empty":
        data = bytearray()
    elif how == "npz":
        b = io.BytesIO()
        np.savez(b, adc=adc)
        data = bytearray(b.getvalue())
    elif how == "pickle":
        b = io.BytesIO()
        np.save(b, np.array([{"a": 1}], dtype=object), allow_pickle=True)
        data = bytearray(b.getvalue())
    else:
        b = io.BytesIO()
        np.save(b, adc.real.astype(np.float32))
        data = bytearray(b.getvalue())
    return how, bytes(data), adc


def test_damaged_adc_files_give_an_error_naming_the_file():
    folder = Path(tempfile.mkdtemp(prefix="rl-prop-adc-"))
    try:
        @_settings(80)
        @given(damaged_npy())
        def prop(case):
            how, data, adc = case
            path = folder / "frame.npy"
            path.write_bytes(data)
            try:
                out = load_adc(path)
            except ValueError as exc:
                msg = _one_line(str(exc))
                assert str(path) in msg, msg
                _tally("adc_files", f"refused ({how})")
                return
            assert out.shape == (1024, 32) and out.dtype == np.complex64 and np.isfinite(out).all()
            if how not in ("flip",):                 # a flip in the samples is a different, valid frame
                np.testing.assert_array_equal(out, adc)
            _tally("adc_files", f"read ({how})")

        prop()
    finally:
        shutil.rmtree(folder)


# ----------------------------------------------------------------------------- box edits
WEIRD = [None, True, "", "abc", "1.5", "nan", [], {}, 1 + 2j, 10**400, -10**400, object()]
numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-60, 60), st.floats(0.0, 40.0),
                    st.integers(-10**6, 10**6), st.sampled_from([0.0, -0.0, 0.3, 30.0, 200.0, 200.0001, 1e308]))
anything = st.one_of(numbers, numbers, st.sampled_from(WEIRD))
FIELDS = ["cx", "cy", "length", "width", "yaw"]


def _snapshot(engine) -> tuple:
    with session_scope(engine) as s:
        return (s.execute(text("SELECT id, frame_id, source, review, cx, cy, length, width, yaw, z, height, version, "
                               "deleted_at, deleted_reason, corrects_box_id FROM boxes ORDER BY id")).all(),
                s.execute(text("SELECT id, verification, scene, version FROM frames ORDER BY id")).all(),
                s.execute(text("SELECT count(*) FROM audit_log")).scalar(),
                s.execute(text("SELECT count(*) FROM annotators")).scalar())


def _canonical(b) -> None:
    assert all(math.isfinite(v) for v in b.params)
    assert 0.3 < b.width <= b.length < 30 and -math.pi / 2 <= b.yaw < math.pi / 2
    assert abs(b.cx) <= 200 and abs(b.cy) <= 200


@SQLITE_PROJECT
def test_edits_from_the_web_app_are_stored_canonical_or_refused_with_the_db_unchanged(project):
    c = make_controller(project)  # noqa: F405
    s = c.session("ana")
    assert s.open_first().ok

    def pick(i: int):
        s.reload()
        live = s.boxes
        s.select(live[i % len(live)].id)
        return s.selected_box

    @_settings(120)
    @given(st.integers(0, 50), st.sampled_from(["edit", "move", "add", "scene"]),
           st.dictionaries(st.sampled_from(FIELDS), anything, min_size=1, max_size=5),
           st.tuples(numbers, numbers, numbers), st.one_of(st.sampled_from(["highway", "parking-lot", "mall", ""]),
                                                          st.none()), anything)
    def prop(i, entry, vals, xyz, scene, n):
        before_box = pick(i)
        snap = _snapshot(c.engine)
        if entry == "edit":
            r = s.edit(**vals)
            named = list(vals)
        elif entry == "move":
            x, y, yaw = xyz
            r = s.move_to(x, y, yaw)
            named = ["cx", "cy", "yaw"]
        elif entry == "add":
            x, y, _ = xyz
            r = s.add_box(x, y)
            named = ["cx", "cy"]
        else:
            r = s.set_scene(scene, n)
            named = ["scene", "N"]
        if not r.ok:
            assert _snapshot(c.engine) == snap, r.message           # refused: nothing changed
            _one_line(r.message)
            assert any(k in r.message for k in named) or "scene" in r.message.lower(), r.message
            _tally("web_edits", f"refused ({entry})")
            return
        if entry == "scene":
            _tally("web_edits", "stored (scene)")
            return
        b = s.selected_box
        assert b is not None
        _canonical(b)
        if r.message != "no change":
            assert _snapshot(c.engine)[2] == snap[2] + 1             # one audited action
        if entry == "edit" and b.id != before_box.id:
            assert b.corrects_box_id in (before_box.id, before_box.corrects_box_id)
        _tally("web_edits", f"stored ({entry})")

    try:
        prop()
    finally:
        c.engine.dispose()


@SQLITE_PROJECT
def test_db_box_actions_refuse_bad_values_and_change_nothing(project):
    eng = open_db(project)
    frame_ids = [r[0] for r in _snapshot(eng)[1]]

    @_settings(100)
    @given(st.sampled_from(["edit_box", "add_box"]), st.integers(0, 1000),
           st.dictionaries(st.sampled_from(FIELDS + ["z", "height"]), anything, min_size=1, max_size=7))
    def prop(action, i, vals):
        snap = _snapshot(eng)
        boxes = [b for b in snap[0] if b.deleted_at is None and b.source != "prediction"]
        try:
            if action == "edit_box":
                b = boxes[i % len(boxes)]
                out = run_write(eng, q.edit_box, b.id, annotator="prop", expected_version=b.version, **vals)
            else:
                full = {"cx": 10.0, "cy": 0.0, "length": 4.5, "width": 1.8, "yaw": 0.0, **vals}
                out = run_write(eng, q.add_box, frame_ids[i % len(frame_ids)], annotator="prop", **full)
        except InvalidEditError as exc:
            msg = _one_line(str(exc))
            assert any(k in msg for k in vals) or "verified" in msg, msg
            assert _snapshot(eng) == snap
            _tally("db_actions", f"refused ({action})")
            return
        _canonical(out)
        _tally("db_actions", f"stored ({action})")

    try:
        prop()
    finally:
        eng.dispose()


# ----------------------------------------------------------------------------- CLI arguments
junk_text = st.text(alphabet=string.ascii_letters + string.digits + "-_.,=/ ", max_size=10)
num_text = st.one_of(st.sampled_from(["nan", "inf", "-inf", "1e309", "-1", "0", "-0.0", "1e-300", "3601",
                                      "99999999999999999999999", "0x10", "1_000", "4.5", "2"]),
                     st.floats(-1e6, 1e6).map(repr), st.integers(-10**9, 10**9).map(str), junk_text)


def _opt(name: str, values) -> st.SearchStrategy:
    """[] (option left out) or [name, value]."""
    return st.one_of(st.just([]), values.map(lambda v: [name, v]))


@st.composite
def cli_args(draw, paths: dict):
    cmd = draw(st.sampled_from(["sample", "train", "export", "split", "dsp", "simulate", "eval", "status"]))
    parts: list[list[str]] = []
    if cmd == "sample":
        parts = [["--db", paths["sample_db"]], draw(_opt("--fraction", num_text)), draw(_opt("--seed", num_text))]
    elif cmd == "train":
        parts = [["--db", paths["train_db"], "--out", paths["out"] + "/train"], draw(_opt("--iterations", num_text)),
                 draw(_opt("--checkpoint-every", num_text)), draw(_opt("--labels", junk_text | st.just("auto"))),
                 draw(_opt("--format", junk_text | st.just("img-fft"))), draw(_opt("--threads", num_text)),
                 draw(_opt("--set", junk_text | st.just("base_channels=x"))), draw(_opt("--max-minutes", num_text))]
    elif cmd == "export":
        parts = [["--db", paths["export_db"], "--out", paths["out"] + "/export"],
                 ["--format", draw(junk_text | st.sampled_from(["json", "kitti-bev"]))],
                 draw(_opt("--drive", junk_text)), draw(_opt("--resolution", num_text))]
    elif cmd == "split":
        parts = [["--db", paths["split_db"]], draw(_opt("--val", junk_text)), draw(_opt("--test", junk_text)),
                 draw(_opt("--seed", num_text))]
    elif cmd == "dsp":
        parts = [[draw(st.sampled_from([paths["adc_good"], paths["adc_bad"], paths["out"], paths["out"] + "/none"]))],
                 ["--format", draw(junk_text | st.sampled_from(["img-fft", "data-fft"]))],
                 ["--out", paths["out"] + "/dsp.npz"], draw(_opt("--resolution", num_text))]
    elif cmd == "simulate":    # --out is a non-empty folder: valid values end at "not empty" (nothing written)
        parts = [["--out", paths["nonempty"]], ["--seconds", draw(num_text.filter(_not_long))],
                 draw(_opt("--calib-seconds", num_text.filter(_not_long))), draw(_opt("--scene", junk_text)),
                 draw(_opt("--seed", num_text)), draw(_opt("--lidar-start-deg", num_text))]
    elif cmd == "eval":
        parts = [["--db", paths["export_db"]], draw(_opt("--run", junk_text)), draw(_opt("--split", junk_text))]
    else:
        parts = [draw(_opt("--db", st.sampled_from([paths["export_db"], paths["out"] + "/no.db", ""]) | junk_text))]
    parts.append(draw(st.sampled_from([[], [], [], ["--json"], ["--json"], ["--no-such-option"], ["extra-arg"]])))
    order = draw(st.permutations(range(len(parts))))
    return [*cmd.split(), *[a for k in order for a in parts[k]]]


def _not_long(v: str) -> bool:
    """Simulated seconds the scene builder does quickly (an hour-long drive takes minutes)."""
    try:
        f = float(v)
    except ValueError:
        return True
    return not (1.0 < f <= 3600.0)


@SQLITE_PROJECT
def test_cli_options_give_exit_code_and_one_line_never_a_traceback(project, tmp_path):
    paths = {"out": str(tmp_path / "out"), "nonempty": str(tmp_path / "nonempty")}
    Path(paths["out"]).mkdir()
    Path(paths["nonempty"]).mkdir()
    (Path(paths["nonempty"]) / "keep.txt").write_text("not a drive\n")
    for k in ("sample_db", "train_db", "export_db", "split_db"):
        paths[k] = str(tmp_path / f"{k}.db")
        shutil.copy(project, paths[k])
    rng = np.random.default_rng(0)
    adc = (rng.normal(size=(1024, 32)) + 1j * rng.normal(size=(1024, 32))).astype(np.complex64)
    paths["adc_good"], paths["adc_bad"] = str(tmp_path / "good.npy"), str(tmp_path / "bad.npy")
    np.save(paths["adc_good"], adc)
    Path(paths["adc_bad"]).write_bytes(Path(paths["adc_good"]).read_bytes()[:1000])

    @_settings(60)
    @given(cli_args(paths))
    def prop(argv):
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(argv)
        e = err.getvalue()
        assert "Traceback" not in e and "Traceback" not in out.getvalue(), (argv, e)
        assert rc in (0, 1, 2), (argv, rc, e)
        if rc == 1:
            lines = [ln for ln in re.split(r"[\r\n]", e) if "radarlabel: error:" in ln]
            assert len(lines) == 1 and lines[0].startswith("radarlabel: error: "), (argv, e)
        elif rc == 2:
            assert "Error:" in e, (argv, e)
        elif "--json" in argv:
            json.loads(out.getvalue())                      # exactly one JSON object
        _tally("cli_arguments", f"exit {rc} ({argv[0]})")

    prop()


# ----------------------------------------------------------------------------- damaged drive folders
@pytest.fixture(scope="module")
def tiny_drive(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("prop_drive") / "d"
    simulate_drive(out, SimOptions(seconds=0.2, calib_seconds=0.2, scene="local", seed=4, progress=False))
    return out


def _read_everything(root: Path) -> dict:
    """What the pipeline reads through store.drive: metadata, timestamps, every radar frame
    and LiDAR sweep of both sequences."""
    d = open_drive(root)
    out = {"meta": d.meta}
    for rec in (d, d.calibration()):
        t = rec.radar_timestamps()
        out[f"{rec.name}/t"] = t
        out[f"{rec.name}/radar"] = [rec.read_radar_counts(i).copy() for i in range(len(t))]
        sw = rec.lidar_sweeps()
        out[f"{rec.name}/t_start"] = sw.t_start
        out[f"{rec.name}/sweeps"] = [(s.points, s.t, s.ring, s.column) for s in (sw[j] for j in range(len(sw)))]
    return out


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return (isinstance(b, (list, tuple)) and len(a) == len(b)
                and all(_same(x, y) for x, y in zip(a, b, strict=True)))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    return a == b


def test_damaged_drive_files_are_named_never_a_raw_traceback(tiny_drive):
    assert validate_drive(tiny_drive) == []
    original = _read_everything(tiny_drive)
    files = sorted(str(p.relative_to(tiny_drive)) for p in tiny_drive.rglob("*")
                   if p.is_file() and not str(p.relative_to(tiny_drive)).startswith("truth"))
    work = Path(tempfile.mkdtemp(prefix="rl-prop-drive-"))

    @_settings(40)
    @given(st.sampled_from(files), st.sampled_from(["truncate", "flip", "flip_head", "flip_tail", "junk", "empty",
                                                    "zero_run"]),
           st.integers(0, 2**32 - 1))
    # found by CI: a flipped .npy header length makes numpy raise a three-line ValueError
    @example("calib/lidar/sweep_000000.npz", "flip_head", 91849283)
    def prop(rel, how, seed):
        rng = np.random.default_rng(seed)
        root = work / "copy"
        if root.exists():
            shutil.rmtree(root)
        shutil.copytree(tiny_drive, root, copy_function=os.link)
        data = bytearray((tiny_drive / rel).read_bytes())
        if how == "truncate":
            data = data[:int(rng.integers(0, len(data)))]
        elif how.startswith("flip"):   # anywhere, in the first 200 bytes, or in the last 200 (zip directory)
            lo, hi = {"flip": (0, len(data)), "flip_head": (0, min(200, len(data))),
                      "flip_tail": (max(0, len(data) - 200), len(data))}[how]
            for _ in range(int(rng.integers(1, 9))):
                data[int(rng.integers(lo, hi))] ^= 1 << int(rng.integers(0, 8))
        elif how == "junk":
            data = bytearray(rng.integers(0, 256, size=int(rng.integers(1, 5000)), dtype=np.uint8).tobytes())
        elif how == "empty":
            data = bytearray()
        else:
            a = int(rng.integers(0, len(data)))
            data[a:a + int(rng.integers(1, 4096))] = bytes(min(len(data) - a, 4096))[:len(data[a:a + 4096])]
        (root / rel).unlink()                                   # a new inode: the hard-linked original stays
        (root / rel).write_bytes(bytes(data))
        problems = validate_drive(root)                         # never raises
        named = [p for p in problems if p.path == rel or (rel == "drive.json" and p.path == "drive.json")]
        for p in problems:
            _one_line(str(p))
        try:
            got = _read_everything(root)
        except (ValueError, FileNotFoundError) as exc:
            msg = _one_line(str(exc))
            assert rel in msg or str(root / rel) in msg, (rel, msg)
            assert named or rel == "drive.json", (rel, how, problems)
            _tally("drive_files", f"named ({how})")
            return
        if named:          # the validator saw damage the readers did not trip over (e.g. a size or CRC)
            _tally("drive_files", f"named by validate only ({how})")
            return
        if rel == "drive.json" and got["meta"] != original["meta"]:
            # still valid JSON with a changed value: drive.json carries no checksum of itself, so
            # only what the validator cross-checks (manifest sizes, counts, keys) can be caught
            assert _same({k: v for k, v in got.items() if k != "meta"},
                         {k: v for k, v in original.items() if k != "meta"}), (rel, how)
            _tally("drive_files", f"drive.json altered, unnoticed ({how})")
            return
        assert _same(got, original), (rel, how)                 # unnoticed damage changed nothing read
        _tally("drive_files", f"harmless ({how})")

    try:
        prop()
    finally:
        shutil.rmtree(work)
