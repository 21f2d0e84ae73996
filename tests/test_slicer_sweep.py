"""The slicer's fast sweep (helixhost.geometry.sweep) against its reference path, run for run.

The reference path (``HelixSlicer._sweep = False``: per-pair above/below codes, the faces' own
angular sectors, a lexsort on (line, radius)) is the one the analytic and trimesh-``contains`` tests
were written against; the sweep must give exactly the same runs (not merely close: the binder
estimate and the driver's record are compared to 1e-12).  The sample-level oracles of
tests/test_slicer.py and tests/test_slicer_corpus.py run on the default (sweep) path.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from helixhost.geometry import sweep_jit
from helixhost.machine import Machine
from helixhost.slicer import HelixSlicer

from test_slicer import check_runs_invariants, expand, revolved, samples, small_machine
from test_slicer_corpus import CORPUS, placed


@pytest.fixture(scope="module")
def mini() -> Machine:
    return Machine.load("helix-mini")


def both(sl: HelixSlicer, n: int):
    """(compiled or numpy sweep, reference, the sweep's stats); the numpy sweep is compared with the
    reference here too when the compiled one is in use."""
    sl._sweep = True
    fast = sl._runs_raw(n)
    stats = dict(sl.last_stats)
    if sweep_jit.available():
        sweep_jit._JIT = False
        try:
            plain = sl._runs_raw(n)
        finally:
            sweep_jit._JIT = True
        for a, b in zip(fast, plain):
            assert np.array_equal(a, b), n
    sl._sweep = False
    ref = sl._runs_raw(n)
    sl._sweep = True
    return fast, ref, stats


def assert_same(sl: HelixSlicer, revs, min_runs: int = 1):
    total = 0
    m = sl.machine
    for n in revs:
        fast, ref, stats = both(sl, n)
        for a, b in zip(fast, ref):
            assert a.dtype == b.dtype and np.array_equal(a, b), n
        check_runs_invariants(fast, m.lines_per_rev, m.num_nozzles)
        total += len(fast[1])
    assert total >= min_runs
    return total


def test_vertices_on_rays_and_rims_at_sample_heights():
    """A ring whose vertices sit on sample rays and whose rims are sample heights: the sweep's
    per-range edges and its tighter sectors decide every degenerate ray as the reference does, and
    both match the analytic ring on the rays through vertices."""
    m = small_machine(lines=360, heads=[{"nozzles": 600, "pitch_mm": 0.1, "radius_mm": 20.0}])
    s, L = m.layer_mm, m.lines_per_rev
    z_lo, z_hi = 1 * s + 40 * s / L, 3 * s + 100 * s / L
    ring = revolved([(30.0, z_lo), (70.0, z_lo), (70.0, z_hi), (30.0, z_hi)], sections=L // 4)
    sl = HelixSlicer(ring, m)
    assert_same(sl, range(0, 5), min_runs=100)
    cov = sl.coverage(2)
    p = samples(m, 2)
    r, z = np.hypot(p[..., 0], p[..., 1]), p[..., 2]
    exact = np.zeros(r.shape, dtype=bool)
    exact[::4] = True
    exact &= (np.abs(r - 30.0) > 1e-9) & (np.abs(r - 70.0) > 1e-9)
    ref = (r > 30.0) & (r < 70.0) & (z >= z_lo) & (z < z_hi)
    assert np.array_equal(cov[exact], ref[exact])


def test_lattice_boxes_groups_with_phase_and_dz():
    """Touching and overlapping boxes on lattice planes through the axis and sample rays, over two ray
    groups (phase and dz offsets) and a face spanning the axis."""
    m = small_machine(lines=96, heads=[
        {"nozzles": 400, "pitch_mm": 0.25, "radius_mm": 10.0, "phase_deg": 0.0},
        {"nozzles": 200, "pitch_mm": 0.25, "radius_mm": 60.0, "phase_deg": 3.75, "dz_mm": 0.1}])
    s = m.layer_mm
    boxes = [trimesh.creation.box(bounds=[[40, 0, 2 * s], [65, 15, 2 * s + 3 * s / 4]]),
             trimesh.creation.box(bounds=[[65, 0, 2 * s], [80, 15, 4 * s]]),            # touches the first
             trimesh.creation.box(bounds=[[50, 5, 2.5 * s], [70, 30, 3 * s]]),          # overlaps both
             trimesh.creation.box(bounds=[[-20, -20, 1 * s], [20, 20, 2.25 * s]])]      # spans the axis
    sl = HelixSlicer(trimesh.util.concatenate(boxes), m)
    assert_same(sl, sl.revolutions, min_runs=100)


def test_tilted_torus_around_the_axis_wraps_line_zero(mini):
    """A tilted torus around the axis: faces whose sectors wrap past line 0 and faces taller than a
    revolution's band (where the sweep tests the band's slice of the face only)."""
    t = trimesh.creation.torus(major_radius=70.0, minor_radius=12.0, major_sections=96, minor_sections=32)
    t.apply_transform(trimesh.transformations.rotation_matrix(math.radians(9.0), [1, 0.3, 0]))
    t.apply_translation([0, 0, 30.0 - t.bounds[0, 2]])
    sl = HelixSlicer(t, mini)
    revs = sl.revolutions
    picks = sorted(set(np.linspace(revs.start, revs.stop - 1, 9).astype(int)))
    assert_same(sl, picks, min_runs=1000)
    # the sweep tests fewer (face, line) pairs than the reference and finds the same crossings
    fast, ref, stats = both(sl, picks[len(picks) // 2])
    sl._sweep = False
    sl._runs_raw(picks[len(picks) // 2])
    assert stats["crossings"] == sl.last_stats["crossings"] > 0
    assert stats["pairs"] < sl.last_stats["pairs"]
    sl._sweep = True


@pytest.mark.parametrize("name", CORPUS)
def test_corpus_meshes_slice_the_same(shared_models, mini, name):
    mesh = placed(shared_models / name, mini)
    sl = HelixSlicer(mesh, mini)
    revs = sl.revolutions
    picks = sorted(set(np.linspace(revs.start, revs.stop - 1, 5).astype(int)))
    assert_same(sl, picks, min_runs=10)


def test_dense_packed_revolution_on_helix_ref(shared_models):
    """Many corpus parts side by side in one helix-ref revolution (the preflight's case): six heads
    in two ray groups, 43,816 lines."""
    m = Machine.load("helix-ref")
    parts = []
    for i, name in enumerate(CORPUS * 3):
        mesh = placed(shared_models / name, m, size_mm=30.0, tilt_deg=11.0 + 7 * i)
        a = 2 * math.pi * i / (3 * len(CORPUS))
        r = 100.0 + 330.0 * ((i * 0.37) % 1.0)
        c = mesh.bounds.mean(axis=0)
        mesh.apply_translation([r * math.cos(a) - c[0], r * math.sin(a) - c[1], 0.0])
        parts.append(mesh)
    sl = HelixSlicer(trimesh.util.concatenate(parts), m)
    revs = [sl.revolutions.start + 3, sl.revolutions.start + 20, sl.revolutions.start + 41]
    assert_same(sl, revs, min_runs=10000)
    if not sweep_jit.available():
        return
    # each run's face names the part that holds the run's middle sample (trimesh's own inside test),
    # also where two parts meet within one gap between nozzles or heads
    part_of_face = np.repeat(np.arange(len(parts)), [len(p.faces) for p in parts])
    rng = np.random.default_rng(13)
    for n in revs:
        offsets, start, stop, face = sl.runs_faces(n)
        k = np.repeat(np.arange(m.lines_per_rev), np.diff(offsets))
        a, b = sl.runs(n), (offsets, start, stop)          # the same samples, per line
        for x in (a, b):
            assert int((x[2] - x[1]).sum()) > 0
        assert int((a[2] - a[1]).sum()) == int((stop - start).sum())
        cov_a = np.bincount(np.repeat(np.arange(m.lines_per_rev), np.diff(a[0])), weights=a[2] - a[1],
                            minlength=m.lines_per_rev)
        cov_b = np.bincount(k, weights=stop - start, minlength=m.lines_per_rev)
        assert np.array_equal(cov_a, cov_b)
        pick = rng.choice(len(start), min(1500, len(start)), replace=False)
        kk, jj = k[pick], (start[pick] + stop[pick] - 1) // 2      # the contract's sample positions
        ang = m.phi0_rad + 2 * math.pi * kk / m.lines_per_rev + m.nozzle_phase_rad[jj]
        r = m.nozzle_radius_mm[jj]
        pts = np.column_stack([r * np.cos(ang), r * np.sin(ang),
                               m.z0_mm + (n + kk / m.lines_per_rev) * m.layer_mm + m.nozzle_dz_mm[jj]])
        who = part_of_face[face[pick]]
        held = np.array([parts[w].contains(p[None])[0] for w, p in zip(who, pts)])
        assert held.mean() >= 0.999, (n, int((~held).sum()))


def test_runs_faces_name_the_part_of_each_run(mini):
    """Each run's face lies on the box that holds the run's samples (checked from the geometry
    contract's sample positions, not from the slicer), for boxes side by side and stacked."""
    if not sweep_jit.available():
        pytest.skip("numba is not installed: runs_faces is the compiled sweep's")
    s = mini.layer_mm
    specs = [((40, -10, 0.0), (60, 10, 3 * s)), ((62, -10, 0.0), (80, 10, 3 * s)),
             ((-70, -5, 0.5 * s), (-45, 5, 2.5 * s)), ((40, 20, 1.2 * s), (70, 40, 3.5 * s))]
    boxes = [trimesh.creation.box(bounds=[lo, hi]) for lo, hi in specs]
    sl = HelixSlicer(trimesh.util.concatenate(boxes), mini)
    part_of_face = np.repeat(np.arange(len(boxes)), [len(b.faces) for b in boxes])
    seen = set()
    for n in sl.revolutions:
        offsets, start, stop, face = sl.runs_faces(n)
        # the same samples as runs(n) (unmerged: a run may be split where heads meet)
        assert np.array_equal(expand((offsets, start, stop), mini.lines_per_rev, mini.num_nozzles),
                              sl.coverage(n))
        if not len(start):
            continue
        k = np.repeat(np.arange(mini.lines_per_rev), np.diff(offsets))
        mid = (start + stop - 1) // 2
        p = samples(mini, n)[k, mid]
        for i, (lo, hi) in enumerate(specs):
            inside = np.all((p >= np.array(lo) - 1e-9) & (p <= np.array(hi) + 1e-9), axis=1)
            assert np.all(part_of_face[face[inside]] == i), (n, i)
            seen.add(i) if inside.any() else None
    assert seen == set(range(len(boxes)))
