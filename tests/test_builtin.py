"""The built-in propeller: closed, outward, fits helix-mini, conical bore, deterministic."""
from __future__ import annotations

import numpy as np
import pytest

from helixhost.builtin import propeller
from helixhost.machine import Machine
from helixhost.model import prepare


@pytest.fixture(scope="module")
def mini():
    return Machine.load("helix-mini")


@pytest.fixture(scope="module")
def prop(mini):
    return propeller(mini)


def test_watertight_and_positive(prop):
    assert prop.is_watertight and prop.is_winding_consistent
    assert prop.volume > 0
    assert len(prop.split(only_watertight=False, repair=False)) == 1


def test_fits_helix_mini(prop, mini):
    b = prop.bounds
    assert b[0, 2] == pytest.approx(mini.z0_mm)
    assert 10.0 <= b[1, 2] - b[0, 2] <= 14.0
    axis = np.array([0.5 * (mini.r_min_mm + mini.r_max_mm), 0.0])
    assert abs(axis[0] - 50.0) < 0.5
    r_from_axis = np.hypot(*(prop.vertices[:, :2] - axis).T)
    assert 2 * r_from_axis.max() <= 54.0
    pm = prepare(prop, mini)                   # raises if it does not fit
    assert mini.r_min_mm <= pm.parts[0].r_min_mm and pm.parts[0].r_max_mm <= mini.r_max_mm


def _bore_radius(mesh, centre, z):
    """Radius at height z where material starts, going out from the hub axis (several directions)."""
    r = np.linspace(0.05, 8.0, 400)
    out = []
    for a in np.linspace(0, 2 * np.pi, 6, endpoint=False):
        pts = np.column_stack([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a), np.full_like(r, z)])
        inside = mesh.contains(pts)
        assert inside.any(), "no material found around the bore"
        out.append(r[np.argmax(inside)])
    return float(np.median(out))


def test_conical_bore(prop, mini):
    centre = (0.5 * (mini.r_min_mm + mini.r_max_mm), 0.0)
    h = prop.bounds[1, 2] - prop.bounds[0, 2]
    bottom = _bore_radius(prop, centre, prop.bounds[0, 2] + 0.05 * h)
    top = _bore_radius(prop, centre, prop.bounds[0, 2] + 0.95 * h)
    assert bottom > 0.5                        # there is a bore at all
    assert top > bottom + 1.0                  # narrow at the bottom, wider at the top
    assert not prop.contains([[centre[0], centre[1], prop.bounds[0, 2] + 0.5 * h]])[0]


def test_three_blades_twisted(prop, mini):
    """At mid-blade radius, a ring around the hub meets material in 3 separate arcs."""
    c = 0.5 * (mini.r_min_mm + mini.r_max_mm)
    a = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    hits = []
    for z in (prop.bounds[0, 2] + 6.0,):
        ring = np.column_stack([c + 18 * np.cos(a), 18 * np.sin(a), np.full_like(a, z)])
        hits = prop.contains(ring)
    runs = np.count_nonzero(hits & ~np.roll(hits, 1))
    assert runs == 3
    # twist: the blade's angular centre at the blade's top differs between root and tip
    def span(rr):
        zs = np.linspace(prop.bounds[0, 2], prop.bounds[1, 2], 121)
        pts = np.column_stack([np.full_like(zs, c + rr), np.zeros_like(zs), zs])
        inside = prop.contains(pts)
        return np.ptp(zs[inside]) if inside.any() else 0.0
    assert span(10.0) > span(24.0) + 0.5       # steep at the root, flatter at the tip


def test_deterministic_and_scaled_for_other_machine(prop, mini):
    again = propeller(mini)
    assert np.array_equal(again.vertices, prop.vertices) and np.array_equal(again.faces, prop.faces)
    ref = Machine.load("helix-ref")
    big = propeller(ref)
    assert big.is_watertight and big.volume > prop.volume * 100
    pm = prepare(big, ref)
    assert ref.r_min_mm <= pm.parts[0].r_min_mm and pm.parts[0].r_max_mm <= ref.r_max_mm
    assert propeller().vertices.shape == prop.vertices.shape          # default machine = helix-mini
