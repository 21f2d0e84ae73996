"""The report's "inside the model" test: trimesh rays (embree / rtree backends) against the slicer's print grid.

    python bench/bench_inside.py [--quick] [--models ../shared/models]

``helixhost.report.volume_iou`` needs, for every sub-sample point of its voxel grid (0.5 mm voxels, 3^3
points each), whether the point is inside the model.  Two ways to answer it:

  (a) trimesh rays: one ray per (x, y) column along +z and the parity of the crossings below each point
      (``report.inside_voxels``), with trimesh's embree backend (``embreex``) or its pure-numpy backend
      (``ray_triangle``, candidate triangles from an ``rtree`` index);
  (b) the project's own exact sampler: ``HelixSlicer.coverage(n)`` answers "inside" for every print sample
      (line k, nozzle j); a point takes the answer of the print sample whose drop cell holds it (nearest
      nozzle radius within pitch/2, nearest line on that nozzle's helix), outside the nozzles' reach it is
      outside.

For the demo's propeller on helix-mini and a few shared models (placed by ``helixhost.model.prepare``):
time (median of 3) of each method over the whole sub-sample grid of ``volume_iou``, and its agreement with
an independent oracle, the generalised winding number (sum of signed solid angles of all triangles,
inside when > 0.5), evaluated on every point where the methods disagree (up to a cap, then a random
sample) and on a random sample of the points where they all agree.  Also the model voxels (>= half of the
points inside) each method gives, and for the propeller the demo's IoU of a perfect print (the datapath's
firing of every revolution) with each method's model side.
Prints every figure and the machine; the last line is one JSON object of named figures.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402

from helixhost import report as R  # noqa: E402
from helixhost.machine import Machine  # noqa: E402
from helixhost.model import prepare  # noqa: E402
from helixhost.slicer import HelixSlicer  # noqa: E402

MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "models"
SHARED = [("busted.STL", "mm"), ("torus.STL", "cm"), ("unit_sphere.STL", "cm"), ("20mm-xyz-cube.stl", "mm")]
VOXEL, SUB = 0.5, 3


def fine_grid(mesh, vx=VOXEL, sub=SUB):
    """The sub-sample grid volume_iou uses for the model side (drops assumed inside the mesh bounds)."""
    step = np.array([vx, vx, vx])
    lo = (np.floor(mesh.bounds[0] / step) - 1).astype(np.int64)
    hi = (np.ceil(mesh.bounds[1] / step) + 1).astype(np.int64)
    shape = hi - lo + 1
    return lo * sub, shape * sub, vx / sub


def grid_points(lo, shape, h) -> np.ndarray:
    ax = [(np.arange(int(n)) + int(a) + 0.5) * h for a, n in zip(lo, shape)]
    g = np.meshgrid(*ax, indexing="ij")
    return np.stack([x.ravel() for x in g], axis=1)


def fresh(mesh):
    """A new mesh object: no ray index or acceleration structure cached from an earlier run."""
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)


def inside_rays(mesh, backend, grid):
    return R.inside_voxels(fresh(mesh), *grid, backend=backend).ravel()


def print_sample_of(points: np.ndarray, machine: Machine):
    """(nozzle j, absolute line t, ok) of the print sample whose drop cell holds each point."""
    m = machine
    L = m.lines_per_rev
    r = np.hypot(points[:, 0], points[:, 1])
    theta = np.arctan2(points[:, 1], points[:, 0])
    z = points[:, 2]
    radius = np.asarray(m.nozzle_radius_mm, dtype=np.float64)
    best_d = np.full(len(points), np.inf)
    best_j = np.zeros(len(points), np.int64)
    for h in m.heads:                      # nearest nozzle of each head: split at the midpoints between radii
        order = np.arange(h.first, h.stop)[np.argsort(radius[h.first:h.stop])]
        mids = (radius[order][1:] + radius[order][:-1]) / 2
        j = order[np.searchsorted(mids, r)]
        d = np.abs(r - radius[j])
        better = (d <= float(h.pitch_mm) / 2) & (d < best_d)
        best_d[better], best_j[better] = d[better], j[better]
    ok = np.isfinite(best_d)
    j = best_j
    frac = np.mod((theta - m.phi0_rad - m.nozzle_phase_rad[j]) / (2 * np.pi), 1.0)
    turn = np.rint((z - m.z0_mm - m.nozzle_dz_mm[j]) / m.layer_mm - frac)
    t = np.rint(frac * L + turn * L).astype(np.int64)
    return j, t, ok


def inside_slicer(mesh, machine, points):
    sl = HelixSlicer(mesh, machine)
    L = machine.lines_per_rev
    j, t, ok = print_sample_of(points, machine)
    n, k = np.divmod(t, L)
    out = np.zeros(len(points), dtype=bool)
    revs = sl.revolutions
    for rev in np.unique(n[ok]):
        if int(rev) not in revs:
            continue
        sel = np.flatnonzero(ok & (n == rev))
        out[sel] = sl.coverage(int(rev))[k[sel], j[sel]]
    return out


def winding_inside(mesh, points: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Generalised winding number > 0.5 (Van Oosterom-Strackee solid angles), point by point: the oracle."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)          # (F, 3, 3)
    out = np.zeros(len(points), dtype=bool)
    for c in range(0, len(points), chunk):
        p = points[c:c + chunk]
        a = tri[None, :, 0, :] - p[:, None, :]
        b = tri[None, :, 1, :] - p[:, None, :]
        d = tri[None, :, 2, :] - p[:, None, :]
        la, lb, ld = (np.linalg.norm(v, axis=2) for v in (a, b, d))
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, d))
        den = (la * lb * ld + np.einsum("pfi,pfi->pf", a, b) * ld + np.einsum("pfi,pfi->pf", b, d) * la
               + np.einsum("pfi,pfi->pf", d, a) * lb)
        w = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
        out[c:c + chunk] = w > 0.5
    return out


def median_time(fn, repeat):
    ts, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def voxels(inside_flat, shape_f, sub=SUB):
    nx, ny, nz = (int(v) // sub for v in shape_f)
    n = inside_flat.reshape(nx, sub, ny, sub, nz, sub).sum(axis=(1, 3, 5))
    return n >= (sub ** 3 + 1) // 2


def perfect_print_iou(mesh, machine) -> dict:
    """volume_iou of a perfect print (the datapath's firing of every revolution), once per method: the
    report's inside test (``report.inside_voxels``) is swapped for each method in turn, in this process only."""
    from helixhost.datapath import firing
    sl = HelixSlicer(mesh, machine)
    L = machine.lines_per_rev
    js, ts = [], []
    for n in sl.revolutions:
        k, j = np.nonzero(firing(sl, n, machine))
        js.append(j)
        ts.append(n * L + k)
    fired = (np.concatenate(js), np.concatenate(ts))
    shipped = R.inside_voxels

    def grid(lo, sh, h, hz):
        assert hz is None or hz == h, "the bench keeps cubic voxels"
        return grid_points(lo, sh, h)

    ways = {"rays_embree": lambda me, lo, sh, h, hz=None: shipped(fresh(me), lo, sh, h, hz, backend="embree"),
            "rays_rtree": lambda me, lo, sh, h, hz=None: shipped(fresh(me), lo, sh, h, hz, backend="rtree"),
            "slicer_grid": lambda me, lo, sh, h, hz=None: inside_slicer(me, machine, grid(lo, sh, h, hz)).reshape(
                tuple(int(v) for v in sh))}
    out = {}
    try:
        for k, fn in ways.items():
            R.inside_voxels = fn
            out[k] = R.volume_iou(fired, mesh, machine, VOXEL)["iou"]
    finally:
        R.inside_voxels = shipped
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="one timing run, fewer oracle points")
    ap.add_argument("--models", type=Path, default=MODELS, help=f"the shared model corpus (default {MODELS})")
    args = ap.parse_args()
    repeat = 1 if args.quick else 3
    cap = 4000 if args.quick else 20000
    rng = np.random.default_rng(20240609)
    info = machine_info()
    print("machine:", json.dumps(info))
    mini = Machine.load("helix-mini")
    cases = [("builtin:propeller", prepare("builtin:propeller", mini).mesh)]
    if args.models.is_dir():
        for name, units in SHARED[:2 if args.quick else len(SHARED)]:
            cases.append((name, prepare(str(args.models / name), mini, units=units).mesh))
    else:
        print(f"{args.models} is absent: only the built-in propeller")
    figures = {"machine": info, "voxel_mm": VOXEL, "subsamples": SUB ** 3, "embree_available":
               bool(trimesh.ray.has_embree), "models": {}}
    for name, mesh in cases:
        grid = fine_grid(mesh)
        pts = grid_points(*grid)
        res = {}
        t_e, a_e = median_time(lambda: inside_rays(mesh, "embree", grid), repeat)
        t_r, a_r = median_time(lambda: inside_rays(mesh, "rtree", grid), repeat)
        t_s, a_s = median_time(lambda: inside_slicer(mesh, mini, pts), repeat)
        res["points"] = int(len(pts))
        res["faces"] = int(len(mesh.faces))
        res["seconds"] = {"rays_embree": round(t_e, 3), "rays_rtree": round(t_r, 3), "slicer_grid": round(t_s, 3)}
        meth = {"rays_embree": a_e, "rays_rtree": a_r, "slicer_grid": a_s}
        disagree = (a_e != a_r) | (a_e != a_s)
        d_idx = np.flatnonzero(disagree)
        a_idx = np.flatnonzero(~disagree)
        d_s = d_idx if len(d_idx) <= cap else rng.choice(d_idx, cap, replace=False)
        a_s_idx = rng.choice(a_idx, min(len(a_idx), cap // 4), replace=False)
        t0 = time.perf_counter()
        o_d = winding_inside(mesh, pts[d_s])
        o_a = winding_inside(mesh, pts[a_s_idx])
        t_o = time.perf_counter() - t0
        res["oracle"] = {"points_checked": int(len(d_s) + len(a_s_idx)), "seconds": round(t_o, 2),
                         "disagreeing_points": int(len(d_idx)),
                         "all_agree_but_oracle_differs": int((a_e[a_s_idx] != o_a).sum()),
                         "all_agree_sample": int(len(a_s_idx))}
        scale_d = len(d_idx) / max(len(d_s), 1)
        scale_a = len(a_idx) / max(len(a_s_idx), 1)
        for k, v in meth.items():
            wrong = (v[d_s] != o_d).sum() * scale_d + (v[a_s_idx] != o_a).sum() * scale_a
            res.setdefault("wrong_points_est", {})[k] = int(round(wrong))
            res.setdefault("agreement_pct", {})[k] = round(100.0 * (1 - wrong / len(pts)), 4)
        vox = {k: voxels(v, grid[1]) for k, v in meth.items()}
        res["model_voxels"] = {k: int(v.sum()) for k, v in vox.items()}
        res["model_voxels_differing_from_embree"] = {k: int((v != vox["rays_embree"]).sum()) for k, v in vox.items()}
        if name == "builtin:propeller":
            res["perfect_print_iou"] = perfect_print_iou(mesh, mini)
        figures["models"][name] = res
        print(f"{name}: {res['faces']} faces, {res['points']:,} points: "
              + ", ".join(f"{k} {s:.3f} s / {res['agreement_pct'][k]:.3f}% agree"
                          for k, s in res["seconds"].items())
              + f"; model voxels {res['model_voxels']}")
    p = figures["models"]["builtin:propeller"]["seconds"]
    figures["propeller_rtree_over_embree"] = round(p["rays_rtree"] / p["rays_embree"], 1)
    figures["propeller_slicer_over_embree"] = round(p["slicer_grid"] / p["rays_embree"], 1)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
