"""Compiled inner loops of the slicer's sweep (numba), used when numba imports.

:mod:`helixhost.geometry.sweep` builds the (edge a, edge b, line range) pieces of a revolution with
numpy; what is left is a loop over ~10^6 (piece, line) pairs per dense helix-ref revolution, each a
dozen floating-point operations, and over the crossings it finds.  In numpy every operation is a
pass over memory; here the loop is compiled once (numba's on-disk cache) and each pair is done in
registers.  The arithmetic is the slicer's, operation for operation and without fast-math (no
reassociation, no fused multiply-add), so the crossings are bit-identical to the numpy paths':
``tests/test_slicer_sweep.py`` compares the three run for run.

:func:`available` says whether the compiled path can be used (``HELIXHOST_NO_JIT=1`` turns it off).
"""
from __future__ import annotations

import os

import numpy as np

_JIT = None
# faces whose own angular sector spans at most this many lines use it as their filter (a few more
# pairs, no arc tangents); wider ones get the hull of the band's slice of them (fewer pairs)
FACE_LINES = 48.0


def available() -> bool:
    """True when numba imports (and HELIXHOST_NO_JIT is not set); compiles on first use."""
    global _JIT
    if _JIT is None:
        if os.environ.get("HELIXHOST_NO_JIT", "") not in ("", "0"):
            _JIT = False
        else:
            try:
                _build()
                _JIT = True
            except ImportError:
                _JIT = False
    return _JIT


_runs = None
_rev_keys = None
_sort_keys = None


def _build():
    global _runs, _rev_keys, _sort_keys
    from . import _sweep_kernels as kn
    _runs, _rev_keys, _sort_keys = kn.runs, kn.rev_keys, kn.sort_keys


def _grid_tables(grid):
    if not hasattr(grid, "tabs"):
        U = grid.U
        grid.tabs = np.ascontiguousarray(np.stack([t for t, _ in grid.heads]))
        grid.firsts = np.array([f for _, f in grid.heads], dtype=np.int64)
        # buckets no wider than the closest two radii, each holding its first index into U (a
        # starting guess: the kernel corrects it both ways, so rounding here cannot change J)
        gap = float(np.diff(U).min()) if len(U) > 1 else 1.0
        span = float(U[-1] - U[0]) if len(U) > 1 else 1.0
        nb = int(min(max(span / max(gap, 1e-12), 1.0) * 1.5 + 2, 1 << 22))
        grid.b0 = float(U[0])
        grid.binv = nb / (span * 1.0000001 + 1e-300)
        edges = grid.b0 + np.arange(nb) / grid.binv
        grid.bucket = np.searchsorted(U, edges, "left").astype(np.int64)
    return grid


def face_bits(sl) -> int:
    """Bits of a face id in the sort key, or 0 (no face labels) when the key would not fit 63 bits."""
    fb = max(1, int(sl.num_faces - 1).bit_length())
    G1 = max(len(g.grid.U) for g in sl._groups) + 1
    return fb if (sl.machine.lines_per_rev * G1).bit_length() + fb + 1 <= 62 else 0


def group_runs(sl, g, n: int):
    """The compiled sweep of group ``g`` in revolution ``n`` -> its runs as lists of (line, start,
    stop, face) arrays (unsorted across heads), like :func:`helixhost.geometry.sweep.group_runs`
    plus the face that closes each run (-1 everywhere when face ids do not fit the key)."""
    from .sweep import band
    m = sl.machine
    zl, faces = band(sl, g, n)
    if len(faces) == 0:
        return [], [], [], []
    grid = _grid_tables(g.grid)
    G1 = len(grid.U) + 1
    FB = getattr(sl, "_face_bits", None)
    if FB is None:
        FB = sl._face_bits = face_bits(sl)
    key, pairs = _rev_keys(faces, sl._f_zmin, sl._f_zmid, sl._f_zmax, sl._f_edges, sl._f_all, sl._f_a0, sl._f_aw,
                           FACE_LINES, *sl._edge_cols,
                           zl, g.cos, g.sin, float(g.rmin), float(m.phi0_rad + g.phase), grid.U,
                           grid.bucket, grid.b0, grid.binv, G1, FB if FB else 0)
    sl.last_stats["pairs"] += int(pairs)
    sl.last_stats["crossings"] += len(key)
    if len(key) == 0:
        return [], [], [], []
    key = _sort_keys(key, G1, FB if FB else 0, len(zl))
    line, a, b, f = _runs(key, G1, FB, grid.tabs, grid.firsts)
    if not FB:
        f[:] = -1
    return [line], [a], [b], [f]
