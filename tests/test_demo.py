"""``helixhost demo`` end to end (simulator + daemon subprocesses), and the report's measures."""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import trimesh
from PIL import Image

from conftest import PYTHON
from driver_record import assert_fired_exactly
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
    # the figure BENCHMARKS.md states (0.981; the any-drop rule 0.845): the demo is deterministic, so a
    # change beyond this band is a change of the product (or of the measure) and BENCHMARKS must follow
    assert rep["iou"] == pytest.approx(0.981, abs=0.005), rep["iou_detail"]
    assert rep["iou_detail"]["iou_any_drop_vs_centre"] == pytest.approx(0.845, abs=0.01), rep["iou_detail"]
    sliced = sorted((out / "sliced").glob("rev_*.png"))
    printed = sorted((out / "printed").glob("rev_*.png"))
    assert len(sliced) == len(printed) == rep["revolutions"]
    # the simulated driver's own count (driver.json, written by it as the demo stops it): every line of the
    # job's revolutions fired exactly once, none twice
    n0 = int(sliced[0].stem.split("_")[1])
    L = mini.lines_per_rev
    assert_fired_exactly(out / "driver.json", n0 * L, (n0 + rep["revolutions"]) * L - 1, job_id=rep["job_id"])
    # the steps' wall seconds (the README's first command's budget, BENCHMARKS.md)
    assert list(rep["phases_s"]) == ["model", "sim_start", "daemon_start", "upload", "job_start", "print", "stop",
                                     "compare", "iou", "picture"], rep["phases_s"]
    assert sum(rep["phases_s"].values()) == pytest.approx(rep["total_s"], abs=0.2)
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

    def both():          # the one-pass comparison the demo uses answers as the two functions do
        c, fired = R.compare_and_fired(tmp_path / "sliced", tmp_path / "printed", mini)
        assert c == R.compare_revolutions(tmp_path / "sliced", tmp_path / "printed")
        want = R.fired_drops(tmp_path / "printed", mini)
        assert all(np.array_equal(a, b) for a, b in zip(fired, want))
        return c
    assert both()["identical"]
    # the same pixels written with other settings (other bytes): still identical, pixel for pixel
    Image.fromarray(img, "L").save(tmp_path / "printed" / "rev_00000.png", compress_level=9)
    assert both()["identical"]
    img2 = img.copy()
    img2[150, 1200] = 255
    Image.fromarray(img2, "L").save(tmp_path / "printed" / "rev_00000.png")
    c = R.compare_revolutions(tmp_path / "sliced", tmp_path / "printed")
    assert not c["identical"] and c["differing"] == [0] and c["pixels_differing"] == 1
    assert both() == c
    Image.fromarray(img, "L").save(tmp_path / "printed" / "rev_00001.png")        # a revolution never sliced
    assert both()["extra"] == [1]
    (tmp_path / "printed" / "rev_00001.png").unlink()
    drops = R.drop_positions(tmp_path / "printed", mini)
    assert len(drops) == 100 * 500 - 1
    r = np.hypot(drops[:, 0], drops[:, 1])
    j = N - 1 - np.arange(100, 200)
    assert r.min() >= mini.nozzle_radius_mm[j].min() - 1e-9 and r.max() <= mini.nozzle_radius_mm[j].max() + 1e-9
    with pytest.raises(R.ReportError, match="lines x"):
        Image.fromarray(img[:, :100], "L").save(tmp_path / "printed" / "rev_00001.png")
        R.drop_positions(tmp_path / "printed", mini)


@pytest.fixture(scope="module")
def box_print():
    """A perfect print of a 6 x 6 x 4 mm box at r = 50 mm on helix-mini (its faces off the 0.5 mm voxel grid):
    (machine, mesh, {revolution: (nozzles, absolute lines) fired})."""
    from helixhost.datapath import planner_for
    from helixhost.slicer import HelixSlicer
    mini = Machine.load("helix-mini")
    mesh = trimesh.creation.box(extents=(6.0, 6.0, 4.0))
    mesh.apply_translation([50.13, 0.13, 2.13 + mini.z0_mm])
    sl = HelixSlicer(mesh, mini)
    planner = planner_for(mini)
    by_rev = {}
    for n in sl.revolutions:
        k, j = np.nonzero(planner.firing(sl, n))
        if len(k):
            by_rev[n] = (j.astype(np.int64), n * mini.lines_per_rev + k.astype(np.int64))
    return mini, mesh, by_rev


def _cat(parts):
    parts = list(parts)
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def test_iou_of_a_perfect_box_print_is_near_one_and_says_how(box_print):
    mini, mesh, by_rev = box_print
    r = R.volume_iou(_cat(by_rev.values()), mesh, mini, 0.5)
    assert r["iou"] > 0.95, r
    assert "sub-sample" in r["method"] and "cell of a fired drop" in r["method"]
    assert r["subsamples"] == 27 and r["model_voxels"] > 0.9 * (6 * 6 * 4) / 0.5 ** 3
    # the earlier, lopsided figure is kept and is lower on the same print
    assert r["iou_any_drop_vs_centre"] < r["iou"]


def test_iou_drops_for_missing_revolutions_and_for_drops_outside(box_print):
    mini, mesh, by_rev = box_print
    base = R.volume_iou(_cat(by_rev.values()), mesh, mini, 0.5)
    full = base["iou"]
    revs = sorted(by_rev)
    kept = [by_rev[n] for i, n in enumerate(revs) if i % 4 != 3]          # a quarter of the revolutions lost
    missing = R.volume_iou(_cat(kept), mesh, mini, 0.5)["iou"]
    assert missing < full - 0.1, (missing, full)
    # the same drops again, plus a copy of the part's first layers 10 mm further out: outside the model
    j, t = _cat(by_rev.values())
    pitches = int(round(10.0 / mini.heads[1].pitch_mm))
    low = (t < revs[0] * mini.lines_per_rev + 3 * mini.lines_per_rev) & (j + pitches < mini.num_nozzles)
    extra = R.volume_iou((np.concatenate([j, j[low] + pitches]), np.concatenate([t, t[low]])), mesh, mini, 0.5)
    assert extra["iou"] < full - 0.05 and extra["printed_voxels"] > base["printed_voxels"] + 300 and extra["intersection"] > 0


def test_iou_refuses_voxels_thinner_than_a_layer(box_print):
    mini, mesh, by_rev = box_print
    with pytest.raises(R.ReportError, match="layer pitch"):
        R.volume_iou(_cat(by_rev.values()), mesh, mini, 0.5, voxel_z_mm=0.3)
