"""helixhost pack: parts packed into the annulus, checked by an independent mesh-distance oracle
(tests/mesh_distance.py), the job reader's own fit check, and ray casts for removability."""
from __future__ import annotations

import itertools
import threading

import numpy as np
import pytest
import trimesh

from helixhost.cli import main
from helixhost.machine import Machine
from helixhost.model import prepare
from helixhost.planning.pack import PackCancelled, PackError, PartSpec, pack, parse_part_arg, write_job

from mesh_distance import job_meshes, min_distance


@pytest.fixture(scope="module")
def shapes(tmp_path_factory):
    """Test parts made here (the project's tests must not depend on ../shared alone)."""
    d = tmp_path_factory.mktemp("shapes")
    box = trimesh.creation.box([30, 12, 8])
    ring = trimesh.creation.annulus(r_min=6, r_max=11, height=9, sections=48)
    rod = trimesh.creation.cylinder(radius=4, height=40, sections=32)      # stands up in its file
    out = {}
    for name, m in (("box", box), ("ring", ring), ("rod", rod)):
        p = d / f"{name}.stl"
        m.export(p)
        out[name] = str(p)
    return out


def check_build(job_path, machine, gap):
    """Independent checks of a written job: gap by true distance, inside the volume, removable."""
    meshes = job_meshes(job_path)
    prepare(str(job_path), machine)               # the job reader's exact fit check (raises when outside)
    worst = float("inf")
    for a, b in itertools.combinations(meshes, 2):
        worst = min(worst, min_distance(a, b, limit=gap + 5.0))
    assert worst >= gap - 1e-6, f"two parts are only {worst:.4f} mm apart (gap {gap} mm)"
    # removable in reverse packing order, each straight up: nothing packed earlier lies above a later part
    for k in range(1, len(meshes)):
        below = trimesh.util.concatenate(meshes[:k])
        pts, _ = trimesh.sample.sample_surface(meshes[k], 400, seed=k)
        pts = np.vstack([pts, meshes[k].vertices]) + [0, 0, 1e-4]
        hit = below.ray.intersects_any(pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1)))
        assert not hit.any(), f"part {k + 1} is under a part packed before it: it cannot be lifted out"
    return meshes, worst


@pytest.mark.parametrize("rotate", ["none", "z", "free"])
def test_pack_keeps_gap_fits_and_is_removable(tmp_path, shapes, rotate):
    m = Machine.load("helix-mini")
    specs = [PartSpec("builtin:propeller", copies=5), PartSpec(shapes["box"], copies=4),
             PartSpec(shapes["ring"], copies=4), PartSpec(shapes["rod"], copies=3)]
    res = pack(specs, m, gap_mm=2.5, rotate=rotate)
    assert not res.unplaced and len(res.placements) == 16
    job = write_job(res, tmp_path / "job.yaml")
    meshes, worst = check_build(job, m, 2.5)
    # the job file reproduces the packer's own placement (what was checked is what gets printed)
    for pl, mesh in zip(res.placements, meshes):
        assert np.allclose(pl.mesh.bounds, mesh.bounds, atol=1e-4)
        assert abs(mesh.volume - pl.volume_mm3) < 1e-6 * pl.volume_mm3 + 1e-6
    assert res.height_mm >= res.lower_bound_mm
    if rotate == "free":                          # the 40 mm rod lies down: the build is lower than it
        assert res.height_mm < 40.0
    else:
        assert res.height_mm >= 40.0


def test_pack_stacks_when_the_floor_is_full(tmp_path):
    m = Machine.load("helix-mini")
    # 8 fill the floor (6 fit one layer): 2 layers prove the stacking as 24 did, with 28 pairs to check, not 276
    res = pack([PartSpec("builtin:propeller", copies=8)], m, gap_mm=2.0, rotate="z")
    assert not res.unplaced
    zs = sorted({round(p.translate_mm[2], 3) for p in res.placements})
    assert len(zs) >= 2, "8 propellers do not fit one layer of helix-mini; some must be stacked"
    check_build(write_job(res, tmp_path / "job.yaml"), m, 2.0)


def test_too_big_names_the_parts_that_did_not_fit(tmp_path, capsys):
    out = tmp_path / "big.yaml"
    rc = main(["pack", "builtin:propeller:70", "--machine", "helix-mini", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists()
    assert "do not fit helix-mini" in err and "builtin:propeller copy 70" in err and "--partial" in err
    rc = main(["pack", "builtin:propeller:70", "--machine", "helix-mini", "--partial", "--out", str(out)])
    assert rc == 0 and out.exists() and out.with_suffix(".png").exists()
    text = out.read_text()
    assert "# did not fit: " in text and "builtin:propeller copy 70" in text
    placed = text.count("- file: builtin:propeller")
    assert 40 <= placed < 70


def test_cli_writes_a_job_that_slice_reads(tmp_path, shapes, capsys):
    out = tmp_path / "j.yaml"
    rc = main(["pack", f"{shapes['box']}:3", "builtin:propeller", "--machine", "helix-mini", "--gap", "2",
               "--rotate", "free", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert "packed 4 parts" in capsys.readouterr().out
    pm = prepare(str(out), "helix-mini")
    assert len(pm.parts) == 4
    rc = main(["slice", str(out), "--machine", "helix-mini", "--revs", "0:2", "--disk-size", "0",
               "--out", str(tmp_path / "sl")])
    assert rc == 0 and (tmp_path / "sl" / "rev_00000.png").exists()


def test_bad_arguments_are_named(tmp_path, capsys):
    assert main(["pack", "nothere.stl", "--machine", "helix-mini", "--out", str(tmp_path / "a.yaml")]) == 2
    assert "nothere.stl" in capsys.readouterr().err
    assert main(["pack", "builtin:propeller", "--gap", "-1", "--out", str(tmp_path / "a.yaml")]) == 2
    assert "gap -1" in capsys.readouterr().err
    # a gap wider than the annulus (helix-mini: 20..80 mm) is named at once, not a MemoryError in the dilation
    assert main(["pack", "builtin:propeller", "--machine", "helix-mini", "--gap", "100",
                 "--out", str(tmp_path / "a.yaml")]) == 2
    err = capsys.readouterr().err
    assert "gap 100 mm" in err and "annulus" in err and not (tmp_path / "a.yaml").exists()
    assert main(["pack", "builtin:propeller", "--out", str(tmp_path / "a.png")]) == 2
    assert "must end in .yaml" in capsys.readouterr().err
    assert parse_part_arg("builtin:propeller:3") == PartSpec("builtin:propeller", "mm", 3)
    assert parse_part_arg("a.stl:2:inch") == PartSpec("a.stl", "inch", 2)
    assert parse_part_arg("builtin:propeller") == PartSpec("builtin:propeller", "mm", 1)
    with pytest.raises(PackError, match="out of range"):
        parse_part_arg("a.stl:0")


def test_cancel_stops_cleanly():
    ev = threading.Event()

    def progress(done, total, label):
        if done == 2:
            ev.set()
    with pytest.raises(PackCancelled):
        pack([PartSpec("builtin:propeller", copies=6)], "helix-mini", progress=progress, cancel=ev)


def test_corpus_parts_into_helix_ref(tmp_path, shared_models):
    m = Machine.load("helix-ref")
    specs = [PartSpec(str(shared_models / "torus.STL"), "inch", 4),
             PartSpec(str(shared_models / "idler_riser.STL"), "inch", 4),
             PartSpec(str(shared_models / "20mm-xyz-cube.stl"), "mm", 4),
             PartSpec(str(shared_models / "featuretype.STL"), "inch", 3),
             PartSpec(str(shared_models / "cylinder.stl"), "inch", 3)]
    res = pack(specs, m, gap_mm=3.0, rotate="free")
    assert not res.unplaced
    _, worst = check_build(write_job(res, tmp_path / "job.yaml"), m, 3.0)
    assert res.height_mm < 60        # the 203 mm cylinders lie down


def test_the_distance_oracle_itself():
    a = trimesh.creation.box([10, 10, 10])
    b = trimesh.creation.box([10, 10, 10])
    b.apply_translation([13.0, 0, 0])                         # faces 3 mm apart
    assert min_distance(a, b, 5.0) == pytest.approx(3.0, abs=1e-9)
    c = trimesh.creation.box([10, 10, 10])
    c.apply_translation([12.0, 12.0, 0])                      # edges sqrt(2*2^2) apart, no vertex-face pair
    c.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 4, [0, 0, 1], [12, 12, 0]))
    d_exact = float(np.hypot(12, 12) - 5 * np.sqrt(2) - 5 * np.sqrt(2) * 0) - 5.0
    assert min_distance(a, c, 10.0) == pytest.approx(d_exact, abs=1e-9)
    e = trimesh.creation.box([10, 10, 10])
    e.apply_translation([8.0, 3.0, 2.0])                      # overlapping
    assert min_distance(a, e, 5.0) == 0.0
    f = trimesh.creation.box([2, 2, 2])                       # nested inside a
    assert min_distance(a, f, 5.0) == 0.0


def test_ctrl_c_cancels_cleanly(tmp_path, procs):
    import signal
    import subprocess
    import time
    from conftest import PYTHON
    out = tmp_path / "c.yaml"
    # 150 parts on helix-ref: about 25 s of packing (this VM, busy), so a Ctrl-C sent when the bar shows lands
    # mid-pack even when this test's process is starved for seconds (CI, load 9: 60 parts on helix-mini, 3.5 s,
    # had packed to the end and exited 2 before the signal could be told from a lost one)
    p = procs.start([PYTHON, "-m", "helixhost.cli", "pack", "builtin:propeller:150", "--machine", "helix-ref",
                     "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    buf = b""
    t_end = time.monotonic() + 120
    while b"packing:" not in buf and time.monotonic() < t_end and p.poll() is None:
        buf += p.stderr.read1(4096)          # the progress bar is up: packing has started
    p.send_signal(signal.SIGINT)
    rest_out, rest_err = p.communicate(timeout=60)
    err = (buf + rest_err).decode()
    assert p.returncode == 130, err
    assert "cancelled; nothing written" in err and "Traceback" not in err
    assert "150/150" not in err, err[-500:]          # it stopped mid-pack, not after the last part
    assert not out.exists() and not out.with_suffix(".png").exists()
