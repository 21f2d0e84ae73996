"""The print path's writes to the job store, kept safe from a store that cannot take them (chaos findings 3, 4).

A full disk, a read-only data dir, a disk I/O error or another process holding the SQLite file locked made
the journal write raise on the event loop (and ``_stop_machine`` raise it again: a dead print task, the job
``printing`` for good) or block it for up to the 30 s busy timeout (the driver heard nothing).  Here:

- every print-path write runs with a short busy timeout (:attr:`StoreGuard.BUSY_MS`), so a lock blocks the
  loop for at most that long per attempt; a locked store is retried every :attr:`RETRY_S`;
- a write that fails is kept in memory (the last journal line, the last job state) and written when the
  store works again (:meth:`flush`, tried on every journal tick and before a resume);
- :attr:`problem` names the database, the cause and what to do; the controller pauses the job on it at once
  for a full / read-only / broken store, and after :attr:`LOCK_PAUSE_S` for a lock that persists (a short
  lock only delays the journal, which is durable again within a retry or two).

The journal stays durable before what depends on it: the print is paused (no more lines fired past the
one we could not record) while the journal write fails, and a resume first writes what is pending.
"""
from __future__ import annotations

import logging
import sqlite3
import time

from .. import ledger
from ..store import TRANSITIONS, StoreError

log = logging.getLogger("helixhost.printer")


def describe(store, e: BaseException) -> tuple[str, str]:
    """(kind, message) of a failed store write: kind is 'locked', 'full', 'readonly' or 'io'."""
    path = getattr(store, "path", "the job database")
    data_dir = getattr(path, "parent", path)
    text = str(e).lower()
    if "locked" in text or "busy" in text:
        return "locked", (f"the job database {path} is locked by another process ({e}): the print journal "
                          f"cannot be written; close whatever holds it (sqlite3 shell, backup tool) and resume")
    if "full" in text or "too big" in text or "too large" in text:
        return "full", f"the data dir {data_dir} is full ({e}): free space and resume"
    if "readonly" in text or "read-only" in text or "permission" in text:
        return "readonly", (f"the data dir {data_dir} is read-only ({e}): make it writable for the daemon and "
                            f"resume")
    return "io", f"the data dir {data_dir}: disk I/O error writing the job database ({e}): free space or " \
                 f"check the disk, then resume"


class StoreGuard:
    """Writes of the print path (journal line, job state) that never raise and never block the loop long."""

    BUSY_MS = 100            # SQLite busy timeout of a print-path write (the loop waits at most this long)
    RETRY_S = 0.5            # a failed write is tried again after this long
    LOCK_PAUSE_S = 3.0       # a lock held this long pauses the job (the driver's buffer covers less)

    def __init__(self, store):
        self.store = store
        self.problem: str | None = None       # what is wrong with the store, for status and the pause reason
        self.kind: str | None = None
        self.since: float | None = None       # monotonic time of the first failure of this run
        self.failures = 0                     # writes that failed (all jobs)
        self._journal: tuple | None = None    # (job_id, line) not yet written
        self._state: tuple | None = None      # (job_id, state, message, fields, events) not yet written
        self._events: list = []               # (job_id, kind, message) not yet written (oldest first)
        self._t_try = 0.0

    @property
    def pending(self) -> bool:
        return self._journal is not None or self._state is not None or bool(self._events)

    def must_pause(self) -> bool:
        """The job should stop firing: the store cannot take the journal or the job's state (at once for
        full / read-only / I/O, after LOCK_PAUSE_S for a lock)."""
        if self.problem is None or not self.pending:
            return False
        return self.kind != "locked" or time.monotonic() - (self.since or 0) >= self.LOCK_PAUSE_S

    def _write(self, fn) -> bool:
        limit = getattr(self.store, "busy_limit", None)
        try:
            if limit is not None:
                with limit(self.BUSY_MS):
                    fn()
            else:
                fn()
            return True
        except StoreError as e:      # refused by the store's rules (not a storage fault): cannot be kept
            log.error("job store refused a kept write (dropped): %s", e)
            return True
        except (sqlite3.Error, OSError) as e:
            self.failures += 1
            kind, msg = describe(self.store, e)
            if self.problem != msg:
                log.error("job store write failed: %s", msg)
            self.kind, self.problem = kind, msg
            if self.since is None:
                self.since = time.monotonic()
            self._t_try = time.monotonic()
            return False

    def journal(self, job_id, line: int, force: bool = False) -> bool:
        """Record the driver's confirmed line (or keep it in memory); True once written."""
        self._journal = (job_id, int(line))
        if not force and self.problem is not None and time.monotonic() - self._t_try < self.RETRY_S:
            return False
        return self.flush()

    def _keep_state(self, job_id, state: str, message, fields: dict, events) -> None:
        """The newest job state replaces one not yet written, and carries that one's events (a report) first."""
        mine = tuple((job_id, k, m) for k, m in events)
        if self._state is not None and self._state[4]:
            mine = self._state[4] + mine
        self._state = (job_id, state, message, dict(fields), mine)

    def job_state(self, job_id, state: str, message, fields: dict, events=()) -> bool:
        """Move the job to ``state`` (or update it) in the store, or keep it in memory; True once written.
        ``events``: (kind, message) pairs written with the state, in its transaction (the job's report)."""
        self._keep_state(job_id, state, message, fields, events)
        return self.flush()

    MAX_EVENTS = 200

    def event(self, job_id, kind: str, message: str) -> bool:
        """Add a history event (a report, a fault), or keep it in memory; True once written."""
        if len(self._events) < self.MAX_EVENTS:
            self._events.append((job_id, kind, message))
        else:
            log.warning("job store: %d events waiting, dropped: %s %s", len(self._events), kind, message)
        return self.flush()

    def flush(self) -> bool:
        """Write what is pending (job state first: the journal line belongs to it); True when nothing is left."""
        if self._state is not None:
            if not self._write(lambda: self._put_state(*self._state)):
                return False
            self._state = None
        if self._journal is not None:
            jid, line = self._journal
            if not self._write(lambda: ledger.journal_write(self.store, jid, line)):   # + fired counts (issue 23)
                return False
            self._journal = None
        while self._events:
            jid, kind, message = self._events[0]
            if not self._write(lambda: self.store.add_event(jid, kind, message)):
                return False
            self._events.pop(0)
        if self.problem is not None:
            log.warning("job store writable again (%s); pending writes done", self.problem)
        self.problem = self.kind = self.since = None
        return True

    def _put_state(self, jid, state: str, message, fields: dict, events=()) -> None:
        """``events``: (job_id, kind, message); this job's go in the state's transaction."""
        other = [e for e in events if e[0] != jid]
        events = [(k, m) for j, k, m in events if j == jid]
        for e in other:       # a state of another job replaced theirs before it was written
            self.store.add_event(*e)
        cur = self.store.get_job(jid).get("state")
        if cur != state and state not in TRANSITIONS.get(cur, ()) and "printing" in \
                TRANSITIONS.get(cur, ()) and state in TRANSITIONS["printing"]:
            # "printing" was not written either (the store failed at the segment's start)
            self.store.set_state(jid, "printing", None)
            cur = "printing"
        if cur != state:
            self.store.set_state(jid, state, message, events=events, **fields)
        else:
            self.store.update_job(jid, message=message, **fields)
            for kind, msg in events:
                self.store.add_event(jid, kind, msg)

    def status(self) -> dict:
        return {"store_problem": self.problem, "store_pending": self.pending, "store_failures": self.failures}
