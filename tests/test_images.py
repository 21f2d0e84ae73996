"""Flattened images, projection disks and the preview, on coverage arrays made here."""
from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from helixhost.images import (coverage_image, disk_array, disk_image, levels_image, preview_image,
                              subsample_runs, write_revolution)
from helixhost.machine import Machine


@pytest.fixture(scope="module")
def mini():
    return Machine.load("helix-mini")


def test_orientation_outermost_nozzle_at_top_line_k_at_x(mini):
    L, N = 40, 12
    cov = np.zeros((L, N), bool)
    cov[7, N - 1] = True                       # outermost nozzle at line 7
    cov[30, 0] = True                          # innermost nozzle at line 30
    im = coverage_image(cov)
    assert im.mode == "1" and im.size == (L, N)
    a = np.array(im)                           # (N, L), True = white
    assert not a[0, 7] and not a[N - 1, 30]
    assert a.sum() == L * N - 2
    assert np.array_equal(~a, cov.T[::-1])


@pytest.mark.parametrize("L,N", [(8, 3), (13, 5), (1001, 77)])
def test_coverage_image_roundtrip_any_width(L, N):
    cov = np.random.default_rng(L).random((L, N)) < 0.3
    a = np.array(coverage_image(cov))
    assert np.array_equal(~a[::-1].T, cov)


def test_coverage_image_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        coverage_image(np.zeros(5, bool))
    with pytest.raises(ValueError, match="bool"):
        coverage_image(np.zeros((4, 4), np.uint8))


def test_levels_image_greys():
    lv = np.array([[0, 1, 2, 3]], np.uint8).T        # (L=4, N=1)
    im = levels_image(lv, 2)
    assert im.mode == "L" and im.size == (4, 1)
    g = np.array(im)[0]
    assert g[0] == 255 and g[3] == 0 and 255 > g[1] > g[2] > 0
    assert g[1] == 170 and g[2] == 85
    with pytest.raises(ValueError, match="0..3"):
        levels_image(np.full((2, 2), 4, np.uint8), 2)


def _point_px(mini, size, r, ang):
    R = mini.r_max_mm * 1.03
    x, y = r * math.cos(ang), r * math.sin(ang)
    col = int((x + R) / (2 * R) * size)
    row = int((R - y) / (2 * R) * size)
    return row, col


def test_disk_polar_mapping(mini):
    L, N = mini.lines_per_rev, mini.num_nozzles
    cov = np.zeros((L, N), bool)
    # a wedge of lines 0..L/8 on the outer half of the first head: angles 0..45 deg, radius ~ 30..50
    j0, j1 = 140, 420
    cov[: L // 8, j0:j1] = True
    d = disk_array(cov, mini, size=512)
    assert d.shape == (512, 512) and d.dtype == np.uint8
    r_mid = 0.5 * (mini.nozzle_radius_mm[j0] + mini.nozzle_radius_mm[j1 - 1])
    row, col = _point_px(mini, 512, r_mid, math.radians(22.5))
    assert d[row, col] < 30                       # black inside the wedge (+x, +y quadrant, upper right)
    row, col = _point_px(mini, 512, r_mid, math.radians(-22.5))
    assert d[row, col] > 240                      # white in the mirror image below the x axis
    row, col = _point_px(mini, 512, r_mid, math.radians(180 + 22.5))
    assert d[row, col] > 240
    assert d[256, 256] == 255                     # centre (inside r_min): nothing
    # faint annulus edges drawn, not black
    row, col = _point_px(mini, 512, mini.r_max_mm, math.radians(200))
    assert 150 < d[max(row - 1, 0):row + 2, col - 1:col + 2].min() < 255


def test_disk_respects_head_phase(mini):
    """Head 2 trails by 3 degrees: its line 0 sits at +3 deg."""
    L, N = mini.lines_per_rev, mini.num_nozzles
    h = mini.heads[1]
    cov = np.zeros((L, N), bool)
    dk = int(round(math.radians(2.0) / (2 * math.pi) * L))
    cov[:dk, h.first + 100:h.first + 300] = True          # 2 degrees of lines
    d = disk_array(cov, mini, size=1024, supersample=1)
    r = mini.nozzle_radius_mm[h.first + 200]
    assert d[_point_px(mini, 1024, r, math.radians(4.0))] < 30        # 3..5 deg: black
    assert d[_point_px(mini, 1024, r, math.radians(1.0))] > 240       # 0..2 deg: empty (phase shift)


def test_disk_rejects_wrong_shape(mini):
    with pytest.raises(ValueError, match="does not match machine"):
        disk_image(np.zeros((10, 10), bool), mini)


def test_write_revolution(tmp_path, mini):
    L, N = mini.lines_per_rev, mini.num_nozzles
    cov = np.zeros((L, N), bool)
    cov[100:200, 10:20] = True
    flat, disk = write_revolution(tmp_path / "out", 7, cov, mini, disk_size=256)
    assert flat.name == "rev_00007.png" and disk.name == "rev_00007_disk.png"
    im = Image.open(flat)
    assert im.mode == "1" and im.size == (L, N)
    assert np.array_equal(~np.array(im)[::-1].T, cov)
    dm = Image.open(disk)
    assert dm.size == (256, 256) and np.array(dm).min() < 128


def test_subsample_runs_matches_dense():
    rng = np.random.default_rng(3)
    L, N = 50, 40
    cov = rng.random((L, N)) < 0.4
    # CSR runs from the dense array
    offsets, start, stop = [0], [], []
    for k in range(L):
        row = np.concatenate([[False], cov[k], [False]]).astype(np.int8)
        e = np.flatnonzero(np.diff(row))
        start += e[0::2].tolist()
        stop += e[1::2].tolist()
        offsets.append(len(start))
    lines = np.arange(0, L, 3)
    nozzles = np.arange(1, N, 4)
    sub = subsample_runs((np.array(offsets), np.array(start), np.array(stop)), N, lines, nozzles)
    assert np.array_equal(sub, cov[np.ix_(lines, nozzles)])


class FakeSlicer:
    """A stand-in *input* (not the thing under test): coverage of a cylinder r 40..60 mm, 4 revolutions."""

    def __init__(self, m):
        self.machine = m
        self.revolutions = range(3, 7)
        self.name = "cylinder"

    def coverage(self, n):
        L = self.machine.lines_per_rev
        r = self.machine.nozzle_radius_mm
        cov = np.zeros((L, len(r)), bool)
        cov[: L // 3, (r > 40) & (r < 60)] = True
        return cov


def test_preview_draws_something_labelled(mini):
    im = preview_image(FakeSlicer(mini), size=(800, 600))
    assert im.mode == "RGB" and im.size == (800, 600)
    a = np.asarray(im).astype(int)
    coloured = (np.abs(a[..., 0] - a[..., 2]) > 40)          # height colours, not greys
    assert coloured[80:].sum() > 2000
    assert (a[:60] < 100).all(axis=2).sum() > 50              # a dark text label at the top
