"""Head health from the nozzle checks applied (issue 23; ``calibrate apply nozzle-check``).

Each applied reading (the nozzles out) is kept (table ``nozzle_checks``) with each head's score.

Score mapping (0-10, as HP's service firmware scores a printhead): every 0.5 % of the head's nozzles out costs
one point, ``score = max(0, 10 - floor(out_percent / 0.5))``: no nozzle out is 10; on a 430-nozzle head 1-2
out (<= 0.47 %) is still 10, 3 out (0.7 %) 9, 22 out (5.1 %) 0.  Trend: the score now minus the score of the
oldest of the last five checks.  A head warns when its score fell at the last check, when it is below the
profile's ``head_health.warn_below``, or when its out fraction is past ``head_health.redistribute_limit``
(density compensation hands an out nozzle's drops to its neighbours; past the limit they cannot carry them).
"""
from __future__ import annotations

import json
import math
import time

TREND_CHECKS = 5


def score(out: int, nozzles: int) -> int:
    pct = 100.0 * out / max(1, nozzles)
    return max(0, 10 - int(math.floor(pct / 0.5 + 1e-9)))


def head_scores(machine, nozzles_out) -> list[dict]:
    outs = set(int(j) for j in nozzles_out)
    out = []
    for h in machine.heads:
        n_out = sum(1 for j in range(h.first, h.stop) if j in outs)
        out.append({"head": h.index, "nozzles": h.nozzles, "out": n_out, "out_fraction": n_out / max(1, h.nozzles),
                    "score": score(n_out, h.nozzles)})
    return out


def record_check(store, machine, nozzles_out, by=None) -> dict:
    """Keep an applied nozzle-check reading (its nozzles out) and each head's score; the check as stored."""
    from .consumables_db import ensure
    ensure(store)
    heads = head_scores(machine, nozzles_out)
    with store._tx() as c:
        c.execute("INSERT INTO nozzle_checks (time, machine, nozzles_out, heads, by) VALUES (?,?,?,?,?)",
                  (time.time(), machine.name, json.dumps(sorted(int(j) for j in nozzles_out)), json.dumps(heads), by))
    return {"machine": machine.name, "nozzles_out": sorted(int(j) for j in nozzles_out), "heads": heads}


def history(store, machine_name: str, limit: int = 50) -> list[dict]:
    from .consumables_db import ensure
    ensure(store)
    rows = store._db.execute("SELECT * FROM nozzle_checks WHERE machine=? ORDER BY id DESC LIMIT ?",
                             (machine_name, int(limit))).fetchall()
    return [{"id": r["id"], "time": r["time"], "by": r["by"], "nozzles_out": json.loads(r["nozzles_out"]),
             "heads": json.loads(r["heads"])} for r in rows][::-1]


def health(store, machine) -> list[dict]:
    """Per head: score, out, trend, warnings (a check not yet applied: scored from the profile's nozzles_out)."""
    hist = history(store, machine.name, TREND_CHECKS)
    limits = (machine.service or {}).get("head_health")
    outs = hist[-1]["nozzles_out"] if hist else list(machine.nozzles_out)
    now = head_scores(machine, outs)
    out = []
    for h in now:
        scores = [next(x["score"] for x in c["heads"] if x["head"] == h["head"]) for c in hist] or [h["score"]]
        warn = []
        if len(scores) >= 2 and scores[-1] < scores[-2]:
            warn.append(f"head {h['head']}: health fell from {scores[-2]} to {scores[-1]} at the last nozzle check")
        if limits is not None and h["score"] < limits.warn_below:
            warn.append(f"head {h['head']}: health {h['score']}/10 is below {limits.warn_below:g} ({h['out']} of "
                        f"{h['nozzles']} nozzles out): clean or replace the head")
        if limits is not None and h["out_fraction"] > limits.redistribute_limit:
            warn.append(f"head {h['head']}: {h['out']} nozzles out ({100 * h['out_fraction']:.1f} %) is past the "
                        f"density compensation's limit of {100 * limits.redistribute_limit:.1f} %: its neighbours "
                        f"cannot carry their drops; expect light streaks")
        hd = machine.heads[h["head"]]
        out.append(dict(h, trend=scores[-1] - scores[0], history=scores, checks=len(hist), warnings=warn,
                        out_nozzles=[j - hd.first for j in outs if hd.first <= j < hd.stop]))
    return out


def record_from_cli(machine, nozzles_out, config=None) -> str:
    """``helixhost calibrate apply nozzle-check --write``: keep the reading in the daemon's store (the settings'
    data dir); a line saying what was kept, or why not."""
    import getpass
    from .settings import Settings
    from .store import JobStore
    try:
        db = Settings.load(config).data_dir / "helixhost.db"
    except Exception as e:
        return f"head health history not kept: no daemon settings ({e})"
    if not db.exists():
        return f"head health history not kept: no daemon database at {db}"
    store = JobStore(db)
    try:
        rec = record_check(store, machine, nozzles_out, by=f"cli:{getpass.getuser()}")
    finally:
        store.close()
    return "head health: " + ", ".join(f"head {h['head']} {h['score']}/10 ({h['out']} out)" for h in rec["heads"])
