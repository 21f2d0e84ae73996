"""helixhost.model on the shared real-world corpus (skipped where ../shared/models is absent)."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import trimesh

from helixhost.machine import Machine
from helixhost.model import Job, MeshError, MeshWarning, PlacementError, load_mesh, prepare


def quiet_load(path, units="mm"):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshWarning)
        return load_mesh(path, units)


def test_empty_stl_refused(shared_models):
    p = shared_models / "empty.stl"
    with pytest.raises(MeshError, match="no triangles") as e:
        load_mesh(p)
    assert str(p) in str(e.value)


def test_soup_refused(shared_models):
    with pytest.raises(MeshError, match="triangle soup: 100 disconnected triangles"):
        load_mesh(shared_models / "soup.stl")


def test_teapot_open_surface_refused(shared_models):
    with pytest.raises(MeshError) as e:
        load_mesh(shared_models / "teapot.stl")
    msg = str(e.value)
    raw = trimesh.load(str(shared_models / "teapot.stl"), force="mesh")
    open_edges = len(trimesh.grouping.group_rows(raw.edges_sorted, require_count=1))
    assert f"{open_edges} open edges remain after repair in 4 bodies" in msg
    assert "teapot.stl" in msg and "closed surface" in msg


def test_multibody_winding_fixed_and_outward(shared_models):
    raw = trimesh.load(str(shared_models / "multibody.stl"), force="mesh")
    assert not raw.is_winding_consistent
    lm = quiet_load(shared_models / "multibody.stl", units="inch")
    m = lm.mesh
    assert m.is_watertight and m.is_winding_consistent
    bodies = m.split(only_watertight=False, repair=False)
    assert len(bodies) == 2 and all(b.volume > 0 for b in bodies)
    assert lm.report.fixed_winding_faces > 0 and lm.report.bodies == 2
    # outward: points far outside are outside, the centroid of each convex-ish body inside
    assert not m.contains([[1e4, 1e4, 1e4]])[0]


def test_multibody_in_mm_warns_about_scale(shared_models):
    with pytest.warns(MeshWarning, match="units='inch'"):
        lm = load_mesh(shared_models / "multibody.stl")
    assert lm.report.warnings


def test_propeller_strays_dropped_metres(shared_models):
    lm = load_mesh(shared_models / "propeller.stl", units="m")
    r = lm.report
    assert r.dropped_fragments == 5 and r.bodies == 1
    assert lm.mesh.is_watertight and lm.mesh.volume > 0
    assert lm.mesh.extents.max() == pytest.approx(1483.69, rel=1e-3)
    assert not r.warnings                      # metres is right: no scale warning
    assert "dropped 5 stray open fragments" in str(r)


def test_busted_loads_closed(shared_models):
    lm = load_mesh(shared_models / "busted.STL")
    assert lm.mesh.is_watertight and lm.mesh.is_winding_consistent and lm.mesh.volume > 0
    assert lm.report.merged_vertices > 0


@pytest.mark.parametrize("name,units", [("20mm-xyz-cube.stl", "mm"), ("unit_sphere.STL", "cm"),
                                        ("torus.STL", "cm"), ("featuretype.STL", "mm")])
def test_clean_corpus_unchanged(shared_models, name, units):
    lm = quiet_load(shared_models / name, units)
    raw = trimesh.load(str(shared_models / name), force="mesh")
    assert not lm.report.repaired
    assert lm.mesh.volume == pytest.approx(abs(raw.volume) * lm.report.scale ** 3, rel=1e-6)


def test_corpus_prepare_on_helix_mini(shared_models):
    mini = Machine.load("helix-mini")
    pm = prepare(shared_models / "busted.STL", mini)
    b = pm.mesh.bounds
    assert b[0, 2] == pytest.approx(0.0, abs=1e-5)
    assert mini.r_min_mm <= pm.parts[0].r_min_mm and pm.parts[0].r_max_mm <= mini.r_max_mm
    with pytest.raises(PlacementError, match=r"part 1 \(1002_tray_bottom.STL\)"):
        prepare(shared_models / "1002_tray_bottom.STL", mini)


def test_job_with_corpus_parts(shared_models, tmp_path):
    import yaml
    job = {"name": "corpus", "parts": [
        {"file": str(shared_models / "20mm-xyz-cube.stl"), "translate_mm": [50, 0, 0], "copies": 3},
        {"file": str(shared_models / "propeller.stl"), "units": "m"}]}
    p = tmp_path / "j.yaml"
    p.write_text(yaml.safe_dump(job))
    with pytest.raises(PlacementError) as e:
        prepare(p, "helix-mini")
    msg = str(e.value)
    assert "part 4 (propeller.stl)" in msg and "cube" not in msg
    ok = Job.load(p)
    ok.parts = ok.parts[:1]
    pm = prepare(ok, "helix-mini")
    assert len(pm.parts) == 3 and pm.mesh.volume == pytest.approx(3 * 7938.68, rel=1e-4)
