"""Hardware in the loop: a resume during a fault never hangs and never stays refused for good (issue 12, chaos
finding 7 and the s12d reboot-heal 409), and the keeper's stop on connect runs outside its lock.

Between the controller and the simulated driver, a frame-aware proxy (bench/_chaos_proxy.py, as the chaos suite
uses) swallows every host frame of chosen message types: the driver keeps reporting, the host keeps
retransmitting, nothing is ever acknowledged, the await on the resume path that has no deadline waits for good.
- CONFIGURE swallowed during a resume: the resume comes back (well inside the API's 30 s) with the job paused
  and a reason naming what did not answer, the arm at standstill, nothing fired; the next resume prints the
  rest, every line once by the simulated driver's own record;
- the driver reboots while the job is paused and its tile re-upload is held up (TILE_END swallowed): an
  operator's resume during the heal waits for it, bounded, or is answered "retry in a moment" with the printer
  still ``paused`` (never "the printer is starting"), and the job resumes by itself once the heal ends;
- a drive found turning on connect is stopped outside the keeper's lock (a second connector is not held up by
  the stop) and no job starts on it before its standstill (the sim drive's own reading).
"""
from __future__ import annotations

import asyncio
import sys
import time
from pathlib import Path

import pytest

from driver_record import assert_fired_exactly, assert_fired_prefix
from helixhost.host.printing.base import PrintError
from helixhost.host.printing.controller import PrintController
from helixhost.host.store import JobStore
from helixhost.wire import messages as M
from test_printer_hil import Rig, RecordWatcher, Sim, mini, small_job, wait_line, wait_state  # noqa: F401

pytestmark = pytest.mark.timeout(240)

BENCH = Path(__file__).resolve().parent.parent / "bench"


def _proxy_class():
    sys.path.insert(0, str(BENCH))
    try:
        from _chaos_proxy import ChaosProxy
    finally:
        sys.path.remove(str(BENCH))

    class SwallowProxy(ChaosProxy):
        """Passes everything, except that host frames whose message type is in :attr:`swallow` vanish."""

        def __init__(self, target_port: int):
            super().__init__(target_port)
            self.swallow: frozenset = frozenset()
            self.swallowed = 0
            self.swallowed_bytes = 0
            self._burst = ["parse", 1 << 60]      # parse the host's frames always (the base only does in a burst)

        _dup = 0                                  # the next N sequenced host frames are sent twice
        duplicated = 0

        def _mangle(self, frame: bytes, sequenced: int, held_ref: list) -> bytes:
            if frame[2] in self.swallow:
                self.swallowed += 1
                self.swallowed_bytes += len(frame)
                return b""
            with self._lock:
                if sequenced and self._dup > 0:
                    self._dup -= 1
                    self.duplicated += 1
                    return frame + frame
            return frame
    return SwallowProxy


class ProxyRig(Rig):
    """:class:`test_printer_hil.Rig` with the inkjet link through a :class:`SwallowProxy`."""

    def __init__(self, procs, tmp_path, mini, time_scale=5.0, **print_kw):
        self.tmp = tmp_path
        self.sim = Sim(procs, tmp_path / "rec", time_scale=time_scale)
        self.proxy = _proxy_class()(int(self.sim.inkjet_port))
        port = self.proxy.start()
        self.sim.ready = dict(self.sim.ready, inkjet_url=f"socket://127.0.0.1:{port}")
        self.store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
        self.pc = PrintController(self.sim.settings(tmp_path, **print_kw), self.store, mini,
                                  record_dir=tmp_path / "rec")
        self.mini = mini
        self.watcher = RecordWatcher(tmp_path / "rec")

    async def __aexit__(self, *exc):
        try:
            await super().__aexit__(*exc)
        finally:
            self.proxy.stop()


def sim_drive(sim) -> dict:
    ans = sim.control(op="status")
    assert ans.get("ok") and ans.get("drive"), ans
    return ans["drive"]


def drive_velocity(sim) -> float:
    d = sim_drive(sim)
    for k in ("velocity_rps", "velocity", "speed_rps"):
        if k in d:
            return float(d[k])
    raise AssertionError(f"no velocity in the sim drive's status: {sorted(d)}")


async def finish(r, job, rounds=4):
    """To the end; a loaded machine may pause for an underrun: the operator resumes those."""
    for _ in range(rounds):
        await wait_state(r.pc, ("idle", "error", "paused"), 120)
        if r.pc.state != "paused":
            break
        await r.pc.resume()
    assert r.pc.state == "idle", r.pc.message
    assert r.store.get_job(job["id"])["state"] == "completed"


async def test_resume_whose_configure_is_never_acked_comes_back_paused_and_the_next_one_prints(procs, tmp_path, mini):
    async with ProxyRig(procs, tmp_path, mini, time_scale=3.0, codec=1) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev)
        last = await r.pc.pause()
        assert r.pc.state == "paused"
        r.proxy.swallow = frozenset({M.Configure.TYPE})
        t0 = time.monotonic()
        with pytest.raises(PrintError) as ei:
            await asyncio.wait_for(r.pc.resume(), 28.0)     # inside the API's control_timeout_s (30 s)
        took = time.monotonic() - t0
        assert r.proxy.swallowed >= 1, "the resume sent no CONFIGURE"
        msg = str(ei.value)
        assert "CONFIGURE" in msg and "did not answer within" in msg, msg
        assert r.pc.state == "paused", (r.pc.state, r.pc.message)
        j = r.store.get_job(job["id"])
        assert j["state"] == "paused" and "CONFIGURE" in j["message"], j
        assert took < 28.0
        # the arm stands (the sim drive's own reading) and nothing fired since the pause (the driver's record)
        await asyncio.sleep(0.3)
        assert abs(drive_velocity(r.sim)) < 1e-3
        assert assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"]) == last
        # the link works again: the next resume prints the rest, every line once
        r.proxy.swallow = frozenset()
        await asyncio.wait_for(r.pc.resume(), 28.0)
        await finish(r, job)
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])


async def test_resume_during_the_reboot_heal_is_never_refused_for_good(procs, tmp_path, mini):
    async with ProxyRig(procs, tmp_path, mini, time_scale=3.0, codec=2, auto_resume_after_s=0.5,
                        auto_resume_max=3) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev)
        await r.pc.pause()                       # the operator's pause: nothing resumes it but a resume
        r.pc.healer.HEAL_WAIT_S = 1.0            # the test's patience (10 s in the daemon)
        r.proxy.swallow = frozenset({M.TileEnd.TYPE})     # the tile re-upload cannot complete for now
        r.sim.control(op="reboot")
        t_end = time.monotonic() + 20
        while r.proxy.swallowed == 0:            # the heal's tile upload is under way (its TILE_END held up)
            assert time.monotonic() < t_end, f"no tile upload in the heal: {r.pc.status()['tile']}"
            await asyncio.sleep(0.02)
        assert r.pc.state == "paused", (r.pc.state, r.pc.message)      # not "starting"
        with pytest.raises(PrintError, match="retry in a moment"):
            await asyncio.wait_for(r.pc.resume(), 10.0)
        assert r.pc.state == "paused" and r.store.get_job(job["id"])["state"] == "paused"
        # the heal ends (the tile gets through): the resume the operator asked for happens by itself
        r.proxy.swallow = frozenset()
        await wait_state(r.pc, ("printing", "idle", "error"), 60)
        assert r.pc.state in ("printing", "idle"), r.pc.message
        await finish(r, job)
        kinds = [e["kind"] for e in r.store.events(job["id"], limit=1000)]
        assert "driver_reboot" in kinds, kinds
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])


async def test_the_stop_on_connect_runs_outside_the_keeper_lock_and_no_job_starts_on_a_turning_drive(
        procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=1.0, codec=1) as r:
        pc = r.pc
        await pc.keeper.stop()                   # race it by hand
        # a drive left turning (the host's link dropped shorter than the drive's watchdog)
        await pc.drive.fault_reset()
        await pc.drive.enable()
        await pc.drive.set_velocity(1.0, 10.0)
        t_end = time.monotonic() + 10
        while abs(drive_velocity(r.sim)) < 0.9:
            assert time.monotonic() < t_end, sim_drive(r.sim)
            await asyncio.sleep(0.02)
        await pc.keeper._drop()
        pc._set_state("error", "lost the machine")
        done = {}

        async def connect(name):
            ok = await pc.keeper.connect_once()
            done[name] = (time.monotonic(), ok)
        a = asyncio.ensure_future(connect("a"))
        await asyncio.sleep(0)
        b = asyncio.ensure_future(connect("b"))
        await asyncio.gather(a, b)
        assert done["a"][1] and done["b"][1]
        # neither connector waited for the stop (up to 5 s under the lock before): both returned with the arm
        # still turning, the lock free
        assert abs(drive_velocity(r.sim)) > 0.05, "the connectors returned only once the stop on connect had ended"
        assert not pc.keeper.lock.locked()
        # a job asked for now starts only on a drive at standstill (the sim drive's reading when it starts)
        pc._set_state("idle")
        job = small_job(r.store, tmp_path, mini, height_mm=2.0)
        seen = {}
        real_begin = pc._begin

        async def begin(*a, **kw):
            seen["v"] = drive_velocity(r.sim)
            return await real_begin(*a, **kw)
        pc._begin = begin
        await pc.start_job(job["id"])
        assert abs(seen["v"]) < 1e-3, seen
        await finish(r, job)
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])


@pytest.mark.parametrize("frames", [1, 3, 6])
async def test_resume_with_its_frames_duplicated_goes_on(procs, tmp_path, mini, frames):
    """Chaos finding 7 (link_frames_dup@pause): the resume's first host frames arrive twice."""
    async with ProxyRig(procs, tmp_path, mini, time_scale=3.0) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev)
        await r.pc.pause()
        r.proxy.swallow = frozenset()
        with r.proxy._lock:
            r.proxy._dup = frames
        await asyncio.wait_for(r.pc.resume(), 28.0)
        await finish(r, job)
        assert r.proxy.duplicated == frames
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])


@pytest.mark.parametrize("frames", [2, 4])
async def test_resume_after_a_link_drop_and_duplicated_frames_goes_on(procs, tmp_path, mini, frames):
    """Chaos finding 7 as the harness struck it (``link_frames_dup@pause+link_drop@prefill``): the inkjet link
    dropped and reopened while printing, the operator pauses, the resume's first frames arrive twice. A line block
    the pause left queued in the link (waiting for credit a paused driver never gives) held the resume's CONFIGURE
    behind it: the resume hung for good (1 of 4 such runs before the fix); it must go on, every line once."""
    async with ProxyRig(procs, tmp_path, mini, time_scale=3.0) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev)
        r.sim.control(op="inject", target="inkjet", fault="drop_link")
        await asyncio.sleep(1.0)
        if r.pc.state == "paused":                # a loaded machine: the drop paused it (the resume is the test)
            await r.pc.resume()
        await wait_state(r.pc, ("printing",), 30)
        await r.pc.pause()
        with r.proxy._lock:
            r.proxy._dup = frames
        await asyncio.sleep(1.0)
        await asyncio.wait_for(r.pc.resume(), 28.0)   # the first resume goes on: no stale frame in its way
        await finish(r, job)
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
