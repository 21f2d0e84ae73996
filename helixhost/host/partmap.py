"""Which part is at each pixel of the live disk (issue 13: click a part on the dashboard's disk to exclude it).

A part-label image of revolution ``n`` on exactly the grid of the live projection disk
(:meth:`helixhost.host.printing.pictures.LivePictures.render_disk`: ``size`` x ``size`` pixels spanning
``+-1.02 r_max`` on both axes, y up, pixel centres at ``(i + 0.5) / size``), so a pointer over the disk
picture looks up the very pixel it sees.  Pixel value = 1-based part index (as the estimate and the
exclude API number parts), 0 = no part; sent as an RGB PNG with ``index = R * 256 + G`` (B = 0), so up to
65,535 parts survive any viewer.

What a pixel shows: the disk picture maps pixel angle ``th`` (from ``phi0``) to line ``k = th / 2 pi * L``
and its radius to the nozzle there, which fired at machine angle ``phi0 + th + nozzle_phase_rad[j]``.  So
the label of a pixel is the part whose cross-section at the revolution's height contains the machine
point ``r * (cos, sin)(phi0 + th + phase_j)``.  The cross-section is the plane section of each placed part
mesh at the revolution's middle height ``z0 + (n + 1/2) s`` (the helicoid rises ``s`` = 0.4 mm per
revolution: a wall sloped more than a few degrees moves well under a pixel), tested by the even-odd rule
on the section's segments (no ring assembly needed, holes come out right).
"""
from __future__ import annotations

import io
import math

import numpy as np

__all__ = ["DISK_SIZE", "DISK_SPAN", "label_image", "label_png", "decode_label_png", "disk_frame"]

DISK_SIZE = 256          # the live disk picture's size (LivePictures.render_disk)
DISK_SPAN = 1.02         # ... spanning +-DISK_SPAN * r_max


def disk_frame(machine, size: int = DISK_SIZE) -> dict:
    """How the disk's pixels map to machine millimetres (for clients and tests)."""
    R = machine.r_max_mm * DISK_SPAN
    return {"size": int(size), "span_mm": round(R, 6), "r_min_mm": machine.r_min_mm, "r_max_mm": machine.r_max_mm,
            "phi0_deg": math.degrees(machine.phi0_rad),
            "pixel": "x_mm = (col + 0.5) / size * 2 * span_mm - span_mm; y_mm = span_mm - (row + 0.5) / size * 2 * span_mm"}


_PHASES: dict = {}


def _grid(machine, size: int):
    """The disk picture's pixel grid: (x, y, r) mm of each pixel centre, the annulus mask, and the phase
    (rad) of the nozzle the picture shows at each pixel's radius (render_disk's nozzle lookup)."""
    m = machine
    R = m.r_max_mm * DISK_SPAN
    c = (np.arange(size) + 0.5) / size * 2 * R - R
    x, y = np.meshgrid(c, -c)
    r = np.hypot(x, y)
    inside = (r >= m.r_min_mm) & (r <= m.r_max_mm)
    order = np.argsort(m.nozzle_radius_mm, kind="stable")
    j = np.clip(np.searchsorted(m.nozzle_radius_mm[order], r) - 1, 0, m.num_nozzles - 1)
    return x, y, r, inside, m.nozzle_phase_rad[order][j]


def _phases(machine, size: int) -> list[tuple[float, np.ndarray]]:
    """[(phase_rad, mask)]: the annulus pixels whose nozzle (the disk picture's nozzle at that radius) has
    that angular phase; one entry per distinct head phase (cached per machine object and size)."""
    key = (id(machine), size)
    hit = _PHASES.get(key)
    if hit is not None and hit[0] is machine:
        return hit[1]
    if len(_PHASES) > 8:
        _PHASES.clear()
    _, _, _, inside, ph = _grid(machine, size)
    out = [(float(p), inside & (ph == p)) for p in np.unique(ph[inside])]
    _PHASES[key] = (machine, out)
    return out


def _pixels(machine, size: int):
    """(rows, cols) of the annulus' pixels and the machine xy (mm) of the sample each shows (for checks
    and the benchmark's baseline)."""
    x, y, r, inside, ph = _grid(machine, size)
    rows, cols = np.nonzero(inside)
    rr = r[rows, cols]
    a = np.arctan2(y[rows, cols], x[rows, cols]) + ph[rows, cols]
    return rows, cols, np.column_stack([rr * np.cos(a), rr * np.sin(a)])


def _section(mesh, z: float) -> np.ndarray:
    """Segments (S, 2, 2) xy of the mesh's plane section at height z (empty when the plane misses it): each
    triangle with vertices on both sides (a vertex at z counts as above, so the curves close) gives the
    segment between its two crossing edges."""
    lo, hi = mesh.bounds
    if not lo[2] < z < hi[2]:
        return np.zeros((0, 2, 2))
    tri = mesh.triangles                                   # (F, 3, 3), cached by trimesh
    above = tri[:, :, 2] >= z
    na = above.sum(axis=1)
    t = tri[(na == 1) | (na == 2)]
    if not len(t):
        return np.zeros((0, 2, 2))
    ab = t[:, :, 2] >= z
    lone = np.where(ab.sum(axis=1) == 1, np.argmax(ab, axis=1), np.argmin(ab, axis=1))   # the odd vertex out
    f = np.arange(len(t))
    a, b, c = t[f, lone], t[f, (lone + 1) % 3], t[f, (lone + 2) % 3]

    def cross(p, q):
        w = (z - p[:, 2]) / (q[:, 2] - p[:, 2])
        return p[:, :2] + w[:, None] * (q[:, :2] - p[:, :2])
    return np.stack([cross(a, b), cross(a, c)], axis=1)


def _fill(seg: np.ndarray, size: int, R: float) -> tuple[int, int, np.ndarray]:
    """(row0, col0, bool window): the pixel centres of the +-R square (y up) inside the closed curves the
    segments make up, by the even-odd rule (a scanline per pixel row, crossings sorted and paired), as a
    window of the grid whose top-left pixel is (row0, col0)."""
    empty = (0, 0, np.zeros((0, 0), dtype=bool))
    if not len(seg):
        return empty
    x1, y1, x2, y2 = seg[:, 0, 0], seg[:, 0, 1], seg[:, 1, 0], seg[:, 1, 1]
    k = size / (2 * R)
    ya, yb = np.minimum(y1, y2), np.maximum(y1, y2)
    # row i has its centre yc = R - (i + 1/2) / k; a segment crosses it when ya <= yc < yb
    i_hi = np.floor((R - ya) * k - 0.5).astype(np.int64)
    i_lo = np.floor((R - yb) * k - 0.5).astype(np.int64) + 1
    i_lo, i_hi = np.maximum(i_lo, 0), np.minimum(i_hi, size - 1)
    cnt = np.maximum(i_hi - i_lo + 1, 0)
    if not cnt.sum():
        return empty
    sidx = np.repeat(np.arange(len(seg)), cnt)
    row = i_lo[sidx] + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    yc = R - (row + 0.5) / k
    xint = x1[sidx] + (yc - y1[sidx]) * (x2[sidx] - x1[sidx]) / (y2[sidx] - y1[sidx])
    o = np.lexsort((xint, row))
    row, xint = row[o], xint[o]
    first = np.r_[0, np.flatnonzero(np.diff(row)) + 1]
    rank = np.arange(len(row)) - np.repeat(first, np.diff(np.r_[first, len(row)]))
    a = np.flatnonzero((rank % 2 == 0)[:-1] & (row[1:] == row[:-1]))      # each opening crossing with its pair
    c0 = np.clip(np.ceil((xint[a] + R) * k - 0.5), 0, size).astype(np.int64)
    c1 = np.clip(np.ceil((xint[a + 1] + R) * k - 0.5), 0, size).astype(np.int64)
    keep = c1 > c0
    if not keep.any():
        return 0, 0, np.zeros((0, 0), dtype=bool)
    r, c0, c1 = row[a][keep], c0[keep], c1[keep]
    r_lo, k_lo = int(r.min()), int(c0.min())                # only the part's window of the grid
    d = np.zeros((int(r.max()) - r_lo + 1, int(c1.max()) - k_lo + 1), dtype=np.int32)
    np.add.at(d, (r - r_lo, c0 - k_lo), 1)
    np.add.at(d, (r - r_lo, c1 - k_lo), -1)
    return r_lo, k_lo, np.cumsum(d[:, :-1], axis=1) > 0


def label_image(meshes: list, machine, n: int, size: int = DISK_SIZE) -> np.ndarray:
    """uint16 (size, size): the 1-based part at each disk pixel for revolution ``n``, 0 where none.
    ``meshes``: the placed part meshes in part order (index 1 = meshes[0]).  Per head phase, the section is
    turned back by the phase into the picture's frame and scan-filled on the pixel grid."""
    m = machine
    z = m.z0_mm + (n + 0.5) * m.layer_mm
    R = m.r_max_mm * DISK_SPAN
    out = np.zeros((size, size), dtype=np.uint16)
    phases = _phases(m, size)
    for i, mesh in enumerate(meshes, 1):
        seg = _section(mesh, z)
        if not len(seg):
            continue
        for ph, mask in phases:
            c, s_ = np.cos(-ph), np.sin(-ph)
            rot = np.stack([seg[..., 0] * c - seg[..., 1] * s_, seg[..., 0] * s_ + seg[..., 1] * c], axis=-1)
            r0, c0, win = _fill(rot, size, R)
            if not win.size:
                continue
            sub = out[r0:r0 + win.shape[0], c0:c0 + win.shape[1]]          # a view: written in place
            hit = win & mask[r0:r0 + win.shape[0], c0:c0 + win.shape[1]] & (sub == 0)   # apart: ties only at edges
            sub[hit] = i
    return out


def label_png(labels: np.ndarray) -> bytes:
    """RGB PNG of a label image: R = index >> 8, G = index & 255, B = 0."""
    from PIL import Image
    rgb = np.zeros(labels.shape + (3,), dtype=np.uint8)
    rgb[..., 0] = labels >> 8
    rgb[..., 1] = labels & 255
    buf = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buf, format="PNG")
    return buf.getvalue()


def decode_label_png(data: bytes) -> np.ndarray:
    """Inverse of :func:`label_png`."""
    from PIL import Image
    rgb = np.asarray(Image.open(io.BytesIO(data)).convert("RGB")).astype(np.uint16)
    return (rgb[..., 0] << 8) | rgb[..., 1]
