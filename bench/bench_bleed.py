"""Bleed compensation cost on the print path (figures, not assertions).

    python bench/bench_bleed.py [--quick] [--bleed XY,Z ...] [--models DIR]

helix-ref, three workloads: the shared propeller (as bench_slicer.py places it; skipped without
../shared), five 20 mm cubes around the machine at r = 250 mm, and an R = 40 mm sphere at r = 250 mm.
For each bleed setting and the same revolutions of the same run:
  * ``runs(n)`` without compensation and with it (median and max, ms/rev) and their ratio;
  * the print path of codec 2 (compensated ``runs(n)`` + ``encode_run_blocks``) against the real-time
    budget L / line_rate (goal: >= 20x real time);
  * revolutions are sliced in order, as a pipeline worker does (neighbouring revolutions are cached);
    ``cold`` is the same with the cache emptied before every revolution (a worker jumping around).
Prints every figure and the machine; the last line is one JSON object of named figures.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402
import bench_slicer  # noqa: E402

from helixhost.machine import Machine  # noqa: E402
from helixhost.protocol import encode_run_blocks  # noqa: E402
from helixhost.slicer import HelixSlicer  # noqa: E402


def workloads(quick: bool):
    out = []
    if (bench_slicer.MODELS / "propeller.stl").is_file():
        out.append(("propeller", bench_slicer.propeller_mm()))
    else:
        print(f"(no {bench_slicer.MODELS / 'propeller.stl'}: propeller skipped; --models DIR)")
    cubes = []
    for i in range(5):
        c = trimesh.creation.box(extents=[20, 20, 20])
        a = 2 * np.pi * i / 5
        c.apply_translation([250 * np.cos(a), 250 * np.sin(a), 10.0])
        cubes.append(c)
    out.append(("cubes5", trimesh.util.concatenate(cubes)))
    sph = trimesh.creation.icosphere(subdivisions=5, radius=40.0)
    sph.apply_translation([250.0, 0.0, 40.0])
    out.append(("sphere40", sph))
    return out


def pick_revs(sl: HelixSlicer, count: int) -> list[int]:
    r = sl.revolutions
    if len(r) <= count:
        return list(r)
    # runs of 3 consecutive revolutions spread over the part (a worker slices neighbours in order)
    starts = np.linspace(r.start, r.stop - 3, max(1, count // 3)).astype(int)
    return sorted({int(s + i) for s in starts for i in range(3)})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--models", default=None, help="the shared model corpus (default ../shared/models)")
    ap.add_argument("--bleed", action="append", default=None, help="XY,Z in mm (repeatable); default 0.3,0.3 and 0.5,0.5")
    args = ap.parse_args()
    if args.models:
        bench_slicer.MODELS = Path(args.models)
    bleeds = [tuple(float(x) for x in b.split(",")) for b in (args.bleed or ["0.3,0.3", "0.5,0.5"])]
    info = machine_info()
    print("machine:", json.dumps(info))
    base = Machine.load("helix-ref")
    budget = base.rev_period_s
    print(f"{base.summary()}; real-time budget {budget:.3f} s/rev")
    fig: dict = {"machine": info, "budget_s_per_rev": round(budget, 4)}
    nrev = 9 if args.quick else 18
    for name, mesh in workloads(args.quick):
        raw = HelixSlicer(mesh, base)
        revs = pick_revs(raw, nrev)
        t_raw = {}
        for n in revs:
            t = time.perf_counter()
            raw.runs(n)
            t_raw[n] = time.perf_counter() - t
        print(f"{name}: {len(mesh.faces)} faces, revolutions {raw.revolutions.start}..{raw.revolutions.stop - 1}, "
              f"{len(revs)} timed; uncompensated runs(n) median {statistics.median(t_raw.values()) * 1e3:.1f} ms")
        for bxy, bz in bleeds:
            d = dict(base.to_dict())
            d["compensation"] = {"bleed_xy_mm": bxy, "bleed_z_mm": bz}
            m = Machine.from_dict(d, source="helix-ref+bleed")
            sl = HelixSlicer(mesh, m)
            warm, cold, path, ratio = [], [], [], []
            kept = total = 0
            for n in revs:
                t = time.perf_counter()
                o, a, b = sl.runs(n)
                dt = time.perf_counter() - t
                t2 = time.perf_counter()
                encode_run_blocks(n * m.lines_per_rev, (o, a, b), m.num_nozzles, m.bits_per_pixel)
                path.append(dt + time.perf_counter() - t2)
                warm.append(dt)
                ratio.append(dt / t_raw[n])
                kept += int((b - a).sum())
                ro, ra, rb = raw.runs(n)
                total += int((rb - ra).sum())
            for n in revs[::3]:
                sl._eroder._cache.clear()
                t = time.perf_counter()
                sl.runs(n)
                cold.append(time.perf_counter() - t)
            key = f"{name}_b{bxy:g}_{bz:g}".replace(".", "p")
            med, mx = statistics.median(warm), max(warm)
            pmed, pmx = statistics.median(path), max(path)
            print(f"  bleed xy {bxy} z {bz}: runs(n) median {med * 1e3:.1f} ms, max {mx * 1e3:.1f} ms "
                  f"(x{statistics.median(ratio):.1f} the uncompensated, same revolutions); cold median "
                  f"{statistics.median(cold) * 1e3:.1f} ms, max {max(cold) * 1e3:.1f} ms; codec-2 print path median "
                  f"{pmed * 1e3:.1f} ms = {budget / pmed:.0f}x real time, worst {pmx * 1e3:.1f} ms = "
                  f"{budget / pmx:.0f}x; {kept / max(total, 1) * 100:.1f} % of the samples kept")
            fig.update({f"{key}_median_ms": round(med * 1e3, 2), f"{key}_max_ms": round(mx * 1e3, 2),
                        f"{key}_ratio_vs_raw": round(statistics.median(ratio), 2),
                        f"{key}_cold_max_ms": round(max(cold) * 1e3, 2),
                        f"{key}_path_x_realtime_median": round(budget / pmed, 1),
                        f"{key}_path_x_realtime_worst": round(budget / pmx, 1)})
    print(json.dumps(fig))


if __name__ == "__main__":
    main()
