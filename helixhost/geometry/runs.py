"""Runs: the one form samples take between the slicer and the wire, and the few operations on them.

A run ``(major, a, b)`` says minor indices ``a:b`` are inside in row ``major``: a line's nozzles ``a:b``
(the slicer's CSR runs), or a nozzle column's lines (the bleed erosion's column runs). The slicer, the
bleed erosion and the print-grid patterns build their runs piece by piece (one head, one mark, one
erosion term at a time) and put them together here: sorted, the pieces that touch at a head seam or
overlap joined, and, for the CSR form ``(offsets (L+1,), start (R,), stop (R,))``, counted per line.
"""
from __future__ import annotations

import numpy as np

__all__ = ["merge_sorted", "union", "sort_runs", "csr_offsets", "to_csr", "transpose_runs"]

_E = np.empty(0, np.int64)


def merge_sorted(major, a, b):
    """Runs sorted by (major, a) -> their union as disjoint runs, sorted: runs of one row that overlap or
    touch (``a`` of one at or before the farthest ``b`` so far: a head seam) become one."""
    n = len(major)
    if n == 0:
        return _E, _E, _E
    new = np.ones(n, dtype=bool)
    same = major[1:] == major[:-1]
    last = np.empty(n, dtype=bool)
    last[-1] = True
    if not np.any(same & (a[1:] < b[:-1])):       # disjoint (the slicer's, the erosion's): join where they touch
        np.logical_or(~same, a[1:] != b[:-1], out=new[1:])
        last[:-1] = new[1:]
        return major[new], a[new], b[last]
    lo = int(min(a.min(), b.min()))
    span = int(b.max()) - lo + 1
    base = (major - major[0]) * span             # rows apart by a whole span: the running max restarts
    runmax = np.maximum.accumulate(b - lo + base)
    new[1:] = ~same | (a[1:] - lo + base[1:] > runmax[:-1])
    last[:-1] = new[1:]
    return major[new], a[new], runmax[last] - base[last] + lo


def union(major, a, b):
    """Runs in any order, possibly overlapping -> their union as disjoint runs sorted by (major, a)."""
    if len(major) == 0:
        return _E, _E, _E
    major, a, b = (np.asarray(x, np.int64) for x in (major, a, b))
    o = np.lexsort((a, major))
    return merge_sorted(major[o], a[o], b[o])


def sort_runs(lines, starts, stops, N: int):
    """Lists of (line, start, stop) pieces (per head, per group) -> one set sorted by (line, start), and the
    order taken (to carry anything given per piece along): ``(line, start, stop, order)``."""
    line = np.concatenate(lines).astype(np.int64)
    start = np.concatenate(starts).astype(np.int64)
    stop = np.concatenate(stops).astype(np.int64)
    order = np.argsort(line * N + start, kind="stable")
    return line[order], start[order], stop[order], order


def csr_offsets(line, L: int):
    """Sorted lines of runs -> CSR offsets (L+1,): line k's runs are ``offsets[k]:offsets[k+1]``."""
    offsets = np.zeros(L + 1, dtype=np.int64)
    np.cumsum(np.bincount(line, minlength=L), out=offsets[1:])
    return offsets


def to_csr(lines, starts, stops, L: int, N: int):
    """Lists of (line, start, stop) pieces -> CSR runs ``(offsets, start, stop)``, sorted, touching pieces
    (head seams) and overlapping ones joined."""
    if not lines or sum(len(x) for x in lines) == 0:
        return np.zeros(L + 1, dtype=np.int64), _E.copy(), _E.copy()
    line, start, stop, _ = sort_runs(lines, starts, stops, N)
    line, start, stop = merge_sorted(line, start, stop)
    return csr_offsets(line, L), start, stop


def transpose_runs(major, a, b):
    """Runs (major, a, b) (minor a:b inside in row ``major``; no two overlap) -> the same set as runs
    (minor, u, v) (major u:v inside in column ``minor``), sorted by minor then u.

    Column runs begin and end where the coverage of consecutive rows differs, so the work follows the
    boundaries, never rows x columns: the difference of rows t-1 and t is the running sum of +-1 events
    at the ends of both rows' runs."""
    if len(major) == 0:
        return _E, _E, _E
    major = np.asarray(major, np.int64)
    a = np.asarray(a, np.int64)
    b = np.asarray(b, np.int64)
    one = np.ones(len(major), np.int64)
    # at boundary t = row: +1 at a, -1 at b (row enters); at t = row + 1: the reverse (row leaves)
    t = np.concatenate([major, major, major + 1, major + 1])
    x = np.concatenate([a, b, a, b])
    dl = np.concatenate([one, -one, -one, one])
    order = np.lexsort((x, t))
    t, x, dl = t[order], x[order], dl[order]
    g = np.cumsum(dl)                                         # f_t - f_(t-1) on [x[i], x[i+1])
    seg = np.flatnonzero((g[:-1] != 0) & (t[1:] == t[:-1]) & (x[1:] > x[:-1]))
    x0, x1, gt, tt = x[seg], x[seg + 1], g[seg], t[seg]
    width = x1 - x0
    cols = np.repeat(x0 - np.cumsum(width) + width, width) + np.arange(int(width.sum()))
    rows = np.repeat(tt, width)
    sign = np.repeat(gt, width)
    st = sign > 0
    so = np.lexsort((rows[st], cols[st]))
    eo = np.lexsort((rows[~st], cols[~st]))
    return cols[st][so], rows[st][so], rows[~st][eo]
