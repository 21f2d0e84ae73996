"""Hardware in the loop: the chaos suite's drive-side findings (issue 12, BENCHMARKS "Chaos suite"), fixed.

Judged by the simulator's own drive (its velocity and state over the control port) and the simulated
driver's record of what fired, never by the controller's word:

- a Modbus drop shorter than the drive's 1 s watchdog while printing (finding 2, UNSAFE: the arm kept turning
  at print speed with the job failed): the job pauses, the sim drive stands still, the job resumes and every
  line fires exactly once (by hand with auto-resume off; by itself with it on: a Modbus drop is the one drive
  cause that resumes by itself);
- a drive turning with no print streaming when the host (re)connects: the host stops it.
(The drive fault while printing: tests/test_printer_hil.py::test_drive_fault_stops_the_print_and_says_so.)
"""
from __future__ import annotations

import asyncio
import time

import pytest

from driver_record import assert_fired_exactly, assert_fired_prefix
from helixhost.motion import DriveClient
from test_printer_hil import Rig, mini, small_job, wait_line, wait_state  # noqa: F401 (fixture)

pytestmark = pytest.mark.timeout(240)


def sim_drive(r) -> dict:
    return r.sim.control(op="status")["drive"]


async def sim_standstill(r, timeout: float) -> dict:
    """The sim drive's own word: velocity ~0 within ``timeout`` wall seconds (else AssertionError)."""
    t_end = time.monotonic() + timeout
    while True:
        d = sim_drive(r)
        if abs(d["velocity_rps"]) < 1e-3:
            return d
        assert time.monotonic() < t_end, f"the sim drive still turns at {d['velocity_rps']:.3f} rps ({d['state']})"
        await asyncio.sleep(0.05)


@pytest.mark.parametrize("auto", [False, True])
async def test_short_modbus_drop_while_printing_pauses_stops_the_arm_and_resumes(procs, tmp_path, mini, auto):
    kw = {"auto_resume_after_s": 1.0} if auto else {"auto_resume_after_s": 0}
    async with Rig(procs, tmp_path, mini, time_scale=3.0, **kw) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev, 60)
        assert sim_drive(r)["velocity_rps"] > 0.1          # printing: the arm turns (the check below can fail)
        ans = r.sim.control(op="inject", target="drive", fault="drop_link", duration_s=0.5, mode="close")
        assert ans["ok"], ans
        t_drop = time.monotonic()
        if not auto:
            await wait_state(r.pc, ("paused", "error", "idle"), 30)
            j = r.store.get_job(job["id"])
            assert j["state"] == "paused" and "drive" in j["message"].lower(), j
            d = await sim_standstill(r, 15)
            assert d["silence"]["max_moving_silent_s"] < d["comm_timeout_s"] + 2.0, d["silence"]
            last = assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"])
            assert last < r.pc.info.last_line and r.store.journal_read(job["id"]) == last
            await asyncio.sleep(1.0)                        # standing still: nothing fires, the arm stays
            assert abs(sim_drive(r)["velocity_rps"]) < 1e-3
            assert assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"]) == last
            await r.pc.resume()
        await wait_state(r.pc, ("idle", "error"), 90)
        j = r.store.get_job(job["id"])
        assert j["state"] == "completed", (j, r.pc.message)
        if auto:
            kinds = [e["kind"] for e in r.store.events(job["id"], limit=1000)]
            assert "auto_resume" in kinds, kinds
        assert time.monotonic() - t_drop > 0.5
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
        await sim_standstill(r, 10)


async def test_a_drive_turning_with_no_print_is_stopped_when_the_host_reconnects(procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=3.0) as r:
        assert r.pc.state == "idle"
        # the idle guard would stop the arm within ~1 s (tests/test_idle_guard_hil.py); this test is about the
        # keeper's stop on connect, the other line of defence, so the guard is off here
        await r.pc.idleguard.stop()
        # someone else (a service tool on the same Modbus TCP server) leaves the arm turning; the host's own poll
        # keeps the drive's comm watchdog fed, so the drive does not stop by itself
        other = DriveClient(f"tcp://127.0.0.1:{r.sim.modbus_port}", poll_hz=20, auto_reconnect=False)
        await other.connect()
        await other.enable()
        await other.set_velocity(1.0, 2.0, wait=True)
        await other.close()
        await asyncio.sleep(1.5)                              # longer than the 1 s watchdog: still turning
        assert sim_drive(r)["velocity_rps"] > 0.5, sim_drive(r)
        reconnects = r.pc.keeper.reconnects
        ans = r.sim.control(op="inject", target="drive", fault="drop_link", duration_s=0.4, mode="close")
        assert ans["ok"], ans
        t_end = time.monotonic() + 30
        while r.pc.keeper.reconnects == reconnects:
            assert time.monotonic() < t_end, f"the keeper did not reconnect ({r.pc.state}: {r.pc.message})"
            await asyncio.sleep(0.05)
        d = await sim_standstill(r, 15)
        assert d["state"] != "operation enabled" or abs(d["target_velocity_rps"]) < 1e-3, d
        await asyncio.sleep(0.5)
        assert abs(sim_drive(r)["velocity_rps"]) < 1e-3
