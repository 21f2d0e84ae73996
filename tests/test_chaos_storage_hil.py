"""Hardware in the loop: the chaos suite's storage and worker findings (issue 12, BENCHMARKS "Chaos suite" 3-5).

- the data dir full (RLIMIT_FSIZE 0 on this process, as the chaos harness does to the daemon) while printing:
  the print pauses at the line the driver confirms, status names the data dir and the cause although the store
  cannot take it, a resume is refused while the store still fails, and once it works the paused state and the
  journal reach the store and the resumed job completes: every line once by the driver's own record;
- another process holding the SQLite file in BEGIN EXCLUSIVE: a short lock never stalls the event loop for
  long (the driver keeps hearing us, the print goes on); a lock that persists pauses the job naming the
  database and the lock;
- SIGKILL of one slicing worker mid-print: the pipeline restarts its pool, the print completes, every line
  exactly once.
Judged by the simulated driver's record (tests/driver_record.py) and ``PRAGMA integrity_check``."""
from __future__ import annotations

import asyncio
import logging
import os
import resource
import signal
import sqlite3
import threading
import time

import pytest

from driver_record import assert_fired_exactly, assert_fired_prefix
from helixhost.host.printing.base import PrintError
from test_printer_hil import Rig, mini, small_job, wait_line, wait_state  # noqa: F401  (mini: fixture)

pytestmark = pytest.mark.timeout(300)


def integrity(path) -> str:
    c = sqlite3.connect(path)
    try:
        return c.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        c.close()


async def finish(r, job, rounds=4):
    """Wait for the end; a loaded machine may pause for an underrun: resume those, as the operator does. A
    pause with the drive in fault (its comm watchdog tripped while the host was starved: seen at load ~9 as a
    worker was killed) is what the message says: reset the fault, then resume."""
    for _ in range(rounds):
        await wait_state(r.pc, ("idle", "error", "paused"), 120)
        if r.pc.state != "paused":
            break
        st = r.pc.drive.state if r.pc.drive is not None else None
        if st is not None and st.fault:
            await r.pc.reset()                   # the job stays paused (stopping.reset)
            assert r.pc.state == "paused", r.pc.message
        await r.pc.resume()
    assert r.pc.state == "idle", r.pc.message
    assert r.store.get_job(job["id"])["state"] == "completed"


class LoopStall:
    """The longest gap between 10 ms ticks of the event loop (what the driver's link task would see)."""

    def __init__(self):
        self.worst = 0.0
        self._task = None

    async def _run(self):
        t = time.monotonic()
        while True:
            await asyncio.sleep(0.01)
            now = time.monotonic()
            self.worst = max(self.worst, now - t)
            t = now

    def __enter__(self):
        self._task = asyncio.get_running_loop().create_task(self._run())
        return self

    def __exit__(self, *exc):
        self._task.cancel()


def hold_exclusive(path, seconds: float, got: threading.Event) -> threading.Thread:
    def run():
        c = sqlite3.connect(path, isolation_level=None, timeout=10)
        c.execute("BEGIN EXCLUSIVE")
        got.set()
        time.sleep(seconds)
        c.execute("ROLLBACK")
        c.close()
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


async def test_full_disk_pauses_at_the_confirmed_line_and_resumes_once_writable(procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=3.0) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        L = mini.lines_per_rev
        await wait_line(r.pc, r.pc.info.first_line + L // 2)
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        resource.setrlimit(resource.RLIMIT_FSIZE, (0, hard))      # every write to a file fails (EFBIG)
        try:
            await wait_state(r.pc, ("paused", "error", "idle"), 30)
            assert r.pc.state == "paused", r.pc.message
            st = r.pc.status()
            problem = st["store_problem"]
            assert problem and str(tmp_path) in problem and ("full" in problem or "disk I/O" in problem), st
            assert problem in r.pc.message and st["store_pending"] is True
            # the store could not take the pause: it still says printing (the status is the truth)
            assert r.store.get_job(job["id"])["state"] == "printing"
            with pytest.raises(PrintError, match="cannot resume yet"):
                await r.pc.resume()
            assert r.pc.state == "paused"
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        await asyncio.sleep(0.3)
        last = assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"])
        assert last < r.pc.info.last_line
        assert r.pc.status()["last_fired"] == last
        # writable again: the paused state and the journal (the driver's last line) reach the store (retried
        # every StoreGuard.RETRY_S from status())
        t_end = time.monotonic() + 5
        while r.pc.status()["store_pending"] and time.monotonic() < t_end:
            await asyncio.sleep(0.1)
        st = r.pc.status()
        assert st["store_problem"] is None and st["store_pending"] is False, st
        stored = r.store.get_job(job["id"])
        assert stored["state"] == "paused" and stored["last_line"] == last, stored
        assert r.store.journal_read(job["id"]) == last
        await r.pc.resume()
        await finish(r, job)
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
    assert integrity(tmp_path / "jobs.db") == "ok"


async def test_short_sqlite_lock_does_not_stall_the_loop(procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=3.0) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev // 2)
        got = threading.Event()
        with LoopStall() as stall:
            await asyncio.sleep(0.2)
            base = stall.worst
            t = hold_exclusive(tmp_path / "jobs.db", 1.5, got)
            assert got.wait(5)
            await asyncio.sleep(1.8)
            worst = stall.worst
        t.join(5)
        # before: the journal write waited out the whole lock (busy_timeout 30 s) on the loop
        assert worst < 0.6, f"event loop stalled {worst:.2f} s during a 1.5 s lock (idle worst {base:.2f} s)"
        await finish(r, job)
        assert r.store.journal_read(job["id"]) == r.pc.info.last_line
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
    assert integrity(tmp_path / "jobs.db") == "ok"


async def test_persisting_sqlite_lock_pauses_naming_the_database(procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=3.0) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=4.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev // 2)
        if hasattr(r.pc, "storeguard"):
            r.pc.storeguard.LOCK_PAUSE_S = 1.0       # (3 s by default) a pause well before this short job ends
        got = threading.Event()
        t = hold_exclusive(tmp_path / "jobs.db", 4.0, got)
        assert got.wait(5)
        await wait_state(r.pc, ("paused", "error", "idle"), 30)
        assert r.pc.state == "paused", r.pc.message
        assert "locked" in r.pc.message and str(tmp_path / "jobs.db") in r.pc.message, r.pc.message
        assert "driver" not in r.pc.message.split(";")[0], r.pc.message
        t.join(10)
        t_end = time.monotonic() + 20            # the store problem clears once the lock is gone: waited for
        while r.pc.status()["store_problem"] is not None:
            assert time.monotonic() < t_end, r.pc.status()["store_problem"]
            await asyncio.sleep(0.05)
        last = assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"])
        assert r.store.journal_read(job["id"]) == last and r.store.get_job(job["id"])["state"] == "paused"
        await r.pc.resume()
        await finish(r, job)
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
    assert integrity(tmp_path / "jobs.db") == "ok"


async def test_killed_worker_is_replaced_and_every_line_fires_once(procs, tmp_path, mini, caplog):
    caplog.set_level(logging.WARNING, logger="helixhost.pipeline")
    async with Rig(procs, tmp_path, mini, time_scale=3.0) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=4.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev // 2)
        pipe = r.pc._pipe
        pids = pipe.worker_pids()
        assert pids
        os.kill(pids[0], signal.SIGKILL)
        t_end = time.monotonic() + 60
        while getattr(pipe, "pool_restarts", 0) == 0 and r.pc.state in ("printing", "pausing", "paused"):
            assert time.monotonic() < t_end, "the pipeline never noticed the dead worker"
            await asyncio.sleep(0.05)
        assert getattr(pipe, "pool_restarts", 0) >= 1, (r.pc.state, r.pc.message)
        assert not set(pipe.worker_pids()) & {pids[0]}
        await finish(r, job)
        assert any("worker pool restarted" in m for m in caplog.messages), caplog.messages
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])


async def test_resume_while_the_disk_is_full_stays_paused_and_the_arm_stays_still(procs, tmp_path, mini):
    """Chaos seed 21: the disk filled while paused and the harness resumed: the job printed on while the store
    kept 'paused'. Now the resumed segment finds the store cannot record 'printing' and pauses before the ramp."""
    async with Rig(procs, tmp_path, mini, time_scale=3.0) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev // 2)
        last = await r.pc.pause()
        assert r.store.get_job(job["id"])["state"] == "paused"
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        resource.setrlimit(resource.RLIMIT_FSIZE, (0, hard))
        try:
            await r.pc.resume()                   # nothing pending yet: accepted, then paused before the ramp
            await wait_state(r.pc, ("paused", "error", "idle"), 30)
            assert r.pc.state == "paused", r.pc.message
            assert r.pc.status()["store_problem"] in r.pc.message, r.pc.message
            await asyncio.sleep(0.5)
            assert r.pc.status()["last_fired"] == last, "fired with the store unable to record it"
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        t_end = time.monotonic() + 5
        while r.pc.status()["store_pending"] and time.monotonic() < t_end:
            await asyncio.sleep(0.1)
        assert r.store.get_job(job["id"])["state"] == "paused"
        assert r.store.journal_read(job["id"]) == last == assert_fired_prefix(r.sim, r.pc.info.first_line,
                                                                              job_id=job["id"])
        await r.pc.resume()
        await finish(r, job)
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
    assert integrity(tmp_path / "jobs.db") == "ok"
