"""Estimate / preflight benchmark (figures, not assertions).

    python bench/bench_estimate.py [--layers N] [--workers 2]

A dense packed helix-ref job of 3,750 revolutions (the whole 1500 mm height): ``helixhost pack``
packs 100 parts of the shared corpus + the built-in propeller (bench_pack's 100-part mix, free
rotation, 3 mm gap) into one layer; the layer is repeated up the build, evenly from z0 until its top
copy ends at the top of the volume: as many layers as fit >= 3 mm apart, at most 1000 parts (the job
file's limit), so 10 layers of 100 parts.  Figures: wall and CPU seconds of the whole-job
preflight (every revolution sliced, exact binder per part) on 2 workers, against the goal of 30 s,
the same on 1 worker, and the estimate's time, binder and sand.  The last line is one JSON object.

``--job FILE``: preflight that job instead of packing a new one (the same job for runs that are to be
compared; the packer changes).  ``--baseline-src DIR``: the same estimate of the same job, in the
same run, by the source tree DIR (e.g. ``git archive BASE | tar -x -C DIR``) in its own process,
reported as ``baseline_*`` with the ratio and whether the binder agrees (``--baseline-layers N``:
the baseline preflights a job of N layers instead, when the whole job would take it too long;
then this tree is timed on that job too).  ``HELIXHOST_NO_JIT=1`` times the numpy sweep.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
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


_CHILD = r"""
import json, resource, sys, time, warnings
warnings.simplefilter("ignore")
import helixhost
from helixhost.machine import Machine
from helixhost.planning.estimate import estimate
m = Machine.load("helix-ref")
t0, c0 = time.perf_counter(), time.process_time()
est = estimate(sys.argv[1], m, workers=int(sys.argv[2]))
ch = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"preflight_s": est.preflight_s, "estimate_wall_s": time.perf_counter() - t0,
                  "parent_cpu_s": time.process_time() - c0, "workers_cpu_s": ch.ru_utime + ch.ru_stime,
                  "binder_pl": est.binder_pl, "revolutions": len(est.revolutions),
                  "parts_binder_pl": [p.binder_pl for p in est.parts], "src": helixhost.__file__}))
"""


def run_tree(src: str | None, job: Path, workers: int) -> dict:
    """The estimate of ``job`` by the tree ``src`` (None: this one) in a fresh process."""
    env = dict(os.environ)
    if src:
        env["PYTHONPATH"] = os.path.abspath(src) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", _CHILD, str(job), str(workers)], env=env, check=True,
                         capture_output=True, text=True, cwd=src or None).stdout
    return json.loads(out.strip().splitlines()[-1])


def compare(fig: dict, job: Path, src: str, workers: int, label: str) -> None:
    print(f"{label}: this tree and {src} on {job.name}, one after the other")
    a = run_tree(None, job, workers)
    b = run_tree(src, job, workers)
    print(f"  trees: {a['src']} | {b['src']}")
    assert a["src"] != b["src"], "the baseline tree was not the one imported"
    for k in ("preflight_s", "workers_cpu_s"):
        fig[f"{label}_{k}"] = round(a[k], 2)
        fig[f"{label}_baseline_{k}"] = round(b[k], 2)
        fig[f"{label}_ratio_{k}"] = round(b[k] / max(a[k], 1e-9), 2)
    fig[f"{label}_revolutions"] = a["revolutions"]
    fig[f"{label}_binder_rel_diff"] = abs(a["binder_pl"] - b["binder_pl"]) / max(b["binder_pl"], 1e-300)
    pa, pb = a["parts_binder_pl"], b["parts_binder_pl"]
    fig[f"{label}_part_binder_max_rel_diff"] = round(max(abs(x - y) / max(y, 1e-300) for x, y in zip(pa, pb)), 6)
    print(f"  preflight {a['preflight_s']:.1f} s (workers CPU {a['workers_cpu_s']:.1f} s) vs baseline "
          f"{b['preflight_s']:.1f} s ({b['workers_cpu_s']:.1f} s): {fig[label + '_ratio_preflight_s']}x wall, "
          f"{fig[label + '_ratio_workers_cpu_s']}x CPU; binder {a['binder_pl'] * 1e-9:.4f} vs "
          f"{b['binder_pl'] * 1e-9:.4f} ml (rel diff {fig[label + '_binder_rel_diff']:.2e}), largest per-part "
          f"difference {fig[label + '_part_binder_max_rel_diff']:.2e}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--layers", type=int, default=None, help="layers (default: fill the build height)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="/tmp/helixhost-bench-estimate")
    ap.add_argument("--job", default=None, help="an existing job file (default: pack a dense one)")
    ap.add_argument("--baseline-src", default=None, help="source tree to compare against, same run")
    ap.add_argument("--baseline-layers", type=int, default=None,
                    help="the baseline runs on a job of this many layers (default: the whole job)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    m = Machine.load("helix-ref")
    info = machine_info()
    print(f"machine: {info}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.job:
        import yaml
        job = Path(args.job)
        nparts = len(yaml.safe_load(job.read_text())["parts"])
        print(f"job: {nparts} parts, {job}")
    else:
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
               sand_bound_l=d["sand_bound_l"], jit=os.environ.get("HELIXHOST_NO_JIT", "") in ("", "0"))
    if args.baseline_src:
        small = job
        if args.baseline_layers:
            small = subset_job(job, args.baseline_layers, out / f"dense-{args.baseline_layers}.yaml")
        compare(fig, small, args.baseline_src, args.workers, "same_run")
    print(json.dumps(fig))


def subset_job(job: Path, layers: int, out: Path, per: int = 100) -> Path:
    """``layers`` of a dense job's layers (``per`` parts each, in order), evenly spread and with its
    top layer, so the job keeps its height (every revolution is still preflighted)."""
    import yaml
    doc = yaml.safe_load(job.read_text())
    n_all = max(1, len(doc["parts"]) // per)
    pick = sorted({round(i * (n_all - 1) / max(layers - 1, 1)) for i in range(layers)}) if layers > 1 else [n_all - 1]
    doc["parts"] = [p for i in pick for p in doc["parts"][i * per:(i + 1) * per]]
    doc["name"] = f"{doc.get('name', 'dense')}, layers {pick}"
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out

if __name__ == "__main__":
    main()
