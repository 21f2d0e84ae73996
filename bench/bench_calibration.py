"""Calibration jobs on the print path (figures, not assertions).

    python bench/bench_calibration.py [--machine helix-ref]

For each calibration job of the machine: time to generate it (job + sheet), slicer set-up (loading the
pattern file or the mesh), and ``runs(n)`` + codec-2 encoding per revolution over all its revolutions
(first, median, max) against the real-time budget L / line_rate (goal: >= 20x).  Print-grid patterns
repeat their layers, so later revolutions come from the pattern's cache; the first ones show the cost.
Prints every figure and the machine; the last line is one JSON object of named figures.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine_info import machine_info  # noqa: E402

from helixhost.calibration.jobs import KINDS, generate  # noqa: E402
from helixhost.machine import Machine  # noqa: E402
from helixhost.protocol import encode_run_blocks  # noqa: E402
from helixhost.slicer import HelixSlicer  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--machine", default="helix-ref")
    args = ap.parse_args()
    info = machine_info()
    print("machine:", json.dumps(info))
    m = Machine.load(args.machine)
    budget = m.rev_period_s
    print(f"{m.summary()}; real-time budget {budget:.3f} s/rev")
    fig: dict = {"machine": info, "profile": m.name, "budget_s_per_rev": round(budget, 4)}
    with tempfile.TemporaryDirectory() as d:
        for kind in KINDS:
            t = time.perf_counter()
            job = generate(kind, m, Path(d) / kind)
            t_gen = time.perf_counter() - t
            t = time.perf_counter()
            sl = HelixSlicer(str(job.job_file), m)
            t_set = time.perf_counter() - t
            per = []
            for n in sl.revolutions:
                t = time.perf_counter()
                runs = sl.runs(n)
                encode_run_blocks(n * m.lines_per_rev, runs, m.num_nozzles, m.bits_per_pixel)
                per.append(time.perf_counter() - t)
            med, mx = statistics.median(per), max(per)
            print(f"{kind}: generate {t_gen:.2f} s, slicer set-up {t_set:.2f} s, {len(per)} revolutions: first "
                  f"{per[0] * 1e3:.1f} ms, median {med * 1e3:.1f} ms, max {mx * 1e3:.1f} ms = {budget / mx:.0f}x "
                  f"real time at worst")
            k = kind.replace("-", "_")
            fig.update({f"{k}_generate_s": round(t_gen, 3), f"{k}_setup_s": round(t_set, 3),
                        f"{k}_revs": len(per), f"{k}_median_ms": round(med * 1e3, 2), f"{k}_max_ms": round(mx * 1e3, 2),
                        f"{k}_worst_x_realtime": round(budget / mx, 1)})
    print(json.dumps(fig))


if __name__ == "__main__":
    main()
