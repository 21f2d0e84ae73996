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


def _pixels(machine, size: int):
    """(rows, cols) of the annulus' pixels and the machine xy (mm) of the sample each shows."""
    m = machine
    R = m.r_max_mm * DISK_SPAN
    c = (np.arange(size) + 0.5) / size * 2 * R - R
    x, y = np.meshgrid(c, -c)
    r = np.hypot(x, y)
    inside = (r >= m.r_min_mm) & (r <= m.r_max_mm)
    rows, cols = np.nonzero(inside)
    rr = r[rows, cols]
    th = np.arctan2(y[rows, cols], x[rows, cols])
    order = np.argsort(m.nozzle_radius_mm, kind="stable")
    edges = m.nozzle_radius_mm[order]
    j = np.clip(np.searchsorted(edges, rr) - 1, 0, m.num_nozzles - 1)
    a = th + m.nozzle_phase_rad[order][j]
    return rows, cols, np.column_stack([rr * np.cos(a), rr * np.sin(a)])


def _section(mesh, z: float) -> np.ndarray:
    """Segments (S, 2, 2) xy of the mesh's plane section at height z (empty when the plane misses it)."""
    lo, hi = mesh.bounds
    if not lo[2] < z < hi[2]:
        return np.zeros((0, 2, 2))
    from trimesh.intersections import mesh_plane
    seg = mesh_plane(mesh, plane_normal=[0.0, 0.0, 1.0], plane_origin=[0.0, 0.0, float(z)])
    return np.asarray(seg, dtype=float)[:, :, :2] if len(seg) else np.zeros((0, 2, 2))


def _inside(pts: np.ndarray, seg: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Even-odd rule: which points lie inside the closed curves the segments make up."""
    out = np.zeros(len(pts), dtype=bool)
    if not len(seg) or not len(pts):
        return out
    x1, y1, x2, y2 = seg[:, 0, 0], seg[:, 0, 1], seg[:, 1, 0], seg[:, 1, 1]
    dy = np.where(y2 == y1, 1.0, y2 - y1)
    step = max(1, chunk * 256 // max(1, len(seg)))
    for i in range(0, len(pts), step):
        px, py = pts[i:i + step, 0:1], pts[i:i + step, 1:2]
        crosses = (y1 > py) != (y2 > py)
        xint = x1 + (py - y1) * (x2 - x1) / dy
        out[i:i + step] = (np.count_nonzero(crosses & (px < xint), axis=1) % 2) == 1
    return out


def label_image(meshes: list, machine, n: int, size: int = DISK_SIZE) -> np.ndarray:
    """uint16 (size, size): the 1-based part at each disk pixel for revolution ``n``, 0 where none.
    ``meshes``: the placed part meshes in part order (index 1 = meshes[0])."""
    m = machine
    z = m.z0_mm + (n + 0.5) * m.layer_mm
    out = np.zeros((size, size), dtype=np.uint16)
    rows, cols, pts = _pixels(m, size)
    for i, mesh in enumerate(meshes, 1):
        seg = _section(mesh, z)
        if not len(seg):
            continue
        lo, hi = seg.reshape(-1, 2).min(axis=0), seg.reshape(-1, 2).max(axis=0)
        cand = np.flatnonzero((pts[:, 0] >= lo[0]) & (pts[:, 0] <= hi[0]) & (pts[:, 1] >= lo[1]) & (pts[:, 1] <= hi[1]))
        if not len(cand):
            continue
        hit = cand[_inside(pts[cand], seg)]
        free = out[rows[hit], cols[hit]] == 0          # parts are apart: a tie only at a shared edge
        out[rows[hit[free]], cols[hit[free]]] = i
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
