"""The helical slicer's inner loop, faster and with the same results (issue 13's preflight speed).

:class:`helixhost.geometry.slicer.HelixSlicer` pairs every face of a revolution's z band with the
lines whose ray may cut it and tests each (face, line) pair.  This module does the same test on the
same numbers, with less work per pair and fewer pairs:

* **Constant edges per piece.**  Along a revolution z_k only rises, so a face's above/below code
  (bit i = vertex i above z_k) is constant on two line ranges: ``[klo, kmid)`` (lowest vertex
  below, the other two above) and ``[kmid, khi)`` (only the highest above), ``kmid`` = first line
  at or above the middle vertex.  The two cut edges of each range are looked up once per face at
  set-up (:func:`face_edges`), not per pair; the pair's arithmetic is the slicer's own, from the
  same edge table, so every crossing is bit-identical.
* **A tighter angular filter.**  Over one range the segment's ends slide along the two edges, so
  the segment stays inside the convex hull of its four end points at the range's first and last
  lines; only rays inside that hull's angular sector (padded by a line each side) can cut it.  A
  face taller than the band thus pays for the band's slice of itself, not for its whole sector.
  Pieces whose hull comes near the axis keep every line of their range.
* **Integer winding keys.**  A crossing at radius r changes the winding of the samples with
  r_j < r only, so it is replaced by ``J`` = the number of the group's nozzle radii below r.  The
  winding at sample j is the sum of the signs of the crossings with J > j, so crossings with the
  same (line, J) are interchangeable: one ``np.sort`` of an int64 key (line, J, sign) replaces the
  lexsort on (line, radius), and the inside intervals come out in nozzle indices directly.

The results equal the reference path's (``HelixSlicer._crossings`` + ``_intervals`` before issue 13)
run for run: ``tests/test_slicer_sweep.py`` checks it against an independent per-sample oracle.
"""
from __future__ import annotations

import math

import numpy as np

# (piece, line) pairs per vectorised chunk: small enough that the pair arrays stay in cache
SWEEP_CHUNK = 1 << 16


def face_edges(fedge: np.ndarray, fz: np.ndarray, lut_first: np.ndarray, lut_second: np.ndarray):
    """(F, 4) edge ids: first and second cut edge on the lower range, then on the upper range,
    and (F,) the middle vertex height (the ranges' boundary)."""
    F = len(fz)
    order = np.argsort(fz, axis=1, kind="stable")           # vertex positions by height
    imin, imid, imax = order[:, 0], order[:, 1], order[:, 2]
    code_lo = 7 - (1 << imin)                                # all but the lowest vertex above
    code_hi = 1 << imax                                      # only the highest above
    t3 = np.arange(F, dtype=np.int64) * 3
    out = np.stack([fedge[t3 + lut_first[code_lo]], fedge[t3 + lut_second[code_lo]],
                    fedge[t3 + lut_first[code_hi]], fedge[t3 + lut_second[code_hi]]], axis=1)
    return np.ascontiguousarray(out), fz[np.arange(F), imid]


def _cut(edge: np.ndarray, e: np.ndarray, z: np.ndarray):
    """The slicer's cut point of edges ``e`` at heights ``z`` (the same formula as its kernel)."""
    A = edge[e]
    t = (z - A[:, 0]) * A[:, 1]
    return A[:, 2] + t * A[:, 3], A[:, 4] + t * A[:, 5]


def _hull_sector(xs: np.ndarray, ys: np.ndarray):
    """Angular sector (start, width) of each row's points (P, 4); ``full`` where it is >= pi wide or
    a point lies on the axis (the ray may then meet the hull at any angle)."""
    ang = np.sort(np.arctan2(ys, xs), axis=1)
    gaps = np.concatenate([np.diff(ang, axis=1), (ang[:, :1] + 2 * math.pi - ang[:, -1:])], axis=1)
    gi = gaps.argmax(axis=1)
    rows = np.arange(len(ang))
    width = 2 * math.pi - gaps[rows, gi]
    start = ang[rows, (gi + 1) % ang.shape[1]]
    rr = xs * xs + ys * ys
    full = (width >= math.pi - 1e-3) | (rr.min(axis=1) <= 1e-12 * max(1.0, float(rr.max(initial=1.0))))
    return start, width, full


def band(sl, g, n: int):
    """(z_k (L,), the faces group ``g``'s rays may cut in revolution ``n``), counted in last_stats."""
    m = sl.machine
    zl = m.z0_mm + (n + sl._kL) * m.layer_mm + g.dz                # (L,) the contract's z_k
    faces = sl._band_faces(float(zl[0]), float(zl[-1]))
    if len(faces):
        faces = faces[sl._f_rmax[faces] > g.rmin]
    sl.last_stats["faces"] += len(faces)
    return zl, faces


def pieces(sl, g, n: int):
    """Revolution ``n``'s pieces for group ``g``: (z_k (L,), edge a, edge b, first line, line count)
    per piece, or None when no ray can cut anything."""
    m = sl.machine
    zl, faces = band(sl, g, n)
    if len(faces) == 0:
        return None
    klo = np.searchsorted(zl, sl._f_zmin[faces], "left")
    kmid = np.searchsorted(zl, sl._f_zmid[faces], "left")
    khi = np.searchsorted(zl, sl._f_zmax[faces], "left")
    fe = sl._f_edges[faces]
    # pieces: (edge a, edge b, first line, end line) per non-empty range
    ea = np.concatenate([fe[:, 0], fe[:, 2]])
    eb = np.concatenate([fe[:, 1], fe[:, 3]])
    s0 = np.concatenate([klo, kmid])
    e0 = np.concatenate([kmid, khi])
    allf = np.concatenate([sl._f_all[faces], sl._f_all[faces]])
    keep = e0 > s0
    ea, eb, s0, e0, allf = ea[keep], eb[keep], s0[keep], e0[keep], allf[keep]
    if len(ea) == 0:
        return None
    # the hull of the segment's ends at the range's first and last lines
    za, zb = zl[s0], zl[e0 - 1]
    x1, y1 = _cut(sl._edge, ea, za)
    x2, y2 = _cut(sl._edge, ea, zb)
    x3, y3 = _cut(sl._edge, eb, za)
    x4, y4 = _cut(sl._edge, eb, zb)
    a0, aw, full = _hull_sector(np.stack([x1, x2, x3, x4], axis=1), np.stack([y1, y2, y3, y4], axis=1))
    idx, start, cnt = sector_lines(a0, aw, allf | full, s0, e0, m, g, pad=1)
    if len(cnt) == 0:
        return None
    pa, pb = ea[idx], eb[idx]
    sl.last_stats["pairs"] += int(cnt.sum())
    return zl, pa, pb, start, cnt


def crossings(sl, g, n: int):
    """All crossings of group ``g``'s rays in revolution ``n``: (line int64, radius f64, sign int8),
    the same set as the reference kernel's, in another order."""
    empty = (np.empty(0, np.int64), np.empty(0, np.float64), np.empty(0, np.int8))
    p = pieces(sl, g, n)
    if p is None:
        return empty
    zl, pa, pb, start, cnt = p
    cols = sl._edge_cols
    k, r, sg = joined(_kernel(cols, g, zl, pa[i:j], pb[i:j], cnt[i:j], kk)
                      for i, j, kk in chunks(cnt, start, SWEEP_CHUNK))
    sl.last_stats["crossings"] += len(k)
    return k, r, sg


def _cut_rep(cols, e, c, zk):
    """The cut points of the pieces' edge ``e`` at the pairs' heights ``zk`` (piece i repeated
    ``c[i]`` times): the slicer's formula, on per-piece columns gathered once and repeated."""
    z0, inv, x0, dx, y0, dy = (np.repeat(col.take(e), c) for col in cols)
    t = (zk - z0) * inv
    return x0 + t * dx, y0 + t * dy


def _kernel(cols, g, zl, ea, eb, cnt, k):
    """Pieces (edge a, edge b, count) and their pairs' lines ``k`` -> crossings beyond the group's
    innermost nozzle; the arithmetic of ``HelixSlicer._kernel`` operation for operation (so the
    radii are bit-identical)."""
    zk = zl.take(k)
    c = g.cos.take(k)
    s = g.sin.take(k)
    xa, ya = _cut_rep(cols, ea, cnt, zk)
    xb, yb = _cut_rep(cols, eb, cnt, zk)
    return ray_hits(xa, ya, xb, yb, c, s, k, g.rmin)


def ray_hits(xa, ya, xb, yb, c, s, k, rmin: float):
    """Segments (xa, ya)-(xb, yb) at the pairs' heights and their lines' rays (cos c, sin s of theta_k)
    -> crossings (line, radius, sign) beyond ``rmin``: the end points' sides in the line's frame
    (``y' > 0`` positive), the radius interpolated, +1 leaving (negative to positive side), -1 entering.
    Both the reference kernel and the sweep's call it, so their radii are bit-identical."""
    ypa = ya * c - xa * s
    ypb = yb * c - xb * s
    pb = ypb > 0
    hit = np.flatnonzero((ypa > 0) != pb)
    if len(hit) == 0:
        return np.empty(0, np.int64), np.empty(0, np.float64), np.empty(0, np.int8)
    c, s = c[hit], s[hit]
    xpa = xa[hit] * c + ya[hit] * s
    xpb = xb[hit] * c + yb[hit] * s
    ya_, yb_ = ypa[hit], ypb[hit]
    r = xpa + (xpb - xpa) * (ya_ / (ya_ - yb_))
    keep = r > rmin
    sign = np.where(pb[hit][keep], 1, -1).astype(np.int8)
    return k[hit][keep], r[keep], sign


def sector_lines(a0, aw, allf, s0, e0, m, g, pad: int):
    """Pieces with an angular sector (start ``a0``, width ``aw``; ``allf``: every line) on line ranges
    ``s0:e0`` -> the lines whose ray may meet them, as ``(piece index, first line, line count)`` per
    non-empty window (a sector across line L gives two windows): the sector in group ``g``'s lines,
    padded by ``pad`` lines before and ``pad + 1`` after, cut to the range."""
    L = m.lines_per_rev
    scale = L / (2 * math.pi)
    a0 = (a0 - m.phi0_rad - g.phase) * scale
    ka = np.floor(a0).astype(np.int64) - pad
    kb = np.ceil(a0 + aw * scale).astype(np.int64) + pad + 1
    length = kb - ka
    allf = allf | (length >= L)
    ka = np.mod(ka, L)
    s1 = np.where(allf, s0, np.maximum(s0, ka))
    e1 = np.where(allf, e0, np.minimum(e0, ka + length))
    s2 = np.where(allf, 0, np.maximum(s0, ka - L))
    e2 = np.where(allf, 0, np.minimum(e0, ka + length - L))
    start = np.concatenate([s1, s2])
    cnt = np.maximum(np.concatenate([e1 - s1, e2 - s2]), 0)
    sel = np.flatnonzero(cnt > 0)
    return sel % len(s0), start[sel], cnt[sel]


def joined(parts):
    """Crossings found chunk by chunk, (line, radius, sign) each -> one (line, radius, sign)."""
    ks, rs, ss = zip(*parts)
    return np.concatenate(ks), np.concatenate(rs), np.concatenate(ss)


def chunks(cnt, start, size: int):
    """Pieces of ``cnt[i]`` lines from ``start[i]`` -> per chunk of about ``size`` (piece, line) pairs:
    ``(i, j, lines)``, pieces ``i:j`` and each pair's line (piece by piece, in order): bounded memory."""
    cum = np.cumsum(cnt)
    i = 0
    while i < len(cnt):
        base = cum[i - 1] if i else 0
        j = max(int(np.searchsorted(cum, base + size, "right")), i + 1)
        c = cnt[i:j]
        yield i, j, np.arange(int(cum[j - 1] - base), dtype=np.int64) - np.repeat(np.cumsum(c) - c - start[i:j], c)
        i = j


class GroupGrid:
    """A ray group's nozzle radii as one sorted breakpoint list ``U`` and, per head, the table
    ``tab[u]`` = number of the head's radii below ``U[u]`` (``tab[len(U)]`` = all of them)."""

    def __init__(self, heads):
        self.U = np.unique(np.concatenate([r for r, _ in heads]))
        ext = np.concatenate([self.U, [np.inf]])
        self.heads = [(np.searchsorted(r, ext, "left").astype(np.int64), first) for r, first in heads]



def winding_walk(k: np.ndarray, sg: np.ndarray):
    """Crossings sorted by (line k, radius) with signs sg (+1 leaving, -1 entering) -> the inside intervals'
    ends: (ei, from_axis, leave): ei the crossings where an interval starts, from_axis (per ei) where it
    starts at the axis instead (a line that starts inside), leave the mask of the crossings where one ends.
    The winding number at a crossing counts the crossings strictly beyond it (the slicer's rule)."""
    cnt = len(k)
    newline = np.ones(cnt, dtype=bool)
    newline[1:] = k[1:] != k[:-1]
    lend = np.empty(cnt, dtype=bool)
    lend[:-1] = newline[1:]
    lend[-1] = True
    cs = np.cumsum(sg)
    line_id = np.cumsum(newline) - 1
    wb = cs[lend][line_id] - cs + sg             # winding on the inner side of crossing i
    wa = wb - sg                                  # on its outer side
    inside_b = wb > 0
    inside_a = wa > 0
    enter = (~inside_b & inside_a) | (newline & inside_b)
    ei = np.flatnonzero(enter)
    return ei, newline[ei] & inside_b[ei], inside_b & ~inside_a

def group_runs(grid: GroupGrid, k, r, sg):
    """Crossings of one group -> its nozzle runs (line, start, stop), unsorted across heads."""
    G1 = len(grid.U) + 1
    J = np.searchsorted(grid.U, r, "left")
    key = (k * G1 + J) * 2 + (sg > 0)
    key.sort()
    pos = key >> 1
    sgn = (key & 1).astype(np.int64) * 2 - 1
    k = pos // G1
    J = pos - k * G1
    ei, from_axis, leave = winding_walk(k, sgn)
    jin = np.where(from_axis, 0, J[ei])
    jout = J[leave]
    lk = k[ei]
    lines, starts, stops = [], [], []
    for tab, first in grid.heads:
        a = tab[jin]
        b = tab[jout]
        keep = b > a
        lines.append(lk[keep])
        starts.append(a[keep] + first)
        stops.append(b[keep] + first)
    return lines, starts, stops
