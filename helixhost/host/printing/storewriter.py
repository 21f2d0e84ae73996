"""The print path's store writes on one writer thread: the event loop never waits on SQLite (issue 12, s12h).

:class:`StoreWriter` is a :class:`.storeguard.StoreGuard` whose writes (journal line, job state, history
events) are handed to a thread instead of being made on the loop: ``journal()``, ``job_state()`` and
``event()`` only record what is to be written (the newest journal line and job state, the events in order)
and wake the writer; they return at once.  The writer writes in the guard's order (state, journal, events)
with the guard's short busy timeout, and tries again every :attr:`RETRY_S` while the store fails (locked,
full, read-only, I/O error: :attr:`problem` names it, as before).

What depends on durability awaits the writer's acknowledgement without blocking the loop:
:meth:`settle` returns True once everything handed over until then is written (False after ``timeout``,
or at once when the store has failed with a fault that does not clear by itself: full, read-only, I/O).
The controller settles before the arm ramps (the job is ``printing`` in the store), before a pause is
reported (``paused`` with its last line), before a resume, and at the job's end.

When the job pauses (:meth:`must_pause`): at once for a full / read-only / broken store; for a lock, only
once the journal falls behind the line the driver has confirmed by more than :attr:`margin_lines` (a
double fault, the driver's record lost as well as the daemon, would fire those lines twice), or the lock has
lasted :attr:`LOCK_PAUSE_S`.  A short lock only delays the journal.
"""
from __future__ import annotations

import asyncio
import logging
import threading
import time

from .. import ledger
from .storeguard import StoreGuard

log = logging.getLogger("helixhost.printer")


class StoreWriter(StoreGuard):
    BUSY_MS = 200             # the writer thread's busy timeout per attempt (no loop waits on it)
    RETRY_S = 0.25            # a failed write is tried again after this long
    LOCK_PAUSE_S = 30.0       # a lock held this long pauses the job even if the journal keeps up (slow print)
    MARGIN_REVS = 5           # journal lag (revolutions) a lock may cause before the job pauses
    START_WAIT_S = 3.0        # the arm ramps once "printing" is written: a lock longer than this pauses first
    REPORT_WAIT_S = 2.0       # a pause / the end is reported once written, or after this long (then kept)
    IDLE_EXIT_S = 5.0         # the thread ends after this long with nothing to write (started again on demand)

    def __init__(self, store, lines_per_rev: int | None = None):
        super().__init__(store)
        self.margin_lines = None if lines_per_rev is None else int(lines_per_rev) * self.MARGIN_REVS
        self._cv = threading.Condition()
        self._seq = 0                  # bumped by every hand-over
        self._done = 0                 # everything handed over up to this number is written
        self._waiters: list = []       # (seq, loop, future) of settle()
        self._thread: threading.Thread | None = None
        self._closing = False
        self.asked: tuple | None = None      # (job_id, line): the newest journal line handed over
        self.written: tuple | None = None    # (job_id, line): the newest journal line written
        self.writes = 0                # attempts that succeeded (for tests / bench)
        self.max_write_s = 0.0         # the longest write attempt (on the writer thread, not the loop)

    # -- hand-over (loop side: never touches SQLite) -----------------------------------------------
    def _hand(self) -> None:
        self._seq += 1
        if self._thread is None or not self._thread.is_alive():
            self._thread = threading.Thread(target=self._run, name="store-writer", daemon=True)
            self._thread.start()
        self._cv.notify()

    def journal(self, job_id, line: int, force: bool = False) -> bool:
        with self._cv:
            self._journal = self.asked = (job_id, int(line))
            self._hand()
        return self.problem is None

    def job_state(self, job_id, state: str, message, fields: dict, events=()) -> bool:
        with self._cv:
            self._keep_state(job_id, state, message, fields, events)
            self._hand()
        return self.problem is None

    def event(self, job_id, kind: str, message: str) -> bool:
        with self._cv:
            if len(self._events) < self.MAX_EVENTS:
                self._events.append((job_id, kind, message))
            else:
                log.warning("job store: %d events waiting, dropped: %s %s", len(self._events), kind, message)
            self._hand()
        return self.problem is None

    def flush(self) -> bool:
        """Wake the writer (never writes on the caller's thread); True when nothing is left to write."""
        with self._cv:
            if self.pending:
                self._cv.notify()
            return not self.pending

    @property
    def lag_lines(self) -> int:
        """How far the written journal is behind the newest line handed over (same job), in lines."""
        a, w = self.asked, self.written
        if a is None:
            return 0
        if w is None or w[0] != a[0]:
            return a[1] + 1
        return max(0, a[1] - w[1])

    def must_pause(self) -> bool:
        if self.problem is None or not self.pending:
            return False
        if self.kind != "locked":
            return True
        if self.margin_lines is not None and self.lag_lines > self.margin_lines:
            return True
        return time.monotonic() - (self.since or time.monotonic()) >= self.LOCK_PAUSE_S

    async def settle(self, timeout: float) -> bool:
        """Wait (without blocking the loop) until everything handed over so far is written: True; False after
        ``timeout`` or as soon as an attempt (made at once) fails with a fault other than a lock (full, read-only,
        I/O: it will not clear soon)."""
        loop = asyncio.get_running_loop()
        with self._cv:
            if self._done >= self._seq and not self.pending:
                return True
            fut = loop.create_future()
            w = (self._seq, loop, fut)
            self._waiters.append(w)
            self._cv.notify()
        try:
            return await asyncio.wait_for(asyncio.shield(fut), timeout)
        except asyncio.TimeoutError:
            return False
        finally:
            with self._cv:
                if w in self._waiters:
                    self._waiters.remove(w)

    def close(self, timeout: float = 2.0) -> bool:
        """Write what is pending (up to ``timeout``) and end the thread; True if nothing was left."""
        with self._cv:
            self._closing = True
            self._cv.notify()
            t = self._thread
        if t is not None:
            t.join(timeout)
        return not self.pending

    # -- the writer thread ---------------------------------------------------------------------------
    def _answer(self, ok_upto: int | None, failed: bool) -> None:
        """Resolve the settle() futures: written up to ``ok_upto``; or False for all on a lasting fault."""
        keep = []
        for seq, loop, fut in self._waiters:
            if ok_upto is not None and seq <= ok_upto:
                res = True
            elif failed:
                res = False
            else:
                keep.append((seq, loop, fut))
                continue
            try:
                loop.call_soon_threadsafe(lambda f=fut, r=res: f.done() or f.set_result(r))
            except RuntimeError:       # that loop is closed
                pass
        self._waiters = keep

    def _timed(self, fn) -> bool:
        t0 = time.monotonic()
        ok = self._write(fn)
        self.max_write_s = max(self.max_write_s, time.monotonic() - t0)
        if ok:
            self.writes += 1
        return ok

    def _drain(self) -> bool:
        """One pass over what is pending (snapshot under the lock, written outside it); True if all written."""
        with self._cv:
            state, journal, events, seq = self._state, self._journal, list(self._events), self._seq
        if state is not None:
            if not self._timed(lambda: self._put_state(*state)):
                return False
            with self._cv:
                if self._state is state:
                    self._state = None
                elif self._state is not None and state[4] and self._state[4][:len(state[4])] == state[4]:
                    # replaced while being written: the newer one carried these events, now written
                    self._state = self._state[:4] + (self._state[4][len(state[4]):],)
        if journal is not None:
            if not self._timed(lambda: ledger.journal_write(self.store, *journal)):   # + fired counts (issue 23)
                return False
            with self._cv:
                self.written = journal
                if self._journal is journal:
                    self._journal = None
        for ev in events:
            if not self._timed(lambda: self.store.add_event(*ev)):
                return False
            with self._cv:
                if self._events and self._events[0] is ev:
                    self._events.pop(0)
        with self._cv:
            self._done = max(self._done, seq)
            if not self.pending and self.problem is not None:
                log.warning("job store writable again (%s); pending writes done", self.problem)
                self.problem = self.kind = self.since = None
            self._answer(seq, False)
        return True

    def _run(self) -> None:
        idle_since = time.monotonic()
        while True:
            with self._cv:
                while not self.pending and self._done >= self._seq:
                    self._answer(self._done, False)
                    if self._closing or time.monotonic() - idle_since > self.IDLE_EXIT_S:
                        self._thread = None if self._thread is threading.current_thread() else self._thread
                        return
                    self._cv.wait(0.5)
            try:
                ok = self._drain()
            except Exception:                # never let the writer die with writes in hand
                log.exception("job store writer: unexpected error (retrying)")
                ok = False
            idle_since = time.monotonic()
            if not ok:
                with self._cv:
                    self._answer(None, self.kind != "locked")
                    if self._closing:
                        self._thread = None
                        return
                    self._cv.wait(self.RETRY_S)
