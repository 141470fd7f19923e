"""`radarlabel dsp` end to end on real files."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from db.models import SCENES, SPLITS
from detector.config import PRESETS
from radar.formats import FORMATS, grids
from radar.synthetic import point_targets_adc
from radarlabel.cli import main
from radarlabel.options import ConfigName, ExportFormat, Format, Scene, Split
from review.export import FORMATS as EXPORT_FORMATS
from store.radar_images import load_radar_image

R, AZ = 18.0, math.radians(-20.0)


@pytest.fixture(scope="module")
def adc_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("adc") / "frame.npy"
    np.save(p, point_targets_adc([R], [AZ], [1.0], noise_std=0.05, rng=np.random.default_rng(0)))
    return p


@pytest.mark.parametrize("fmt", ["data-fft", "data-music", "img-fft", "img-music"])
def test_dsp_json(fmt, adc_file, tmp_path, capsys):
    out = tmp_path / f"{fmt}.npz"
    rc = main(["dsp", str(adc_file), "--format", fmt, "--out", str(out), "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    lines = captured.out.strip().splitlines()
    assert len(lines) == 1
    info = json.loads(lines[0])
    assert info["format"] == fmt and info["out"] == str(out)
    with np.load(out, allow_pickle=False) as z:
        image = z["image"]
        assert image.dtype == np.float32 and list(image.shape) == info["shape"]
        bev, polar = grids(0.25)
        if fmt.startswith("data"):
            assert image.shape == polar.shape
            assert z["range_m"].shape == (polar.n_range,) and z["azimuth_rad"].shape == (polar.n_azimuth,)
            assert abs(info["peak"]["range_m"] - R) <= 0.15
            assert abs(info["peak"]["azimuth_deg"] + 20.0) <= 2.0
        else:
            assert image.shape == (160, 320)
            np.testing.assert_allclose(z["x_m"], bev.x_m)
            np.testing.assert_allclose(z["y_m"], bev.y_m)
            assert abs(info["peak"]["x_m"] - R * math.cos(AZ)) <= 0.4
            assert abs(info["peak"]["y_m"] - R * math.sin(AZ)) <= 0.4
        assert float(image.max()) == 0.0 == info["peak"]["value_db"]
    img = load_radar_image(out)
    assert img.format == fmt
    assert [p.name for p in tmp_path.iterdir()] == [out.name]      # no temp files left behind


def test_dsp_resolution_and_human_output(adc_file, tmp_path, capsys):
    out = tmp_path / "o.npz"
    rc = main(["dsp", str(adc_file), "--format", "img-fft", "--out", str(out), "--resolution", "0.5"])
    captured = capsys.readouterr()
    assert rc == 0
    assert "img-fft 80 x 160" in captured.out
    with np.load(out) as z:
        assert z["image"].shape == (80, 160)


def test_dsp_rig_flags(adc_file, tmp_path, capsys):
    out = tmp_path / "o.npz"
    rc = main(["dsp", str(adc_file), "--format", "data-fft", "--out", str(out), "--json", "--reverse-channels"])
    info = json.loads(capsys.readouterr().out)
    assert rc == 0 and abs(info["peak"]["azimuth_deg"] - 20.0) <= 2.0     # mirrored


@pytest.mark.parametrize("content,needle", [
    (b"", "empty"),
    (b"\x93NUMPY\x01\x00", "truncated"),
    (b"not an array at all" * 10, "not a valid .npy"),
])
def test_dsp_bad_file(content, needle, tmp_path, capsys):
    bad = tmp_path / "bad.npy"
    bad.write_bytes(content)
    out = tmp_path / "o.npz"
    rc = main(["dsp", str(bad), "--format", "img-music", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0
    assert len(err) == 1 and err[0].startswith("radarlabel: error:") and needle in err[0], err
    assert not out.exists()


def test_dsp_bad_array_and_paths(tmp_path, capsys):
    p = tmp_path / "real.npy"
    np.save(p, np.ones((1024, 32)))
    assert main(["dsp", str(p), "--format", "data-fft", "--out", str(tmp_path / "o.npz")]) != 0
    assert "real-valued" in capsys.readouterr().err
    assert main(["dsp", str(tmp_path / "missing.npy"), "--format", "data-fft",
                 "--out", str(tmp_path / "o.npz")]) != 0
    assert "not found" in capsys.readouterr().err
    good = tmp_path / "good.npy"
    np.save(good, np.zeros((1024, 32), np.complex64))
    assert main(["dsp", str(good), "--format", "data-fft", "--out", str(tmp_path / "no" / "o.npz")]) != 0
    assert "output folder does not exist" in capsys.readouterr().err
    assert main(["dsp", str(good), "--format", "img-fft", "--out", str(tmp_path / "o.npz"),
                 "--resolution", "0.3"]) != 0
    assert "does not divide" in capsys.readouterr().err


def test_console_script(adc_file, tmp_path):
    exe = os.path.join(os.path.dirname(sys.executable), "radarlabel")
    out = tmp_path / "o.npz"
    ok = subprocess.run([exe, "dsp", str(adc_file), "--format", "img-music", "--out", str(out), "--json"],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["shape"] == [160, 320]
    bad = tmp_path / "bad.npy"
    bad.write_bytes(b"")
    fail = subprocess.run([exe, "dsp", str(bad), "--format", "img-music", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert fail.returncode != 0
    assert len(fail.stderr.strip().splitlines()) == 1 and "empty" in fail.stderr


def test_cli_choices_are_the_models_lists():
    """radarlabel.options writes the choices out (importing db.models would slow --help down); they
    must stay the lists of db.models, radar.formats, review.export and detector.config."""
    assert [s.value for s in Split] == list(SPLITS)
    assert [s.value for s in Scene] == [*SCENES, "mixed"]
    assert [f.value for f in Format] == list(FORMATS)
    assert [f.value for f in ExportFormat] == list(EXPORT_FORMATS)
    assert {c.value for c in ConfigName} == set(PRESETS)


def test_help_does_not_import_the_heavy_modules():
    """Command modules defer their work's imports (radarlabel.lazy), so --help stays fast."""
    code = ("import sys; from radarlabel.cli import main; main(['--help']); "
            "print(sorted(m for m in ('numpy', 'torch', 'sqlalchemy', 'scipy', 'rerun', 'viser') if m in sys.modules))")
    got = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert got.stdout.strip().splitlines()[-1] == "[]", got.stdout + got.stderr
