"""Bleed and shrink compensation (issue 14): the erosion on the print grid against analytic solids and a
brute-force evaluation of the documented rule with an independent inside test; the profile section; the
scale where parts are placed; the warning for parts the bleed erases."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import trimesh

from helixhost.geometry.bleed import BleedEroder, transpose_runs
from helixhost.config import ConfigError
from helixhost.machine import Machine
from helixhost.model import Job, MeshWarning, prepare
from helixhost.slicer import HelixSlicer


def with_comp(base: Machine | dict, **comp) -> Machine:
    d = dict(base.to_dict() if isinstance(base, Machine) else base)
    d["compensation"] = comp
    return Machine.from_dict(d, source="test-profile")


def positions(m: Machine, n: int, k: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Sample positions straight from the geometry contract (not the slicer's code)."""
    ang = m.phi0_rad + 2 * math.pi * k / m.lines_per_rev + m.nozzle_phase_rad[j]
    z = m.z0_mm + (n + k / m.lines_per_rev) * m.layer_mm + m.nozzle_dz_mm[j]
    r = m.nozzle_radius_mm[j]
    return np.stack([r * np.cos(ang), r * np.sin(ang), z], axis=-1)


def covered(offsets, start, stop):
    """(line, nozzle) of every sample the CSR runs cover."""
    line = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    cnt = stop - start
    k = np.repeat(line, cnt)
    j = np.repeat(start - np.cumsum(cnt) + cnt, cnt) + np.arange(int(cnt.sum()))
    return k, j


def expand(runs, L, N) -> np.ndarray:
    offsets, start, stop = runs
    out = np.zeros((L, N), dtype=bool)
    line = np.repeat(np.arange(L), np.diff(offsets))
    for k, a, b in zip(line, start, stop):
        out[k, a:b] = True
    return out


# --------------------------------------------------------------------------- profile section
def test_profile_section_defaults_bounds_and_unknown_keys():
    m = Machine.load("helix-ref")
    c = m.compensation
    assert (c.bleed_xy_mm, c.bleed_z_mm, c.scale_xy, c.scale_z) == (0.0, 0.0, 1.0, 1.0)
    assert not c.bleeds and not c.scales
    m2 = with_comp(m, bleed_xy_mm=0.3, bleed_z_mm=0.2, scale_xy=1.01, scale_z=0.99)
    assert m2.compensation.bleed_xy_mm == 0.3 and m2.compensation.scale_z == 0.99
    assert Machine.from_dict(m2.to_dict()).compensation == m2.compensation      # survives the worker copy
    with pytest.raises(ConfigError, match=r"compensation: unknown key\(s\) 'bleed_mm'"):
        with_comp(m, bleed_mm=0.3)
    with pytest.raises(ConfigError, match=r"compensation\.scale_xy: value 3\.0 is out of range"):
        with_comp(m, scale_xy=3.0)
    with pytest.raises(ConfigError, match=r"compensation\.bleed_z_mm: value -0\.1 is out of range"):
        with_comp(m, bleed_z_mm=-0.1)


# --------------------------------------------------------------------------- transpose
def test_transpose_runs_round_trip_against_dense():
    rng = np.random.default_rng(5)
    dense = rng.random((60, 45)) < 0.55
    dense[10:20] = True
    rows, cols = np.nonzero(np.diff(np.pad(dense, ((0, 0), (1, 1))).astype(np.int8), axis=1) == 1)
    _, ends = np.nonzero(np.diff(np.pad(dense, ((0, 0), (1, 1))).astype(np.int8), axis=1) == -1)
    c, u, v = transpose_runs(rows, cols, ends)
    back = np.zeros_like(dense.T)
    for ci, a, b in zip(c, u, v):
        assert not back[ci, a:b].any()
        back[ci, a:b] = True
    assert np.array_equal(back, dense.T)
    assert np.all(np.diff(c * 1000 + u) > 0)                                 # sorted by column, row


# --------------------------------------------------------------------------- analytic solids
def test_sphere_prints_as_sphere_R_minus_b_across_the_seam():
    """helix-mini: the sphere straddles the seam of the two heads (stagger 3 deg)."""
    mini = Machine.load("helix-mini")
    b = 0.5
    m = with_comp(mini, bleed_xy_mm=b, bleed_z_mm=b)
    R, c = 10.0, np.array([50.0, 3.0, 12.13])
    sph = trimesh.creation.icosphere(subdivisions=6, radius=R)           # chord error < 0.002 mm
    sph.apply_translation(c)
    sl, raw = HelixSlicer(sph, m), HelixSlicer(sph, mini)
    p, s = 0.0705556, m.layer_mm
    seen_kept = 0
    for n in (6, 18, 30, 45, 54):
        cov, cov0 = sl.coverage(n), raw.coverage(n)
        assert not (cov & ~cov0).any()                                       # erosion never adds
        # the oracle: every sample of the sphere R - b (less the facet error) prints, and nothing
        # farther out than R - b plus one nozzle pitch sideways / one layer vertically
        k, j = np.nonzero(cov0)
        q = positions(m, n, k, j) - c
        d = np.linalg.norm(q, axis=1)
        el = np.arcsin(np.clip(np.abs(q[:, 2]) / np.maximum(d, 1e-9), 0, 1))
        tol = np.hypot(p * np.cos(el), s * np.sin(el))
        kept = cov[k, j]
        assert kept[d <= R - b - 0.003].all()
        assert not kept[d > R - b + tol].any()
        seen_kept += int(kept.sum())
    assert seen_kept > 50_000
    assert {int(x) for x in np.unique(mini.nozzle_head)} == {0, 1}


def test_box_keeps_its_corners_within_a_pitch_and_a_layer():
    mini = Machine.load("helix-mini")
    bxy, bz = 0.4, 0.8
    m = with_comp(mini, bleed_xy_mm=bxy, bleed_z_mm=bz)
    lo, hi = np.array([42.03, -7.01, 2.11]), np.array([58.02, 6.97, 7.93])
    box = trimesh.creation.box(bounds=[lo, hi])
    sl = HelixSlicer(box, m)
    slo, shi = lo + [bxy, bxy, bz], hi - [bxy, bxy, bz]                   # the eroded box
    tol = np.array([0.0705556, 0.0705556, m.layer_mm])
    pts = []
    for n in sl.revolutions:
        offsets, start, stop = sl.runs(n)
        q = positions(m, n, *covered(offsets, start, stop))
        assert np.all(q >= slo - tol - 1e-9) and np.all(q <= shi + tol + 1e-9), n
        pts.append(q)
        # every sample strictly inside the eroded box prints
        raw = expand(sl._runs_raw(n), m.lines_per_rev, m.num_nozzles)
        kk, jj = np.nonzero(raw)
        qq = positions(m, n, kk, jj)
        inner = np.all((qq > slo + 1e-6) & (qq < shi - 1e-6), axis=1)
        got = expand((offsets, start, stop), m.lines_per_rev, m.num_nozzles)[kk, jj]
        assert got[inner].all(), n
    pts = np.concatenate(pts)
    for corner in np.stack(np.meshgrid(*zip(slo, shi), indexing="ij"), -1).reshape(-1, 3):
        err = np.max(np.abs(pts - corner) / tol, axis=1).min()
        assert err <= 1.0, (corner, err)


def tiny_machine(**comp) -> Machine:
    return Machine.from_dict({
        "name": "tiny", "layer_mm": 0.4, "lines_per_rev": 240, "line_rate_hz": 1000, "bits_per_pixel": 1,
        "drop_volumes_pl": [0, 10], "build_height_mm": 40,
        "heads": [{"nozzles": 30, "pitch_mm": 0.5, "radius_mm": 20.0, "phase_deg": 0.0},
                  {"nozzles": 30, "pitch_mm": 0.5, "radius_mm": 34.0, "phase_deg": 4.0, "dz_mm": 0.05}],
        "compensation": comp}, source="tiny")


@pytest.mark.parametrize("bxy,bz", [(1.2, 0.9), (1.2, 0.0), (0.0, 1.3), (2.6, 0.5)])
def test_erosion_is_the_documented_rule_sample_for_sample(bxy, bz):
    """Brute force over the rule in bleed.py's docstring, with an independent inside test (a convex
    polyhedron: inside all face planes) on every head's lattice continued beyond its ends."""
    m = tiny_machine(bleed_xy_mm=bxy, bleed_z_mm=bz)
    poly = trimesh.creation.icosphere(subdivisions=2, radius=7.0)
    poly.apply_transform(np.diag([1.0, 0.8, 0.6, 1.0]))
    poly.apply_translation([33.9, 8.13, 6.07])
    nrm = poly.face_normals
    off = np.einsum("ij,ij->i", nrm, poly.triangles[:, 0])
    sl = HelixSlicer(poly, m)
    L, s = m.lines_per_rev, m.layer_mm
    M = int(math.floor(bz / s + 1e-9)) if bz > 0 else 0
    revs = list(sl.revolutions)
    assert len(revs) > 10
    total = 0
    for n in revs[1::4]:
        cov = sl.coverage(n)
        want = np.zeros_like(cov)
        for h in m.heads:
            W = int(math.floor(bxy / h.pitch_mm + 1e-9))
            jj = np.arange(-W, h.nozzles + W)
            r = h.radius_mm + h.pitch_mm * jj
            # inside on absolute lines (n-M-1)L .. (n+M+2)L of this head's lattice
            A = np.arange((n - M - 1) * L, (n + M + 2) * L)
            ang = m.phi0_rad + 2 * math.pi * (A % L) / L + h.phase_rad
            z = m.z0_mm + A / L * s + h.dz_mm
            P = np.stack(np.broadcast_arrays(r[None, :] * np.cos(ang)[:, None],
                                             r[None, :] * np.sin(ang)[:, None], z[:, None]), -1)
            inside = ((P.reshape(-1, 3) @ nrm.T - off) < 0).all(axis=1).reshape(len(A), len(jj))
            base = (M + 1) * L                                   # row of line 0 of revolution n
            for kl in range(L):
                for jl in range(h.nozzles):
                    rj = r[jl + W]
                    ok = inside[base + kl, jl + W]
                    mm_range = range(-M, M + 1)
                    for mo in mm_range:
                        if not ok:
                            break
                        fz = 1 - (mo * s / bz) ** 2 if bz > 0 else 1.0
                        for dj in range(-W, W + 1):
                            rem = bxy ** 2 * fz - (dj * h.pitch_mm) ** 2
                            if rem < -1e-12:
                                continue
                            dmax = int(math.floor(math.sqrt(max(rem, 0)) / (rj * 2 * math.pi / L) + 1e-9))
                            row = base + kl + mo * L
                            if not inside[row - dmax:row + dmax + 1, jl + W + dj].all():
                                ok = False
                                break
                    want[kl, h.first + jl] = ok
        assert np.array_equal(cov, want), (n, int((cov != want).sum()))
        total += int(want.sum())
    assert total > 100


# --------------------------------------------------------------------------- parts: scale and warnings
def _stl(tmp_path, name, mesh):
    p = tmp_path / name
    mesh.export(p)
    return p


def test_thin_part_vanishes_with_a_warning_naming_it(tmp_path):
    mini = Machine.load("helix-mini")
    m = with_comp(mini, bleed_xy_mm=0.3, bleed_z_mm=0.4)
    _stl(tmp_path, "block.stl", trimesh.creation.box(extents=[10, 10, 4]))
    _stl(tmp_path, "plate.stl", trimesh.creation.box(extents=[10, 10, 0.7]))       # < 2 x 0.4 in z
    _stl(tmp_path, "fin.stl", trimesh.creation.box(extents=[0.5, 10, 4]))          # < 2 x 0.3 in x
    _stl(tmp_path, "wall.stl", trimesh.creation.box(extents=[1.0, 10, 4]))         # > 2 x 0.3: prints
    job = Job.from_dict({"name": "t", "parts": [
        {"file": "block.stl", "translate_mm": [50, -20, 0]},
        {"file": "plate.stl", "translate_mm": [50, 0, 1]},
        {"file": "fin.stl", "translate_mm": [50, 20, 0]},
        {"file": "wall.stl", "translate_mm": [35, 0, 0]}]}, base_dir=tmp_path)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        pm = prepare(job, m)
    msgs = [str(w.message) for w in rec if issubclass(w.category, MeshWarning)]
    named = [x for x in msgs if "thinner than twice the bleed" in x]
    assert any("plate.stl" in x for x in named) and any("fin.stl" in x for x in named)
    assert not any("block.stl" in x or "wall.stl" in x for x in named)
    assert len([w for w in pm.report.warnings if "thinner than twice the bleed" in w]) == 2
    # and on the grid: nothing of the plate or the fin prints, the block and the wall do
    sl = HelixSlicer(pm, m)
    hit = {"block": 0, "plate": 0, "fin": 0, "wall": 0}
    for n in sl.revolutions:
        offsets, start, stop = sl.runs(n)
        q = positions(m, n, *covered(offsets, start, stop))
        hit["block"] += int((q[:, 1] < -10).sum())
        hit["fin"] += int((q[:, 1] > 10).sum())
        mid = np.abs(q[:, 1]) < 10
        hit["plate"] += int((mid & (q[:, 0] > 40)).sum())
        hit["wall"] += int((mid & (q[:, 0] < 40)).sum())
    assert hit["plate"] == 0 and hit["fin"] == 0
    assert hit["block"] > 1000 and hit["wall"] > 100


def test_scale_about_the_part_centre_where_it_is_placed(tmp_path):
    mini = Machine.load("helix-mini")
    m = with_comp(mini, scale_xy=1.02, scale_z=0.98)
    _stl(tmp_path, "cube.stl", trimesh.creation.box(extents=[20, 10, 8]))
    job = {"name": "t", "parts": [{"file": "cube.stl", "translate_mm": [50, 5, 2]}]}
    pm = prepare(Job.from_dict(job, base_dir=tmp_path), m)
    b = pm.mesh.bounds
    assert np.allclose(b[1] - b[0], [20.4, 10.2, 7.84])
    assert np.allclose(0.5 * (b[0, :2] + b[1, :2]), [50, 5]) and np.isclose(b[0, 2], 2.0)
    pm0 = prepare(Job.from_dict(job, base_dir=tmp_path), mini)                # default: unchanged
    assert np.allclose(pm0.mesh.bounds[1] - pm0.mesh.bounds[0], [20, 10, 8])
    # a mesh in machine coordinates keeps its xy centre and its bottom
    mesh = trimesh.creation.box(bounds=[[40, -5, 0], [60, 5, 10]])
    b = prepare(mesh, m).mesh.bounds
    assert np.allclose(b, [[39.8, -5.1, 0.0], [60.2, 5.1, 9.8]])


def test_default_profiles_slice_as_before():
    """No compensation section: runs() is the raw slicer, bit for bit (the hook is inert)."""
    mini = Machine.load("helix-mini")
    sph = trimesh.creation.icosphere(subdivisions=3, radius=8.0)
    sph.apply_translation([45, 0, 9])
    sl = HelixSlicer(sph, mini)
    for n in (5, 20, 35):
        a, b = sl.runs(n), sl._runs_raw(n)
        assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert getattr(sl, "_eroder", None) is None
    assert isinstance(BleedEroder(sl, 0.2, 0.0), BleedEroder)


def test_vanishing_check_finds_thin_parts_at_any_angle_and_never_false_alarms():
    from helixhost.geometry.bleed import vanishing_parts
    tilt = trimesh.transformations.rotation_matrix(math.pi / 4, [1, 0, 0])
    thin = trimesh.creation.box(extents=[10, 10, 0.25])
    thin.apply_transform(tilt)                    # extents ~7 mm: only the voxel depth can tell
    thick = trimesh.creation.box(extents=[10, 10, 1.2])
    thick.apply_transform(tilt)
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.7)          # holds a ball of 0.4
    bead = trimesh.creation.icosphere(subdivisions=3, radius=0.38)         # does not
    got = dict(vanishing_parts([("thin", thin), ("thick", thick), ("ball", ball), ("bead", bead)], 0.4, 0.4))
    assert set(got) == {"thin", "bead"} and got["thin"] < 1.0
    # bleed in xy only: a flat disc 0.5 mm thick holds a horizontal disc of radius 0.4
    disc = trimesh.creation.cylinder(radius=3.0, height=0.5)
    assert vanishing_parts([("disc", disc)], 0.4, 0.0) == []
    assert vanishing_parts([("disc", disc)], 0.0, 0.3) == [("disc", pytest.approx(0.5 / 0.6))]


def test_slice_images_show_the_compensated_samples(tmp_path):
    """helixhost slice with a profile that sets a bleed writes the eroded revolution, and the preview runs."""
    from PIL import Image
    from helixhost.cli import main
    mini = Machine.load("helix-mini")
    d = mini.to_dict()
    d["compensation"] = {"bleed_xy_mm": 0.5, "bleed_z_mm": 0.4}
    prof = tmp_path / "bled.yaml"
    import yaml
    prof.write_text(yaml.safe_dump(d))
    assert main(["slice", "builtin:propeller", "--machine", str(prof), "--out", str(tmp_path / "s"), "--revs", "20",
                 "--disk-size", "0"]) == 0
    m = Machine.load(prof)
    pm = prepare("builtin:propeller", m)
    want = HelixSlicer(pm, m).coverage(20)
    raw = HelixSlicer(pm, mini).coverage(20)
    got = ~np.array(Image.open(tmp_path / "s" / "rev_00020.png"))[::-1].T
    assert np.array_equal(got, want) and want.sum() < 0.9 * raw.sum() and not (want & ~raw).any()
    assert main(["preview", "builtin:propeller", "--machine", str(prof), "--out", str(tmp_path / "p.png")]) == 0
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_pipeline_scales_a_builtin_model_like_a_file():
    """The daemon hands built-in models to the workers as meshes: they are shrink-scaled there too."""
    import asyncio
    from helixhost.builtin import propeller
    from helixhost.pipeline import RevolutionPipeline
    mini = Machine.load("helix-mini")
    m = with_comp(mini, scale_z=1.2)

    async def revs(machine):
        pipe = RevolutionPipeline(propeller(mini), machine, workers=1, lookahead_revs=1)
        try:
            return (await pipe.start()).revolutions
        finally:
            await pipe.aclose()
    plain, scaled = asyncio.run(revs(mini)), asyncio.run(revs(m))
    assert plain.start == scaled.start == 0
    assert abs(len(scaled) - 1.2 * len(plain)) <= 1.5, (plain, scaled)
