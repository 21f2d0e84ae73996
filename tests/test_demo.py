"""``helixhost demo`` end to end (simulator + daemon subprocesses), and the report's measures."""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import trimesh
from PIL import Image

from conftest import PYTHON
from helixhost import report as R
from helixhost.machine import Machine


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_demo_prints_the_propeller_bit_identical(tmp_path):
    out = tmp_path / "demo-out"
    r = subprocess.run([PYTHON, "-m", "helixhost.cli", "demo", "--out", str(out), "--no-progress"],
                       capture_output=True, text=True, timeout=220, start_new_session=True)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    for key in ("revolutions", "lines_sent", "lines_fired", "underruns", "retransmits", "printed_identical",
                "iou", "duration_s", "time_scale"):
        assert key in rep, key
    mini = Machine.load("helix-mini")
    assert rep["printed_identical"] is True and rep["underruns"] == 0
    assert rep["lines_fired"] == rep["lines_sent"] == rep["revolutions"] * mini.lines_per_rev
    assert rep["iou"] > 0.75
    sliced = sorted((out / "sliced").glob("rev_*.png"))
    printed = sorted((out / "printed").glob("rev_*.png"))
    assert len(sliced) == len(printed) == rep["revolutions"]
    assert Image.open(out / "printed.png").size[0] >= 400
    m = trimesh.load(out / "model.stl", force="mesh")
    assert m.is_watertight and m.bounds[0][2] >= mini.z0_mm - 1e-6
    assert Machine.load(out / "machine.yaml").lines_per_rev == mini.lines_per_rev
    # nothing left running: the demo stops what it started
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(out) not in ps


def test_inside_voxels_agree_with_trimesh_contains():
    mesh = trimesh.creation.annulus(r_min=3.0, r_max=7.0, height=5.0)
    mesh.apply_translation([40.0, 2.0, 2.5])
    lo = np.floor(mesh.bounds[0] / 0.5).astype(np.int64) - 1
    shape = (np.ceil(mesh.bounds[1] / 0.5).astype(np.int64) - lo + 2)
    grid = R.inside_voxels(mesh, lo, shape, 0.5)
    idx = np.argwhere(np.ones(shape, bool))
    centres = (idx + lo + 0.5) * 0.5
    want = mesh.contains(centres).reshape(tuple(shape))
    assert grid.sum() > 0 and (grid == want).mean() > 0.995


def test_iou_and_compare_detect_differences(tmp_path):
    mini = Machine.load("helix-mini")
    L, N = mini.lines_per_rev, mini.num_nozzles
    for d in ("sliced", "printed"):
        (tmp_path / d).mkdir()
    img = np.full((N, L), 255, np.uint8)
    img[100:200, 1000:1500] = 0
    Image.fromarray(img, "L").save(tmp_path / "sliced" / "rev_00000.png")
    Image.fromarray(img, "L").save(tmp_path / "printed" / "rev_00000.png")
    assert R.compare_revolutions(tmp_path / "sliced", tmp_path / "printed")["identical"]
    img2 = img.copy()
    img2[150, 1200] = 255
    Image.fromarray(img2, "L").save(tmp_path / "printed" / "rev_00000.png")
    c = R.compare_revolutions(tmp_path / "sliced", tmp_path / "printed")
    assert not c["identical"] and c["differing"] == [0] and c["pixels_differing"] == 1
    drops = R.drop_positions(tmp_path / "printed", mini)
    assert len(drops) == 100 * 500 - 1
    r = np.hypot(drops[:, 0], drops[:, 1])
    j = N - 1 - np.arange(100, 200)
    assert r.min() >= mini.nozzle_radius_mm[j].min() - 1e-9 and r.max() <= mini.nozzle_radius_mm[j].max() + 1e-9
    with pytest.raises(R.ReportError, match="lines x"):
        Image.fromarray(img[:, :100], "L").save(tmp_path / "printed" / "rev_00001.png")
        R.drop_positions(tmp_path / "printed", mini)
