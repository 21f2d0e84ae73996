"""Hardware in the loop: every step of a pause has a deadline (issue 20 deliverable 5).

A chaos run (seed 20261222, scenario 3, ``drive_fault@mid+link_corrupt@pause``) left the printer "pausing" for
good and the job "printing": the pause's STOP_AT was a reliable frame the link retransmitted with nothing
acknowledging it, and the monitor sat on that await (no deadline, no other check running). The race is forced
here with the frame-aware proxy of the chaos suite (tests/test_resume_faults_hil.py): it swallows every STOP_AT
the host sends, so the acknowledgement never comes, whatever the timing. The pause must come back ``paused``
with the step named, the arm standing (the sim drive's own reading), every line fired at most once (the
simulated driver's own record), and a resume must print the rest, each line once.

While the STOP_AT stays lost, every copy of the frames after it and every heartbeat probe makes the driver NAK.
Once under the parallel suite the resume's CONFIGURE timed out: the link retransmitted its whole window on each
of those NAKs, faster than the link carries it, and the copies queued up (4.4 MB in a quiet 16 s pause; the
resume's CONFIGURE waited ~5 s behind them, more than its 10 s under load). The queue is judged here by bytes,
whatever the timing: what the host sent, less what the proxy swallowed and what the simulated driver took, is
at most a window's worth when the resume starts.
"""
from __future__ import annotations

import asyncio
import time

import pytest

from driver_record import assert_fired_exactly, assert_fired_prefix, driver_status
from helixhost.wire import messages as M
from test_printer_hil import mini, small_job, wait_line  # noqa: F401 (the module's fixtures)
from test_resume_faults_hil import ProxyRig, drive_velocity, finish

pytestmark = pytest.mark.timeout(240)


async def test_a_pause_whose_stop_at_is_never_acked_lands_paused_naming_the_step(procs, tmp_path, mini):
    async with ProxyRig(procs, tmp_path, mini, time_scale=3.0, codec=1) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev // 2)
        r.proxy.swallow = frozenset({M.StopAt.TYPE})
        last = await asyncio.wait_for(r.pc.pause(), 28.0)       # inside the API's control_timeout_s (30 s)
        assert r.proxy.swallowed >= 1, "the pause sent no STOP_AT"
        assert r.pc.state == "paused", (r.pc.state, r.pc.message)
        assert "STOP_AT" in r.pc.message and "did not answer within" in r.pc.message, r.pc.message
        j = r.store.get_job(job["id"])
        assert j["state"] == "paused" and "STOP_AT" in j["message"], j
        t_end = time.monotonic() + 10
        while abs(drive_velocity(r.sim)) >= 1e-3:               # the arm stands (the sim drive's own reading)
            assert time.monotonic() < t_end, f"the arm still turns at {drive_velocity(r.sim)} turns/s"
            await asyncio.sleep(0.05)
        assert assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"]) == last
        # the STOP_AT still lost: no pile of stale retransmissions between the host and the driver
        queued = (r.pc.link.stats["bytes_tx"] - r.proxy.swallowed_bytes
                  - driver_status(r.sim)["bytes_rx"])
        assert queued <= r.pc.link.window_bytes, (queued, r.pc.link.stats["retransmits"])
        # the link works again: the resume prints the rest, every line once
        r.proxy.swallow = frozenset()
        await asyncio.wait_for(r.pc.resume(), 28.0)
        await finish(r, job)
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
