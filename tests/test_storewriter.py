"""StoreWriter (host/printing/storewriter.py): the print path's store writes on one writer thread, against a
real SQLite file held locked by another connection (judged by reading the file back with its own connection):
handing a write over never waits on SQLite (the event loop's own timer sees no stall during a 1.5 s lock),
settle() acknowledges only what is durable, the order is job state, journal, events; a lock pauses the job only
once the journal falls behind by more than the margin."""
from __future__ import annotations

import asyncio
import sqlite3
import time

from helixhost.host.printing.storewriter import StoreWriter
from helixhost.host.store import JobStore


def _store(tmp_path):
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    job = store.create_job(store.add_file("a.stl", b"solid a\nendsolid a\n"))
    return store, job["id"]


def _read(tmp_path, sql, *args):
    c = sqlite3.connect(tmp_path / "jobs.db")
    try:
        return c.execute(sql, args).fetchone()
    finally:
        c.close()


async def _worst_gap(stop: asyncio.Event) -> float:
    worst, t = 0.0, time.monotonic()
    while not stop.is_set():
        await asyncio.sleep(0.005)
        now = time.monotonic()
        worst, t = max(worst, now - t), now
    return worst


async def test_writes_are_handed_off_and_acknowledged_once_durable(tmp_path):
    store, jid = _store(tmp_path)
    w = StoreWriter(store, lines_per_rev=500)         # margin: 5 revolutions = 2500 lines
    other = sqlite3.connect(tmp_path / "jobs.db", isolation_level=None)
    other.execute("BEGIN EXCLUSIVE")
    stop = asyncio.Event()
    probe = asyncio.get_running_loop().create_task(_worst_gap(stop))
    t0 = time.monotonic()
    w.job_state(jid, "printing", "printing from line 0", {})
    for line in range(0, 4000, 100):
        w.journal(jid, line)
    w.event(jid, "report", "{}")
    handed = time.monotonic() - t0
    assert handed < 0.05, f"handing 42 writes over took {handed:.3f} s"
    assert await w.settle(0.5) is False               # locked: nothing is durable yet
    assert w.kind == "locked" and str(tmp_path / "jobs.db") in w.problem
    assert _read(tmp_path, "SELECT abs_line FROM journal WHERE job_id=?", jid) is None
    assert w.lag_lines == 3901 and w.must_pause()      # 3900 lines fired, none journalled: past the 2500
    await asyncio.sleep(1.0)
    other.execute("ROLLBACK")
    other.close()
    assert await w.settle(3.0) is True
    stop.set()
    gap = await probe
    assert gap < 0.1, f"the event loop stalled {gap:.3f} s during a 1.5 s lock"
    assert _read(tmp_path, "SELECT state FROM jobs WHERE id=?", jid)[0] == "printing"
    assert _read(tmp_path, "SELECT abs_line FROM journal WHERE job_id=?", jid)[0] == 3900
    assert _read(tmp_path, "SELECT kind FROM events WHERE job_id=? ORDER BY id DESC LIMIT 1", jid)[0] == "report"
    assert w.problem is None and not w.pending and w.lag_lines == 0 and not w.must_pause()
    assert w.close(2.0)
    assert _read(tmp_path, "PRAGMA integrity_check")[0] == "ok"
    store.close()


async def test_a_short_lock_within_the_margin_does_not_pause(tmp_path):
    store, jid = _store(tmp_path)
    w = StoreWriter(store, lines_per_rev=1000)
    w.journal(jid, 10)
    assert await w.settle(2.0) is True
    other = sqlite3.connect(tmp_path / "jobs.db", isolation_level=None)
    other.execute("BEGIN EXCLUSIVE")
    try:
        w.journal(jid, 2000)                           # 2 revolutions behind: within the 5-revolution margin
        assert await w.settle(0.4) is False
        assert w.kind == "locked" and not w.must_pause()
        w.journal(jid, 5011)                           # 5001 lines behind the written 10: past it
        assert w.must_pause()
    finally:
        other.execute("ROLLBACK")
        other.close()
    assert await w.settle(3.0) is True and not w.must_pause()
    assert store.journal_read(jid) == 5011
    w.close()
    store.close()


async def test_a_state_refused_by_the_store_is_dropped_not_retried_for_ever(tmp_path):
    store, jid = _store(tmp_path)
    store.set_state(jid, "aborted", "by hand")
    w = StoreWriter(store)
    w.job_state(jid, "completed", "done", {})          # aborted -> completed: IllegalTransition (logged, dropped)
    assert await w.settle(2.0) is True
    assert store.get_job(jid)["state"] == "aborted" and not w.pending
    w.close()
    store.close()


async def test_a_report_is_written_with_its_state_and_once(tmp_path):
    """The job's end and its report are one transaction (a reader that sees "completed" sees the report: the
    CI failure of stop 26, which read the store between the two), and a state replaced before it was written
    still brings its report, once."""
    store, jid = _store(tmp_path)
    w = StoreWriter(store, lines_per_rev=100)
    w.job_state(jid, "printing", "printing", {})
    assert await w.settle(2.0) is True
    other = sqlite3.connect(tmp_path / "jobs.db", isolation_level=None)
    other.execute("BEGIN EXCLUSIVE")                   # nothing below is written until the lock goes
    w.job_state(jid, "paused", "paused after line 9", {"last_line": 9}, (("report", '{"n": 1}'),))
    w.job_state(jid, "paused", "paused after line 9 (kept)", {"last_line": 9})          # replaces it unwritten
    assert await w.settle(0.3) is False
    other.execute("ROLLBACK")
    other.close()
    assert await w.settle(3.0) is True
    c = sqlite3.connect(tmp_path / "jobs.db")
    try:
        reps = c.execute("SELECT message FROM events WHERE job_id=? AND kind='report'", (jid,)).fetchall()
        assert reps == [('{"n": 1}',)], reps
        # same transaction: the report carries the time of the state change it came with
        t_state = c.execute("SELECT time FROM events WHERE job_id=? AND kind='state' ORDER BY id DESC", (jid,)
                            ).fetchone()[0]
        t_rep = c.execute("SELECT time FROM events WHERE job_id=? AND kind='report'", (jid,)).fetchone()[0]
        assert t_rep == t_state
    finally:
        c.close()
    assert w.close(2.0)
    store.close()
