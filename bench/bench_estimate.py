"""Estimate / preflight benchmark (figures, not assertions).

    python bench/bench_estimate.py [--layers N] [--workers 2]

A dense packed helix-ref job of 3,750 revolutions (the whole 1500 mm height): ``helixhost pack``
packs 100 parts of the shared corpus + the built-in propeller (bench_pack's 100-part mix, free
rotation, 3 mm gap) into one layer; the layer is repeated up the build, evenly from z0 until its top
copy ends at the top of the volume: as many layers as fit >= 3 mm apart, at most 1000 parts (the job
file's limit), so 10 layers of 100 parts.  Figures: wall and CPU seconds of the whole-job
preflight (every revolution sliced, exact binder per part) on 2 workers, against the goal of 30 s,
the same on 1 worker, and the estimate's time, binder and sand.  The last line is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402
from bench_pack import specs_for  # noqa: E402

from helixhost.machine import Machine  # noqa: E402
from helixhost.planning.estimate import estimate  # noqa: E402
from helixhost.planning.pack import pack, write_job  # noqa: E402


def dense_job(out: Path, machine, layers: int | None) -> tuple[Path, int]:
    import yaml
    res = pack(specs_for(100), machine, gap_mm=3.0, rotate="free")
    one = write_job(res, out.parent / "layer.yaml", absolute=True)
    doc = yaml.safe_load(one.read_text())
    h = res.height_mm
    span = machine.build_height_mm - h
    n = layers or int(span // (h + 3.0)) + 1
    n = min(n, 1000 // len(doc["parts"]))          # a job file holds at most 1000 entries
    step = span / (n - 1) if n > 1 else 0.0
    assert n == 1 or step >= h + 3.0
    parts = []
    for i in range(n):
        for p in doc["parts"]:
            q = dict(p)
            q["translate_mm"] = [p["translate_mm"][0], p["translate_mm"][1], p["translate_mm"][2] + i * step]
            parts.append(q)
    out.write_text(yaml.safe_dump({"name": f"dense {n} layers", "machine": machine.name, "parts": parts},
                                  sort_keys=False))
    return out, len(parts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--layers", type=int, default=None, help="layers (default: fill the build height)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="/tmp/helixhost-bench-estimate")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    m = Machine.load("helix-ref")
    info = machine_info()
    print(f"machine: {info}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    job, nparts = dense_job(out / "dense.yaml", m, args.layers)
    print(f"job: {nparts} parts, written in {time.perf_counter() - t0:.1f} s -> {job}")
    fig = {"machine": info, "parts": nparts}
    t0, c0 = time.perf_counter(), time.process_time()
    est = estimate(str(job), m, workers=args.workers)
    wall = time.perf_counter() - t0
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    d = est.to_dict()
    print(f"estimate: revolutions {d['revolutions']}, time {d['time_s'] / 3600:.2f} h, binder {d['binder_ml']:.1f} ml, "
          f"sand {d['sand_total_l']:.1f} l (bound {d['sand_bound_l']:.1f} l, loose {d['sand_loose_l']:.1f} l)")
    print(f"whole estimate {wall:.1f} s wall (load + slicer set-up + preflight); preflight {est.preflight_s:.1f} s "
          f"on {args.workers} workers (goal <= 30 s); parent CPU {time.process_time() - c0:.1f} s, workers CPU "
          f"{ch.ru_utime + ch.ru_stime:.1f} s")
    fig.update(revolutions=len(est.revolutions), preflight_s=round(est.preflight_s, 2), estimate_wall_s=round(wall, 2),
               workers=args.workers, workers_cpu_s=round(ch.ru_utime + ch.ru_stime, 2),
               parent_cpu_s=round(time.process_time() - c0, 2),
               per_rev_ms=round(1000 * est.preflight_s / max(len(est.revolutions), 1), 2),
               time_h=round(d["time_s"] / 3600, 3), binder_ml=d["binder_ml"], sand_total_l=d["sand_total_l"],
               sand_bound_l=d["sand_bound_l"])
    print(json.dumps(fig))


if __name__ == "__main__":
    main()
