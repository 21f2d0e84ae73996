"""Column models for the packer (helixhost.planning.pack): a part's lowest and highest point over
every grid column, conservative but as tight in z as the surface allows.

The surface is sampled so that every point ``p`` of a triangle ``T`` lies within ``s`` (the sample
spacing, = the grid cell) of a sample ``q`` of the same triangle: each triangle gets a barycentric
grid whose sub-triangles' edges are <= s (a point of a triangle is within its longest edge of each of
its corners).  Then ``p``'s column is ``q``'s or a neighbour (so the model takes the 3 x 3 maximum /
minimum over columns, as before), and ``p``'s height differs from ``q``'s by at most ``s`` times the
sine of ``T``'s tilt, and never leaves ``T``'s own z range.  So a sample of triangle ``T`` bounds the
points it stands for by::

    hi = min(q_z + s * sin(tilt_T), max z of T)      lo = max(q_z - s * sin(tilt_T), min z of T)

Flat tops and bottoms (the common case: plates, trays, anything laid on a face) are exact, where the
old model padded every column by a whole cell up and down: two 3 mm parts stacked 3 mm apart needed
3 + 2 cells between them.  Vertical walls are clamped to their own end heights.
"""
from __future__ import annotations

import numpy as np
import trimesh
from scipy import ndimage


def surface_samples(mesh: trimesh.Trimesh, spacing: float) -> tuple:
    """(points (N, 3), triangle index (N,)): every surface point is within ``spacing`` of a point
    of its own triangle (that triangle's corners included)."""
    tri = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]          # (F, 3, 3)
    edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    n = np.maximum(1, np.ceil(edge / spacing - 1e-12)).astype(np.int64)
    pts, idx = [], []
    for k in np.unique(n):
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        keep = (i + j) <= k
        a = i[keep] / k
        b = j[keep] / k
        w = np.stack([1.0 - a - b, a, b], axis=1)                                       # (K, 3)
        sel = np.flatnonzero(n == k)
        pts.append(np.einsum("kc,fcd->fkd", w, tri[sel]).reshape(-1, 3))
        idx.append(np.repeat(sel, len(w)))
    return np.concatenate(pts), np.concatenate(idx)


def tilt_sines(tri: np.ndarray) -> np.ndarray:
    """sin of each triangle's tilt from the horizontal (1 for degenerate triangles: no bound)."""
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = np.linalg.norm(nrm, axis=1)
    nz = np.where(ln > 1e-12, np.abs(nrm[:, 2]) / np.where(ln > 1e-12, ln, 1.0), 0.0)
    return np.sqrt(np.maximum(0.0, 1.0 - nz * nz))


def column_bounds(samples, mesh: trimesh.Trimesh, R: np.ndarray, cell: float, cache: dict | None = None) -> tuple:
    """For the part rotated by R and moved to the origin corner: (ext, lo, hi) with lo/hi (fy, fx)
    float64 grids (+inf / -inf outside the footprint) bounding every surface point's z per column.
    ``cache``: a dict kept across calls for the same samples; the per-sample z bounds depend only on
    R's last row (a turn about z does not change them), so they are computed once per tilt."""
    pts, tix = samples
    key = ("z", np.asarray(R[2], dtype=np.float64).tobytes())
    zb = cache.get(key) if cache is not None else None
    if zb is None:
        tri = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]             # (F, 3, 3)
        z = pts @ R[2]
        z0 = float(z.min())
        z = z - z0
        tz = tri @ R[2] - z0                                                                   # (F, 3)
        pad = (cell * tilt_sines(tri @ R.T))[tix]
        zb = (np.maximum(z - pad, tz.min(axis=1)[tix]), np.minimum(z + pad, tz.max(axis=1)[tix]), float(z.max()))
        if cache is not None:
            cache[key] = zb
    zlo, zhi, zext = zb
    x = pts @ R[0]
    y = pts @ R[1]
    x = x - x.min()
    y = y - y.min()
    ext = np.array([x.max(), y.max(), zext])
    ix = np.floor(x / cell).astype(np.int64) + 1
    iy = np.floor(y / cell).astype(np.int64) + 1
    fx, fy = int(ix.max()) + 2, int(iy.max()) + 2
    key = iy * fx + ix
    order = np.argsort(key)
    ks = key[order]
    first = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    hi = np.full(fy * fx, -np.inf, dtype=np.float64)
    lo = np.full(fy * fx, np.inf, dtype=np.float64)
    hi[ks[first]] = np.maximum.reduceat(zhi[order], first)
    lo[ks[first]] = np.minimum.reduceat(zlo[order], first)
    hi = ndimage.maximum_filter(hi.reshape(fy, fx), size=3, mode="constant", cval=-np.inf)
    lo = ndimage.minimum_filter(lo.reshape(fy, fx), size=3, mode="constant", cval=np.inf)
    return ext, lo, hi


def footprint_sums(D: np.ndarray, z0: float, mask: np.ndarray, fft_n: int, cache: dict, col_cache: dict):
    """Sum of the height map (dilated ``D``, the floor z0 where empty) over the footprint ``mask``
    at every offset where the footprint lies inside the grid: (n - fy + 1, n - fx + 1), one FFT
    correlation (the map's transform is kept in ``cache`` until the map changes, the footprint's in
    ``col_cache``)."""
    from scipy import fft as sfft
    n = D.shape[0]
    fy, fx = mask.shape
    F = cache.get(("fft", fft_n))
    if F is None:
        Dc = (np.where(np.isfinite(D), D, z0) - z0).astype(np.float32)     # float32: a heuristic's sums
        F = cache[("fft", fft_n)] = sfft.rfft2(Dc, s=(fft_n, fft_n), workers=1)
    M = col_cache.get(fft_n)
    if M is None:
        M = col_cache[fft_n] = sfft.rfft2(mask[::-1, ::-1].astype(np.float32), s=(fft_n, fft_n), workers=1)
    full = sfft.irfft2(F * M, s=(fft_n, fft_n), workers=1)
    return full[fy - 1:n, fx - 1:n].astype(np.float64) + z0 * float(mask.sum())
