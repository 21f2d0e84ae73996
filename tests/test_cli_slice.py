"""``helixhost slice`` and ``helixhost preview`` end to end on helix-mini."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import trimesh
from PIL import Image

from helixhost.cli import main
from helixhost.machine import Machine

pytest.importorskip("helixhost.slicer")


def run_cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "helixhost.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)


def test_slice_builtin_propeller_subprocess(tmp_path):
    out = tmp_path / "imgs"
    r = run_cli("slice", "builtin:propeller", "--machine", "helix-mini", "--out", out, "--revs", "14:17",
                "--disk-size", "256")
    assert r.returncode == 0, r.stderr
    mini = Machine.load("helix-mini")
    files = sorted(p.name for p in out.iterdir())
    assert files == [f"rev_{n:05d}{s}.png" for n in (14, 15, 16) for s in ("", "_disk")]
    im = Image.open(out / "rev_00015.png")
    assert im.mode == "1" and im.size == (mini.lines_per_rev, mini.num_nozzles)
    a = ~np.array(im)                                  # True = binder, (N, L)
    assert 0 < a.sum() < a.size // 4
    # the hub at radius ~50 mm is printed on every revolution: rows of nozzles near 50 mm are black
    rows = mini.num_nozzles - 1 - np.flatnonzero(np.abs(mini.nozzle_radius_mm - 50.16 - 6.5) < 0.5)
    assert a[rows].any()
    assert "revolutions 0..29" in r.stdout and "wrote 14..16 (3)" in r.stdout
    assert "no repairs needed" in r.stdout and "ms/rev" in r.stdout


def test_slice_matches_slicer(tmp_path):
    from helixhost.builtin import propeller
    from helixhost.slicer import HelixSlicer
    assert main(["slice", "builtin:propeller", "--out", str(tmp_path), "--revs", "20", "--disk-size", "0"]) == 0
    mini = Machine.load("helix-mini")
    cov = HelixSlicer(propeller(mini), mini).coverage(20)
    a = ~np.array(Image.open(tmp_path / "rev_00020.png"))
    assert np.array_equal(a[::-1].T, cov)
    assert not (tmp_path / "rev_00020_disk.png").exists()


def test_slice_repaired_mesh_reports(tmp_path, capsys):
    b = trimesh.creation.box(extents=(8, 8, 2))
    b.invert()
    p = tmp_path / "flipped.stl"
    b.export(str(p))
    assert main(["slice", str(p), "--out", str(tmp_path / "o"), "--disk-size", "64"]) == 0
    out = capsys.readouterr().out
    assert "inverted 1 inside-out bodies" in out
    assert len(list((tmp_path / "o").glob("rev_*_disk.png"))) == 5        # 2 mm / 0.4 mm


def test_slice_job_file(tmp_path):
    import yaml
    job = {"name": "two", "parts": [{"file": "builtin:propeller", "translate_mm": [50.16, 0, 0], "copies": 2}]}
    p = tmp_path / "job.yaml"
    p.write_text(yaml.safe_dump(job))
    assert main(["slice", str(p), "--out", str(tmp_path / "o"), "--revs", "5:6", "--disk-size", "128"]) == 0
    a = ~np.array(Image.open(tmp_path / "o" / "rev_00005.png"))
    L = a.shape[1]
    # two copies 180 deg apart: material in both halves of the revolution
    assert a[:, : L // 4].any() or a[:, 3 * L // 4:].any()
    assert a[:, L // 4: 3 * L // 4].any()


@pytest.mark.parametrize("args,needle", [
    (["slice", "nope.stl", "--out", "{tmp}"], "file not found"),
    (["slice", "builtin:teapot", "--out", "{tmp}"], "unknown built-in model"),
    (["slice", "builtin:propeller", "--machine", "helix-giant", "--out", "{tmp}"], "no machine profile"),
    (["slice", "builtin:propeller", "--out", "{tmp}", "--revs", "x:y"], "--revs"),
    (["slice", "builtin:propeller", "--out", "{tmp}", "--revs", "500:600"], "holds no material"),
    (["slice", "{tmp}/empty.stl", "--out", "{tmp}"], "empty"),
    (["slice", "{tmp}/wide.stl", "--out", "{tmp}"], "beyond the outermost nozzle"),
    (["slice", "{tmp}/wide.stl", "--units", "parsec", "--out", "{tmp}"], "unknown units"),
    (["preview", "builtin:propeller", "--out", "{tmp}/x.jpg"], "must end in .png"),
])
def test_bad_input_one_line_error(tmp_path, capsys, args, needle):
    (tmp_path / "empty.stl").write_bytes(b"")
    trimesh.creation.box(extents=(90, 5, 5)).export(str(tmp_path / "wide.stl"))
    argv = [a.replace("{tmp}", str(tmp_path)) for a in args]
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc != 0
    assert needle in err and "Traceback" not in err
    assert len(err.splitlines()) == 1


def test_bad_input_subprocess_no_traceback(tmp_path):
    r = run_cli("slice", tmp_path / "missing.stl", "--out", tmp_path)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "missing.stl: file not found" in r.stderr


def test_preview_builtin(tmp_path):
    out = tmp_path / "p.png"
    r = run_cli("preview", "builtin:propeller", "--machine", "helix-mini", "--out", out, "--size", "640x480")
    assert r.returncode == 0, r.stderr
    im = Image.open(out)
    assert im.size == (640, 480) and im.mode == "RGB"
    a = np.asarray(im).astype(int)
    assert (np.abs(a[..., 0] - a[..., 2]) > 40).sum() > 5000         # the coloured slices
    assert "revolutions 0..29" in r.stdout
