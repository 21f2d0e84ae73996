"""Bleed compensation: an exact erosion of the sliced samples on the print grid.

Binder wicks into the sand, so a printed sample binds sand up to ``bleed_xy_mm`` beside it and
``bleed_z_mm`` above and below it.  To print the model's size, a sample is fired only where the model
holds the whole neighbourhood of that size.

The rule (exact on the print grid)
-----------------------------------
Every head ``h`` samples the helicoid on its own lattice: nozzle radii ``r_j = r_h + p_h*j``, the
machine's lines ``A = n*L + k`` (absolute, so a shift of ``L`` lines is the same angle one revolution
(one layer pitch ``s``) higher), the head's phase and dz.  For the erosion this lattice is continued by
``W = floor(bleed_xy / p_h)`` virtual nozzles beyond both ends of the head (sampled from the mesh like
real ones), so a head's edge and the seams see the model beyond them.  Sample ``(A, j)`` of head ``h`` is
kept iff it is inside the model and so is every lattice point ``(A + m*L + d, j + dj)`` with

    ((dj * p_h)**2 + (r_j * 2*pi*d / L)**2) / bleed_xy**2  +  (m * s)**2 / bleed_z**2  <=  1

(radial distance via the nozzle radii, tangential via the arc ``r * dphi`` at the sample's radius,
vertical via whole revolutions of the helix; with ``bleed_xy = 0`` only ``d = dj = 0`` and with
``bleed_z = 0`` only ``m = 0`` take part).  The neighbourhood is an ellipsoid with semi-axes
``(bleed_xy, bleed_xy, bleed_z)``, so a sphere of radius R prints as the sphere R - b and a box loses
``bleed_xy`` at its sides and ``bleed_z`` at its top and bottom.  The rise of ``d*s/L`` between
neighbouring lines (under 0.001 mm on the shipped machines) is not counted as vertical distance.

How it is computed
------------------
The ellipsoid is the union, over revolution offsets ``m`` and nozzle offsets ``dj``, of tangential
segments ``|d| <= h(m, dj, j) = floor(sqrt(rho_m**2 - (dj*p)**2) / (r_j*2*pi/L))`` with
``rho_m = bleed_xy * sqrt(1 - (m*s/bleed_z)**2)``.  So sample ``(A, j)`` is kept iff, for every term
``(m, dj)``, the run of inside lines through ``(A + m*L, j + dj)`` reaches ``h`` lines both ways.  Per head
and revolution the slicer's runs (per line, along the nozzles) are turned into runs per nozzle column
along the lines (:func:`transpose_runs`: the work follows run boundaries, never lines x nozzles), each
term shrinks them by its ``h``, a sweep keeps what every term keeps, and the result is transposed back.
Only the lines and nozzles where the head has coverage (plus the neighbourhood) are looked at.
"""
from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict

import numpy as np

from .runs import merge_sorted, to_csr, transpose_runs

__all__ = ["BleedEroder", "vanishing_parts", "transpose_runs"]


class _Head:
    __slots__ = ("index", "first", "nozzles", "group", "W", "H", "ext_r", "terms")


class BleedEroder:
    """Compensated runs for a :class:`helixhost.slicer.HelixSlicer` (its ``runs(n)`` calls :meth:`runs`)."""

    def __init__(self, slicer, bleed_xy_mm: float | None = None, bleed_z_mm: float | None = None):
        m = slicer.machine
        c = m.compensation
        self.slicer = slicer
        self.bxy = float(c.bleed_xy_mm if bleed_xy_mm is None else bleed_xy_mm)
        self.bz = float(c.bleed_z_mm if bleed_z_mm is None else bleed_z_mm)
        L, s = m.lines_per_rev, m.layer_mm
        self.L, self.N = L, m.num_nozzles
        M = int(math.floor(self.bz / s + 1e-9)) if self.bz > 0 else 0
        self.moffsets = list(range(-M, M + 1))
        rho = {}
        for mo in self.moffsets:
            f = 1.0 - (mo * s / self.bz) ** 2 if self.bz > 0 else 1.0
            rho[mo] = self.bxy * math.sqrt(max(f, 0.0))
        self.heads = []
        for h in m.heads:
            gi = next(i for i, g in enumerate(slicer._groups) if any(first == h.first for _, first in g.heads))
            e = _Head()
            e.index, e.first, e.nozzles, e.group = h.index, h.first, h.nozzles, gi
            p = h.pitch_mm
            e.W = int(math.floor(self.bxy / p + 1e-9)) if self.bxy > 0 else 0
            e.ext_r = h.radius_mm + p * (np.arange(h.nozzles + 2 * e.W, dtype=np.float64) - e.W)
            r_real = np.asarray(m.nozzle_radius_mm[h.first:h.stop], dtype=np.float64)
            arc = r_real * 2 * math.pi / L                          # mm per line at each real nozzle
            terms = []
            hmax = 0
            for mo in self.moffsets:
                for dj in range(-e.W, e.W + 1):
                    rem = rho[mo] ** 2 - (dj * p) ** 2
                    if rem < -1e-12:
                        continue
                    thr = np.floor(math.sqrt(max(rem, 0.0)) / arc + 1e-9).astype(np.int64)
                    hmax = max(hmax, int(thr.max()))
                    terms.append((mo, dj, np.minimum(thr, 10000).astype(np.int16)))
            e.terms = terms
            e.H = hmax
            self.heads.append(e)
        # the slicer's ray groups, reaching in to the innermost virtual nozzle (crossings inside a
        # group's innermost real nozzle are dropped by the slicer, but virtual nozzles need them)
        reach = {}
        for e in self.heads:
            reach[e.group] = min(reach.get(e.group, math.inf), float(e.ext_r[0]))
        self._groups = [dataclasses.replace(g, rmin=min(g.rmin, reach.get(i, g.rmin) - 1e-6))
                        for i, g in enumerate(slicer._groups)]
        self._cache: OrderedDict = OrderedDict()
        self._cache_size = (2 * M + 3) * max(1, len(slicer._groups)) + 2
        #: figures of the last runs(): head blocks, column runs looked at, erosion terms (all heads)
        self.last_stats = {"blocks": 0, "column_runs": 0, "terms": sum(len(e.terms) for e in self.heads)}

    # ---------------------------------------------------------------- raw lattice of a head
    def _intervals(self, n: int, gi: int):
        key = (n, gi)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        sl = self.slicer
        lo, hi = sl._rev_bounds()
        if lo <= n < hi:
            k, r, sg = sl._crossings(self._groups[gi], n)
            iv = sl._intervals(k, r, sg) if len(k) else None
        else:
            iv = None
        if iv is None:
            iv = (np.empty(0, np.int64), np.empty(0), np.empty(0))
        self._cache[key] = iv
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return iv

    def _ext_runs(self, e: _Head, n: int):
        """(line, a, b) runs of head e's extended lattice in revolution n (columns of ext_r)."""
        lk, rin, rout = self._intervals(n, e.group)
        a = np.searchsorted(e.ext_r, rin, "left")
        b = np.searchsorted(e.ext_r, rout, "left")
        keep = b > a
        return lk[keep], a[keep], b[keep]

    def _column_runs(self, e: _Head, a_abs: int, b_abs: int, c0: int, c1: int):
        """Head e's extended lattice, columns c0:c1, absolute lines a_abs:b_abs, as column runs
        (col - c0, u, v): rows u:v (relative to a_abs) inside, sorted by column then row."""
        L = self.L
        R, ncol = b_abs - a_abs, c1 - c0
        rows, As, Bs = [], [], []
        for q in range(a_abs // L, (b_abs - 1) // L + 1):
            line, a, b = self._ext_runs(e, q)
            row = line + q * L - a_abs
            a = np.clip(a - c0, 0, ncol)
            b = np.clip(b - c0, 0, ncol)
            sel = (row >= 0) & (row < R) & (b > a)
            rows.append(row[sel])
            As.append(a[sel])
            Bs.append(b[sel])
        return transpose_runs(np.concatenate(rows), np.concatenate(As), np.concatenate(Bs))

    # ---------------------------------------------------------------- public
    def runs(self, n: int):
        """Compensated CSR runs of revolution n (same form as ``HelixSlicer.runs``)."""
        L, N = self.L, self.N
        lines, starts, stops = [], [], []
        self.last_stats.update(blocks=0, column_runs=0)
        for e in self.heads:
            line, a, b = self._ext_runs(e, n)
            real = (b > e.W) & (a < e.W + e.nozzles)          # lines where the head's real nozzles are covered
            if not real.any():
                continue
            k0, k1 = int(line[real].min()), int(line[real].max()) + 1
            j0 = max(int(a[real].min()), e.W) - e.W             # real columns covered: nothing else is kept
            j1 = min(int(b[real].max()), e.W + e.nozzles) - e.W
            jr, u, v = self._block(e, n, k0, k1, j0, j1)
            if len(jr) == 0:
                continue
            # back to rows: (line - (k0 - H), nozzle - j0) runs
            rr, ra, rb = transpose_runs(jr, u, v)
            lines.append(rr + (k0 - e.H))
            starts.append(ra + e.first + j0)
            stops.append(rb + e.first + j0)
        return to_csr(lines, starts, stops, L, N)

    def _block(self, e: _Head, n: int, k0: int, k1: int, j0: int, j1: int):
        """Kept samples of head e's real nozzles j0:j1, lines k0:k1 of revolution n, as column runs
        (j - j0, u, v) with rows relative to line k0 - H.  Extended columns j0 .. j1 + 2W hold every
        neighbour they need, rows k0 - H .. k1 + H of each revolution n + m too."""
        L, H, W = self.L, e.H, e.W
        nc = j1 - j0
        self.last_stats["blocks"] += 1
        cols = {}
        for mo in self.moffsets:
            base = (n + mo) * L
            cols[mo] = self._column_runs(e, base + k0 - H, base + k1 + H, j0, j1 + 2 * W)
            self.last_stats["column_runs"] += len(cols[mo][0])
        # each term (m, dj, h): column j keeps the rows of column j + dj of revolution n + m whose
        # run reaches h rows both ways; a sample is kept where every term keeps it
        ev_c, ev_p, ev_d = [], [], []
        for mo, dj, thr in e.terms:
            w, u, v = cols[mo]
            jr = w - W - dj
            ok = (jr >= 0) & (jr < nc)
            jr, u, v = jr[ok], u[ok], v[ok]
            h = thr[j0 + jr]
            s0 = np.maximum(u + h, H)
            s1 = np.minimum(v - h, H + k1 - k0)
            ok = s1 > s0
            ev_c.append(jr[ok])
            ev_p.append(s0[ok])
            ev_c.append(jr[ok])
            ev_p.append(s1[ok])
            ev_d.append(np.ones(int(ok.sum()), np.int32))
            ev_d.append(-np.ones(int(ok.sum()), np.int32))
        T = len(e.terms)
        c = np.concatenate(ev_c).astype(np.int64)
        p = np.concatenate(ev_p).astype(np.int64)
        d = np.concatenate(ev_d)
        if len(c) == 0:
            return c, c, c
        order = np.lexsort((d, p, c))                          # ends before starts at a tie
        c, p, d = c[order], p[order], d[order]
        cnt = np.cumsum(d)                                     # terms covering [p[i], p[i+1])
        seg = np.flatnonzero((cnt[:-1] == T) & (c[1:] == c[:-1]) & (p[1:] > p[:-1]))
        jr, u, v = c[seg], p[seg], p[seg + 1]
        return merge_sorted(jr, u, v)                          # join pieces that touch


def vanishing_parts(parts, bleed_xy_mm: float, bleed_z_mm: float, max_voxels: int = 200_000):
    """Parts the bleed erases: ``parts`` is [(label, trimesh.Trimesh)], returns [(label, depth)] for
    each part that holds no ellipsoid of semi-axes (bleed_xy, bleed_xy, bleed_z) anywhere (with a zero
    bleed_z: no horizontal disc of radius bleed_xy; with a zero bleed_xy: no vertical segment).

    ``depth`` is the largest inside distance found in units of the bleed (1 = exactly the bleed).  An
    extent under twice the bleed along an axis is decided at once; otherwise voxel centres are tested
    inside (trimesh) and an exact Euclidean distance transform (scipy) gives each its distance to the
    nearest outside centre, which bounds the true depth from above; a part is named only when even that
    bound plus half a voxel stays below 1, so a warning is never a false alarm (a part just thicker than
    twice the bleed may go unnamed)."""
    from scipy.ndimage import distance_transform_edt
    b = np.array([bleed_xy_mm, bleed_xy_mm, bleed_z_mm], dtype=np.float64)
    if not (b > 0).any():
        return []
    out = []
    for label, mesh in parts:
        lo, hi = np.asarray(mesh.bounds, dtype=np.float64)
        ext = hi - lo
        if np.any((b > 0) & (ext < 2 * b)):
            out.append((label, float(np.min(np.where(b > 0, ext / np.where(b > 0, 2 * b, 1), np.inf)))))
            continue
        pitch = np.where(b > 0, b / 4.0, b[b > 0].min() / 4.0)
        cnt = np.ceil(ext / pitch)
        if np.prod(cnt) > max_voxels:
            pitch = pitch * (np.prod(cnt) / max_voxels) ** (1 / 3)
            cnt = np.ceil(ext / pitch)
        cnt = cnt.astype(np.int64)
        axes = [lo[i] + (np.arange(cnt[i]) + 0.5) * ext[i] / cnt[i] for i in range(3)]
        step = ext / cnt
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        inside = np.zeros(tuple(cnt + 2), dtype=bool)          # a border of outside voxels
        inside[1:-1, 1:-1, 1:-1] = mesh.contains(pts).reshape(tuple(cnt))
        if not inside.any():
            out.append((label, 0.0))
            continue
        # distances in units of the bleed; an axis without bleed is never crossed (sampling huge)
        samp = np.where(b > 0, step / np.where(b > 0, b, 1), 1e9)
        depth = float(distance_transform_edt(inside, sampling=samp).max())
        half = 0.5 * float(np.sqrt(np.sum(np.where(b > 0, samp, 0.0) ** 2)))
        if depth + half < 1.0:
            out.append((label, depth))
    return out
