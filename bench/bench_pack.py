"""Packing benchmark (figures, not assertions).

    python bench/bench_pack.py [--quick] [--rotate free|z|none]

Packs 30 and 100 parts from the shared corpus (the usable, sensibly sized ones, in the units that
make them so) plus the built-in propeller into helix-ref with a 3 mm gap, and in the same run a simple
baseline: each part's bounding box, laid on its smallest extent (and, second, as in its file), on shelves (rows across the disk,
layers up the build, next-fit by decreasing height, boxes 3 mm apart and wholly inside the annulus).

Figures per scenario: packing density = part volume / (annulus area x packed height) for both,
their ratio, build height against the volume lower bound (part volume / annulus area), and the
packer's wall and CPU seconds.  Prints every figure and the machine; the last line is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402

from helixhost.machine import Machine  # noqa: E402
from helixhost.planning.pack import PartSpec, _load, pack  # noqa: E402

MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "models"
if not MODELS.is_dir():
    MODELS = Path("/work/shared/models")

# (file, units, copies in the 100-part mix); 30-part mix = the first copies of each, scaled down
CORPUS = [("1002_tray_bottom.STL", "mm", 3), ("plate_holes.STL", "mm", 5), ("cylinder.stl", "inch", 8),
          ("featuretype.STL", "inch", 10), ("idler_riser.STL", "inch", 10), ("torus.STL", "inch", 10),
          ("unit_sphere.STL", "inch", 8), ("20mm-xyz-cube.stl", "mm", 12), ("round.stl", "mm", 8),
          ("busted.STL", "mm", 6), ("multibody.stl", "inch", 6), ("octagonal_pocket.stl", "m", 4),
          ("builtin:propeller", "mm", 10)]
LEFT_OUT = {"propeller.stl": "1484 mm long in metres: it only fits standing, alone", "teapot.stl": "open surface, refused",
            "soup.stl": "triangle soup, refused", "empty.stl": "no triangles"}


def specs_for(n_parts: int) -> list[PartSpec]:
    if n_parts < len(CORPUS):     # one copy each of the first n_parts models (the trim below could not reach it)
        return [PartSpec(f if f.startswith("builtin:") else str(MODELS / f), u, 1) for f, u, _ in CORPUS[:n_parts]]
    total = sum(c for _, _, c in CORPUS)
    out = []
    for f, u, c in CORPUS:
        k = max(1, round(c * n_parts / total))
        out.append(PartSpec(f if f.startswith("builtin:") else str(MODELS / f), u, k))
    # trim / pad to exactly n_parts (the small parts absorb the rounding)
    diff = n_parts - sum(s.copies for s in out)
    i = len(out) - 1
    while diff:
        step = 1 if diff > 0 else -1
        if out[i].copies + step >= 1:
            out[i].copies += step
            diff -= step
        i = (i - 1) % len(out)
    return out


def shelf_baseline(specs, machine, gap: float, lay_flat: bool = True) -> dict:
    """Bounding boxes on shelves: the simple baseline.  Returns height, density, placed, unplaced.
    lay_flat: each box on its smallest extent (else as in the file)."""
    boxes = []
    for s in specs:
        m = _load(s)
        ext = np.asarray(m.extents, dtype=float).tolist()
        if lay_flat:
            ext = sorted(ext, reverse=True)
        for _ in range(s.copies):
            boxes.append((ext[2], ext[0], ext[1], abs(float(m.volume))))          # (height, x, y, volume)
    boxes.sort(key=lambda b: -b[0])
    R, r0 = machine.r_max_mm, machine.r_min_mm

    def inside(x0, y0, w, d):
        xs, ys = (x0, x0 + w), (y0, y0 + d)
        if max(math.hypot(x, y) for x in xs for y in ys) > R:
            return False
        nx = min(max(0.0, x0), x0 + w)
        ny = min(max(0.0, y0), y0 + d)
        return math.hypot(nx, ny) >= r0

    z = machine.z0_mm
    top_limit = machine.z0_mm + machine.build_height_mm
    placed, unplaced, vol = 0, 0, 0.0
    queue = list(boxes)
    top = z
    while queue:
        layer_h = queue[0][0]
        if z + layer_h > top_limit:
            unplaced += len(queue)
            break
        y = -R
        row_d = None
        x = -R
        rest = []
        for b in queue:
            h, w, d, v = b
            ok = False
            while True:
                if row_d is None:
                    row_d = d
                if d <= row_d:
                    xx = x
                    while xx + w <= R:
                        if inside(xx, y, w, d):
                            ok = True
                            break
                        xx += 1.0
                    if ok:
                        x = xx + w + gap
                        break
                y += row_d + gap             # next row
                row_d, x = d, -R
                if y + d > R:
                    break
            if ok:
                placed += 1
                vol += v
                top = max(top, z + h)
            else:
                rest.append(b)
                y, row_d, x = R + 1, None, -R    # this layer is full
        if len(rest) == len(queue):
            unplaced += len(rest)
            break
        z += layer_h + gap
        queue = rest
    height = top - machine.z0_mm
    area = math.pi * (R ** 2 - r0 ** 2)
    return {"placed": placed, "unplaced": unplaced, "height_mm": round(height, 3),
            "density": round(vol / (area * height), 4) if height > 0 else 0.0}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="only the 30-part scenario")
    ap.add_argument("--rotate", default="free", choices=["none", "z", "free"])
    ap.add_argument("--gap", type=float, default=3.0)
    ap.add_argument("--strategy", default="waste", choices=["waste", "low", "stack"],
                    help="the packer's placement rule (waste: the default; low: the rule before it)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    m = Machine.load("helix-ref")
    info = machine_info()
    print(f"machine: {info}")
    print(f"printer: {m.summary()}; annulus {math.pi * (m.r_max_mm ** 2 - m.r_min_mm ** 2):.0f} mm^2")
    print(f"left out of the corpus: {LEFT_OUT}")
    fig = {"machine": info, "rotate": args.rotate, "gap_mm": args.gap, "strategy": args.strategy}
    for n in ([30] if args.quick else [30, 100]):
        specs = specs_for(n)
        base = shelf_baseline(specs, m, args.gap)
        base_file = shelf_baseline(specs, m, args.gap, lay_flat=False)
        t0, c0 = time.perf_counter(), time.process_time()
        res = pack(specs, m, gap_mm=args.gap, rotate=args.rotate, strategy=args.strategy)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        s = res.summary()
        ratio = s["density"] / base["density"] if base["density"] else float("inf")
        print(f"{n} parts ({', '.join(f'{Path(x.file).name} x{x.copies}' for x in specs)}):")
        print(f"  packer ({args.rotate}, {args.strategy}): height {s['height_mm']:.1f} mm vs volume lower bound "
              f"{s['volume_lower_bound_mm']:.1f} mm ({s['height_mm'] / s['volume_lower_bound_mm']:.2f}x), "
              f"density {s['density']:.4f}, {s['parts']} placed, unplaced {s['unplaced']}, "
              f"{wall:.1f} s wall, {cpu:.1f} s CPU")
        print(f"  shelves baseline: height {base['height_mm']:.1f} mm, density {base['density']:.4f}, "
              f"{base['placed']} placed, {base['unplaced']} unplaced")
        print(f"  shelves baseline, boxes as in the files: height {base_file['height_mm']:.1f} mm, density "
              f"{base_file['density']:.4f}, {base_file['placed']} placed, {base_file['unplaced']} unplaced")
        ratio_file = s["density"] / base_file["density"] if base_file["density"] else float("inf")
        print(f"  density ratio packer / baseline: {ratio:.2f}x (laid flat), {ratio_file:.2f}x (file orientation)")
        tallest = max(sorted(_load(x).extents)[0] for x in specs)
        bound = max(tallest, s["volume_lower_bound_mm"])
        best_ratio = base["height_mm"] / bound
        print(f"  no packing is lower than {bound:.1f} mm (the tallest part's smallest box extent {tallest:.1f} mm, "
              f"volume bound {s['volume_lower_bound_mm']:.1f} mm): the best possible ratio to the laid-flat "
              f"baseline is {best_ratio:.2f}x; the packer is {s['height_mm'] / bound:.2f}x that bound")
        fig[f"parts_{n}"] = {"height_mm": s["height_mm"], "lower_bound_mm": s["volume_lower_bound_mm"],
                             "height_over_bound": round(s["height_mm"] / s["volume_lower_bound_mm"], 3),
                             "density": s["density"], "unplaced": len(s["unplaced"]),
                             "baseline_height_mm": base["height_mm"], "baseline_density": base["density"],
                             "baseline_unplaced": base["unplaced"], "density_ratio": round(ratio, 3),
                             "height_bound_mm": round(bound, 3), "best_possible_ratio": round(best_ratio, 3),
                             "baseline_file_height_mm": base_file["height_mm"],
                             "baseline_file_density": base_file["density"],
                             "density_ratio_file": round(ratio_file, 3),
                             "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
                             "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
    print(json.dumps(fig))


if __name__ == "__main__":
    main()
