"""helixhost.model on tiny meshes made here: formats, units, repairs, refusals, jobs, placement."""
from __future__ import annotations

import math
import struct
import warnings

import numpy as np
import pytest
import trimesh
import yaml

from helixhost.config import ConfigError
from helixhost.machine import Machine
from helixhost.model import (Job, MeshError, MeshWarning, PlacementError, load_mesh, prepare,
                             xy_radius_range)


@pytest.fixture(scope="module")
def mini():
    return Machine.load("helix-mini")


def box(extents=(10, 10, 10)):
    return trimesh.creation.box(extents=extents)


def write(mesh, path, **kw):
    mesh.export(str(path), **kw)
    return path


# -- formats --------------------------------------------------------------------------------
@pytest.mark.parametrize("ext,kw", [("stl", {}), ("stl", {"file_type": "stl_ascii"}), ("obj", {}),
                                    ("ply", {}), ("3mf", {})])
def test_formats_load_closed_and_same_volume(tmp_path, ext, kw):
    if ext == "3mf":
        pytest.importorskip("lxml", reason="trimesh reads and writes 3MF through lxml")
    m = trimesh.creation.icosphere(subdivisions=2, radius=7.0)
    p = write(m, tmp_path / f"s.{ext}", **kw)
    lm = load_mesh(p)
    assert lm.mesh.is_watertight and lm.mesh.is_winding_consistent
    assert lm.mesh.volume == pytest.approx(m.volume, rel=1e-5)
    assert lm.report.faces_out == len(m.faces)
    assert not lm.report.repaired


def test_3mf_without_lxml_says_what_to_install(tmp_path):
    # a controller PC without lxml, whatever this machine has installed: a fresh interpreter where
    # "import lxml" fails (None in sys.modules) before trimesh is imported
    import subprocess
    import sys
    import zipfile
    p = tmp_path / "m.3mf"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("3D/3dmodel.model", "<model/>")
    code = ("import sys; sys.modules['lxml'] = None; sys.modules['lxml.etree'] = None\n"
            "from helixhost.model import load_mesh, MeshError\n"
            "try:\n    load_mesh(sys.argv[1])\nexcept MeshError as e:\n    print(e)\n    sys.exit(3)\n")
    r = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stdout + r.stderr
    assert "pip install lxml" in r.stdout and str(p) in r.stdout


def test_ascii_stl_is_ascii_and_loads(tmp_path):
    p = write(box(), tmp_path / "a.stl", file_type="stl_ascii")
    assert p.read_bytes().startswith(b"solid")
    mesh, report = load_mesh(p)
    assert mesh.volume == pytest.approx(1000.0)


# -- bad files --------------------------------------------------------------------------------
def test_missing_file(tmp_path):
    with pytest.raises(MeshError, match="not found") as e:
        load_mesh(tmp_path / "nope.stl")
    assert "nope.stl" in str(e.value)


def test_empty_file(tmp_path):
    p = tmp_path / "e.stl"
    p.write_bytes(b"")
    with pytest.raises(MeshError, match="empty") as e:
        load_mesh(p)
    assert str(p) in str(e.value)


def test_binary_stl_with_zero_faces(tmp_path):
    p = tmp_path / "z.stl"
    p.write_bytes(b"\0" * 80 + struct.pack("<I", 0))
    with pytest.raises(MeshError, match="no triangles"):
        load_mesh(p)


def test_truncated_binary_stl(tmp_path):
    full = write(box(), tmp_path / "full.stl").read_bytes()
    n = struct.unpack("<I", full[80:84])[0]
    p = tmp_path / "cut.stl"
    p.write_bytes(full[: 84 + 50 * (n - 3) + 17])
    with pytest.raises(MeshError, match="truncated") as e:
        load_mesh(p)
    msg = str(e.value)
    assert str(p) in msg and f"{n} triangles" in msg and f"only {n - 3}" in msg


def test_not_a_mesh(tmp_path):
    p = tmp_path / "junk.stl"
    p.write_bytes(b"this is a shopping list, not a mesh\n" * 20)
    with pytest.raises(MeshError) as e:
        load_mesh(p)
    assert str(p) in str(e.value)
    q = tmp_path / "notes.txt"
    q.write_text("hello")
    with pytest.raises(MeshError, match="unsupported file type"):
        load_mesh(q)


def test_folder_is_refused(tmp_path):
    with pytest.raises(MeshError, match="folder"):
        load_mesh(tmp_path)


# -- units ------------------------------------------------------------------------------------
@pytest.mark.parametrize("units,factor", [("mm", 1.0), ("cm", 10.0), ("m", 1000.0), ("inch", 25.4)])
def test_units_scale_to_mm(tmp_path, units, factor):
    p = write(box((0.8, 0.4, 0.2)), tmp_path / "b.stl")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshWarning)
        lm = load_mesh(p, units=units)
    assert np.allclose(lm.mesh.extents, np.array([0.8, 0.4, 0.2]) * factor)
    assert lm.report.scale == factor


def test_inch_model_read_as_mm_warns_with_the_fix(tmp_path, caplog):
    p = write(box((1.0, 0.5, 0.25)), tmp_path / "inchy.stl")       # a 1 x 0.5 x 0.25 inch block
    with pytest.warns(MeshWarning, match="units='inch'"):
        lm = load_mesh(p)
    assert lm.report.warnings and "inch" in lm.report.warnings[0]
    assert any("probably" in r.getMessage() for r in caplog.records)
    with warnings.catch_warnings():
        warnings.simplefilter("error", MeshWarning)                 # the right units: no warning
        ok = load_mesh(p, units="inch")
    assert ok.report.warnings == []
    assert ok.mesh.extents[0] == pytest.approx(25.4)


def test_huge_model_warns(tmp_path):
    p = write(box((40, 40, 40)), tmp_path / "big.stl")
    with pytest.warns(MeshWarning, match="larger than any machine"):
        lm = load_mesh(p, units="m")
    assert "units='mm'" in lm.report.warnings[0]


def test_unknown_units(tmp_path):
    p = write(box(), tmp_path / "b.stl")
    with pytest.raises(MeshError, match="unknown units 'furlong'"):
        load_mesh(p, units="furlong")


# -- repairs ----------------------------------------------------------------------------------
def test_flipped_winding_box_is_inverted(tmp_path):
    b = box()
    b.invert()
    assert b.volume < 0
    lm = load_mesh(write(b, tmp_path / "flip.stl"))
    assert lm.mesh.volume == pytest.approx(1000.0)
    assert lm.report.inverted_bodies == 1


def test_inconsistent_winding_is_fixed(tmp_path):
    s = trimesh.creation.icosphere(subdivisions=2, radius=5)
    f = s.faces.copy()
    f[::7] = f[::7, ::-1]                                              # flip every 7th face
    bad = trimesh.Trimesh(s.vertices, f, process=False)
    assert not bad.is_winding_consistent
    lm = load_mesh(write(bad, tmp_path / "mixed.stl"))
    assert lm.mesh.is_winding_consistent and lm.mesh.volume == pytest.approx(s.volume, rel=1e-6)
    assert lm.report.fixed_winding_faces > 0


def test_nan_vertices_removed_and_hole_filled(tmp_path):
    s = trimesh.creation.icosphere(subdivisions=3, radius=10)
    v = s.vertices.copy()
    v[0] = np.nan                                                      # a vertex shared by 5 faces
    p = tmp_path / "nan.ply"
    trimesh.Trimesh(v, s.faces, process=False).export(str(p))
    lm = load_mesh(p)
    assert lm.report.removed_nan_faces == 5
    assert lm.report.filled_holes == 1
    assert lm.mesh.is_watertight and np.isfinite(lm.mesh.vertices).all()
    assert lm.mesh.volume == pytest.approx(s.volume, rel=0.01)


def test_all_nan_is_refused(tmp_path):
    v = np.full((3, 3), np.nan)
    p = tmp_path / "allnan.ply"
    trimesh.Trimesh(v, [[0, 1, 2]], process=False).export(str(p))
    with pytest.raises(MeshError, match="NaN"):
        load_mesh(p)


def test_degenerate_and_duplicate_faces_removed(tmp_path):
    b = box()
    v = np.vstack([b.vertices, [[0, 0, 0]]])
    f = np.vstack([b.faces, b.faces[:2], [[0, 0, 1]]])                 # 2 duplicates, 1 collapsed
    lm = load_mesh(write(trimesh.Trimesh(v, f, process=False), tmp_path / "dd.ply"))
    assert lm.report.removed_duplicate_faces == 2
    assert lm.report.removed_degenerate_faces == 1
    assert len(lm.mesh.faces) == 12 and lm.mesh.is_watertight


def test_open_box_is_refused_with_counts(tmp_path):
    b = box()
    keep = np.abs(b.face_normals[:, 2] - 1.0) > 1e-9                    # the whole top side missing
    assert keep.sum() == 10
    opened = trimesh.Trimesh(b.vertices, b.faces[keep], process=False)
    with pytest.raises(MeshError) as e:
        load_mesh(write(opened, tmp_path / "open.stl"))
    msg = str(e.value)
    assert "4 open edges remain after repair in 1 bodies" in msg and "open.stl" in msg
    assert "closed surface" in msg


def test_stray_fragment_dropped(tmp_path):
    big = trimesh.creation.icosphere(subdivisions=3, radius=10)
    frag = trimesh.Trimesh([[30, 0, 0], [31, 0, 0], [30, 1, 0]], [[0, 1, 2]])
    both = trimesh.util.concatenate([big, frag])
    lm = load_mesh(write(both, tmp_path / "frag.stl"))
    assert lm.report.dropped_fragments == 1 and lm.report.dropped_fragment_faces == 1
    assert len(lm.mesh.faces) == len(big.faces)
    assert "dropped 1 stray open fragments" in str(lm.report)


def test_soup_is_refused(tmp_path):
    rng = np.random.default_rng(1)
    tris = rng.random((30, 3, 3))
    soup = trimesh.Trimesh(tris.reshape(-1, 3), np.arange(90).reshape(-1, 3), process=False)
    with pytest.raises(MeshError, match="soup"):
        load_mesh(write(soup, tmp_path / "soup.stl"))


# -- placement --------------------------------------------------------------------------------
def test_bare_file_placed_mid_annulus_bottom_at_z0(tmp_path, mini):
    p = write(box((10, 6, 4)).apply_translation([-100, 7, 33]), tmp_path / "b.stl")
    pm = prepare(p, mini)
    b = pm.mesh.bounds
    r_mid = 0.5 * (mini.r_min_mm + mini.r_max_mm)
    assert 0.5 * (b[0, 0] + b[1, 0]) == pytest.approx(r_mid)
    assert 0.5 * (b[0, 1] + b[1, 1]) == pytest.approx(0.0, abs=1e-9)
    assert b[0, 2] == pytest.approx(mini.z0_mm)
    assert len(pm.parts) == 1 and pm.parts[0].r_max_mm == pytest.approx(math.hypot(r_mid + 5, 3))


def test_trimesh_is_not_moved(mini):
    m = box((4, 4, 4)).apply_translation([0, 40, 2])
    pm = prepare(m, mini)
    assert np.allclose(pm.mesh.bounds, m.bounds)


def test_radius_range_exact_when_axis_pierces(mini):
    m = box((10, 10, 1))                                  # around the axis
    assert xy_radius_range(m)[0] == 0.0
    with pytest.raises(PlacementError, match="within 0.0 mm of the axis"):
        prepare(m, mini)
    # a triangle whose edge passes closer to the axis than any of its vertices
    t = trimesh.Trimesh([[30, -30, 0], [30, 30, 0], [40, 0, 1]], [[0, 1, 2]])
    assert xy_radius_range(t)[0] == pytest.approx(30.0)


def test_too_big_part_says_by_how_much(tmp_path, mini):
    p = write(box((70, 10, 10)), tmp_path / "wide.stl")
    with pytest.raises(PlacementError) as e:
        prepare(p, mini)
    msg = str(e.value)
    r_mid = 0.5 * (mini.r_min_mm + mini.r_max_mm)
    over = math.hypot(r_mid + 35, 5) - mini.r_max_mm
    assert "part 1 (wide.stl)" in msg and f"{over:.1f} mm beyond the outermost nozzle" in msg
    assert f"{mini.r_max_mm:.1f} mm" in msg


def test_too_tall_part(tmp_path, mini):
    p = write(box((5, 5, mini.build_height_mm + 3)), tmp_path / "tall.stl")
    with pytest.raises(PlacementError, match=r"3\.0 mm above the top of the build volume"):
        prepare(p, mini)


# -- jobs -------------------------------------------------------------------------------------
def job_file(tmp_path, parts, **top):
    d = {"name": "test job", "parts": parts, **top}
    p = tmp_path / "job.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


def test_job_with_copies_placed_around_axis(tmp_path, mini):
    write(box((6, 6, 5)), tmp_path / "cube.stl")
    p = job_file(tmp_path, [{"file": "cube.stl", "translate_mm": [50, 0, 0], "copies": 4}])
    pm = prepare(p, mini)
    assert pm.name == "test job" and len(pm.parts) == 4
    assert [pp.label for pp in pm.parts] == [f"cube.stl copy {i}" for i in range(1, 5)]
    assert pm.mesh.volume == pytest.approx(4 * 180.0)
    centres = np.array([m.centroid for m in pm.mesh.split()])
    ang = np.sort(np.degrees(np.arctan2(centres[:, 1], centres[:, 0])) % 360)
    assert np.allclose(ang, [0, 90, 180, 270], atol=1e-6)
    assert np.allclose(np.hypot(centres[:, 0], centres[:, 1]), 50.0)


def test_job_copy_pitch_rotation_units_and_two_parts(tmp_path, mini):
    write(box((1.0, 0.2, 0.2)), tmp_path / "bar_inch.stl")
    write(box((4, 4, 4)), tmp_path / "c.stl")
    p = job_file(tmp_path, [
        {"file": "bar_inch.stl", "units": "inch", "rotate_deg": [0, 0, 90], "translate_mm": [60, 0, 1.5],
         "copies": 2, "copy_pitch_deg": 30},
        {"file": "c.stl"},
    ], machine="helix-mini")
    job = Job.load(p)
    assert job.machine == "helix-mini" and job.parts[0].units == "inch" and job.parts[1].copies == 1
    pm = prepare(job, mini)
    assert len(pm.parts) == 3
    first = pm.parts[0]
    # rotated 90 deg about its own centre: the 25.4 mm bar now runs along y, centred at x = 60
    assert first.r_min_mm == pytest.approx(60 - 2.54, abs=1e-6)
    assert first.z_min_mm == pytest.approx(1.5, abs=1e-5)
    second = pm.mesh.split()
    assert len(second) == 3


def test_job_copy_out_of_annulus_names_the_copy(tmp_path, mini):
    write(box((6, 6, 5)), tmp_path / "cube.stl")
    write(box((4, 4, 4)), tmp_path / "ok.stl")
    # copy 3 of part 2 is turned by 2*100 deg; translation keeps it fine, so break it with z
    p = job_file(tmp_path, [{"file": "ok.stl"},
                            {"file": "cube.stl", "translate_mm": [78, 0, 0], "copies": 3}])
    with pytest.raises(PlacementError) as e:
        prepare(p, mini)
    msg = str(e.value)
    over = math.hypot(81, 3) - mini.r_max_mm
    for c in (1, 2, 3):
        assert f"part {c + 1} (cube.stl copy {c})" in msg
    assert f"{over:.1f} mm beyond the outermost nozzle at {mini.r_max_mm:.1f} mm" in msg
    assert "part 1 " not in msg


def test_job_unknown_key_rejected(tmp_path):
    write(box(), tmp_path / "c.stl")
    p = job_file(tmp_path, [{"file": "c.stl", "translate": [1, 2, 3]}])
    with pytest.raises(ConfigError, match="unknown key.*'translate'") as e:
        Job.load(p)
    assert "parts[0]" in str(e.value)


def test_job_bad_values(tmp_path):
    with pytest.raises(ConfigError, match="copies"):
        Job.from_dict({"parts": [{"file": "x.stl", "copies": 0}]}, tmp_path)
    with pytest.raises(ConfigError, match="translate_mm"):
        Job.from_dict({"parts": [{"file": "x.stl", "translate_mm": [1, 2]}]}, tmp_path)
    with pytest.raises(ConfigError, match="units"):
        Job.from_dict({"parts": [{"file": "x.stl", "units": "parsec"}]}, tmp_path)
    with pytest.raises(ConfigError, match="parts"):
        Job.from_dict({"name": "no parts"}, tmp_path)


def test_job_missing_part_file(tmp_path, mini):
    p = job_file(tmp_path, [{"file": "gone.stl"}])
    with pytest.raises(MeshError, match="gone.stl: file not found"):
        prepare(p, mini)


def test_example_job_in_config_loads():
    from pathlib import Path
    import helixhost
    ex = Path(helixhost.__file__).resolve().parents[1] / "config" / "jobs" / "example.yaml"
    job = Job.load(ex)
    assert job.parts and all(pp.file.exists() or str(pp.file).startswith('builtin:') for pp in job.parts)
    pm = prepare(job, Machine.load(job.machine or "helix-mini"))
    assert pm.mesh.is_watertight and len(pm.parts) == 4 and len(pm.mesh.split()) == 4
