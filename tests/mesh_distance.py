"""An independent oracle for packed builds: the true least distance between two closed triangle meshes.

Nothing here uses the packer's grid.  For two meshes that neither cross nor nest, the least distance
between their surfaces is reached between a vertex of one and a triangle of the other, or between an
edge of each; both are computed exactly (trimesh.proximity for vertex-triangle, the clamped
segment-segment formula for edge-edge, candidates from a scipy KD-tree).  Crossing is caught by
casting each edge of one mesh as a ray against the other (a hit within the edge's length), nesting
by ``contains`` of a vertex.  Either gives distance 0.
"""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree


def _aabb_distance(a: trimesh.Trimesh, b: trimesh.Trimesh) -> float:
    lo = np.maximum(a.bounds[0], b.bounds[0])
    hi = np.minimum(a.bounds[1], b.bounds[1])
    return float(np.linalg.norm(np.maximum(lo - hi, 0.0)))


def _segment_distances(p1, q1, p2, q2) -> np.ndarray:
    """Distances between segments p1q1[i] and p2q2[i] (arrays (K, 3)); Ericson, Real-Time Collision Det. 5.1.9."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = (d1 * d1).sum(1)
    e = (d2 * d2).sum(1)
    f = (d2 * r).sum(1)
    c = (d1 * r).sum(1)
    b = (d1 * d2).sum(1)
    den = a * e - b * b
    eps = 1e-12
    s = np.where(den > eps, np.clip((b * f - c * e) / np.where(den > eps, den, 1), 0, 1), 0.0)
    t = np.where(e > eps, (b * s + f) / np.where(e > eps, e, 1), 0.0)
    s = np.where(t < 0, np.where(a > eps, np.clip(-c / np.where(a > eps, a, 1), 0, 1), 0), s)
    s = np.where(t > 1, np.where(a > eps, np.clip((b - c) / np.where(a > eps, a, 1), 0, 1), 0), s)
    t = np.clip(t, 0, 1)
    c1 = p1 + d1 * s[:, None]
    c2 = p2 + d2 * t[:, None]
    return np.linalg.norm(c1 - c2, axis=1)


def _edges(m: trimesh.Trimesh):
    e = m.edges_unique
    return m.vertices[e[:, 0]], m.vertices[e[:, 1]]


def _crosses(a: trimesh.Trimesh, b: trimesh.Trimesh) -> bool:
    p, q = _edges(a)
    d = q - p                   # a hit within an edge's length means the surfaces cross
    L = np.linalg.norm(d, axis=1)
    ok = L > 0
    p, d, L = p[ok], d[ok] / L[ok, None], L[ok]
    loc, ray, _ = b.ray.intersects_location(p, d, multiple_hits=False)
    if len(ray) == 0:
        return False
    t = np.linalg.norm(loc - p[ray], axis=1)
    return bool(np.any(t <= L[ray]))


def min_distance(a: trimesh.Trimesh, b: trimesh.Trimesh, limit: float) -> float:
    """Least surface distance between a and b, exact where it is below ``limit`` (else >= limit)."""
    if _aabb_distance(a, b) >= limit:
        return float("inf")
    if _crosses(a, b) or _crosses(b, a):
        return 0.0
    if b.contains(a.vertices[:1])[0] or a.contains(b.vertices[:1])[0]:
        return 0.0
    best = float("inf")
    for x, y in ((a, b), (b, a)):
        lo, hi = y.bounds[0] - limit, y.bounds[1] + limit
        near = np.all((x.vertices >= lo) & (x.vertices <= hi), axis=1)
        if near.any():
            _, dist, _ = trimesh.proximity.closest_point(y, x.vertices[near])
            best = min(best, float(dist.min()))
    pa, qa = _edges(a)
    pb, qb = _edges(b)
    ma, mb = 0.5 * (pa + qa), 0.5 * (pb + qb)
    ha, hb = 0.5 * np.linalg.norm(qa - pa, axis=1), 0.5 * np.linalg.norm(qb - pb, axis=1)
    radius = limit + ha.max() + hb.max()
    ta, tb = cKDTree(ma), cKDTree(mb)
    pairs = ta.sparse_distance_matrix(tb, radius, output_type="ndarray")
    if len(pairs):
        i, j = pairs["i"], pairs["j"]
        keep = pairs["v"] <= limit + ha[i] + hb[j]
        i, j = i[keep], j[keep]
        for s in range(0, len(i), 200_000):
            d = _segment_distances(pa[i[s:s + 200_000]], qa[i[s:s + 200_000]],
                                   pb[j[s:s + 200_000]], qb[j[s:s + 200_000]])
            if len(d):
                best = min(best, float(d.min()))
    return best


def job_meshes(job_path) -> list[trimesh.Trimesh]:
    """Each placed copy of a job file, built by helixhost.model's job reader (not by the packer)."""
    from helixhost.model import Job, _load_builtin, _place_at, _rotation, load_mesh
    job = Job.load(job_path)
    out = []
    for part in job.parts:
        f = str(part.file)
        m = _load_builtin(f).mesh if f.startswith("builtin:") else load_mesh(part.file, part.units).mesh
        m = m.copy()
        if any(part.rotate_deg):
            m.apply_transform(_rotation(part.rotate_deg, m.bounds.mean(axis=0)))
        _place_at(m, part.translate_mm)
        assert part.copies == 1
        out.append(m)
    return out
