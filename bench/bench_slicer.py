"""Helical slicer benchmark (figures, not assertions).

    python bench/bench_slicer.py [--quick] [--repeats 3]

helix-ref with the shared propeller (metres -> mm, hub axis turned from +y to +z, stray fragments
dropped, axis at radius 250 mm on +x, bottom at z = 0):
  * seconds per revolution of ``runs(n)`` (median over ~10 revolutions spread over the part) against
    the real-time budget L / line_rate;
  * trimesh ``contains`` on random samples of the heaviest revolution, extrapolated to L*N, timed exactly as the
    slicer is: set-up excluded and reported apart (the slicer's HelixSlicer(), trimesh's ray intersector built
    by a first small query), then ``--repeats`` runs of each, medians. Which ray backend ran is printed and
    recorded (``contains_backend``): embree (``embreex``, trimesh's fast backend) or the rtree fallback, which
    is ~100-1000x slower; where embreex is missing the ratio is printed as "against the rtree fallback",
    not as the comparison BENCHMARKS.md reports;
  * cost against triangle count (subdivided icospheres) and against L (custom machines);
  * tracemalloc peak of ``runs(n)`` for the heaviest revolution.
Prints every figure and the machine; the last line is one JSON object of named figures.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402

from helixhost.machine import Machine  # noqa: E402
from helixhost.slicer import HelixSlicer  # noqa: E402

MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "models"


def propeller_mm() -> trimesh.Trimesh:
    mesh = trimesh.load(MODELS / "propeller.stl", force="mesh")     # MODELS: --models, default ../shared/models
    body = max(mesh.split(only_watertight=False), key=lambda b: len(b.faces))
    body.apply_scale(1000.0)
    body.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1, 0, 0]))   # +y -> +z
    c = body.bounds.mean(axis=0)
    body.apply_translation([250.0 - c[0], -c[1], -body.bounds[0, 2]])
    return body


def timed(fn, repeat=3):
    """Median wall time of ``repeat`` calls (the same rule for every figure, both sides of a comparison)."""
    ts = []
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), out


def ray_backend(mesh: trimesh.Trimesh) -> dict:
    """The ray intersector trimesh uses for ``mesh.contains`` (embree when embreex imports)."""
    r = mesh.ray
    name = f"{type(r).__module__}.{type(r).__name__}"
    return {"has_embree": bool(getattr(trimesh.ray, "has_embree", False)), "intersector": name,
            "backend": "embree" if "embree" in name else "rtree fallback (ray_triangle)"}


def ref_variant(L=None) -> Machine:
    base = Machine.load("helix-ref")
    d = dict(base.to_dict())
    if L is not None:
        d["lines_per_rev"] = int(L)
    return Machine.from_dict(d, source=f"helix-ref(L={L})")


def sample_xyz(m: Machine, n: int, k: np.ndarray, j: np.ndarray) -> np.ndarray:
    L = m.lines_per_rev
    ang = m.phi0_rad + 2 * math.pi * k / L + m.nozzle_phase_rad[j]
    z = m.z0_mm + (n + k / L) * m.layer_mm + m.nozzle_dz_mm[j]
    r = m.nozzle_radius_mm[j]
    return np.stack([r * np.cos(ang), r * np.sin(ang), z], axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer revolutions and smaller sweeps")
    ap.add_argument("--repeats", type=int, default=3, help="runs per timed figure, median (default 3)")
    ap.add_argument("--models", type=Path, default=None, help="the shared model corpus (default ../shared/models)")
    args = ap.parse_args()
    global MODELS
    MODELS = args.models or MODELS
    info = machine_info()
    print("machine:", json.dumps(info))
    fig: dict = {"machine": info}
    m = Machine.load("helix-ref")
    L, N = m.lines_per_rev, m.num_nozzles
    budget = m.rev_period_s
    print(f"{m.summary()}; real-time budget {budget:.3f} s/rev")

    # -- propeller on helix-ref ---------------------------------------------------------
    if (MODELS / "propeller.stl").is_file():
        body = propeller_mm()
        t0 = time.perf_counter()
        sl = HelixSlicer(body, m)
        t_init = time.perf_counter() - t0
        revs = sl.revolutions
        print(f"propeller: {len(body.faces)} faces, z {body.bounds[0, 2]:.1f}..{body.bounds[1, 2]:.1f} mm, "
              f"revolutions {revs.start}..{revs.stop - 1}, setup {t_init:.3f} s")
        # ~10 spread over the part, plus the blades region (most triangles) densely sampled for the worst
        picks = sorted(set(np.linspace(revs.start, revs.stop - 1, 10 if not args.quick else 5).astype(int)))
        per = []
        for n in picks:
            t, (o, a, b) = timed(lambda: sl.runs(int(n)), repeat=args.repeats)
            per.append(t)
            st = sl.last_stats
            print(f"  rev {n:5d}: {t * 1e3:8.2f} ms, {len(a):6d} runs, {st['faces']:5d} faces, "
                  f"{st['pairs']:8d} pairs, {st['crossings']:6d} crossings")
        scan = range(revs.start, revs.stop, 37)
        scan_t = []
        for n in scan:
            t, _ = timed(lambda: sl.runs(int(n)), repeat=1)
            scan_t.append((t, n))
        worst_t, worst_n = max(scan_t)
        worst_t, _ = timed(lambda: sl.runs(int(worst_n)), repeat=args.repeats)
        med = statistics.median(per)
        print(f"  median {med * 1e3:.2f} ms/rev over {len(per)} revolutions = {budget / med:.0f}x real time; "
              f"heaviest (scan every 37th) rev {worst_n}: {worst_t * 1e3:.2f} ms = {budget / worst_t:.0f}x real time")
        fig.update(prop_faces=len(body.faces), prop_setup_s=round(t_init, 4), prop_median_s_per_rev=round(med, 5),
                   prop_median_x_realtime=round(budget / med, 1), prop_worst_rev=int(worst_n),
                   prop_worst_s_per_rev=round(worst_t, 5), prop_worst_x_realtime=round(budget / worst_t, 1))

        # -- against trimesh contains on the same samples --------------------------------
        be = ray_backend(body)
        fast = be["backend"] == "embree"
        rng = np.random.default_rng(0)
        M = (200_000 if fast else 20_000) // (4 if args.quick else 1)
        k = rng.integers(0, L, M)
        j = rng.integers(0, N, M)
        pts = sample_xyz(m, worst_n, k, j)
        t0 = time.perf_counter()
        body.contains(pts[:100])                     # builds the intersector (set-up, as HelixSlicer() is)
        t_c_setup = time.perf_counter() - t0
        t_c, ref = timed(lambda: body.contains(pts), repeat=args.repeats)
        per_sample = t_c / M
        contains_rev = per_sample * L * N
        print(f"  trimesh ray backend: {be['backend']} ({be['intersector']}, trimesh.ray.has_embree="
              f"{be['has_embree']}); intersector set-up {t_c_setup:.2f} s"
              + ("" if fast else "; embreex is not installed, so contains runs on the slow fallback and the ratio "
                                 "below is against that fallback, not against trimesh at its best: "
                                 "pip install embreex"))
        cov = sl.coverage(int(worst_n))
        got = cov[k, j]
        dist = np.abs(trimesh.proximity.signed_distance(body, pts[got != ref])) if np.any(got != ref) else []
        near = int(np.sum(np.asarray(dist) <= 1e-6 * float(body.scale)))
        print(f"  trimesh contains ({be['backend']}): {M} samples in {t_c:.3f} s (median of {args.repeats}) -> "
              f"{contains_rev:.1f} s for the L*N = {L * N} samples of one revolution; slicer "
              f"{contains_rev / worst_t:.0f}x faster (heaviest rev, median of {args.repeats})"
              f"{'' if fast else ' [against the rtree fallback]'}; {int(ref.sum())} inside, "
              f"{int(np.sum(got != ref))} disagree, {near} of them within 1e-6 of the surface")
        fig.update(contains_backend=be["backend"], contains_intersector=be["intersector"],
                   has_embree=be["has_embree"], contains_setup_s=round(t_c_setup, 3), repeats=args.repeats,
                   contains_samples=M, contains_s_per_rev_extrap=round(contains_rev, 1),
                   x_faster_than_contains=round(contains_rev / worst_t, 0),
                   contains_disagree=int(np.sum(got != ref)), contains_disagree_near_surface=near)

        # -- memory of the streaming path ------------------------------------------------
        tracemalloc.start()
        sl.runs(int(worst_n))
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        print(f"  tracemalloc peak of runs({worst_n}): {peak / 2 ** 20:.1f} MB "
              f"(dense (L, N) bool would be {L * N / 2 ** 20:.0f} MB)")
        fig.update(runs_peak_mb=round(peak / 2 ** 20, 1))
    else:
        print(f"propeller: {MODELS} absent; propeller figures skipped")

    # -- cost against triangle count ---------------------------------------------------------
    subdivs = range(3, 9) if not args.quick else range(3, 7)
    tri_rows = []
    print("triangles (icosphere R=100 mm at radius 250 mm, one revolution through the equator):")
    for sd in subdivs:
        sp = trimesh.creation.icosphere(subdivisions=sd, radius=100.0)
        sp.apply_translation([250.0, 0.0, 100.0])
        t0 = time.perf_counter()
        sl = HelixSlicer(sp, m)
        t_init = time.perf_counter() - t0
        n = 249
        t, _ = timed(lambda: sl.runs(n), repeat=args.repeats)
        st = sl.last_stats
        tri_rows.append({"faces": len(sp.faces), "band_faces": st["faces"], "pairs": st["pairs"],
                         "s_per_rev": round(t, 5), "setup_s": round(t_init, 3)})
        print(f"  {len(sp.faces):8d} faces: {t * 1e3:8.2f} ms/rev, {st['faces']:6d} faces meet the band, "
              f"{st['pairs']:8d} pairs, setup {t_init:.2f} s")
        del sl, sp
    fig["scaling_triangles"] = tri_rows

    # -- cost against L ----------------------------------------------------------------------
    sp = trimesh.creation.icosphere(subdivisions=5, radius=100.0)
    sp.apply_translation([250.0, 0.0, 100.0])
    l_rows = []
    print("lines per revolution (icosphere subdiv 5, 20480 faces):")
    for Lx in ([5000, 10000, 20000, 43816, 87632] if not args.quick else [5000, 20000, 43816]):
        mx = ref_variant(Lx)
        sl = HelixSlicer(sp, mx)
        t, _ = timed(lambda: sl.runs(249), repeat=args.repeats)
        st = sl.last_stats
        l_rows.append({"L": Lx, "s_per_rev": round(t, 5), "pairs": st["pairs"], "crossings": st["crossings"]})
        print(f"  L={Lx:6d}: {t * 1e3:8.2f} ms/rev, {st['pairs']:8d} pairs, {st['crossings']:7d} crossings")
    fig["scaling_L"] = l_rows
    print(json.dumps(fig))


if __name__ == "__main__":
    main()
