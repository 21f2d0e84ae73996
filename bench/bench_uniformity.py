"""Binder uniformity across the radius and FiringPlanner speed on helix-ref.

    python bench/bench_uniformity.py [--repeats 5] [--no-propeller]

Figures:
  * max deviation of binder per unit area per 5 mm radial band from the target, for a fully
    covered helix-ref revolution (all 43816 lines x 6144 nozzles), and the band spread (max-min)/mean;
  * seconds per helix-ref revolution of ``FiringPlanner.revolution`` (median of --repeats runs,
    chunk_lines=4096, chunks consumed and dropped as the encoder would), fully covered (the worst
    case: every byte written) and, when the slicer is available, for the built-in propeller
    (runs computed before timing; only the data path is timed);
  * one-off FiringPlanner construction time (the per-machine schedule).
The last line is one JSON object of the named figures.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _machine_info import machine_info  # noqa: E402

from helixhost.datapath import FiringPlanner, band_binder, nozzle_volumes_pl  # noqa: E402
from helixhost.machine import Machine  # noqa: E402


class FullRevolution:
    """Every nozzle covered on every line (runs only)."""

    def __init__(self, machine):
        self.machine = machine
        L, N = machine.lines_per_rev, machine.num_nozzles
        self._runs = (np.arange(L + 1), np.zeros(L, np.int64), np.full(L, N, np.int64))

    def runs(self, n):
        return self._runs


class FixedRuns:
    def __init__(self, machine, runs):
        self.machine, self._runs = machine, runs

    def runs(self, n):
        return self._runs


def time_revolution(planner, slicer, n, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _k0, lev in planner.revolution(slicer, n, chunk_lines=4096):
            del lev
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), ts


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-propeller", action="store_true", help="skip the propeller timing (needs the slicer)")
    args = ap.parse_args(argv)

    info = machine_info()
    print(f"machine: {info}")
    m = Machine.load("helix-ref")
    print(m.summary())
    t = time.perf_counter()
    planner = FiringPlanner(m)
    t_plan = time.perf_counter() - t
    print(f"FiringPlanner construction (period {planner.period} lines): {t_plan:.3f} s")

    full = FullRevolution(m)
    vol = np.zeros(m.num_nozzles)
    drops = 0
    for _k0, lev in planner.revolution(full, 0):
        vol += nozzle_volumes_pl(lev, m.drop_volumes_pl)
        drops += int(np.count_nonzero(lev))
    lo, hi, dens = band_binder(m, vol, m.lines_per_rev, band_mm=5.0)
    dev = dens / planner.density_pl_mm2 - 1.0
    worst = int(np.argmax(np.abs(dev)))
    spread = float((dens.max() - dens.min()) / dens.mean())
    print(f"binder target {planner.density_pl_mm2:.1f} pl/mm^2 (binder_fill {m.binder_fill}, seam {m.seam_policy})")
    print(f"{len(dens)} bands of 5 mm: max |deviation| {100 * abs(dev[worst]):.4f} % "
          f"(band {lo[worst]:.1f}..{hi[worst]:.1f} mm), spread (max-min)/mean {100 * spread:.4f} %")
    print(f"drops per revolution {drops}, binder {vol.sum() / 1e6:.3f} uL per revolution")
    r = m.nozzle_radius_mm
    print(f"inner/outer firing ratio {vol[:64].mean() / vol[-64:].mean():.4f} "
          f"(r ratio {r[:64].mean() / r[-64:].mean():.4f})")

    t_full, ts = time_revolution(planner, full, 0, args.repeats)
    print(f"FiringPlanner.revolution, fully covered: median {t_full * 1000:.1f} ms "
          f"(runs {', '.join(f'{x * 1000:.1f}' for x in ts)} ms); real time {m.rev_period_s:.3f} s/rev "
          f"-> {m.rev_period_s / t_full:.0f}x")

    figures = {"bench": "uniformity", "machine_profile": m.name, "bands": len(dens),
               "band_max_dev_pct": round(100 * abs(float(dev[worst])), 5),
               "band_spread_pct": round(100 * spread, 5),
               "target_pl_per_mm2": round(planner.density_pl_mm2, 3),
               "planner_build_s": round(t_plan, 4),
               "revolution_full_s": round(t_full, 5),
               "revolution_full_x_realtime": round(m.rev_period_s / t_full, 1),
               "rev_period_s": m.rev_period_s}

    if not args.no_propeller:
        try:
            from helixhost.builtin import propeller
            from helixhost.slicer import HelixSlicer
        except Exception as e:  # the slicer may not be there (yet) in this checkout
            print(f"propeller timing skipped: {type(e).__name__}: {e}")
        else:
            s = HelixSlicer(propeller(m), m)
            n = s.revolutions[len(s.revolutions) // 2]
            t = time.perf_counter()
            runs = s.runs(n)
            t_runs = time.perf_counter() - t
            nruns = len(runs[1])
            t_prop, ts = time_revolution(planner, FixedRuns(m, runs), n, args.repeats)
            print(f"propeller revolution {n}: {nruns} runs (slicer runs() {t_runs:.3f} s, not counted); "
                  f"FiringPlanner.revolution median {t_prop * 1000:.1f} ms")
            figures.update({"propeller_rev": int(n), "propeller_runs": nruns,
                            "revolution_propeller_s": round(t_prop, 5)})
    figures.update({"cpu_model": info["cpu_model"], "cpu_count": info["cpu_count"], "platform": info["platform"]})
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
