"""The packer's column model (helixhost.planning.pack_columns): conservative (every surface point of
the part, sampled here independently by trimesh, lies within its column's [lo, hi]) and exact on
flat faces, so thin parts stack exactly ``gap`` apart (checked by the independent distance oracle);
and the default placement rule keeps the floor for the tall parts."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from helixhost.machine import Machine
from helixhost.planning.pack import PartSpec, pack, write_job
from helixhost.planning.pack_columns import column_bounds, surface_samples

from mesh_distance import job_meshes, min_distance


def _meshes():
    box = trimesh.creation.box([30, 12, 3])
    torus = trimesh.creation.torus(major_radius=10, minor_radius=3, major_sections=48, minor_sections=16)
    ico = trimesh.creation.icosphere(subdivisions=1, radius=9)           # coarse: long edges, tilted faces
    return {"box": box, "torus": torus, "ico": ico}


@pytest.mark.parametrize("name", ["box", "torus", "ico"])
@pytest.mark.parametrize("cell", [1.0, 2.5])
def test_column_model_holds_every_surface_point(name, cell):
    mesh = _meshes()[name]
    rng = np.random.default_rng(7)
    R = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    samples, cache = surface_samples(mesh, cell), {}
    column_bounds(samples, mesh, trimesh.transformations.rotation_matrix(0.7, [0, 0, 1])[:3, :3] @ R, cell, cache)
    ext, lo, hi = column_bounds(samples, mesh, R, cell, cache)      # the z bounds of the same tilt, cached
    assert len(cache) == 1
    # an independent dense sample of the same surface, put in the same frame (bounding-box corner at 0)
    pts = trimesh.sample.sample_surface_even(mesh, 20000, seed=3)[0] @ R.T
    v = np.asarray(mesh.vertices) @ R.T
    pts = pts - v.min(axis=0)
    assert np.allclose(ext, v.max(axis=0) - v.min(axis=0))
    ix = np.floor(pts[:, 0] / cell).astype(int) + 1
    iy = np.floor(pts[:, 1] / cell).astype(int) + 1
    z = pts[:, 2]
    assert (lo[iy, ix] <= z + 1e-9).all(), "a surface point lies below its column's lowest bound"
    assert (hi[iy, ix] >= z - 1e-9).all(), "a surface point lies above its column's highest bound"


def test_flat_faces_are_exact():
    box = trimesh.creation.box([30, 12, 3])
    ext, lo, hi = column_bounds(surface_samples(box, 2.0), box, np.eye(3), 2.0)
    inner = np.isfinite(lo)
    assert np.isclose(np.nanmax(np.where(inner, hi, np.nan)), 3.0)     # never above the top face
    assert np.isclose(np.nanmin(np.where(inner, lo, np.nan)), 0.0)     # never below the bottom face


def test_thin_plates_stack_gap_apart(tmp_path):
    """Plates too many for helix-mini's floor stack, each exactly about ``gap`` over the one below."""
    d = tmp_path / "plate.stl"
    trimesh.creation.box([50, 40, 2]).export(d)
    m = Machine.load("helix-mini")
    res = pack([PartSpec(str(d), copies=12)], m, gap_mm=2.0, rotate="z")
    assert not res.unplaced
    job = write_job(res, tmp_path / "plates.yaml")
    meshes = job_meshes(job)
    zs = sorted({round(float(x.bounds[0][2]), 6) for x in meshes})
    assert len(zs) >= 2, "12 plates 50 x 40 mm cannot lie side by side in helix-mini"
    steps = np.diff(zs)
    assert steps.min() >= 2.0 + 2.0 - 1e-6          # plate (2 mm) + gap, at least
    assert steps.min() <= 2.0 + 2.0 + 0.5           # the old model added 2 cells (1 mm on helix-mini) more
    worst = min(min_distance(a, b, limit=7.0) for i, a in enumerate(meshes) for b in meshes[i + 1:])
    assert worst >= 2.0 - 1e-6


def test_thin_parts_go_over_the_tall_ones(tmp_path):
    """Six 40 x 30 x 2 mm plates and thirty 14 mm cubes on helix-mini: side by side on the floor the
    plates leave too little floor for the cubes (the 'low' rule: two layers); the default rule
    stacks the plates and puts them over the cubes, so the build is one cube high, and is still gap
    apart, inside, and removable (the independent checks of test_pack)."""
    from test_pack import check_build
    trimesh.creation.box([40, 30, 2]).export(tmp_path / "plate.stl")
    trimesh.creation.box([14, 14, 14]).export(tmp_path / "cube.stl")
    m = Machine.load("helix-mini")
    specs = [PartSpec(str(tmp_path / "plate.stl"), copies=6), PartSpec(str(tmp_path / "cube.stl"), copies=30)]
    low = pack(specs, m, gap_mm=2.0, rotate="z", strategy="low")
    assert not low.unplaced and low.height_mm > 20.0          # the scenario does need the floor kept
    res = pack(specs, m, gap_mm=2.0, rotate="z")
    assert not res.unplaced
    meshes, _ = check_build(write_job(res, tmp_path / "job.yaml"), m, 2.0)
    top = max(float(x.bounds[1][2]) for x in meshes) - m.z0_mm
    assert top <= 14.0 + 1e-6, f"the build is {top:.2f} mm high; one 14 mm cube is the least possible"


def test_an_unknown_rule_is_named():
    from helixhost.planning.pack import PackError
    with pytest.raises(PackError, match="strategy 'tightest'.*waste"):
        pack([PartSpec("builtin:propeller")], "helix-mini", strategy="tightest")
