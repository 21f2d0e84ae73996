"""The service plan as data (issue 23): the profile's ``maintenance:`` items, due by drops, hours,
revolutions, jobs or days since each was last done (:mod:`helixhost.geometry.service` parses them).

Counters come from the fired ledger (:func:`.ledger.machine_totals`): drops (of the item's ``head`` when it
names one: the sum of its nozzles), hours printing (lines fired / line rate), revolutions, jobs counted.
``done(item)`` keeps the counters as the item's new baseline with who and a note (table ``maintenance_log``;
the API also writes the audit trail).  An item never done counts from the first time the plan was read.
An item is ``due`` at 90 % of any of its limits and ``overdue`` at 100 %; a job start warns on an overdue
item and is refused while a ``blocking: true`` item is overdue.
"""
from __future__ import annotations

import json
import time

DUE_SOON = 0.9


class MaintenanceError(ValueError):
    """A maintenance request was refused; the message names the item and what to do."""


def counters(store, machine) -> dict:
    """The machine's counters now: drops (total and per head), hours, revolutions, jobs, time."""
    from .ledger import ensure, machine_totals
    ensure(store)
    t = machine_totals(store, machine.name)
    noz = t["nozzles"]
    heads = [int(sum(noz[h.first:h.stop])) if noz else 0 for h in machine.heads]
    jobs = store._db.execute("SELECT COUNT(*) FROM ledger_jobs WHERE machine=? AND lines > 0",
                             (machine.name,)).fetchone()[0]
    return {"drops": int(t["drops"]), "head_drops": heads, "hours": t["print_s"] / 3600.0,
            "revolutions": int(t["revolutions"]), "jobs": int(jobs), "time": time.time(),
            "travel_mm": t["travel_mm"], "binder_ml": t["binder_ml"], "lines": t["lines"]}


def _baseline(store, item) -> dict | None:
    r = store._db.execute("SELECT * FROM maintenance_log WHERE item=? ORDER BY id DESC LIMIT 1", (item,)).fetchone()
    return None if r is None else dict(r, baseline=json.loads(r["baseline"]))


def _use(cur: dict, base: dict, key: str, head) -> float:
    if key == "days":       # never negative: a baseline another reader wrote a moment later, or a clock step back
        return max(0.0, cur["time"] - base.get("time", cur["time"])) / 86400.0
    if key == "drops" and head is not None:
        hb = base.get("head_drops") or []
        return cur["head_drops"][head] - (hb[head] if head < len(hb) else 0)
    return float(cur[key]) - float(base.get(key, 0))


def plan(store, machine) -> list[dict]:
    """Every item with its use since last done per limit, fraction, state ok | due | overdue."""
    items = (machine.service or {}).get("maintenance") or ()
    cur = counters(store, machine)
    out = []
    for it in items:
        last = _baseline(store, it.item)
        if last is None:                    # never done: counts from now on (a baseline without a person)
            with store._tx() as c:          # once, however many readers see it first at the same moment
                c.execute("INSERT INTO maintenance_log (item, time, by, note, baseline) SELECT ?,?,?,?,? "
                          "WHERE NOT EXISTS (SELECT 1 FROM maintenance_log WHERE item=?)",
                          (it.item, cur["time"], None, "first seen in the plan", json.dumps(cur), it.item))
            last = _baseline(store, it.item)
        limits = []
        for key, every in it.every.items():
            used = _use(cur, last["baseline"], key, it.head)
            limits.append({"by": key, "every": every, "used": used, "fraction": used / every,
                           "left": every - used})
        worst = max(limits, key=lambda x: x["fraction"])
        state = "overdue" if worst["fraction"] >= 1.0 else "due" if worst["fraction"] >= DUE_SOON else "ok"
        unit = {"drops": "drops", "hours": "h", "revolutions": "revolutions", "jobs": "jobs", "days": "days"}
        msg = (f"{it.item}{f' (head {it.head})' if it.head is not None else ''}: {state}, "
               f"{worst['used']:.4g} of {worst['every']:.4g} {unit[worst['by']]} since "
               f"{'it was last done' if last['by'] else 'the plan was first read'}")
        out.append({"item": it.item, "description": it.description, "head": it.head, "blocking": it.blocking,
                    "state": state, "fraction": worst["fraction"], "limits": limits, "message": msg,
                    "last_done": last["time"] if last["by"] else None, "last_by": last["by"], "note": last["note"]})
    return out


def done(store, machine, item: str, by=None, note=None) -> dict:
    """Mark ``item`` done now: its counters start again from here (kept with who and the note)."""
    names = [it.item for it in (machine.service or {}).get("maintenance") or ()]
    if item not in names:
        raise MaintenanceError(f"no maintenance item {item!r} in the profile of {machine.name}: "
                               f"items are {', '.join(names) or '(none: add a maintenance: section)'}")
    cur = counters(store, machine)
    with store._tx() as c:
        c.execute("INSERT INTO maintenance_log (item, time, by, note, baseline) VALUES (?,?,?,?,?)",
                  (item, cur["time"], by or "unknown", note, json.dumps(cur)))
    return next(p for p in plan(store, machine) if p["item"] == item)


def log(store, limit: int = 50) -> list[dict]:
    from .consumables_db import ensure
    ensure(store)
    return [dict(r, baseline=json.loads(r["baseline"])) for r in store._db.execute(
        "SELECT * FROM maintenance_log WHERE by IS NOT NULL ORDER BY id DESC LIMIT ?", (int(limit),)).fetchall()]
