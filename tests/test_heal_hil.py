"""Hardware in the loop: self-healing where it is safe (helixhost/host/printing/heal.py).

A print paused by a transient inkjet link loss (the simulator drops the TCP link and stays mute for 1.5 s) resumes by itself once
the link has been healthy for ``print.auto_resume_after_s``, at most ``print.auto_resume_max`` times per
job; every line fires exactly once by the simulated driver's own record, and each automatic resume is in
the job's history in the store."""
from __future__ import annotations

import asyncio
import json
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest

from conftest import PYTHON, free_port
from driver_record import assert_fired_exactly, assert_fired_prefix, driver_status
from helixhost.host.printing.controller import PrintController
from helixhost.host.store import JobStore
from test_printer_hil import Rig, Sim, mini, small_job, wait_line, wait_state  # noqa: F401  (mini: fixture)

pytestmark = pytest.mark.timeout(240)


def auto_events(store, job_id) -> list:
    return [e for e in reversed(store.events(job_id, limit=1000)) if e["kind"] == "auto_resume"]


async def wait_paused_by_link(pc, timeout=30.0):
    await wait_state(pc, ("paused", "error", "idle"), timeout)
    assert pc.state == "paused", f"{pc.state}: {pc.message}"
    return pc.message


async def test_paused_by_a_link_loss_resumes_by_itself_once(procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=5.0, auto_resume_after_s=1.0, auto_resume_max=3) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        q = r.pc.subscribe()
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev)
        # the cable pulled: the TCP link dropped, and nothing heard from the driver for 1.5 s
        r.sim.control(op="inject", target="inkjet", fault="drop_link", duration_s=2.0)
        r.sim.control(op="inject", target="inkjet", fault="mute", duration_s=1.5)
        msg = await wait_paused_by_link(r.pc)
        assert "resumes by itself once the link has been healthy for 1 s (automatic resume 1 of 3)" in msg, msg
        st = r.pc.status()["auto_resume"]
        assert st["pending"] is True and st["enabled"] is True and st["max"] == 3 and st["used"] == 0, st
        paused_at = time.monotonic()
        # no operator: it must print to the end by itself
        await wait_state(r.pc, ("idle", "error"), 90)
        assert r.pc.state == "idle", r.pc.message
        assert r.store.get_job(job["id"])["state"] == "completed"
        # not before the link was healthy for the set time
        ev = auto_events(r.store, job["id"])
        assert len(ev) >= 1, r.store.events(job["id"])
        assert ev[0]["message"].startswith("resumed automatically after line ") and "1 of 3" in ev[0]["message"], ev
        healthy_s = float(ev[0]["message"].rsplit("healthy for ", 1)[1].split(" s")[0])
        assert healthy_s >= 1.0 and time.monotonic() - paused_at >= 1.0
        # more than one only if the loaded machine paused it again for a resumable cause (each one counted)
        pauses = [e for e in r.store.events(job["id"], limit=1000) if e["kind"] == "fault"]
        assert len(ev) <= len(pauses), (ev, pauses)
        events = []
        while not q.empty():
            events.append(q.get_nowait())
        assert any(e["type"] == "auto_resume" and e.get("state") == "resumed" for e in events)
        # the driver's own record: every line exactly once, none twice
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
        eq = r.identical()
        assert all(eq.values()), f"printed != sliced in revolutions {[n for n, v in eq.items() if not v]}"


async def test_after_k_automatic_resumes_the_next_loss_waits_for_the_operator(procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=3.0, auto_resume_after_s=0.5, auto_resume_max=1) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=4.0)
        await r.pc.start_job(job["id"])
        L = mini.lines_per_rev
        await wait_line(r.pc, r.pc.info.first_line + L // 2)
        r.sim.control(op="inject", target="inkjet", fault="drop_link", duration_s=1.0)
        r.sim.control(op="inject", target="inkjet", fault="mute", duration_s=1.5)
        msg = await wait_paused_by_link(r.pc)
        assert "automatic resume 1 of 1" in msg, msg
        # it resumes by itself (1 of 1) ...
        await wait_state(r.pc, ("printing", "error", "idle"), 30)
        assert r.pc.state == "printing", r.pc.message
        assert len(auto_events(r.store, job["id"])) == 1
        here = r.pc.status()["last_fired"]
        await wait_line(r.pc, here + L // 4)
        # ... and the next loss waits for the operator, saying why
        r.sim.control(op="inject", target="inkjet", fault="drop_link", duration_s=1.0)
        r.sim.control(op="inject", target="inkjet", fault="mute", duration_s=1.5)
        msg = await wait_paused_by_link(r.pc)
        assert "not resuming by itself: this job already resumed automatically 1 times" in msg, msg
        assert "print.auto_resume_max 1" in msg and "the operator decides" in msg, msg
        assert r.store.get_job(job["id"])["message"] == msg
        st = r.pc.status()["auto_resume"]
        assert st["pending"] is False and st["used"] == 1, st
        await asyncio.sleep(3.0)                 # far longer than auto_resume_after_s: still waiting
        assert r.pc.state == "paused", r.pc.message
        assert len(auto_events(r.store, job["id"])) == 1
        last = assert_fired_prefix(r.sim, r.pc.info.first_line, job_id=job["id"])
        assert last < r.pc.info.last_line
        # the operator resumes: the print completes, every line once
        await r.pc.resume()
        while True:
            await wait_state(r.pc, ("idle", "error", "paused"), 90)
            if r.pc.state != "paused":
                break
            assert "not resuming by itself" in r.pc.message, r.pc.message   # a loaded machine's underrun
            await r.pc.resume()
        assert r.pc.state == "idle", r.pc.message
        assert len(auto_events(r.store, job["id"])) == 1
        assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])


async def test_driver_reboot_without_a_last_report_waits_for_the_operator_naming_the_lines(procs, tmp_path, mini):
    """A power cut of the driver while firing (no reset notice): what fired after its last report is unknown.
    The host does not resume by itself; it names the lines at risk; the operator's resume prints the rest, and
    the driver's record shows every line fired, any line fired twice within the range the host named."""
    async with Rig(procs, tmp_path, mini, time_scale=5.0, auto_resume_after_s=0.5, auto_resume_max=3) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev)
        r.sim.control(op="reboot", notice=False)
        await wait_for(lambda: r.pc.state == "paused" and "may print those lines twice" in r.pc.message, 60,
                       lambda: f"{r.pc.state}: {r.pc.message}")
        m = re.search(r"lines (\d+)\.\.(\d+) may have fired after its last report \(line (\d+)\)", r.pc.message)
        assert m, r.pc.message
        lo, hi, rep = int(m.group(1)), int(m.group(2)), int(m.group(3))
        assert lo == rep + 1 <= hi, r.pc.message
        before = r.sim.control(op="status")["inkjet"]["record"]["boots"][0]
        assert rep <= before["last_fired"] <= hi, (before, lo, hi)      # the truth lies in the named range
        await asyncio.sleep(1.5)
        assert r.pc.state == "paused" and not auto_events(r.store, job["id"])
        await r.pc.resume()
        await wait_state(r.pc, ("idle", "error"), 120)
        assert r.pc.state == "idle", r.pc.message
        st = driver_status(r.sim)
        rec = st["record"]
        assert rec["ranges"] == [[r.pc.info.first_line, r.pc.info.last_line]], rec
        assert rec["lines"] == r.pc.info.total_lines
        assert rec["fired_twice"] == before["last_fired"] - rep <= hi - lo + 1, (rec, before, lo, hi)


async def test_driver_reboot_mid_print_reuploads_the_tile_and_resumes_exactly_once(procs, tmp_path, mini):
    async with Rig(procs, tmp_path, mini, time_scale=5.0, auto_resume_after_s=0.5, auto_resume_max=3) as r:
        job = small_job(r.store, tmp_path, mini, height_mm=3.0)
        await r.pc.start_job(job["id"])
        assert r.pc.codec == 2 and r.pc.status()["tile"]["uploads"] == 1
        await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev)
        boot0 = r.sim.control(op="status")["inkjet"]["boot_id"]
        res = r.sim.control(op="reboot")["result"]
        assert res["previous_boot_id"] == boot0 and res["boot_id"] != boot0
        # the host pauses, sees the reboot, re-uploads the tile and resumes by itself at last fired + 1
        await wait_state(r.pc, ("idle", "error"), 120)
        assert r.pc.state == "idle", r.pc.message
        assert r.store.get_job(job["id"])["state"] == "completed"
        kinds = [e["kind"] for e in reversed(r.store.events(job["id"], limit=1000))]
        assert "driver_reboot" in kinds and "auto_resume" in kinds, kinds
        reb = [e["message"] for e in r.store.events(job["id"], limit=1000) if e["kind"] == "driver_reboot"]
        assert any("the tile is uploaded again" in m for m in reb), reb
        assert r.pc.status()["tile"]["uploads"] == 2, r.pc.status()["tile"]
        # the driver's records before and after the reboot together: every line once, none twice
        st = assert_fired_exactly(r.sim, r.pc.info.first_line, r.pc.info.last_line, job_id=job["id"])
        boots = st["record"]["boots"]
        assert [b["boot_id"] for b in boots] == [boot0, res["boot_id"]], boots
        assert all(b["firings"] > 0 for b in boots), boots
        assert sum(b["firings"] for b in boots) == r.pc.info.total_lines, boots
        assert st["reboots"] == 1
        eq = r.identical()
        assert all(eq.values()), f"printed != sliced in revolutions {[n for n, v in eq.items() if not v]}"


# ---------------------------------------------------------------------------- a power cycle while paused
class SimAt(Sim):
    """``helixhost-sim`` on fixed ports (the machine's addresses), with extra options."""

    def __init__(self, procs, record, ports: tuple[int, int, int], time_scale: float = 5.0, extra=()):
        self.record, self.time_scale = Path(record), time_scale
        self.modbus_port, self.inkjet_port, self.control_port = ports
        self.proc = procs.start([PYTHON, "-m", "helixsim", "--modbus-port", str(ports[0]), "--inkjet-port",
                                 str(ports[1]), "--control-port", str(ports[2]), "--time-scale", str(time_scale),
                                 "--record", str(record), *extra], stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"helixhost-sim exited ({self.proc.wait()}) before it was ready")
        self.ready = json.loads(line)
        assert self.ready["ready"] is True


async def wait_for(pred, timeout: float, what):
    t_end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < t_end, f"{what()} after {timeout} s"
        await asyncio.sleep(0.05)


@pytest.mark.parametrize("encoder", ["absolute", "lost"])
async def test_power_cycle_while_paused_keeps_the_job(procs, tmp_path, mini, encoder):
    """Both devices SIGKILLed while the job is paused and started again on the same ports: the paused job
    survives; the controller reconnects, shakes hands, uploads the tile again and checks the drive against
    the journal. An absolute encoder (the position kept): it waits for the operator's resume, and the two
    drivers' records together fire every line once. The position lost (the drive starts at 0): the job is
    interrupted with the reason, never printed from a wrong place."""
    ports = (free_port(), free_port(), free_port())
    sim = SimAt(procs, tmp_path / "rec1", ports)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    pc = PrintController(sim.settings(tmp_path, auto_resume_after_s=0.5), store, mini, record_dir=tmp_path / "sliced")
    try:
        await pc.start()
        job = small_job(store, tmp_path, mini, height_mm=3.0)
        await pc.start_job(job["id"])
        assert pc.codec == 2
        first = pc.info.first_line
        await wait_line(pc, first + mini.lines_per_rev)
        last = await pc.pause()
        assert pc.state == "paused"
        before = assert_fired_prefix(sim, first, job_id=job["id"])       # the first driver's record, final
        assert before == last
        turns = sim.control(op="status")["drive"]["turns"]             # where the arm stands
        # the power cycle: both devices gone ...
        procs.stop(sim.proc, sig=signal.SIGKILL)
        await asyncio.sleep(1.5)
        assert pc.state == "paused" and store.get_job(job["id"])["state"] == "paused", pc.message
        # ... and back, on the same addresses
        extra = ("--drive-turns", repr(turns)) if encoder == "absolute" else ()
        sim2 = SimAt(procs, tmp_path / "rec2", ports, extra=extra)
        if encoder == "lost":
            await wait_for(lambda: pc.state == "error", 60, lambda: f"still {pc.state}: {pc.message}")
            j = store.get_job(job["id"])
            assert j["state"] == "interrupted", j
            assert "rebooted" in j["message"] and "the drive lost its position" in j["message"], j["message"]
            assert "home the machine" in j["message"], j["message"]
            assert store.journal_read(job["id"]) == last
            rec = assert_fired_prefix(sim2, first, may_be_empty=True)
            assert rec == first - 1                                      # nothing fired on the new driver
            return
        await wait_for(lambda: "shook hands again" in pc.message, 60, lambda: f"{pc.state}: {pc.message}")
        assert pc.state == "paused", pc.message
        assert "the tile was uploaded again" in pc.message and f"from line {last + 1}" in pc.message, pc.message
        assert pc.status()["tile"]["uploads"] == 2, pc.status()["tile"]
        assert sim2.control(op="status")["inkjet"]["tile"]["tile_state"] == "READY"
        assert [e["kind"] for e in store.events(job["id"], limit=1000)].count("driver_reboot") == 1
        await asyncio.sleep(1.5)                 # paused by the operator: no automatic resume
        assert pc.state == "paused" and store.get_job(job["id"])["state"] == "paused"
        await pc.resume()
        while True:
            await wait_state(pc, ("idle", "error", "paused"), 120)
            if pc.state != "paused":
                break
            assert "underrun" in pc.message, pc.message                  # a loaded machine: the record judges
            await pc.resume()
        assert pc.state == "idle", pc.message
        # the two drivers' records together: the first fired first..last, the second last+1..the end, once each
        assert_fired_exactly(sim2, last + 1, pc.info.last_line, job_id=job["id"])
    finally:
        await pc.close()
        store.close()
