"""StoreGuard (host/printing/storeguard.py) against a real SQLite file held locked by another connection:
a write never waits longer than its short busy timeout, what fails is kept and written once the lock is gone
(in order: job state, journal, events), and the problem names the database and the lock."""
from __future__ import annotations

import sqlite3
import time

from helixhost.host.printing.storeguard import StoreGuard
from helixhost.host.store import JobStore


def test_kept_while_locked_then_written_in_order(tmp_path):
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    name = store.add_file("a.stl", b"solid a\nendsolid a\n")
    job = store.create_job(name)
    g = StoreGuard(store)
    other = sqlite3.connect(tmp_path / "jobs.db", isolation_level=None)
    other.execute("BEGIN EXCLUSIVE")
    t0 = time.monotonic()
    # the segment's "printing" never reached the store; then the pause, its journal line and a report
    assert g.job_state(job["id"], "paused", "paused after line 41", {"last_line": 41}) is False
    assert g.journal(job["id"], 41, force=True) is False
    assert g.event(job["id"], "report", "{}") is False
    assert time.monotonic() - t0 < 1.5, "a locked store must not block for the 30 s busy timeout"
    assert g.pending and g.kind == "locked"
    assert str(tmp_path / "jobs.db") in g.problem and "locked" in g.problem
    assert not g.must_pause() or g.kind != "locked"      # a lock pauses only after LOCK_PAUSE_S
    other.execute("ROLLBACK")
    other.close()
    assert g.flush() is True
    assert g.problem is None and not g.pending
    j = store.get_job(job["id"])
    assert j["state"] == "paused" and j["last_line"] == 41 and j["message"] == "paused after line 41"
    assert store.journal_read(job["id"]) == 41
    kinds = [e["kind"] for e in reversed(store.events(job["id"]))]
    assert kinds[-1] == "report"
    c = sqlite3.connect(tmp_path / "jobs.db")
    assert c.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    c.close()
    store.close()
