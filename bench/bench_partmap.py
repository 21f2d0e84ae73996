"""Part-label map of the live disk (issue 13: click a part to exclude it): cost per revolution.

    python bench/bench_partmap.py [--parts 100] [--revs 40] [--baseline-revs 3]

A dense packed helix-ref build (bench_pack's corpus mix, ``--parts`` parts, z rotation, 3 mm gap; the shared
corpus in ../shared/models, else the built-in propeller alone): the dashboard fetches one label image per
revolution (4.4 s on helix-ref) while a job prints, computed in the daemon.  Figures: wall ms per label image
(median, p90, max over ``--revs`` revolutions spread through the packed height; the prepared part meshes are
cached per job, as the API does), its PNG size, the ratio to the revolution period, and a same-run baseline:
the obvious way, trimesh's ``contains`` (ray tests, embreex where available) at every annulus pixel for every
part, on ``--baseline-revs`` revolutions, with the labels it gives compared to ours.  The last line is one
JSON object.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402

from helixhost.geometry.machine import Machine  # noqa: E402
from helixhost.host.partmap import _pixels, label_image, label_png  # noqa: E402
from helixhost.planning.pack import PartSpec, pack  # noqa: E402


def baseline(meshes, m, n) -> np.ndarray:
    """mesh.contains at every annulus pixel's machine point, part by part (the straightforward way)."""
    size = 256
    out = np.zeros((size, size), dtype=np.uint16)
    rows, cols, pts = _pixels(m, size)
    z = m.z0_mm + (n + 0.5) * m.layer_mm
    p3 = np.column_stack([pts, np.full(len(pts), z)])
    for i, mesh in enumerate(meshes, 1):
        lo, hi = mesh.bounds
        if not lo[2] < z < hi[2]:
            continue
        hit = mesh.contains(p3)
        free = hit & (out[rows, cols] == 0)
        out[rows[free], cols[free]] = i
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--parts", type=int, default=100)
    ap.add_argument("--revs", type=int, default=40)
    ap.add_argument("--baseline-revs", type=int, default=3)
    a = ap.parse_args()
    m = Machine.load("helix-ref")
    models = Path(__file__).resolve().parents[2] / "shared" / "models"
    if models.is_dir():
        from bench_pack import specs_for
        specs, source = specs_for(a.parts), "corpus"
    else:
        specs, source = [PartSpec("builtin:propeller", "mm", a.parts)], "propeller"
    t = time.perf_counter()
    res = pack(specs, m, gap_mm=3.0, rotate="z")
    pack_s = time.perf_counter() - t
    meshes = [p.mesh for p in res.placements]
    top = int((res.height_mm - m.z0_mm) / m.layer_mm)          # the packed build's revolutions
    revs = np.linspace(1, max(1, top - 1), a.revs).round().astype(int)
    times, sizes, counts = [], [], []
    for n in revs:
        t = time.perf_counter()
        lab = label_image(meshes, m, int(n))
        png = label_png(lab)
        times.append(time.perf_counter() - t)
        sizes.append(len(png))
        counts.append(len(np.unique(lab)) - 1)
    base_t, agree = [], []
    for n in revs[np.linspace(0, len(revs) - 1, a.baseline_revs).round().astype(int)]:
        t = time.perf_counter()
        ref = baseline(meshes, m, int(n))
        base_t.append(time.perf_counter() - t)
        ours = label_image(meshes, m, int(n))
        inside = (ref > 0) | (ours > 0)
        agree.append(float((ref[inside] == ours[inside]).mean()) if inside.any() else 1.0)
    med = statistics.median(times)
    figs = {
        "bench": "partmap", "machine": m.name, "source": source, "parts": len(meshes), "pack_s": round(pack_s, 2),
        "height_mm": round(res.height_mm, 2), "revolutions_timed": len(times),
        "label_ms_median": round(1000 * med, 2), "label_ms_p90": round(1000 * float(np.percentile(times, 90)), 2),
        "label_ms_max": round(1000 * max(times), 2), "png_bytes_median": int(statistics.median(sizes)),
        "parts_per_map_median": int(statistics.median(counts)),
        "rev_period_s": round(m.rev_period_s, 3), "ratio_to_rev_period": round(med / m.rev_period_s, 5),
        "baseline_contains_ms_median": round(1000 * statistics.median(base_t), 1),
        "speedup_vs_contains": round(statistics.median(base_t) / med, 1),
        "agreement_with_contains": round(min(agree), 5), "machine_info": machine_info(),
    }
    for k, v in figs.items():
        if k != "machine_info":
            print(f"{k}: {v}")
    print(json.dumps(figs))


if __name__ == "__main__":
    main()
