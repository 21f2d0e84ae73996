"""The fired ledger: what the driver actually fired, per job, part and nozzle, exactly once (issue 23).

The print journal holds the driver's confirmed last fired line.  Every journal write of a job the ledger
knows (:func:`journal_write`, called by :mod:`.printing.storewriter` instead of ``store.journal_write``)
counts the lines between the previous counted line and the new journal line **in the same SQLite
transaction** as the journal update: a crash can never count a line twice (the count and the line move
together) or lose one (a line counted is a line journalled).

The counts come from the pipeline's workers (:class:`.ledger_tally.RevCounts` on each
``RevolutionData.counts``), handed to the :class:`Feed` when the sender takes a revolution.  A revolution's
counts cover all its lines, so a resume mid-revolution still counts its first lines.  Lines the driver
fired after the last journal write before a crash are journalled by the restarted daemon's recovery
(``last_fired`` from the driver); revolutions the new pipeline will not produce again are re-derived in a
separate process (slicing is deterministic) and counted up to the journal line (:meth:`Feed.job`), by the
same compare-and-set on ``counted_to`` in one transaction, so a second daemon or a second pass cannot
count them again.

Per line and level (binder = drops x ``drop_volumes_pl`` of the level), per part: exact per line.  Per
nozzle: exact per chunk of ``L / CHUNKS`` lines (``nozzle_to`` is the last line whose chunk is counted);
a print stopped for good mid-chunk leaves that chunk's nozzle counts out (at most ``L/32`` lines).

Tables (:mod:`.consumables_db`): ``ledger_jobs``, ``ledger_parts``, ``ledger_machine`` (lifetime per machine:
lines, revolutions, drops, binder, travel, nozzles).
"""
from __future__ import annotations

import json
import logging
import threading
import time
import weakref

import numpy as np

from .consumables_db import ensure

log = logging.getLogger("helixhost.ledger")

# ---------------------------------------------------------------------------------------------- the feed
class Feed:
    """Revolution counts of the jobs in hand (host side; thread-safe). ``add`` is O(1) on the loop."""

    def __init__(self, store):
        self._store = weakref.ref(store)
        self._lock = threading.Lock()
        self._revs: dict = {}          # job_id -> {n: RevCounts}
        self._meta: dict = {}          # job_id -> {machine, first_line, pipe}
        self.derived = 0               # revolutions re-derived after a crash (tests, status)
        self.threads: list = []

    def knows(self, job_id) -> bool:
        return int(job_id) in self._meta

    def add(self, job_id, rev) -> None:
        c = getattr(rev, "counts", None)
        if c is None:
            return
        with self._lock:
            self._revs.setdefault(int(job_id), {})[int(c.n)] = c

    def revs(self, job_id) -> dict:
        with self._lock:
            return dict(self._revs.get(int(job_id), {}))

    def meta(self, job_id) -> dict | None:
        return self._meta.get(int(job_id))

    def prune(self, job_id, counted_to: int) -> None:
        """Forget revolutions wholly counted."""
        with self._lock:
            revs = self._revs.get(int(job_id))
            if not revs:
                return
            for n in [n for n, c in revs.items() if (n + 1) * c.L - 1 <= counted_to]:
                del revs[n]

    def job(self, job_id, pipe) -> threading.Thread:
        """A job's pipeline started (new job, resume, recovery): the ledger counts its lines from now on, and
        lines journalled but not counted (fired before a crash) are counted in the background."""
        jid = int(job_id)
        self._meta[jid] = {"machine": pipe.machine, "first_line": int(pipe.info.first_line), "pipe": pipe,
                           "exclusions": tuple(pipe.exclusions)}
        return self._spawn(self._catch_up, jid, "catch-up")

    def _spawn(self, fn, jid: int, what: str) -> threading.Thread:
        t = threading.Thread(target=fn, args=(jid,), name=f"ledger-{what}-{jid}", daemon=True)
        self.threads = [x for x in self.threads if x.is_alive()] + [t]
        t.start()
        return t

    def _catch_up(self, jid: int) -> None:
        store = self._store()
        if store is None:
            return
        try:
            ensure(store)
            m = self._meta[jid]
            L = m["machine"].lines_per_rev
            journal = store.journal_read(jid)
            if journal is None:
                return
            row = store._db.execute("SELECT counted_to FROM ledger_jobs WHERE job_id=?", (jid,)).fetchone()
            counted = int(row[0]) if row is not None else m["first_line"] - 1
            if journal <= counted:
                return
            have = self.revs(jid)
            missing = [n for n in range((counted + 1) // L, (journal + 1) // L) if n not in have]
            if missing:
                for c in _derive(m["pipe"], missing, m["exclusions"]):
                    with self._lock:
                        self._revs.setdefault(jid, {}).setdefault(int(c.n), c)
                    self.derived += 1
            d = catch_up(store, jid, self)
            log.info("ledger: job %s: lines %d..%d fired before the restart counted (%s; %d revolution(s) "
                     "re-derived)", jid, counted + 1, journal, "done" if d else "nothing new", len(missing))
        except Exception:
            log.exception("ledger: counting the lines of job %s fired before the restart failed; they stay "
                          "uncounted until the job's next start", jid)


    def done(self, job_id) -> threading.Thread | None:
        """The job's pipeline closed: once the job is final (completed, aborted, failed: it never fires again),
        the lines after its last whole nozzle chunk get their exact per-nozzle counts (in the background)."""
        jid = int(job_id)
        if jid not in self._meta:
            return None
        return self._spawn(self._settle, jid, "settle")

    def _settle(self, jid: int) -> None:
        store = self._store()
        if store is None:
            return
        try:
            for t in [x for x in self.threads if x.name == f"ledger-catch-up-{jid}" and x.is_alive()]:
                t.join(120)
            from .store import FINAL_STATES
            t_end = time.monotonic() + 10.0          # the final state may still be on the writer thread
            while store.get_job(jid).get("state") not in FINAL_STATES and time.monotonic() < t_end:
                time.sleep(0.2)
            settle_nozzles(store, jid, self)
        except Exception:
            log.exception("ledger: the last nozzle counts of job %s were not settled", jid)


def settle_nozzles(store, jid: int, feed: "Feed") -> bool:
    """A final job's lines (nozzle_to, counted_to] counted per nozzle exactly (re-derived); True if done."""
    from .store import FINAL_STATES
    ensure(store)
    m = feed.meta(jid)
    job = store.get_job(jid)
    row = store._db.execute("SELECT counted_to, nozzle_to FROM ledger_jobs WHERE job_id=?", (jid,)).fetchone()
    if m is None or row is None or job.get("state") not in FINAL_STATES or row["nozzle_to"] >= row["counted_to"]:
        return False
    L = m["machine"].lines_per_rev
    a, b = int(row["nozzle_to"]) + 1, int(row["counted_to"])
    n = a // L
    if b // L != n:                        # the chunks of earlier revolutions were not in hand: leave them
        log.warning("ledger: job %s: nozzle counts end at line %d, lines to %d span revolutions; left", jid, a - 1, b)
        return False
    from .ledger_tally import derive_nozzles
    pipe = m["pipe"]
    with _derive_pool(pipe) as ex:
        add = ex.submit(derive_nozzles, n, a - n * L, b - n * L + 1, tuple(pipe.exclusions)).result()
    with store._tx(journal=True) as c:
        r = c.execute("SELECT nozzles FROM ledger_jobs WHERE job_id=? AND nozzle_to=? AND counted_to=?",
                      (jid, a - 1, b)).fetchone()
        if r is None:                       # counted meanwhile: nothing to settle
            return False
        c.execute("UPDATE ledger_jobs SET nozzles=?, nozzle_to=? WHERE job_id=?", (_blob_add(r["nozzles"], add), b, jid))
        mr = c.execute("SELECT nozzles FROM ledger_machine WHERE machine=?", (m["machine"].name,)).fetchone()
        if mr is not None:
            c.execute("UPDATE ledger_machine SET nozzles=? WHERE machine=?",
                      (_blob_add(mr["nozzles"], add), m["machine"].name))
    log.info("ledger: job %s: lines %d..%d counted per nozzle (the print ended mid-chunk)", jid, a, b)
    return True


def _derive_pool(pipe):
    """One fresh spawned process that slices the job as its pipeline does (never the loop or the daemon)."""
    import concurrent.futures
    import multiprocessing
    from .ledger_tally import derive_init
    return concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                                  initializer=derive_init,
                                                  initargs=(pipe.model, pipe.machine.to_dict(), pipe.units,
                                                            getattr(pipe, "mark_texts", None)))


def _derive(pipe, revs: list, exclusions) -> list:
    """RevCounts of ``revs`` re-derived (a crash left them fired, journalled and uncounted)."""
    from .ledger_tally import derive_rev
    with _derive_pool(pipe) as ex:
        return [f.result() for f in [ex.submit(derive_rev, n, tuple(exclusions)) for n in revs]]


_FEEDS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_feeds_lock = threading.Lock()


def feed_for(store) -> Feed:
    with _feeds_lock:
        f = _FEEDS.get(store)
        if f is None:
            f = _FEEDS[store] = Feed(store)
        return f


# ---------------------------------------------------------------------------------------------- counting
def _count(row, revs: dict, meta: dict, upto: int) -> dict | None:
    """What lines (counted_to, upto] fired: the longest prefix whose revolutions are in hand."""
    m = meta["machine"]
    L, N = m.lines_per_rev, m.num_nozzles
    if row is None:
        counted = nozzle_to = meta["first_line"] - 1
    else:
        counted, nozzle_to = int(row["counted_to"]), int(row["nozzle_to"])
    if upto <= counted:
        return None
    levels = np.zeros(1 << m.bits_per_pixel, dtype=np.int64)
    nozzles = np.zeros(N, dtype=np.int64)
    parts: dict = {}
    revolutions = 0
    a = counted + 1
    while a <= upto:
        n = a // L
        rc = revs.get(n)
        if rc is None:
            break
        e = min(upto, (n + 1) * L - 1)
        k0, k1 = a - n * L, e - n * L + 1
        levels += rc.levels_in(k0, k1)
        for p, v in rc.parts_in(k0, k1).items():
            parts[p] = parts.get(p, 0) + v
        revolutions += k0 == 0
        ends = n * L + rc.chunk_edges[1:] - 1
        sel = (ends > nozzle_to) & (ends <= e)
        if sel.any():
            nozzles += rc.nozzle_chunks[sel].sum(axis=0, dtype=np.int64)
            nozzle_to = int(ends[sel].max())
        a = e + 1
    if a - 1 == counted:
        return None
    vol = np.asarray(m.drop_volumes_pl, dtype=float)
    return {"counted_to": a - 1, "nozzle_to": nozzle_to, "lines": a - 1 - counted, "revolutions": revolutions,
            "levels": levels, "drops": int(levels[1:].sum()), "binder_pl": float(levels @ vol),
            "parts": {p: (int(v[1:].sum()), float(v @ vol)) for p, v in parts.items()}, "nozzles": nozzles,
            "print_s": (a - 1 - counted) / float(m.line_rate_hz), "travel_mm": revolutions * m.layer_mm}


def _blob_add(blob, add: np.ndarray) -> bytes:
    cur = np.frombuffer(blob, dtype=np.int64) if blob else np.zeros(len(add), dtype=np.int64)
    if len(cur) != len(add):
        cur = np.resize(cur, len(add)) if len(cur) else np.zeros(len(add), dtype=np.int64)
    return (cur + add).astype(np.int64).tobytes()


def _commit(c, jid: int, upto: int, feed: Feed) -> dict | None:
    """Inside the caller's transaction: count lines up to ``upto`` for job ``jid``; the delta, or None."""
    meta = feed.meta(jid)
    if meta is None:
        return None
    row = c.execute("SELECT * FROM ledger_jobs WHERE job_id=?", (jid,)).fetchone()
    try:
        d = _count(row, feed.revs(jid), meta, int(upto))
    except Exception:                      # a ledger bug must never stop the journal: count later
        log.exception("ledger: counting job %s up to line %s failed (the journal is written)", jid, upto)
        return None
    if d is None:
        return None
    m, now = meta["machine"], time.time()
    if row is None:
        c.execute("INSERT INTO ledger_jobs (job_id, machine, first_line, counted_to, nozzle_to, levels, nozzles, "
                  "updated) VALUES (?,?,?,?,?,?,?,?)", (jid, m.name, meta["first_line"], meta["first_line"] - 1,
                                                        meta["first_line"] - 1, "[]", None, now))
        row = c.execute("SELECT * FROM ledger_jobs WHERE job_id=?", (jid,)).fetchone()
    old = np.asarray(json.loads(row["levels"] or "[]") or [0] * len(d["levels"]), dtype=np.int64)
    c.execute("UPDATE ledger_jobs SET counted_to=?, nozzle_to=?, lines=lines+?, revolutions=revolutions+?, "
              "drops=drops+?, binder_pl=binder_pl+?, levels=?, nozzles=?, updated=? WHERE job_id=? AND counted_to=?",
              (d["counted_to"], d["nozzle_to"], d["lines"], d["revolutions"], d["drops"], d["binder_pl"],
               json.dumps((old + d["levels"]).tolist()), _blob_add(row["nozzles"], d["nozzles"]), now, jid,
               row["counted_to"]))
    for p, (drops, pl) in d["parts"].items():
        c.execute("INSERT INTO ledger_parts (job_id, part, drops, binder_pl) VALUES (?,?,?,?) ON CONFLICT"
                  "(job_id, part) DO UPDATE SET drops=drops+excluded.drops, binder_pl=binder_pl+excluded.binder_pl",
                  (jid, int(p), drops, pl))
    c.execute("INSERT OR IGNORE INTO ledger_machine (machine) VALUES (?)", (m.name,))
    mrow = c.execute("SELECT nozzles FROM ledger_machine WHERE machine=?", (m.name,)).fetchone()
    c.execute("UPDATE ledger_machine SET lines=lines+?, revolutions=revolutions+?, drops=drops+?, "
              "binder_pl=binder_pl+?, travel_mm=travel_mm+?, print_s=print_s+?, nozzles=?, updated=? WHERE machine=?",
              (d["lines"], d["revolutions"], d["drops"], d["binder_pl"], d["travel_mm"], d["print_s"],
               _blob_add(mrow["nozzles"], d["nozzles"]), now, m.name))
    from . import materials
    materials.consume(c, jid, m, d)
    return d


def journal_write(store, job_id, abs_line: int) -> None:
    """``store.journal_write`` plus, in the same transaction, the counts of the lines fired since the last one."""
    feed = _FEEDS.get(store)
    jid = int(job_id)
    if feed is None or not feed.knows(jid) or not hasattr(store, "_tx"):     # (a stand-in store: no ledger)
        store.journal_write(jid, abs_line)
        return
    ensure(store)
    with store._tx(journal=True) as c:
        store.journal_write(jid, abs_line)
        d = _commit(c, jid, int(abs_line), feed)
    if d is not None:
        feed.prune(jid, d["counted_to"])


def catch_up(store, job_id, feed: Feed | None = None) -> dict | None:
    """Count job ``job_id`` up to its journal line (a transaction of its own; safe beside the writer)."""
    feed = feed or _FEEDS.get(store)
    if feed is None:
        return None
    ensure(store)
    jid = int(job_id)
    with store._tx(journal=True) as c:
        row = c.execute("SELECT abs_line FROM journal WHERE job_id=?", (jid,)).fetchone()
        d = None if row is None else _commit(c, jid, int(row[0]), feed)
    if d is not None:
        feed.prune(jid, d["counted_to"])
    return d


# ---------------------------------------------------------------------------------------------- reading
def _vol_ml(pl: float) -> float:
    return float(pl) * 1e-9


def by_part(store, job_id) -> dict:
    """{part_index: {"drops": int, "binder_ml": float}} of the lines counted for the job."""
    ensure(store)
    rows = store._db.execute("SELECT part, drops, binder_pl FROM ledger_parts WHERE job_id=? ORDER BY part",
                             (int(job_id),)).fetchall()
    return {int(r["part"]): {"drops": int(r["drops"]), "binder_ml": _vol_ml(r["binder_pl"])} for r in rows}


def by_nozzle(store, job_id) -> list:
    """Drops fired per nozzle by the job (whole chunks counted; [] before the first)."""
    ensure(store)
    r = store._db.execute("SELECT nozzles FROM ledger_jobs WHERE job_id=?", (int(job_id),)).fetchone()
    return [] if r is None or not r[0] else np.frombuffer(r[0], dtype=np.int64).tolist()


def job_totals(store, job_id) -> dict | None:
    """The job's counted totals: lines, revolutions, drops, binder_ml, counted_to, levels; None before any."""
    ensure(store)
    r = store._db.execute("SELECT * FROM ledger_jobs WHERE job_id=?", (int(job_id),)).fetchone()
    if r is None:
        return None
    return {"job_id": int(r["job_id"]), "machine": r["machine"], "first_line": int(r["first_line"]),
            "counted_to": int(r["counted_to"]), "nozzle_to": int(r["nozzle_to"]), "lines": int(r["lines"]),
            "revolutions": int(r["revolutions"]), "drops": int(r["drops"]), "binder_ml": _vol_ml(r["binder_pl"]),
            "levels": json.loads(r["levels"] or "[]")}


def machine_totals(store, machine: str) -> dict:
    """Lifetime counts of a machine: lines, revolutions, drops, binder_ml, travel_mm, print_s, nozzles."""
    ensure(store)
    r = store._db.execute("SELECT * FROM ledger_machine WHERE machine=?", (machine,)).fetchone()
    if r is None:
        return {"machine": machine, "lines": 0, "revolutions": 0, "drops": 0, "binder_ml": 0.0, "travel_mm": 0.0,
                "print_s": 0.0, "nozzles": []}
    return {"machine": machine, "lines": int(r["lines"]), "revolutions": int(r["revolutions"]),
            "drops": int(r["drops"]), "binder_ml": _vol_ml(r["binder_pl"]), "travel_mm": float(r["travel_mm"]),
            "print_s": float(r["print_s"]),
            "nozzles": np.frombuffer(r["nozzles"], dtype=np.int64).tolist() if r["nozzles"] else []}
