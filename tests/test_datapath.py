"""helixhost.datapath: density compensation, greyscale, seams, nozzle-outs, streaming.

The slicer stand-ins below are fixtures (objects with the slicer's ``runs(n)`` / ``coverage(n)``
interface holding coverage we construct), not mocks of the code under test.
"""
from __future__ import annotations

import numpy as np
import pytest
import yaml

from helixhost.datapath import (DatapathError, FiringPlanner, band_binder, firing, nozzle_volumes_pl)
from helixhost.machine import Machine


# -- fixtures: coverage sources ------------------------------------------------------------------

def runs_from_coverage(cov: np.ndarray):
    """bool (L, N) -> CSR (offsets (L+1,), start, stop), runs sorted within each line."""
    L, N = cov.shape
    d = np.diff(np.pad(cov.astype(np.int8), ((0, 0), (1, 1))), axis=1)
    ks, starts = np.nonzero(d == 1)
    _, stops = np.nonzero(d == -1)
    offsets = np.searchsorted(ks, np.arange(L + 1))
    return offsets, starts, stops


class CoverageSlicer:
    """Holds a coverage array per revolution (same for every n)."""

    def __init__(self, machine, cov: np.ndarray):
        self.machine = machine
        self.cov = cov
        self.revolutions = range(0, 3)

    def coverage(self, n):
        return self.cov

    def runs(self, n):
        return runs_from_coverage(self.cov)


class FullLines:
    """Every nozzle covered on lines [k_a, k_b) (default: the whole revolution), nothing elsewhere.

    Gives runs only (a dense helix-ref coverage is 270 MB)."""

    def __init__(self, machine, k_a=0, k_b=None):
        self.machine = machine
        self.L, self.N = machine.lines_per_rev, machine.num_nozzles
        self.k_a, self.k_b = k_a, self.L if k_b is None else k_b
        self.revolutions = range(0, 3)

    def runs(self, n):
        k = np.arange(self.L + 1)
        offsets = np.clip(k - self.k_a, 0, self.k_b - self.k_a)
        m = self.k_b - self.k_a
        return offsets, np.zeros(m, np.int64), np.full(m, self.N, np.int64)


def machine_variant(name="helix-mini", **changes) -> Machine:
    d = yaml.safe_load(open(Machine.load(name).source))
    d.update(changes)
    return Machine.from_dict(d, source=f"<{name} variant>")


@pytest.fixture(scope="module")
def ref():
    m = Machine.load("helix-ref")
    return m, FiringPlanner(m)


@pytest.fixture(scope="module")
def mini():
    m = Machine.load("helix-mini")
    return m, FiringPlanner(m)


def first_chunk(planner, slicer, n=0, lines=4096):
    k0, lev = next(iter(planner.revolution(slicer, n, chunk_lines=lines)))
    assert k0 == 0 and lev.shape == (min(lines, planner.L), planner.N)
    return lev


def band_deviation(machine, planner, levels, lines):
    lo, hi, d = band_binder(machine, nozzle_volumes_pl(levels, machine.drop_volumes_pl), lines)
    return lo, hi, d, d / planner.density_pl_mm2 - 1.0


# -- density compensation ---------------------------------------------------------------------------

def test_uniform_binder_per_5mm_band_helix_ref(ref):
    m, p = ref
    lev = first_chunk(p, FullLines(m, 0, 4096))            # 4096 fully covered lines of helix-ref
    lo, hi, d, dev = band_deviation(m, p, lev, 4096)
    assert len(d) >= 80                                     # 60..492 mm in 5 mm bands
    assert np.max(np.abs(dev)) < 0.05, (lo[np.argmax(np.abs(dev))], dev.max(), dev.min())
    assert np.max(np.abs(dev)) < 0.01                      # in fact much better than the +-5 % asked
    # compensation is real: inner nozzles fire ~ r_in / r_out as much binder per line as outer ones
    v = nozzle_volumes_pl(lev, m.drop_volumes_pl)
    r = m.nozzle_radius_mm
    ratio = v[:50].mean() / v[-50:].mean()
    assert ratio == pytest.approx(r[:50].mean() / r[-50:].mean(), rel=0.02)
    assert ratio < 0.2


def test_uniform_binder_helix_mini_whole_revolution(mini):
    m, p = mini
    lev = firing(FullLines(m), 0)
    assert lev.shape == (m.lines_per_rev, m.num_nozzles) and lev.dtype == np.uint8
    lo, hi, d, dev = band_deviation(m, p, lev, m.lines_per_rev)
    assert np.max(np.abs(dev)) < 0.05
    # each nozzle individually on target to within one largest drop per revolution
    v = nozzle_volumes_pl(lev, m.drop_volumes_pl)
    assert np.all(np.abs(v - p.target_pl * m.lines_per_rev) <= m.drop_volumes_pl[-1] + 1e-9)


def test_revolution_boundary_is_continuous(mini):
    """The schedule runs on across revolutions: a window straddling the boundary is on target."""
    m, p = mini
    s = FullLines(m)
    a = firing(s, 4)[-300:]
    b = firing(s, 5)[:300]
    v = nozzle_volumes_pl(np.concatenate([a, b]), m.drop_volumes_pl)
    # error diffusion keeps every window within about one largest drop of its target
    assert np.all(np.abs(v - 600 * p.target_pl) <= 1.5 * m.drop_volumes_pl[-1])


# -- moire ----------------------------------------------------------------------------------------

def _across_spectrum_peak(vol: np.ndarray) -> float:
    """Peak / median of the power spectrum across neighbouring nozzles, averaged over lines.

    vol: float (K lines, J nozzles) binder volumes.  Lockstep or lattice-like phases concentrate
    power in a few spatial frequencies across the nozzles (stripes, moire); independent phases
    give a flat spectrum (ratio near 1)."""
    x = vol - vol.mean(axis=0)
    s = (np.abs(np.fft.rfft(x, axis=1)) ** 2).mean(axis=0)
    return float(s.max() / np.median(s))


def _diffuse_with_phases(c, vols, acc0, lines):
    """Plain nearest-level error diffusion with the given start accumulators (control patterns)."""
    vols = np.asarray(vols, float)
    mids = (vols[1:] + vols[:-1]) / 2
    acc = acc0.astype(float).copy()
    out = np.empty((lines, len(c)))
    for k in range(lines):
        acc += c
        q = np.searchsorted(mids, acc)
        out[k] = vols[q]
        acc -= vols[q]
    return out


def test_no_moire_between_neighbouring_nozzles(ref):
    m, p = ref
    lev = first_chunk(p, FullLines(m, 0, 2048), lines=2048)
    vols = np.asarray(m.drop_volumes_pl)
    worst = 0.0
    for j0 in (0, 700, 1500, 3000, 4500, 6016):            # inner edge (sparse firing) .. outer edge
        for k0 in (0, 1024):
            patch = vols[lev[k0:k0 + 512, j0:j0 + 128]]
            worst = max(worst, _across_spectrum_peak(patch))
            # neighbouring nozzles' firing sequences are uncorrelated
            x = patch - patch.mean(axis=0)
            for lag in (1, 2, 3):
                a, b = x[:, :-lag], x[:, lag:]
                corr = (a * b).sum(0) / np.sqrt((a * a).sum(0) * (b * b).sum(0))
                assert abs(corr.mean()) < 0.08, (j0, k0, lag, corr.mean())
    assert worst < 2.0
    # controls: the same metric flags lockstep and lattice (golden-ratio) phases at the inner edge
    c = p.target_pl[:128]
    lock = _diffuse_with_phases(c, vols, np.zeros(128), 512)
    lattice = _diffuse_with_phases(c, vols, (np.arange(128) * 0.6180339887 % 1 - 0.5) * vols[1], 512)
    assert _across_spectrum_peak(lock) > 3.0
    assert _across_spectrum_peak(lattice) > 3.0


# -- greyscale ----------------------------------------------------------------------------------

@pytest.mark.parametrize("bpp,vols", [(1, [0, 14]), (2, [0, 6, 12, 18]),
                                      (4, [0] + [2.0 * i + 1 for i in range(1, 16)])])
def test_bits_per_pixel(bpp, vols):
    m = machine_variant(bits_per_pixel=bpp, drop_volumes_pl=vols)
    p = FiringPlanner(m)
    lev = firing(FullLines(m), 0, machine=m)
    assert lev.dtype == np.uint8 and lev.max() <= 2 ** bpp - 1
    used = np.unique(lev)
    assert used[0] == 0
    if bpp > 1:
        assert len(used) >= 3                              # greyscale really used, not just on/off
    lo, hi, d, dev = band_deviation(m, p, lev, m.lines_per_rev)
    assert np.max(np.abs(dev)) < 0.05


def test_binder_fill_scales_binder_and_too_much_is_an_error():
    half = FiringPlanner(machine_variant(binder_fill=0.375))
    full = FiringPlanner(machine_variant(binder_fill=0.75))
    assert half.target_pl.sum() == pytest.approx(0.5 * full.target_pl.sum())
    m = machine_variant(lines_per_rev=2000)                 # arc per line at the outside >> pitch
    with pytest.raises(DatapathError, match=r"binder_fill 0.75 .*nozzle \d+.*largest drop.*lower binder_fill"):
        FiringPlanner(m)


# -- head seams -----------------------------------------------------------------------------------

def _per_radius_density(m, v, lines):
    """Binder per area on each distinct nozzle radius: (radii, pl/mm^2), both heads summed."""
    r = m.nozzle_radius_mm
    key = np.round(r / m.heads[0].pitch_mm).astype(np.int64)
    uk, inv = np.unique(key, return_inverse=True)
    vol = np.bincount(inv, weights=v)
    rr = np.bincount(inv, weights=r) / np.bincount(inv)
    return rr, vol / (2 * np.pi * rr * m.heads[0].pitch_mm * lines / m.lines_per_rev)


@pytest.mark.parametrize("policy", ["feather", "hard"])
def test_seams_get_binder_once(ref, policy):
    m0, _ = ref
    m = machine_variant("helix-ref", seam_policy=policy)
    p = FiringPlanner(m)
    lev = first_chunk(p, FullLines(m, 0, 4096))
    v = nozzle_volumes_pl(lev, m.drop_volumes_pl)
    rr, dens = _per_radius_density(m, v, 4096)
    assert len(rr) < m.num_nozzles                         # the overlaps really share radii
    for a, b in zip(m.heads, m.heads[1:]):
        seam = (rr >= b.radius_mm - 1e-3) & (rr <= a.last_radius_mm + 1e-3)
        assert 3 <= seam.sum() <= 5
        near = (np.abs(rr - b.radius_mm) < 40 * a.pitch_mm) & ~seam
        assert dens[seam] == pytest.approx(np.full(seam.sum(), dens[near].mean()), rel=0.04)
        if policy == "hard":                               # each overlap radius printed by one head only
            ia = np.arange(a.first, a.stop)[m.nozzle_radius_mm[a.first:a.stop] >= b.radius_mm - 1e-3]
            ib = np.arange(b.first, b.stop)[m.nozzle_radius_mm[b.first:b.stop] <= a.last_radius_mm + 1e-3]
            fires = np.concatenate([(v[ia] > 0), (v[ib] > 0)])
            assert fires.sum() == len(ia)
    lo, hi, d = band_binder(m, v, 4096)
    assert np.max(np.abs(d / p.density_pl_mm2 - 1)) < 0.01


# -- nozzle-outs ------------------------------------------------------------------------------------

def test_nozzle_outs_never_fire_and_neighbours_take_the_work(mini):
    m0, p0 = mini
    outs = [0, 100, 200, 201, 202, 427, 431, 600, 859]     # inner edge, a run of 3, seam twins, outer edge
    m = machine_variant(nozzles_out=outs)
    p = FiringPlanner(m)
    assert p.warnings == []
    lev = firing(FullLines(m), 0, machine=m)
    assert not lev[:, outs].any()
    v = nozzle_volumes_pl(lev, m.drop_volumes_pl)
    v0 = nozzle_volumes_pl(firing(FullLines(m0), 0, machine=m0), m0.drop_volumes_pl)
    assert v.sum() == pytest.approx(v0.sum(), rel=1e-3)
    for j in outs:                                          # work moved next door, not far away
        lo, hi = max(0, j - 5), min(m.num_nozzles, j + 6)
        assert v[lo:hi].sum() == pytest.approx(v0[lo:hi].sum(), rel=0.03), j
    lo_, hi_, d, dev = band_deviation(m, p, lev, m.lines_per_rev)
    assert np.max(np.abs(dev)) < 0.05
    assert np.max(np.abs(dev)) < 0.01


def test_disabled_seam_nozzle_hands_its_share_to_its_twin(mini):
    m0, p0 = mini
    h1 = m0.heads[1]
    j = h1.first + 1                                        # second nozzle of head 1, inside the overlap
    twin = int(np.argmin(np.abs(m0.nozzle_radius_mm[:h1.first] - m0.nozzle_radius_mm[j])))
    assert abs(m0.nozzle_radius_mm[twin] - m0.nozzle_radius_mm[j]) < 1e-3
    p = FiringPlanner(machine_variant(nozzles_out=[j]))
    assert p.target_pl[j] == 0 and not p.tile[:, j].any()
    assert p.target_pl[twin] == pytest.approx(p0.target_pl[twin] + p0.target_pl[j])
    others = np.setdiff1d(np.arange(m0.num_nozzles), [j, twin])
    assert np.array_equal(p.target_pl[others], p0.target_pl[others])


def test_nozzle_out_work_that_cannot_fit_is_reported():
    m = machine_variant("helix-mini", binder_fill=1.0, nozzles_out=[855, 856, 857, 858, 859])
    p = FiringPlanner(m)
    assert any("could not be moved" in w for w in p.warnings)
    assert not np.any(p.tile[:, 855:])


# -- coverage handling --------------------------------------------------------------------------------

def _half_disk_band(m):
    """bool (L, N): a half disk of the annulus plus a ring band of radii 40..60 mm on the other half."""
    L, N = m.lines_per_rev, m.num_nozzles
    ang = (np.arange(L)[:, None] * 2 * np.pi / L + m.nozzle_phase_rad[None, :]) % (2 * np.pi)
    r = m.nozzle_radius_mm[None, :]
    return (ang < np.pi) | ((r > 40) & (r < 60) & (ang > 4.0))


def test_zero_coverage_gives_no_drops(mini):
    m, p = mini
    cov = np.zeros((m.lines_per_rev, m.num_nozzles), bool)
    s = CoverageSlicer(m, cov)
    assert not firing(s, 0).any()
    assert not any(lev.any() for _, lev in p.revolution(s, 2, chunk_lines=777))


def test_runs_equal_coverage_and_chunks_equal_dense(mini):
    m, p = mini
    cov = _half_disk_band(m)
    s = CoverageSlicer(m, cov)
    for n in (0, 1, 2):
        dense = firing(s, n)
        assert np.array_equal(dense, p.levels_from_coverage(cov, n))
        assert not dense[~cov].any()                        # never a drop outside the part
        assert dense[cov].any()
        parts = list(p.revolution(s, n, chunk_lines=1000))
        assert [k0 for k0, _ in parts] == list(range(0, m.lines_per_rev, 1000))
        assert all(lev.dtype == np.uint8 and lev.shape[1] == m.num_nozzles for _, lev in parts)
        assert np.array_equal(np.concatenate([lev for _, lev in parts]), dense)
    # the layers differ (the schedule runs on with the absolute line), so spots don't stack identically
    assert not np.array_equal(firing(s, 0), firing(s, 1))


def test_deterministic_bytes(mini):
    m, p = mini
    cov = _half_disk_band(m)
    a = firing(CoverageSlicer(m, cov), 3)
    m2 = Machine.load("helix-mini")
    b = FiringPlanner(m2).firing(CoverageSlicer(m2, cov), 3)
    assert a.tobytes() == b.tobytes()


# -- bad input ---------------------------------------------------------------------------------------

class BadRuns:
    def __init__(self, machine, runs):
        self.machine, self._runs = machine, runs

    def runs(self, n):
        return self._runs


def test_bad_runs_are_named(mini):
    m, p = mini
    L, N = m.lines_per_rev, m.num_nozzles
    off = np.zeros(L + 1, np.int64)
    off[5:] = 2
    with pytest.raises(DatapathError, match=r"offsets has length 10, expected L\+1"):
        p.firing(BadRuns(m, (np.zeros(10, int), [], [])), 0)
    with pytest.raises(DatapathError, match=r"line 4: runs 0 .* and 1 .* overlap"):
        p.firing(BadRuns(m, (off, np.array([0, 5]), np.array([10, 20]))), 0)
    with pytest.raises(DatapathError, match=rf"line 4: run 1 covers nozzles 5:{N + 1}"):
        p.firing(BadRuns(m, (off, np.array([0, 5]), np.array([3, N + 1]))), 0)
    with pytest.raises(DatapathError, match=r"must return \(offsets, start, stop\)"):
        p.firing(BadRuns(m, None), 0)
    with pytest.raises(DatapathError, match=r"coverage must be bool"):
        p.levels_from_coverage(np.zeros((4, N), np.uint8), 0)
    with pytest.raises(DatapathError, match="chunk_lines"):
        next(p.revolution(FullLines(m), 0, chunk_lines=0))
    with pytest.raises(DatapathError, match="no .machine"):
        firing(object(), 0)


# -- the real slicer ---------------------------------------------------------------------------------

def test_with_real_slicer_propeller(mini):
    slicer_mod = pytest.importorskip("helixhost.slicer")
    builtin = pytest.importorskip("helixhost.builtin")
    m, p = mini
    s = slicer_mod.HelixSlicer(builtin.propeller(m), m)
    n = s.revolutions[len(s.revolutions) // 2]
    cov = s.coverage(n)
    assert cov.any()
    lev = firing(s, n, machine=m)
    assert np.array_equal(lev, p.levels_from_coverage(cov, n))
    assert not lev[~cov].any() and lev[cov].any()
    # binder per covered area is uniform between the inner and outer halves of the part
    v = nozzle_volumes_pl(lev, m.drop_volumes_pl)
    area = cov.sum(axis=0) * 2 * np.pi * m.nozzle_radius_mm / m.lines_per_rev * m.heads[0].pitch_mm
    ok = cov.sum(axis=0) > 200
    per_area = v[ok].sum() / area[ok].sum()
    assert per_area == pytest.approx(p.density_pl_mm2, rel=0.05)


def test_run_copy_and_mask_paths_agree(mini):
    """Sparse chunks copy run by run, dense ones use a byte mask: both give the same bytes."""
    m, _ = mini
    cov = _half_disk_band(m)
    cov[::7] = False                                        # some empty lines too
    s = CoverageSlicer(m, cov)
    loop, mask = FiringPlanner(m), FiringPlanner(m)
    loop.LOOP_COST_BYTES = 0.0                              # always copy runs one by one
    mask.LOOP_COST_BYTES = float("inf")                     # always build the mask
    for chunk in (1, 333, 4096):
        a = np.concatenate([lev for _, lev in loop.revolution(s, 1, chunk_lines=chunk)])
        b = np.concatenate([lev for _, lev in mask.revolution(s, 1, chunk_lines=chunk)])
        assert np.array_equal(a, b) and np.array_equal(a, loop.levels_from_coverage(cov, 1))


def test_planner_pickles_for_worker_processes(mini):
    import pickle
    m, p = mini
    cov = _half_disk_band(m)
    q = pickle.loads(pickle.dumps(p))
    assert np.array_equal(q.firing(CoverageSlicer(q.machine, cov), 2), p.firing(CoverageSlicer(m, cov), 2))
    with pytest.raises(DatapathError, match="period_lines"):
        FiringPlanner(m, period_lines=3)
