"""The helical slicer against trimesh ``contains`` on real-world meshes of ../shared/models
(skipped cleanly where that folder is absent)."""
from __future__ import annotations

import math
import zlib

import numpy as np
import pytest
import trimesh

from helixhost.machine import Machine
from helixhost.slicer import HelixSlicer

# watertight, consistently wound corpus meshes (see ../shared/models/README.md)
CORPUS = ["20mm-xyz-cube.stl", "busted.STL", "featuretype.STL", "idler_riser.STL", "plate_holes.STL",
          "torus.STL", "unit_sphere.STL", "round.stl", "octagonal_pocket.stl"]


@pytest.fixture(scope="module")
def mini() -> Machine:
    return Machine.load("helix-mini")


def placed(path, machine: Machine, size_mm=36.0, tilt_deg=17.0) -> trimesh.Trimesh:
    """Scale to ``size_mm`` largest extent, tilt (so faces are not axis-aligned with the rays), put
    its xy centre on +x at the middle of the annulus, its bottom just above z0."""
    mesh = trimesh.load(path, force="mesh")
    mesh.apply_scale(size_mm / float(mesh.extents.max()))
    mesh.apply_transform(trimesh.transformations.rotation_matrix(math.radians(tilt_deg), [1, 1, 0]))
    c = mesh.bounds.mean(axis=0)
    r_mid = 0.5 * (machine.r_min_mm + machine.r_max_mm)
    mesh.apply_translation([r_mid - c[0], -c[1], machine.z0_mm + 0.05 - mesh.bounds[0, 2]])
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    return mesh


@pytest.mark.parametrize("name", CORPUS)
def test_corpus_mesh_agrees_with_trimesh_contains(shared_models, mini, name):
    mesh = placed(shared_models / name, mini)
    sl = HelixSlicer(mesh, mini)
    revs = sl.revolutions
    assert len(revs) >= 1
    zmin, zmax = mesh.bounds[:, 2]
    assert revs.start <= math.floor((zmin - mini.z0_mm) / mini.layer_mm) + 1
    assert revs.stop >= math.floor((zmax - mini.z0_mm) / mini.layer_mm)
    rng = np.random.default_rng(zlib.crc32(name.encode()))      # the same samples in every process
    L, N = mini.lines_per_rev, mini.num_nozzles
    picks = sorted(set(np.linspace(revs.start, revs.stop - 1, 3).astype(int)))
    checked = inside = 0
    for n in picks:
        cov = sl.coverage(int(n))
        # samples: random in the model's angular window + samples that the slicer says are inside
        ang_lo, ang_hi = -0.5, 0.5
        k = rng.integers(int(ang_lo / (2 * math.pi) * L), int(ang_hi / (2 * math.pi) * L), 1500) % L
        j = rng.integers(0, N, 1500)
        hot = np.argwhere(cov)
        if len(hot):
            h = hot[rng.choice(len(hot), min(500, len(hot)), replace=False)]
            k, j = np.r_[k, h[:, 0]], np.r_[j, h[:, 1]]
        ang = mini.phi0_rad + 2 * math.pi * k / L + mini.nozzle_phase_rad[j]
        z = mini.z0_mm + (n + k / L) * mini.layer_mm + mini.nozzle_dz_mm[j]
        r = mini.nozzle_radius_mm[j]
        pts = np.stack([r * np.cos(ang), r * np.sin(ang), z], axis=1)
        ref = mesh.contains(pts)
        got = cov[k, j]
        bad = np.flatnonzero(got != ref)
        if len(bad):
            # every disagreement must be a sample on the surface (within 1e-6 of the model size)
            d = np.abs(trimesh.proximity.signed_distance(mesh, pts[bad]))
            assert np.all(d <= 1e-6 * float(mesh.scale)), (n, pts[bad][d > 1e-6 * float(mesh.scale)][:5])
        checked += len(got)
        inside += int(ref.sum())
    assert inside > 100 and checked > 3000


def test_path_input_goes_through_model_prepare(shared_models, mini):
    """A bare mesh file (mm) is placed by helixhost.model.prepare and sliced."""
    sl = HelixSlicer(shared_models / "20mm-xyz-cube.stl", mini)
    revs = sl.revolutions
    assert abs(len(revs) - 20.0 / mini.layer_mm) <= 1
    n = revs.start + len(revs) // 2
    cov = sl.coverage(n)
    # a 20 mm calibration cube (letters engraved in its faces) with its xy centre on +x: the lines
    # near angle 0 (head 1 at 3 degrees) cover the radii from its near face to its far face
    (x0, y0, _), (x1, y1, _) = sl.bounds
    assert abs(0.5 * (y0 + y1)) < 1e-6 and x1 - x0 == pytest.approx(20.0, abs=1e-3)
    window = np.r_[np.arange(-100, 0) % mini.lines_per_rev, np.arange(0, 100)]
    radii = mini.nozzle_radius_mm[cov[window].any(axis=0)]
    assert radii.min() == pytest.approx(x0, abs=0.08)
    widest = 2 * math.pi * 100 / mini.lines_per_rev + mini.heads[1].phase_rad
    assert x1 - 0.08 <= radii.max() <= x1 / math.cos(widest) + 0.08
    assert not cov[L_half := mini.lines_per_rev // 2].any()          # the far side of the axis is empty
