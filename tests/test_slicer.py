"""Helical slicer against analytic solids, sample by sample (helix-mini and small custom machines)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings, strategies as st

from helixhost.machine import Machine
from helixhost.slicer import HelixSlicer, SlicerError


@pytest.fixture(scope="module")
def mini() -> Machine:
    return Machine.load("helix-mini")


def small_machine(lines=720, heads=None, phi0_deg=0.0) -> Machine:
    heads = heads or [
        {"nozzles": 300, "pitch_mm": 0.1, "radius_mm": 20.0, "phase_deg": 0.0, "dz_mm": 0.0},
        {"nozzles": 300, "pitch_mm": 0.1, "radius_mm": 49.7, "phase_deg": 0.0, "dz_mm": 0.0},
        {"nozzles": 200, "pitch_mm": 0.1, "radius_mm": 79.5, "phase_deg": -5.0, "dz_mm": 0.13},
    ]
    return Machine.from_dict({
        "name": "test-small", "layer_mm": 0.4, "z0_mm": 0.0, "phi0_deg": phi0_deg, "lines_per_rev": lines,
        "line_rate_hz": 10000, "bits_per_pixel": 1, "drop_volumes_pl": [0, 10], "build_height_mm": 200,
        "heads": heads})


_LATTICE_MACHINE = None


def samples(m: Machine, n: int) -> np.ndarray:
    """Sample positions (L, N, 3) straight from the geometry contract (independent of the slicer)."""
    L = m.lines_per_rev
    k = np.arange(L)[:, None]
    ang = m.phi0_rad + 2 * math.pi * k / L + m.nozzle_phase_rad[None, :]
    z = m.z0_mm + (n + k / L) * m.layer_mm + m.nozzle_dz_mm[None, :]
    r = m.nozzle_radius_mm[None, :]
    return np.stack(np.broadcast_arrays(r * np.cos(ang), r * np.sin(ang), z), axis=-1)


def expand(runs, L, N) -> np.ndarray:
    offsets, start, stop = runs
    out = np.zeros((L, N), dtype=bool)
    for k in range(L):
        for i in range(offsets[k], offsets[k + 1]):
            out[k, start[i]:stop[i]] = True
    return out


def check_runs_invariants(runs, L, N):
    offsets, start, stop = runs
    assert offsets.shape == (L + 1,) and offsets[0] == 0 and offsets[-1] == len(start) == len(stop)
    assert np.all(np.diff(offsets) >= 0)
    assert np.issubdtype(start.dtype, np.integer) and np.issubdtype(stop.dtype, np.integer)
    assert np.all(start < stop) and np.all(start >= 0) and np.all(stop <= N)
    line = np.repeat(np.arange(L), np.diff(offsets))
    same = line[1:] == line[:-1]
    # sorted, disjoint and not adjacent (merged) within a line
    assert np.all(start[1:][same] > stop[:-1][same])


def test_sphere_matches_polyhedron_and_analytic_sphere(mini):
    R, c = 25.0, np.array([50.0, 3.0, 25.0])
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=R)
    sphere.apply_translation(c)
    sl = HelixSlicer(sphere, mini)
    assert sl.revolutions == range(0, 125)
    rng = np.random.default_rng(7)
    normals, offs = sphere.face_normals, np.einsum("ij,ij->i", sphere.face_normals, sphere.triangles[:, 0])
    for n in (3, 62, 121):
        cov = sl.coverage(n)
        assert cov.shape == (mini.lines_per_rev, mini.num_nozzles) and cov.dtype == bool
        p = samples(mini, n)
        d = np.linalg.norm(p - c, axis=-1)
        # analytic sphere away from the facet band (icosphere 3: chord error < 0.1 mm at R=25)
        far = np.abs(d - R) > 0.15
        assert np.array_equal(cov[far], (d < R)[far])
        assert cov.any()
        # exact polyhedron (convex: inside all face planes) on samples near the surface band
        band = np.argwhere(np.abs(d - R) <= 0.15)
        pick = band[rng.choice(len(band), size=min(20000, len(band)), replace=False)]
        q = p[pick[:, 0], pick[:, 1]]
        sd = q @ normals.T - offs                       # (M, F) signed plane distances
        clear = np.abs(sd).min(axis=1) > 1e-6
        ref = (sd < 0).all(axis=1)
        got = cov[pick[:, 0], pick[:, 1]]
        assert clear.sum() > 1000
        assert np.array_equal(got[clear], ref[clear])


def test_sphere_agrees_with_trimesh_contains(mini):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=12.0)
    sphere.apply_translation([-40.0, -20.0, 14.0])      # behind the axis: angles across +-pi
    sl = HelixSlicer(sphere, mini)
    rng = np.random.default_rng(3)
    n = 35
    cov = sl.coverage(n)
    p = samples(mini, n)
    idx = rng.integers(0, [mini.lines_per_rev, mini.num_nozzles], size=(8000, 2))
    hot = np.argwhere(cov)
    idx = np.vstack([idx, hot[rng.choice(len(hot), 4000)]])
    q = p[idx[:, 0], idx[:, 1]]
    ref = sphere.contains(q)
    dist = np.abs(trimesh.proximity.signed_distance(sphere, q))
    ok = dist > 1e-6 * 24
    assert ref[ok].sum() > 1000
    assert np.array_equal(cov[idx[:, 0], idx[:, 1]][ok], ref[ok])


def revolved(profile_rz, sections=512) -> trimesh.Trimesh:
    """Solid of revolution about the z axis from a closed (r, z) profile polygon."""
    prof = np.asarray(list(profile_rz) + [profile_rz[0]], dtype=float)
    mesh = trimesh.creation.revolve(prof, sections=sections)
    mesh.merge_vertices()
    if mesh.volume < 0:
        mesh.invert()
    assert mesh.is_watertight
    return mesh


def test_cone_bore_slices_into_a_spiral(mini):
    """A ring coaxial with the machine whose bore is a cone (radius 30 + 5 z): within one revolution
    the bore radius grows with the line index (the paper's Fig. 15), sample for sample."""
    ring = revolved([(30.0, 0.0), (75.0, 0.0), (75.0, 4.0), (50.0, 4.0)])
    sl = HelixSlicer(ring, mini)
    assert sl.revolutions == range(0, 10)
    n = 4
    cov = sl.coverage(n)
    p = samples(mini, n)
    r = np.hypot(p[..., 0], p[..., 1])
    bore = 30.0 + 5.0 * p[..., 2]
    tol = 0.01                                            # facet error of 512 sections < 0.002 mm
    far = (np.abs(r - bore) > tol) & (np.abs(r - 75.0) > tol)
    assert np.array_equal(cov[far], ((r > bore) & (r < 75.0))[far])
    # the spiral: the first covered nozzle of head 0 (k = 0 .. L-1) never moves inwards and moves
    # out by s * 5 mm over the revolution
    h0 = mini.heads[0]
    first = np.argmax(cov[:, h0.first:h0.stop], axis=1)
    assert np.all(np.diff(first) >= 0)
    grow = (mini.nozzle_radius_mm[first[-1]] - mini.nozzle_radius_mm[first[0]])
    assert abs(grow - 5.0 * mini.layer_mm * (mini.lines_per_rev - 1) / mini.lines_per_rev) < 2 * h0.pitch_mm


def test_torus_off_axis_and_tilted(mini):
    Rm, rm = 14.0, 5.0
    torus = trimesh.creation.torus(major_radius=Rm, minor_radius=rm, major_sections=96, minor_sections=48)
    rot = trimesh.transformations.rotation_matrix(math.radians(70), [1, 0, 0])
    tf = trimesh.transformations.translation_matrix([0.0, 50.0, 22.0]) @ rot
    torus.apply_transform(tf)
    assert torus.is_watertight
    sl = HelixSlicer(torus, mini)
    inv = np.linalg.inv(tf)
    chord = Rm * (1 - math.cos(math.pi / 96)) + rm * (1 - math.cos(math.pi / 48)) + 0.02
    for n in sl.revolutions[::17]:
        cov = sl.coverage(n)
        p = samples(mini, n)
        q = p @ inv[:3, :3].T + inv[:3, 3]
        d = np.hypot(np.hypot(q[..., 0], q[..., 1]) - Rm, q[..., 2])
        far = np.abs(d - rm) > chord
        assert np.array_equal(cov[far], (d < rm)[far])
    assert sum(sl.coverage(n).sum() for n in (55, 60)) > 0


def test_box_on_revolution_boundaries_and_ray_angles(mini):
    """Faces exactly at revolution-boundary heights, a face in line 0's ray plane, vertices exactly at
    angle 0: z is half-open [bottom, top) by the perturbation rule, the rest agrees off the surface."""
    s = mini.layer_mm
    zb, zt = mini.z0_mm + 2 * s, mini.z0_mm + 5 * s
    box = trimesh.creation.box(bounds=[[40.0, 0.0, zb], [60.0, 10.0, zt]])
    sl = HelixSlicer(box, mini)
    assert sl.revolutions == range(2, 5)
    for n in (1, 2, 3, 4, 5):
        cov = sl.coverage(n)
        p = samples(mini, n)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        inside = (x > 40) & (x < 60) & (y > 0) & (y < 10) & (z >= zb) & (z < zt)
        on = ((np.abs(x - 40) < 1e-9) | (np.abs(x - 60) < 1e-9) | (np.abs(y) < 1e-9) | (np.abs(y - 10) < 1e-9))
        assert np.array_equal(cov[~on], inside[~on]), n
        if n in (2, 3, 4):
            assert cov.sum() > 1000
        else:
            assert not cov.any()
    # line 0 of head 0 runs along the y = 0 face: whatever it decides there, nothing beyond the box
    # and nothing before it is inside
    cov = sl.coverage(3)
    h0 = mini.heads[0]
    r0 = mini.nozzle_radius_mm[h0.first:h0.stop]
    line0 = cov[0, h0.first:h0.stop]
    assert not line0[(r0 < 40) | (r0 > 60)].any()
    assert line0[(r0 > 40) & (r0 < 60)].all()          # y + eps: the face belongs to the box's inside


def test_box_with_vertices_on_many_ray_angles():
    """A rotated box whose corners sit on sample rays of several lines and whose faces are at sample
    heights; compared with an exact inside test off the surface."""
    m = small_machine(lines=360)
    L, s = m.lines_per_rev, m.layer_mm
    th = 2 * math.pi * 30 / L
    rot = trimesh.transformations.rotation_matrix(th, [0, 0, 1])
    box = trimesh.creation.box(bounds=[[30.0, -10.0, 0.0], [70.0, 0.0, 3 * s]])
    box.apply_transform(rot)
    sl = HelixSlicer(box, m)
    for n in (0, 1, 2):
        cov = sl.coverage(n)
        p = samples(m, n)
        q = p @ rot[:3, :3]                              # back to the box frame
        x, y, z = q[..., 0], q[..., 1], q[..., 2]
        inside = (x > 30) & (x < 70) & (y > -10) & (y < 0) & (z >= 0) & (z < 3 * s)
        on = ((np.abs(x - 30) < 1e-9) | (np.abs(x - 70) < 1e-9) | (np.abs(y + 10) < 1e-9) | (np.abs(y) < 1e-9))
        assert inside.sum() > 100
        assert np.array_equal(cov[~on], inside[~on])


def test_union_of_overlapping_boxes(mini):
    a = trimesh.creation.box(bounds=[[30.0, -5.0, 0.0], [55.0, 5.0, 2.0]])
    b = trimesh.creation.box(bounds=[[45.0, -8.0, 1.0], [70.0, 2.0, 3.0]])
    both = trimesh.util.concatenate([a, b])
    sl = HelixSlicer(both, mini)
    assert sl.revolutions == range(0, 8)
    for n in (1, 3, 6):
        cov = sl.coverage(n)
        p = samples(mini, n)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        ina = (x > 30) & (x < 55) & (y > -5) & (y < 5) & (z >= 0) & (z < 2)
        inb = (x > 45) & (x < 70) & (y > -8) & (y < 2) & (z >= 1) & (z < 3)
        assert np.array_equal(cov, ina | inb)
        check_runs_invariants(sl.runs(n), mini.lines_per_rev, mini.num_nozzles)


def test_mesh_spanning_the_axis_and_multi_head_groups():
    """A cylinder around the machine axis (rays start inside it) on a machine with a third head that
    has its own phase and dz offset."""
    m = small_machine()
    cyl = revolved([(0.0, 0.0), (65.0, 0.0), (65.0, 2.0), (0.0, 2.0)], sections=720)
    sl = HelixSlicer(cyl, m)
    sph = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    sph.apply_translation([0.0, -84.0, 1.0])
    sl2 = HelixSlicer(trimesh.util.concatenate([cyl, sph]), m)
    for n in (0, 2, 4):
        p = samples(m, n)
        r, z = np.hypot(p[..., 0], p[..., 1]), p[..., 2]
        cov = sl.coverage(n)
        ref = (r < 65.0) & (z >= 0) & (z < 2.0)
        far = np.abs(r - 65.0) > 0.01
        assert np.array_equal(cov[far], ref[far])
        cov2 = sl2.coverage(n)
        d = np.linalg.norm(p - [0.0, -84.0, 1.0], axis=-1)
        far2 = far & (np.abs(d - 10.0) > 0.05)
        assert np.array_equal(cov2[far2], (ref | (d < 10.0))[far2])
    assert sl.coverage(1)[:, :300].all()                 # head 0 entirely inside the cylinder
    assert sl2.coverage(1)[:, 600:].any()                # the third head (phase -5, dz 0.13) hits the ball


def test_model_outside_the_annulus_gives_nothing(mini):
    far = trimesh.creation.box(bounds=[[90.0, -5.0, 0.0], [110.0, 5.0, 5.0]])
    inner = trimesh.creation.box(bounds=[[-8.0, -8.0, 0.0], [8.0, 8.0, 5.0]])
    for mesh in (far, inner):
        sl = HelixSlicer(mesh, mini)
        assert len(sl.revolutions) == 0
        for n in (0, 5):
            assert not sl.coverage(n).any()
            offsets, start, stop = sl.runs(n)
            assert len(start) == 0 and offsets.shape == (mini.lines_per_rev + 1,)


def test_runs_equal_coverage_and_empty_revolutions():
    m = small_machine(lines=256)
    parts = []
    for i, (x, y) in enumerate([(35.0, 0.0), (0.0, 60.0), (-55.0, -5.0), (10.0, -82.0)]):
        sp = trimesh.creation.icosphere(subdivisions=2, radius=6.0 + i)
        sp.apply_translation([x, y, 6.0 + 2 * i])
        parts.append(sp)
    sl = HelixSlicer(trimesh.util.concatenate(parts), m)
    revs = sl.revolutions
    assert revs.start >= 0 and len(revs) > 10
    for n in list(revs[::5]) + [revs.start, revs.stop - 1]:
        runs = sl.runs(n)
        check_runs_invariants(runs, m.lines_per_rev, m.num_nozzles)
        assert np.array_equal(expand(runs, m.lines_per_rev, m.num_nozzles), sl.coverage(n))
    assert sl.coverage(revs.start).any() and sl.coverage(revs.stop - 1).any()
    for n in (revs.start - 1, revs.stop, revs.stop + 1000, -50):
        assert not sl.coverage(n).any()
        offsets, start, stop = sl.runs(n)
        assert len(start) == 0 and np.all(offsets == 0)


def test_input_mesh_is_not_moved_and_machine_by_name():
    box = trimesh.creation.box(bounds=[[40.0, 0.0, 0.0], [60.0, 10.0, 1.0]])
    before = box.vertices.copy()
    sl = HelixSlicer(box, "helix-mini")
    assert sl.machine.name == "helix-mini"
    assert np.array_equal(box.vertices, before)
    assert sl.coverage(1).any()


def test_bad_input_is_refused_clearly(mini, tmp_path):
    open_box = trimesh.creation.box(bounds=[[40.0, 0.0, 0.0], [60.0, 10.0, 1.0]])
    open_box = trimesh.Trimesh(open_box.vertices, open_box.faces[:-1])
    with pytest.raises(SlicerError, match="open or wound inconsistently"):
        HelixSlicer(open_box, mini)
    inv = trimesh.creation.box(bounds=[[40.0, 0.0, 0.0], [60.0, 10.0, 1.0]])
    inv.invert()
    with pytest.raises(SlicerError, match="inside out"):
        HelixSlicer(inv, mini)
    nan = trimesh.creation.box(bounds=[[40.0, 0.0, 0.0], [60.0, 10.0, 1.0]])
    v = nan.vertices.copy()
    v[0, 0] = np.nan
    with pytest.raises(SlicerError, match="NaN"):
        HelixSlicer(trimesh.Trimesh(v, nan.faces, process=False), mini)
    with pytest.raises(SlicerError, match="no triangles"):
        HelixSlicer(trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=int)), mini)
    sl = HelixSlicer(trimesh.creation.box(bounds=[[40.0, 0.0, 0.0], [60.0, 10.0, 1.0]]), mini)
    with pytest.raises(SlicerError, match="whole number"):
        sl.runs(1.5)


def test_revolved_solid_with_vertices_on_every_sample_ray():
    """A coaxial ring whose vertices sit on the sample rays of lines 0, 4, 8, ... and whose rim heights
    are sample heights: rays through vertices and along edges must still count crossings consistently."""
    m = small_machine(lines=360, heads=[{"nozzles": 600, "pitch_mm": 0.1, "radius_mm": 20.0}])
    s, L = m.layer_mm, m.lines_per_rev
    z_lo, z_hi = 1 * s + 40 * s / L, 3 * s + 100 * s / L      # exactly heights of lines 40 and 100
    ring = revolved([(30.0, z_lo), (70.0, z_lo), (70.0, z_hi), (30.0, z_hi)], sections=L // 4)
    sl = HelixSlicer(ring, m)
    assert sl.revolutions == range(1, 4)
    sec = L // 4
    for n in (0, 1, 2, 3, 4):
        cov = sl.coverage(n)
        p = samples(m, n)
        r, z = np.hypot(p[..., 0], p[..., 1]), p[..., 2]
        # inscribed polygon: the samples between the inscribed and the circumscribed radius are close
        # to a facet; all others are decided exactly, z half-open
        c = math.cos(math.pi / sec)
        clear = ((r < 30.0 * c - 1e-9) | ((r > 30.0 + 1e-9) & (r < 70.0 * c - 1e-9)) | (r > 70.0 + 1e-9))
        ref = (r > 30.0) & (r < 70.0) & (z >= z_lo) & (z < z_hi)
        assert np.array_equal(cov[clear], ref[clear]), n
        # on the rays through the vertices (every 4th line) the polygon's radius is exact
        on_vertex = np.zeros_like(clear)
        on_vertex[::4] = True
        exact = on_vertex & (np.abs(r - 30.0) > 1e-9) & (np.abs(r - 70.0) > 1e-9)
        assert np.array_equal(cov[exact], ref[exact]), n
    assert sl.coverage(1)[40:, 150:450].all() and not sl.coverage(1)[:40].any()


lattice = st.integers(-8, 8)
_LATTICE_MACHINE = small_machine(lines=96, heads=[
    {"nozzles": 400, "pitch_mm": 0.25, "radius_mm": 10.0, "phase_deg": 0.0},
    {"nozzles": 200, "pitch_mm": 0.25, "radius_mm": 60.0, "phase_deg": 3.75, "dz_mm": 0.1}])


@settings(max_examples=30, deadline=None)
@given(boxes=st.lists(st.tuples(lattice, lattice, lattice, st.integers(1, 6), st.integers(1, 6),
                                st.integers(1, 12)), min_size=1, max_size=3))
def test_random_lattice_boxes_match_exact_inside_test(boxes):
    """Unions of axis-aligned boxes whose faces sit on lattice planes through the axis, through sample
    rays and at sample heights (quarter revolutions): exact agreement off the vertical faces."""
    m = _LATTICE_MACHINE
    s, L = m.layer_mm, m.lines_per_rev
    meshes, spec = [], []
    for (ix, iy, iz, wx, wy, hz) in boxes:
        x0, y0 = 40.0 + 5.0 * ix, 5.0 * iy
        x1, y1 = x0 + 5.0 * wx, y0 + 5.0 * wy
        z0 = (iz + 8) * s / 4
        z1 = z0 + hz * s / 4
        meshes.append(trimesh.creation.box(bounds=[[x0, y0, z0], [x1, y1, z1]]))
        spec.append((x0, x1, y0, y1, z0, z1))
    sl = HelixSlicer(trimesh.util.concatenate(meshes), m)
    for n in sl.revolutions:
        cov = sl.coverage(n)
        p = samples(m, n)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        ref = np.zeros(x.shape, dtype=bool)
        on = np.zeros(x.shape, dtype=bool)
        for (x0, x1, y0, y1, z0, z1) in spec:
            ref |= (x > x0) & (x < x1) & (y > y0) & (y < y1) & (z >= z0) & (z < z1)
            on |= (np.abs(x - x0) < 1e-9) | (np.abs(x - x1) < 1e-9) | (np.abs(y - y0) < 1e-9) | (np.abs(y - y1) < 1e-9)
        assert np.array_equal(cov[~on], ref[~on]), n
        check_runs_invariants(sl.runs(n), L, m.num_nozzles)


def test_job_and_prepared_model_inputs(mini, tmp_path):
    """A job (placed by helixhost.model.prepare) and a PreparedModel slice like the placed mesh."""
    model = pytest.importorskip("helixhost.model")
    box = trimesh.creation.box(extents=[10.0, 10.0, 2.0])
    box.export(tmp_path / "box.stl")
    job = model.Job.from_dict({"parts": [{"file": "box.stl", "translate_mm": [50.0, 0.0, 1.0]}]},
                              base_dir=tmp_path)
    pm = model.prepare(job, mini)
    a = HelixSlicer(job, mini)
    b = HelixSlicer(pm, mini)
    c = HelixSlicer(pm.mesh, mini)
    assert a.revolutions == b.revolutions == c.revolutions and len(a.revolutions) > 0
    n = a.revolutions.start + 1
    assert np.array_equal(a.coverage(n), c.coverage(n)) and np.array_equal(b.coverage(n), c.coverage(n))
    assert c.coverage(n).any()
