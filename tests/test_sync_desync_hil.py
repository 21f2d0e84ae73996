"""Hardware in the loop: a REAL desync still stops the print (issue 12, after chaos finding B).

The simulated drive's reported position is shifted by one lead-screw turn and stays shifted
(``encoder_glitch`` without a duration: the encoder wiring went wrong), while the simulated driver
fires on the true encoder. The sync check must stop the arm and pause the job naming the desync (the
operator checks the wiring, then resumes); nothing fires twice, by the driver's own record."""
from __future__ import annotations

import asyncio

import pytest

from driver_record import assert_fired_exactly, assert_fired_prefix
from test_printer_hil import Rig, mini, small_job, wait_line, wait_state  # noqa: F401  (mini: fixture)

pytestmark = pytest.mark.timeout(240)


async def test_a_persistent_desync_stops_the_arm_and_pauses_for_the_operator(procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=1.0) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        L = mini.lines_per_rev
        await wait_line(r.pc, r.pc.info.first_line + L // 2, timeout=60)
        counts = r.pc.drive.map.counts_per_rev          # one turn of the motor = one turn of the lead screw
        r.sim.control(op="inject", target="drive", fault="encoder_glitch", counts=int(counts))
        await wait_state(r.pc, ("paused", "error", "idle"), 30)
        j = r.store.get_job(job["id"])
        assert r.pc.state == "paused" and j["state"] == "paused", (r.pc.state, j)
        assert "out of sync" in j["message"] and "encoder" in j["message"], j["message"]
        # the arm stops (waited for, with a generous deadline: how fast is a benchmark's claim) ...
        t_end = asyncio.get_running_loop().time() + 20
        while abs(r.pc.status()["speed_rps"]) >= 1e-3:
            assert asyncio.get_running_loop().time() < t_end, r.pc.status()
            await asyncio.sleep(0.02)
        # ... and nothing more fires: what the driver fired is a prefix, and stays it while we look
        last = assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"])
        assert last < r.pc.info.last_line and r.store.journal_read(job["id"]) == last
        await asyncio.sleep(0.5)                         # a window to see nothing happen in, not a wait for something
        assert r.pc.state == "paused"                    # a desync never resumes by itself
        assert assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"]) == last
        # the operator fixed the wiring: the job resumes from the driver's last fired line
        r.sim.control(op="clear")
        await r.pc.resume()
        await wait_state(r.pc, ("idle", "error"), 120)
        assert r.store.get_job(job["id"])["state"] == "completed", r.pc.message
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
