"""What the fired ledger's counting costs a pipeline worker (issue 23): per revolution of the built-in propeller,
the CPU seconds (process_time: the machine may be shared) to make the drop levels alone vs levels + the ledger's tally (per line and level, per nozzle chunk).

    python bench/ledger_tally.py [--machine helix-ref] [--revs 3]

Last line: one JSON object of named figures."""
from __future__ import annotations

import argparse
import json
import time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--machine", default="helix-ref")
    ap.add_argument("--revs", type=int, default=3)
    a = ap.parse_args()
    from helixhost.datapath import FiringPlanner
    from helixhost.geometry.builtin import propeller
    from helixhost.geometry.machine import Machine
    from helixhost.geometry.slicer import HelixSlicer
    from helixhost.host.ledger_tally import tally_runs
    m = Machine.load(a.machine)
    s = HelixSlicer(propeller(m), m)
    planner = FiringPlanner(m)
    W = {"machine": m, "planner": planner, "chunk_lines": 2048}
    revs = list(s.revolutions)[len(s.revolutions) // 3:][:a.revs]
    t_lv = t_all = 0.0
    drops = 0
    for n in revs:
        runs = planner.check_runs(s.runs(n), n)
        t0 = time.process_time()
        for k0 in range(0, m.lines_per_rev, 2048):
            planner.levels_from_runs(runs, n, k0, min(m.lines_per_rev, k0 + 2048), checked=True)
        t1 = time.process_time()
        c = tally_runs(W, s, n, runs)
        t2 = time.process_time()
        t_lv += t1 - t0
        t_all += t2 - t1
        drops += int(c.line_levels[:, 1:].sum())
    k = len(revs)
    print(json.dumps({"machine": m.name, "revolutions": k, "levels_s_per_rev": round(t_lv / k, 4),
                      "levels_and_tally_s_per_rev": round(t_all / k, 4),
                      "tally_only_s_per_rev": round((t_all - t_lv) / k, 4), "rev_period_s": round(m.rev_period_s, 3),
                      "drops_per_rev": drops // k}))


if __name__ == "__main__":
    main()
