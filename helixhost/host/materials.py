"""Materials on the machine (issue 23): binder (ml), sand (kg) and activator (ml), each loaded with a lot.

On hand = loaded - used.  ``load`` adds an amount (a new lot becomes the current one; the loads are kept),
``set`` corrects what is on hand after a measurement.  ``consume`` runs inside the fired ledger's transaction
(:mod:`.ledger`): binder goes down by the drops the driver fired times the profile's drop volumes, sand by
the revolutions spread times the recoating model (``recoating:``, :mod:`helixhost.geometry.service`), and
activator with the sand; the use is kept per job and lot (``material_use``: the lots of a build record).

:func:`needs_check` compares a job's needs (its estimate) with what is on hand before it starts.
"""
from __future__ import annotations

import time

from .consumables_db import ensure

KINDS = {"binder": "ml", "sand": "kg", "activator": "ml"}
LOW_DEFAULT = {"binder": 0.10, "sand": 0.10, "activator": 0.10}     # low when below this fraction of the load



class MaterialError(ValueError):
    """A materials request was refused; the message says what is wrong and what to do."""


def _ensure(store):
    ensure(store)


def _kind(kind) -> str:
    k = str(kind or "").strip().lower()
    if k not in KINDS:
        raise MaterialError(f"unknown material {kind!r}: the machine takes {', '.join(KINDS)}")
    return k


def _amount(v, what="amount") -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise MaterialError(f"{what} {v!r} is not a number") from None
    if not x >= 0 or x != x or x > 1e9:
        raise MaterialError(f"{what} {v!r} must be a number >= 0")
    return x


def _row(r) -> dict:
    loaded, used = float(r["loaded"]), float(r["used"])
    on_hand = loaded - used
    low_at = float(r["low"]) if r["low"] is not None else LOW_DEFAULT[r["kind"]] * loaded
    return {"kind": r["kind"], "lot": r["lot"], "unit": r["unit"], "loaded": loaded, "used": used,
            "on_hand": on_hand, "low_at": low_at, "low": on_hand <= low_at, "empty": on_hand <= 0,
            "updated": r["updated"], "by": r["by"], "loaded_ever": True}


def listing(store) -> list[dict]:
    """Every material on the machine (loaded or not)."""
    _ensure(store)
    rows = {r["kind"]: _row(r) for r in store._db.execute("SELECT * FROM materials").fetchall()}
    return [rows.get(k) or {"kind": k, "lot": None, "unit": u, "loaded": 0.0, "used": 0.0, "on_hand": 0.0,
                            "low_at": 0.0, "low": False, "empty": True, "updated": None, "by": None, "loaded_ever": False}
            for k, u in KINDS.items()]


def get(store, kind) -> dict:
    return next(m for m in listing(store) if m["kind"] == _kind(kind))


def load(store, kind, amount, lot=None, low=None, by=None, note=None) -> dict:
    """Add ``amount`` of ``kind`` (unit as KINDS says) from lot ``lot`` (it becomes the current lot)."""
    k, a = _kind(kind), _amount(amount)
    if a <= 0:
        raise MaterialError(f"load {k}: the amount must be more than 0 {KINDS[k]}")
    lot = None if lot in (None, "") else str(lot)[:80]
    return _put(store, k, "load", a, lot, low, by, note)


def set_on_hand(store, kind, amount, lot=None, low=None, by=None, note=None) -> dict:
    """Set what is on hand of ``kind`` (after measuring the tank or weighing the hopper)."""
    k, a = _kind(kind), _amount(amount)
    return _put(store, k, "set", a, None if lot in (None, "") else str(lot)[:80], low, by, note)


def _put(store, k, action, a, lot, low, by, note) -> dict:
    _ensure(store)
    low = None if low is None else _amount(low, "low level")
    now = time.time()
    with store._tx(journal=True) as c:          # the ledger's connection: consumption and loads serialise
        r = c.execute("SELECT * FROM materials WHERE kind=?", (k,)).fetchone()
        on_hand = (float(r["loaded"]) - float(r["used"])) if r is not None else 0.0
        new = on_hand + a if action == "load" else a
        # a load is a fresh fill (the bar's 100 %); a correction keeps the fill it corrects
        loaded = new if action == "load" or r is None else max(float(r["loaded"]), new)
        lot = lot if lot is not None else (r["lot"] if r is not None else None)
        low = low if low is not None else (r["low"] if r is not None else None)
        c.execute("INSERT INTO materials (kind, lot, unit, loaded, used, low, updated, by) VALUES (?,?,?,?,?,?,?,?) "
                  "ON CONFLICT(kind) DO UPDATE SET lot=excluded.lot, loaded=excluded.loaded, used=excluded.used, "
                  "low=excluded.low, updated=excluded.updated, by=excluded.by",
                  (k, lot, KINDS[k], loaded, loaded - new, low, now, by))
        c.execute("INSERT INTO material_loads (time, kind, lot, action, amount, on_hand, by, note) VALUES "
                  "(?,?,?,?,?,?,?,?)", (now, k, lot, action, a, new, by, note))
    return get(store, k)


def loads(store, limit: int = 50) -> list[dict]:
    _ensure(store)
    return [dict(r) for r in store._db.execute("SELECT * FROM material_loads ORDER BY id DESC LIMIT ?",
                                               (int(limit),)).fetchall()]


def job_use(store, job_id) -> list[dict]:
    """What a job used, per material and lot (the build record's lots)."""
    _ensure(store)
    return [{"kind": r["kind"], "lot": r["lot"] or None, "used": float(r["used"]), "unit": KINDS.get(r["kind"])}
            for r in store._db.execute("SELECT * FROM material_use WHERE job_id=? ORDER BY kind, lot",
                                       (int(job_id),)).fetchall()]


def consume(c, job_id: int, machine, d: dict) -> None:
    """Inside the ledger's transaction ``c``: take what the counted lines used off what is on hand."""
    rec = (machine.service or {}).get("recoating")
    sand = d["revolutions"] * rec.sand_kg_per_rev(machine) if rec is not None else 0.0
    use = {"binder": d["binder_pl"] * 1e-9, "sand": sand,
           "activator": sand * (rec.activator_ml_per_kg if rec is not None else 0.0)}
    for k, x in use.items():
        if x <= 0:
            continue
        r = c.execute("SELECT * FROM materials WHERE kind=?", (k,)).fetchone()
        if r is not None:
            c.execute("UPDATE materials SET used=used+? WHERE kind=?", (x, k))
            before, after = _row(r), float(r["loaded"]) - float(r["used"]) - x
            if not before["low"] and after <= before["low_at"]:       # crossed its low level: a history event
                c.execute("INSERT INTO events (job_id, time, kind, message) VALUES (?,?,?,?)",
                          (int(job_id), time.time(), "material_low",
                           f"{k} is low: {after:.2f} {r['unit']} on hand (lot {r['lot'] or '-'}, low at "
                           f"{before['low_at']:.2f}): load more before the next job"))
        c.execute("INSERT INTO material_use (job_id, kind, lot, used) VALUES (?,?,?,?) ON CONFLICT(job_id, kind, "
                  "lot) DO UPDATE SET used=used+excluded.used", (int(job_id), k, (r["lot"] if r else None) or "", x))


# ---------------------------------------------------------------------------------------------- before a start
def needs_of(estimate: dict, machine) -> dict:
    """A job's needs from its estimate (``planning.estimate`` as a dict): binder ml, sand kg, activator ml."""
    rec = (machine.service or {}).get("recoating")
    r = estimate.get("revolutions") or 0
    revs = int(r[1]) - int(r[0]) if isinstance(r, (list, tuple)) else int(r)
    sand = revs * rec.sand_kg_per_rev(machine) if rec is not None else 0.0
    return {"binder": float(estimate.get("binder_ml") or 0.0), "sand": sand,
            "activator": sand * (rec.activator_ml_per_kg if rec is not None else 0.0)}


def shortfalls(store, needs: dict) -> list[dict]:
    """The materials a job needs more of than is on hand (only those loaded or needed), with the figures."""
    out = []
    for m in listing(store):
        need = float(needs.get(m["kind"]) or 0.0)
        if m["loaded_ever"] and need > 0 and need > m["on_hand"]:
            out.append({"kind": m["kind"], "unit": m["unit"], "need": need, "on_hand": m["on_hand"],
                        "short": need - m["on_hand"], "lot": m["lot"],
                        "message": f"{m['kind']}: the job needs {need:.2f} {m['unit']}, {m['on_hand']:.2f} "
                                   f"{m['unit']} on hand (short by {need - m['on_hand']:.2f} {m['unit']})"})
    return out
