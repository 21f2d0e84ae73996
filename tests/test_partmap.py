"""The live disk's part-label map (helixhost.host.partmap, issue 13), judged against the disk picture itself:
each part sliced on its own by the slicer (HelixSlicer coverage -> the live preview's pooling -> the disk
picture's renderer) must land on the pixels the map gives that part, and nowhere the map gives another."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
import yaml

from helixhost.geometry.machine import Machine
from helixhost.geometry.model import prepare
from helixhost.geometry.slicer import HelixSlicer
from helixhost.host.partmap import DISK_SIZE, decode_label_png, label_image, label_png
from helixhost.host.printing.pictures import LivePictures


def _job(tmp_path, radius=50.0, copies=3, height=6.0, side=10.0):
    trimesh.creation.box(extents=[side, side, height]).export(tmp_path / "box.stl")
    p = tmp_path / "boxes.yaml"
    p.write_text(yaml.safe_dump({"name": "boxes", "parts": [{"file": "box.stl", "translate_mm": [radius, 0, 0],
                                                               "copies": copies}]}))
    return str(p)


def _disk_dark(mesh, m, n) -> np.ndarray:
    """Where the live disk picture of revolution n shows this mesh: its coverage pooled as the live preview
    (128 nozzle groups x 720 line columns, max) and drawn by the disk renderer (dark = covered)."""
    cov = HelixSlicer(mesh, m).coverage(n)                                       # (L, N)
    L, N = cov.shape
    groups = (np.arange(min(128, N)) * N) // min(128, N)
    g = np.maximum.reduceat(cov, groups, axis=1)                                 # (L, G)
    cols = min(720, L)
    col = (np.arange(L) * cols) // L
    starts = np.flatnonzero(np.r_[True, col[1:] != col[:-1]])
    pv = np.maximum.reduceat(g, starts, axis=0).T[::-1]                           # (G, cols), outermost first
    grey = np.where(pv, 0, 255).astype(np.uint8)
    rgb = LivePictures(m).render_disk(grey, None, size=DISK_SIZE)
    return rgb[..., 0] == 0


@pytest.mark.parametrize("profile", ["helix-mini", "helix-ref"])
def test_labels_sit_where_the_disk_shows_each_part(tmp_path, profile):
    m = Machine.load(profile)
    # each straddles a head seam (phase 3 / 2 degrees)
    radius, side = (50.0, 10.0) if profile == "helix-mini" else (132.0, 40.0)
    pm = prepare(_job(tmp_path, radius=radius, side=side), m)
    n = 5
    lab = label_image(pm.part_meshes, m, n)
    assert lab.shape == (DISK_SIZE, DISK_SIZE)
    assert set(np.unique(lab)) == {0, 1, 2, 3}
    for i, mesh in enumerate(pm.part_meshes, 1):
        dark = _disk_dark(mesh, m, n)
        mine = lab == i
        assert dark.sum() > 20 and mine.sum() > 20
        # the map gives the part nearly every pixel the disk shows it on, and little else (edge pixels differ:
        # the picture max-pools a pixel's samples, the map takes its centre)
        assert (dark & mine).sum() >= 0.85 * dark.sum(), (i, (dark & mine).sum(), dark.sum())
        assert (dark & mine).sum() >= 0.75 * mine.sum(), (i, (dark & mine).sum(), mine.sum())
        others = (lab > 0) & ~mine
        assert not (dark & others).any(), f"part {i} shows on pixels the map gives another part"


def test_label_png_round_trip_and_revolutions_outside_the_part(tmp_path):
    m = Machine.load("helix-mini")
    pm = prepare(_job(tmp_path, height=2.0), m)
    lab = label_image(pm.part_meshes, m, 2)
    assert np.array_equal(decode_label_png(label_png(lab)), lab)
    big = np.arange(DISK_SIZE * DISK_SIZE, dtype=np.uint16).reshape(DISK_SIZE, DISK_SIZE) % 700
    assert np.array_equal(decode_label_png(label_png(big)), big)      # more than 255 parts survive
    above = int(2.0 / m.layer_mm) + 3                                   # above the parts: nothing
    assert not label_image(pm.part_meshes, m, above).any()
