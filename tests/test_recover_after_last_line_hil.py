"""The daemon dies in the last revolution, after the driver has fired the job's last line but before the
store says `completed` (chaos scenario 51 of `bench/chaos.py --scenarios 200 --seed 1`:
daemon_kill@last_rev+storage_readonly@resume). The restarted daemon must complete the job: nothing is left to
print, and a CONFIGURE from past the last line is refused by the driver (it failed the job with BAD_CONFIG)."""
from __future__ import annotations

import asyncio
import sqlite3

import pytest

from driver_record import assert_fired_exactly
from test_printer_hil import Sim, small_job, wait_state
from helixhost.machine import Machine
from helixhost.printer import PrintController
from helixhost.store import JobStore

pytestmark = pytest.mark.timeout(240)


async def test_recovered_after_the_last_line_completes_without_firing(procs, tmp_path):
    mini = Machine.load("helix-mini")
    rec = tmp_path / "rec"
    sim = Sim(procs, rec, time_scale=5.0)
    db = tmp_path / "jobs.db"
    store = JobStore(db, files_dir=tmp_path / "files")
    job = small_job(store, tmp_path, mini, height_mm=1.2)
    pc = PrintController(sim.settings(tmp_path), store, mini, record_dir=rec)
    await pc.start()
    try:
        await pc.start_job(job["id"])
        await wait_state(pc, ("idle", "error"), 90)
        first, last = pc.info.first_line, pc.info.last_line
        assert store.get_job(job["id"])["state"] == "completed", pc.message
    finally:
        await pc.close()
    assert store.journal_read(job["id"]) == last
    fired = assert_fired_exactly(sim, first, last, job_id=job["id"])
    # the store as a daemon killed after the last line and before its completion leaves it: still printing
    with sqlite3.connect(db) as c:
        c.execute("UPDATE jobs SET state = 'printing' WHERE id = ?", (job["id"],))
    assert store.get_job(job["id"])["state"] == "printing"
    pc2 = PrintController(sim.settings(tmp_path), store, mini, record_dir=rec)
    await pc2.start()
    try:
        t_end = asyncio.get_running_loop().time() + 60
        while store.get_job(job["id"])["state"] == "printing" or pc2.state not in ("idle", "error"):
            assert asyncio.get_running_loop().time() < t_end, (store.get_job(job["id"]), pc2.state, pc2.message)
            await asyncio.sleep(0.05)
        j = store.get_job(job["id"])
        assert j["state"] == "completed", (j["state"], j["message"], pc2.message)
        assert pc2.state == "idle", pc2.message
        # nothing fired again: the driver's own record still holds every line once
        again = assert_fired_exactly(sim, first, last, job_id=job["id"])
        assert again["record"] == fired["record"], (fired["record"], again["record"])
    finally:
        await pc2.close()
        store.close()
