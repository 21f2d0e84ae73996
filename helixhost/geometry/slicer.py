"""The helical slicer: exact coverage of every print sample, straight from the helicoid.

Each revolution ``n`` of a helix printer is one helical layer; line ``k`` of it puts the drop
of nozzle ``j`` at (see :mod:`helixhost.machine`)

    radius = nozzle_radius_mm[j]
    angle  = phi0 + 2*pi*k/L + nozzle_phase_rad[j]
    height = z0 + (n + k/L)*s + nozzle_dz_mm[j]

:class:`HelixSlicer` answers, for every such sample, whether it lies inside the model (the union
of its parts).  Instead of the paper's planar sub-level slicing and nearest-neighbour contour
ordering, it samples the helicoid directly:

* Nozzles of one head share phase and dz, and heads with the same (phase, dz) form a *ray
  group*.  For a group and a line ``k`` the samples lie on one horizontal half-ray from the z axis
  at angle ``theta_k`` and height ``z_k``.
* Only triangles whose z-range meets the revolution's z band (a per-height-class sorted index,
  searchsorted) and whose angular sector seen from the axis contains ``theta_k`` (conservatively
  padded; triangles whose xy projection contains or touches the axis take all lines) are paired
  with line ``k``; the (triangle, line) pairs are built vectorised and in bounded chunks.
* Each pair gives at most one crossing of the ray with the triangle: its radius and its sign
  (+1 leaving the solid, -1 entering, from the triangle's orientation).  The winding number at
  radius ``r`` is the signed count of crossings beyond ``r``; a sample is inside when it is > 0,
  which is the union of overlapping, consistently oriented parts.
* Crossings are sorted by (line, radius), turned into inside intervals, and the intervals into
  nozzle runs with ``np.searchsorted`` on each head's radii.  Nothing of size (L, N) is built.

Robustness rule (simulation of simplicity)
------------------------------------------
Real meshes and analytic solids have vertices and edges exactly on sample rays.  The test is
therefore combinatorial and identical for the two triangles that share an edge:

1. Vertices are merged first (``merge_vertices``) so shared edges share vertex indices.
2. Height: a vertex is *above* the ray iff ``z_vertex > z_k``; a vertex at exactly ``z_k``
   counts as below.  This is the point perturbed to ``z_k + eps**2``.  A triangle meets the ray's
   plane iff it has vertices on both sides; it then cuts the plane in a segment whose two ends lie
   on its two straddling edges.
3. Each edge's cut point is computed from the edge's vertices in canonical order (lower vertex
   index first), so both triangles of an edge get bit-identical coordinates.  In the line's frame
   (ray along +x', rotated by ``theta_k``), an end point is on the positive side iff
   ``y' > 0``; ``y' == 0`` counts as negative.  This is the point perturbed to ``y' + eps``.
4. The segment is oriented by the triangle (counter-clockwise about +z for an outward-facing
   surface); it crosses the ray iff its two ends are on different sides and the crossing radius
   (interpolated) is beyond the group's innermost nozzle.  Sign +1 going from the negative to the
   positive side (leaving), -1 the other way.

Because every decision about a shared vertex or edge is taken once, from the same numbers, a ray
crosses a closed surface a consistent number of times whatever passes exactly through vertices or
edges; faces lying in the ray's plane and zero-area triangles contribute nothing.  With the
perturbation, a horizontal face at exactly ``z_k`` belongs to the solid below it: a box from
``z = a`` to ``z = b`` covers the samples with ``a <= z < b``.

The slicer needs a surface without oriented boundary (every edge used equally often in both
directions: watertight, consistently wound parts); anything else is refused with a
:class:`SlicerError` that says how many edges are open and where.  Meshes from files and jobs go
through :func:`helixhost.model.prepare`, which repairs what is safe to repair.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import trimesh

from . import model as _model, sweep, sweep_jit
from .bleed import BleedEroder
from .machine import Machine
from .pattern import PatternError, pattern_of
from .runs import csr_offsets, merge_sorted, sort_runs

__all__ = ["HelixSlicer", "SlicerError"]

# (triangle, line) pairs handled per vectorised chunk: bounds the streaming path's memory
# (about 250 bytes per pair at peak).
CHUNK_PAIRS = 1 << 18

# For the 8 above/below codes (bit i = vertex i above the ray's height): the face-edge positions
# (0: v0->v1, 1: v1->v2, 2: v2->v0) of the oriented segment's first and second end.  Lone vertex i
# above: segment runs from the cut on edge i to the cut on edge (i+2)%3; lone vertex below: the
# reverse.  Codes 0 and 7 (no cut) never reach the kernel; they map to a zero-length segment.
_LUT_FIRST = np.array([0, 0, 1, 2, 2, 1, 0, 0], dtype=np.int64)
_LUT_SECOND = np.array([0, 2, 0, 0, 1, 2, 1, 0], dtype=np.int64)
# check: code 1 (v0 above): first 0, second 2. code 2 (v1): 1, 0. code 4 (v2): 2, 1.
#        code 6 (v0 below): 2, 0.  code 5 (v1 below): 0, 1.  code 3 (v2 below): 1, 2.
_LUT_FIRST[[1, 2, 4, 6, 5, 3]] = [0, 1, 2, 2, 0, 1]
_LUT_SECOND[[1, 2, 4, 6, 5, 3]] = [2, 0, 1, 0, 1, 2]


class SlicerError(ValueError):
    """The model or a request cannot be sliced; the message says what, where and what to do."""


@dataclass
class _Group:
    """Heads sharing phase and dz: one ray per line."""
    phase: float
    dz: float
    heads: list            # [(radii float64 (n_h,), first index)]
    rmin: float
    cos: np.ndarray        # (L,) cos(theta_k)
    sin: np.ndarray        # (L,) sin(theta_k)


def _load_mesh(model, machine: Machine) -> trimesh.Trimesh:
    if isinstance(model, trimesh.Trimesh):
        return model
    if isinstance(getattr(model, "mesh", None), trimesh.Trimesh):   # a helixhost.model.PreparedModel
        return model.mesh
    return _model.prepare(model, machine).mesh       # a mesh or job file, a Job, builtin:propeller


def _axis_distance(tri_xy: np.ndarray) -> float:
    """Smallest distance from the z axis to any triangle of ``tri_xy`` (F, 3, 2) projected on xy."""
    a = tri_xy
    b = np.roll(tri_xy, -1, axis=1)
    e = b - a                                                        # (F, 3, 2)
    cross = a[..., 0] * e[..., 1] - a[..., 1] * e[..., 0]           # orientation of the origin per edge
    contains = (np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1))
    if contains.any():
        return 0.0
    ee = np.einsum("fij,fij->fi", e, e)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.clip(np.where(ee > 0, -np.einsum("fij,fij->fi", a, e) / ee, 0.0), 0.0, 1.0)
    p = a + t[..., None] * e
    return float(np.sqrt(np.einsum("fij,fij->fi", p, p).min()))


class HelixSlicer:
    """Exact helical slicing of ``model`` for ``machine``.

    ``model``: a ``trimesh.Trimesh`` already in machine coordinates (mm; it is not moved or
    changed), a ``helixhost.model.PreparedModel`` (its ``.mesh``), or a mesh/job path or a
    ``helixhost.model.Job`` (placed by ``helixhost.model.prepare``).  ``machine``: a :class:`Machine` or a profile name/path.

    Public API: ``.revolutions`` (range), ``.coverage(n)`` -> bool (L, N), ``.runs(n)`` ->
    ``(offsets (L+1,), start (R,), stop (R,))`` int64 CSR runs, ``.points(n, lines, nozzles)``
    -> float64 (len(lines), len(nozzles), 3) sample positions.
    """

    #: False: the reference path (per-pair codes, face sectors, lexsort on radii); the default
    #: path (geometry.sweep) gives the same runs, faster; tests compare the two
    _sweep = True

    def __init__(self, model, machine: Machine | str | os.PathLike = "helix-mini"):
        if not isinstance(machine, Machine):
            machine = Machine.load(machine)
        self.machine = machine
        mesh = _load_mesh(model, machine)
        try:
            self._pattern = pattern_of(mesh, machine)     # print-grid calibration jobs (issue 14)
        except PatternError as e:                         # made for another machine
            raise SlicerError(str(e)) from None
        self._prepare_mesh(mesh)
        self._prepare_machine()
        self._revolutions = None
        #: figures of the last runs()/coverage() call: faces meeting the band, (face, line) pairs
        #: tested and ray crossings found, summed over ray groups (for benchmarks and diagnostics)
        self.last_stats = {"faces": 0, "pairs": 0, "crossings": 0}
        #: (n, face (R,)) of the last runs(n): the face that closes each run, where known (runs_faces)
        self.last_faces = None

    # ------------------------------------------------------------------ setup
    def _prepare_mesh(self, mesh: trimesh.Trimesh) -> None:
        v = np.asarray(mesh.vertices, dtype=np.float64)
        f = np.asarray(mesh.faces, dtype=np.int64)
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise SlicerError("the model has no triangles: nothing to slice; check the file or job")
        if not np.isfinite(v).all():
            bad = int((~np.isfinite(v)).any(axis=1).sum())
            raise SlicerError(f"the model has {bad} vertices with NaN or infinite coordinates; "
                              f"repair it (helixhost.model.prepare drops such triangles)")
        m = trimesh.Trimesh(v, f, process=False)
        m.merge_vertices()
        v = np.ascontiguousarray(m.vertices, dtype=np.float64)
        f = np.ascontiguousarray(m.faces, dtype=np.int64)
        nv = len(v)
        # edges: unique canonical (lo, hi); face edge position e goes f[:, e] -> f[:, (e+1)%3]
        a = f
        b = np.roll(f, -1, axis=1)
        lo = np.minimum(a, b)
        hi = np.maximum(a, b)
        key = (lo * nv + hi).ravel()
        ukey, inv = np.unique(key, return_inverse=True)
        direction = np.where((a < b).ravel(), 1, -1)
        direction[(a == b).ravel()] = 0
        balance = np.bincount(inv, weights=direction, minlength=len(ukey))
        open_edges = np.flatnonzero(balance != 0)
        if len(open_edges):
            e0 = ukey[open_edges[0]]
            p = v[e0 // nv]
            raise SlicerError(f"the model is not a closed, consistently oriented surface: {len(open_edges)} "
                              f"edges are open or wound inconsistently (first near x={p[0]:.4g}, y={p[1]:.4g}, "
                              f"z={p[2]:.4g} mm), so inside and outside are undefined; repair it, e.g. load it "
                              f"through helixhost.model.prepare, or fix holes and normals")
        elo = ukey // nv
        ehi = ukey % nv
        dzv = v[ehi, 2] - v[elo, 2]
        with np.errstate(divide="ignore"):
            inv_dz = np.where(dzv != 0, 1.0 / np.where(dzv != 0, dzv, 1.0), 0.0)
        # edge table (E, 6): z_lo, 1/dz, x_lo, dx, y_lo, dy
        self._edge = np.ascontiguousarray(np.stack([v[elo, 2], inv_dz, v[elo, 0], v[ehi, 0] - v[elo, 0],
                                                     v[elo, 1], v[ehi, 1] - v[elo, 1]], axis=1))
        self._fedge = inv.astype(np.int64).ravel()           # (F*3,) face edge -> edge id
        self._edge_cols = tuple(np.ascontiguousarray(c) for c in self._edge.T)   # for geometry.sweep
        fz = v[f, 2]                                          # (F, 3)
        self._fz = np.ascontiguousarray(fz)
        self._f_edges, self._f_zmid = sweep.face_edges(self._fedge, fz, _LUT_FIRST, _LUT_SECOND)
        self._f_zmin = fz.min(axis=1)
        self._f_zmax = fz.max(axis=1)
        vol = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0
        if vol < 0:
            raise SlicerError(f"the model is inside out (signed volume {vol:.4g} mm^3 < 0): its triangles "
                              f"face inwards; fix the normals (trimesh.repair.fix_normals) before slicing")
        # radial extent of each face (from its vertices; a triangle never reaches farther out than
        # its farthest vertex)
        rxy = np.hypot(v[:, 0], v[:, 1])
        self._f_rmax = rxy[f].max(axis=1)
        self._r_near = _axis_distance(v[f][:, :, :2])
        # angular sector seen from the axis (conservative; padded when converted to lines)
        scale = float(np.abs(v).max()) or 1.0
        ang = np.sort(np.arctan2(v[:, 1], v[:, 0])[f], axis=1)          # (F, 3)
        gaps = np.stack([ang[:, 1] - ang[:, 0], ang[:, 2] - ang[:, 1],
                         ang[:, 0] + 2 * math.pi - ang[:, 2]], axis=1)
        gi = gaps.argmax(axis=1)
        gmax = gaps[np.arange(len(f)), gi]
        start = ang[np.arange(len(f)), (gi + 1) % 3]                     # first vertex after the gap
        width = 2 * math.pi - gmax
        allf = (width >= math.pi - 1e-6) | (rxy[f].min(axis=1) <= 1e-9 * scale)
        self._f_a0 = start
        self._f_aw = width
        self._f_all = allf
        # band index: faces by height class c (height < s*2**(c+1)), sorted by zmin within a class
        s = self.machine.layer_mm
        h = self._f_zmax - self._f_zmin
        cls = np.maximum(0, np.floor(np.log2(np.maximum(h, 1e-300) / s))).astype(np.int64)
        cls = np.minimum(cls, 60)
        order = np.lexsort((self._f_zmin, cls))
        self._band_order = order
        self._band_zmin = self._f_zmin[order]
        cls_sorted = cls[order]
        self._band_classes = []
        for c in np.unique(cls_sorted):
            i0, i1 = np.searchsorted(cls_sorted, [c, c + 1])
            self._band_classes.append((int(i0), int(i1), s * 2.0 ** (c + 1)))
        self.num_faces = len(f)
        self.num_vertices = nv
        self.bounds = np.array([v.min(axis=0), v.max(axis=0)])
        self._vertices = v
        self._faces = f

    def _prepare_machine(self) -> None:
        m = self.machine
        L = m.lines_per_rev
        self._kL = np.arange(L, dtype=np.float64) / L
        k = np.arange(L, dtype=np.float64)
        groups: dict = {}
        for h in m.heads:
            groups.setdefault((h.phase_rad, h.dz_mm), []).append(h)
        self._groups = []
        for (ph, dz), heads in groups.items():
            # the contract's angle, evaluated once per machine: phi0 + 2*pi*k/L + phase
            theta = m.phi0_rad + 2 * math.pi * k / L + ph
            hs = [(np.asarray(m.nozzle_radius_mm[h.first:h.stop], dtype=np.float64), h.first) for h in heads]
            for r, first in hs:
                if np.any(np.diff(r) <= 0):
                    raise SlicerError(f"{m.source}: head starting at nozzle {first}: nozzle radii must "
                                      f"increase along the head")
            self._groups.append(_Group(ph, dz, hs, min(float(r[0]) for r, _ in hs),
                                       np.cos(theta), np.sin(theta)))
            self._groups[-1].grid = sweep.GroupGrid(hs)
        self._dz_min = min(g.dz for g in self._groups)
        self._dz_max = max(g.dz for g in self._groups)

    # ------------------------------------------------------------------ public API
    @property
    def revolutions(self) -> range:
        """Revolution indices that hold material: from the mesh z-bounds and nozzle dz offsets,
        with empty end revolutions trimmed (a few tries at each end)."""
        if self._revolutions is None and self._pattern is not None:
            self._revolutions = self._pattern.revolutions
        if self._revolutions is None:
            lo, hi = self._rev_bounds()
            tries = 0
            while lo < hi and tries < 4 and len(self._runs_raw(lo)[1]) == 0:
                lo += 1
                tries += 1
            tries = 0
            while lo < hi and tries < 4 and len(self._runs_raw(hi - 1)[1]) == 0:
                hi -= 1
                tries += 1
            if lo >= hi:
                lo = hi = 0
            self._revolutions = range(lo, hi)
        return self._revolutions

    def runs(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSR nozzle runs of revolution ``n``: ``(offsets (L+1,), start (R,), stop (R,))`` int64.

        Line ``k`` covers nozzles ``start[i]:stop[i]`` for ``i in range(offsets[k], offsets[k+1])``;
        runs are sorted by start within a line, disjoint and never adjacent.  Memory is bounded by
        the chunk size and the number of runs, never (L, N).  With a bleed in the machine's
        ``compensation:`` section these are the compensated samples (helixhost.geometry.bleed)."""
        n = self._check_rev(n)
        self.last_faces = None
        if self._pattern is not None:                   # defined on the grid: printed as it is
            return self._pattern.runs(self.machine, n)
        if self.machine.compensation.bleeds:
            if getattr(self, "_eroder", None) is None:
                self._eroder = BleedEroder(self)
            out = self._eroder.runs(n)
            self.last_faces = None                     # eroded runs: no face labels
            return out
        return self._runs_raw(n)

    def coverage(self, n: int) -> np.ndarray:
        """Dense bool (L, N): ``[k, j]`` is True when nozzle j's sample at line k of revolution n is
        inside the model.  The dense expansion of :meth:`runs`."""
        offsets, start, stop = self.runs(n)
        L, N = self.machine.lines_per_rev, self.machine.num_nozzles
        out = np.zeros(L * N + 1, dtype=np.int8)          # one byte per sample, built in place
        if len(start):
            line = np.repeat(np.arange(L, dtype=np.int64), np.diff(offsets))
            np.add.at(out, line * N + start, 1)
            np.add.at(out, line * N + stop, -1)
            np.cumsum(out, out=out)                        # runs are disjoint: values are 0 or 1
        return out[:-1].reshape(L, N).view(bool)

    def points(self, n: int, lines=None, nozzles=None) -> np.ndarray:
        """Sample positions float64 (len(lines), len(nozzles), 3) in mm, by the machine's contract."""
        m = self.machine
        k = np.arange(m.lines_per_rev) if lines is None else np.asarray(lines)
        j = np.arange(m.num_nozzles) if nozzles is None else np.asarray(nozzles)
        ang = m.phi0_rad + 2 * np.pi * k[:, None] / m.lines_per_rev + m.nozzle_phase_rad[j][None, :]
        z = m.z0_mm + (n + k[:, None] / m.lines_per_rev) * m.layer_mm + m.nozzle_dz_mm[j][None, :]
        r = m.nozzle_radius_mm[j][None, :]
        return np.stack(np.broadcast_arrays(r * np.cos(ang), r * np.sin(ang), z), axis=-1)

    def __repr__(self) -> str:
        return (f"HelixSlicer({self.num_faces} faces, machine {self.machine.name}, "
                f"z {self.bounds[0, 2]:.3f}..{self.bounds[1, 2]:.3f} mm)")

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _check_rev(n) -> int:
        if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)):
            raise SlicerError(f"revolution index must be a whole number, got {type(n).__name__} {n!r}")
        return int(n)

    def _rev_bounds(self) -> tuple[int, int]:
        """Conservative [lo, hi) of revolutions whose z band can meet the mesh."""
        m = self.machine
        if (not any(np.any(self._f_rmax > g.rmin) for g in self._groups)
                or self._r_near > float(self.machine.nozzle_radius_mm.max())):
            return 0, 0
        zmin, zmax = self.bounds[0, 2], self.bounds[1, 2]
        lo = math.floor((zmin - m.z0_mm - self._dz_max) / m.layer_mm) - 1
        hi = math.ceil((zmax - m.z0_mm - self._dz_min) / m.layer_mm) + 1
        return lo, hi

    def _band_faces(self, z_first: float, z_last: float) -> np.ndarray:
        """Face ids with zmin <= z_last and zmax > z_first (the faces a band of lines can cut)."""
        parts = []
        for i0, i1, hmax in self._band_classes:
            zs = self._band_zmin[i0:i1]
            a = i0 + int(np.searchsorted(zs, z_first - hmax, "right"))
            b = i0 + int(np.searchsorted(zs, z_last, "right"))
            if b > a:
                cand = self._band_order[a:b]
                parts.append(cand[self._f_zmax[cand] > z_first])
        if not parts:
            return np.empty(0, dtype=np.int64)
        return np.concatenate(parts)

    def runs_faces(self, n: int):
        """The runs of ``runs(n)`` before touching runs are merged (a run that crosses a head seam
        is still two), each with the face (of the slicer's merged mesh, in the model's face order)
        whose crossing closes it: ``(offsets, start, stop, face)``, covering the same samples; so a
        run belongs to one part even where two parts meet across a seam.  None where this slicer
        cannot say (a calibration pattern, bleed compensation, or no compiled sweep).  After any
        ``runs(n)`` the same is in ``last_faces`` = (n, offsets, start, stop, face) or None."""
        self.runs(n)
        lf = self.last_faces
        return lf[1:] if lf is not None and lf[0] == n else None

    def _runs_raw(self, n: int):
        m = self.machine
        L, N = m.lines_per_rev, m.num_nozzles
        lo, hi = self._rev_bounds()
        lines, starts, stops, fids = [], [], [], []
        self.last_stats = {"faces": 0, "pairs": 0, "crossings": 0}
        if lo <= n < hi and self._sweep and sweep_jit.available():    # compiled (geometry.sweep_jit)
            for g in self._groups:
                for x, acc in zip(sweep_jit.group_runs(self, g, n), (lines, starts, stops, fids)):
                    acc += x
        elif lo <= n < hi:
            for g in self._groups:
                k, r, sg = self._crossings(g, n)
                if len(k) == 0:
                    continue
                if self._sweep:                  # integer winding keys (geometry.sweep)
                    for x, acc in zip(sweep.group_runs(g.grid, k, r, sg), (lines, starts, stops)):
                        acc += x
                    continue
                lk, rin, rout = self._intervals(k, r, sg)
                for radii, first in g.heads:
                    a = np.searchsorted(radii, rin, "left")
                    b = np.searchsorted(radii, rout, "left")
                    keep = b > a
                    lines.append(lk[keep])
                    starts.append(a[keep] + first)
                    stops.append(b[keep] + first)
        if not lines or sum(len(x) for x in lines) == 0:
            e = np.empty(0, np.int64)
            self.last_faces = (n, np.zeros(L + 1, dtype=np.int64), e, e, e) if self._labels_ok() else None
            return np.zeros(L + 1, dtype=np.int64), np.empty(0, np.int64), np.empty(0, np.int64)
        line, start, stop, order = sort_runs(lines, starts, stops, N)
        if self._labels_ok() and len(fids):      # the unmerged runs and their faces (runs_faces)
            self.last_faces = (n, csr_offsets(line, L), start, stop, np.concatenate(fids)[order])
        else:
            self.last_faces = None
        # merge runs that touch (head seams, outside gaps narrower than the nozzle pitch)
        line, start, stop = merge_sorted(line, start, stop)
        return csr_offsets(line, L), start, stop

    def _labels_ok(self) -> bool:
        return self._sweep and sweep_jit.available() and bool(getattr(self, "_face_bits", 0))

    @staticmethod
    def _intervals(k, r, sg):
        """Crossings (line k, radius r, sign sg) -> inside intervals (line, r_in, r_out), radius-open
        at r_in (-inf for a line that starts inside) and closed at r_out: samples with
        r_in <= r < r_out are inside (winding number, crossings strictly beyond the sample)."""
        order = np.lexsort((r, k))
        k, r, sg = k[order], r[order], sg[order]
        ei, from_axis, leave = sweep.winding_walk(k, sg)
        rin = np.where(from_axis, -np.inf, r[ei])
        rout = r[leave]
        return k[ei], rin, rout

    def _crossings(self, g: _Group, n: int):
        """All crossings of group g's rays in revolution n: (line int64, radius f64, sign int8)."""
        if self._sweep:                          # the same crossings, less work (geometry.sweep)
            return sweep.crossings(self, g, n)
        m = self.machine
        zl = m.z0_mm + (n + self._kL) * m.layer_mm + g.dz          # (L,) the contract's z_k
        faces = self._band_faces(float(zl[0]), float(zl[-1]))
        if len(faces):
            faces = faces[self._f_rmax[faces] > g.rmin]
        empty = (np.empty(0, np.int64), np.empty(0, np.float64), np.empty(0, np.int8))
        if len(faces) == 0:
            return empty
        self.last_stats["faces"] += len(faces)
        klo = np.searchsorted(zl, self._f_zmin[faces], "left")     # first line with z_k >= zmin
        khi = np.searchsorted(zl, self._f_zmax[faces], "left")     # first line with z_k >= zmax
        face, start, cnt = sweep.sector_lines(self._f_a0[faces], self._f_aw[faces], self._f_all[faces],
                                              klo, khi, m, g, pad=2)
        if len(cnt) == 0:
            return empty
        face = faces[face]
        self.last_stats["pairs"] += int(cnt.sum())
        k, r, sg = sweep.joined(self._kernel(g, zl, np.repeat(face[i:j], cnt[i:j]), kk)
                                for i, j, kk in sweep.chunks(cnt, start, CHUNK_PAIRS))
        self.last_stats["crossings"] += len(k)
        return k, r, sg

    def _kernel(self, g: _Group, zl, tri, k):
        """(triangle, line) pairs (P,) -> crossings beyond the group's innermost nozzle."""
        zk = zl[k]                                                  # (P,)
        above = self._fz[tri] > zk[:, None]                         # (P, 3)
        code = above[:, 0] + 2 * above[:, 1].astype(np.int64) + 4 * above[:, 2]
        t3 = tri * 3
        ea = self._fedge[t3 + _LUT_FIRST[code]]
        eb = self._fedge[t3 + _LUT_SECOND[code]]
        del above, code, t3
        c = g.cos[k]
        s = g.sin[k]
        A = self._edge[ea]                                          # (P, 6)
        t = (zk - A[:, 0]) * A[:, 1]
        xa = A[:, 2] + t * A[:, 3]
        ya = A[:, 4] + t * A[:, 5]
        B = self._edge[eb]
        t = (zk - B[:, 0]) * B[:, 1]
        xb = B[:, 2] + t * B[:, 3]
        yb = B[:, 4] + t * B[:, 5]
        del A, B, t
        return sweep.ray_hits(xa, ya, xb, yb, c, s, k, g.rmin)
