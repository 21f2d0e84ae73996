"""Modbus RTU line faults against the host's DriveClient (hardware in the loop: ``helixhost-sim
--modbus-rtu-pty``, a paced RS-485 line model between two ptys).

RTU carries no transaction id: a reply that comes after the host's response timeout must not be taken as
the answer to the host's next request (``late_reply``: the line model delivers it late, before anything sent
since). Judged by values the test wrote to the drive itself and reads back, and by the line's own count of
injected faults."""
from __future__ import annotations

import asyncio
import json
import subprocess

import pytest

from conftest import PYTHON
from helixhost.motion import DriveClient
from helixhost.motion.errors import DriveCommError

pytestmark = pytest.mark.timeout(120)


class RtuSim:
    """helixhost-sim with only the drive, on Modbus RTU over the paced pty line."""

    def __init__(self, procs, baud=115200, extra=()):
        self.proc = procs.start([PYTHON, "-m", "helixsim", "--modbus-rtu-pty", "--rtu-baudrate", str(baud),
                                 "--control-port", "0", *extra],
                                stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"helixhost-sim exited ({self.proc.wait()}) before it was ready")
        self.ready = json.loads(line)
        self.url = self.ready["drive_url"]
        self.control_port = self.ready["control_port"]

    def control(self, **op) -> dict:
        from test_printer_hil import Sim
        return Sim.control(self, **op)

    def injected(self, fault: str) -> int:
        return self.control(op="status")["rtu"]["injected"][fault]


async def _read_once(c, name):
    """One read request, no retry (as the status poll sends them)."""
    r = c.map.registers[name]
    return c.map.decode(r, await c._raw_read(r.table, r.address, r.words, [r], retries=0))


async def _client(sim, **kw):
    c = DriveClient(sim.url, "generic-cia402", poll_hz=0.1, timeout_s=0.1, auto_reconnect=False, **kw)
    await c.connect()
    # distinct values the test knows, in registers of the same size as the statusword (u16)
    await c._write_raw("profile_acceleration", 0x1234)
    await c._write_raw("profile_deceleration", 0x0567)
    assert await c._read_reg("profile_acceleration") == 0x1234
    assert await c._read_reg("profile_deceleration") == 0x0567
    return c


async def test_a_late_reply_is_not_taken_for_the_next_request(procs):
    sim = await asyncio.to_thread(RtuSim, procs)   # its start-up waits on a pipe: not on the loop
    c = await _client(sim)
    try:
        for _ in range(3):
            assert sim.control(op="inject", target="rtu", fault="late_reply", count=1, delay_s=0.16)["ok"]
            with pytest.raises(DriveCommError, match="no answer"):
                await _read_once(c, "profile_acceleration")        # its reply comes 0.16 s late
            # the very next request: without a settle it is queued behind the late reply and gets 0x1234
            assert await c._read_reg("profile_deceleration") == 0x0567
        assert sim.injected("late_reply") == 3 and c.status()["rtu_settles"] >= 3
        # a command read (retried on rtu): the late reply is settled away, the retry answers it
        assert sim.control(op="inject", target="rtu", fault="late_reply", count=1, delay_s=0.16)["ok"]
        assert await c._read_reg("profile_acceleration") == 0x1234 and c.status()["rtu_retries"] == 1
        assert await c._read_reg("profile_deceleration") == 0x0567
        st = await c.read_status()
        assert st.state == "switch on disabled" and st.turns == 0.0
    finally:
        await c.close()


async def test_reconnect_flushes_a_reply_from_before_it(procs):
    """A two-register reply (the position) that comes after the host gave up and reconnected must not answer
    the reconnect's statusword read (one register): without the settle reconnect() fails on a reply of the
    wrong size, or takes a wrong statusword."""
    sim = await asyncio.to_thread(RtuSim, procs)
    c = await _client(sim)
    events = []
    c.add_listener(events.append)
    try:
        for _ in range(2):
            assert sim.control(op="inject", target="rtu", fault="late_reply", count=1, delay_s=0.16)["ok"]
            with pytest.raises(DriveCommError, match="no answer"):
                await _read_once(c, "position_actual")
            await c.reconnect()
            assert c.connected and c.state.state == "switch on disabled"
            assert await c._read_reg("profile_deceleration") == 0x0567
            assert await c._read_reg("statusword") == c.state.statusword
        assert sim.injected("late_reply") == 2 and c.reconnects == 2
        assert not [e for e in events if e["type"] in ("drive_fault", "fault_cleared")], events
    finally:
        await c.close()


async def test_a_new_client_is_not_answered_by_the_last_ones_reply(procs):
    """A client that closed with a request in flight (a daemon stopped mid-poll, a test's client closed):
    its reply, two registers, comes after a new client opened the line. The new client's connect (one
    register, the statusword) must not take it: on CI it did, "asked for 1 registers at 24641, got 2"."""
    sim = await asyncio.to_thread(RtuSim, procs)
    a = await _client(sim)
    try:
        assert sim.control(op="inject", target="rtu", fault="late_reply", count=1, delay_s=0.3)["ok"]
        with pytest.raises(DriveCommError, match="no answer"):
            await _read_once(a, "position_actual")           # its reply is still on its way
    finally:
        await a.close()
    b = DriveClient(sim.url, "generic-cia402", poll_hz=0.1, timeout_s=0.1, auto_reconnect=False)
    await b.connect()                                        # the reply lands during this connect's settle
    try:
        assert b.state.state == "switch on disabled" and b.status()["rtu_settles"] >= 1
        assert await b._read_reg("profile_deceleration") == 0x0567     # written by the first client
        assert sim.injected("late_reply") == 1
    finally:
        await b.close()


# ------------------------------------------------------------------ whole prints over RTU with line faults
def _rtu_print_rig(procs, tmp_path, time_scale=5.0, **print_kw):
    from test_serial_hil import SerialSim
    from helixhost.geometry.machine import Machine
    from helixhost.host.printing import PrintController
    from helixhost.host.settings import Settings
    from helixhost.host.store import JobStore
    mini = Machine.load("helix-mini")
    sim = SerialSim(procs, tmp_path / "rec", time_scale=time_scale)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    cfg = sim.settings_dict(tmp_path, codec="auto")
    cfg["inkjet"]["baudrate"] = 1_000_000
    cfg.setdefault("print", {}).update(print_kw)
    pc = PrintController(Settings.from_dict(cfg, source="<test>", base_dir=tmp_path), store, mini,
                         record_dir=tmp_path / "rec")
    return mini, sim, store, pc


async def test_rtu_faults_below_the_threshold_are_retried_and_the_print_is_exact(procs, tmp_path):
    """A CRC error, a silent slave and a timing gap, each alone (fewer in a row than max_failed_polls):
    each is counted, retried (by the next poll, or the command's retry), and the print fires every line once.
    Time scale 2: each fault holds the drive's answers up for a response timeout and a settle (~1 s), which the
    speed governor must ride out; at 5x the arm outruns the link while it cannot be slowed."""
    import asyncio
    from driver_record import assert_fired_exactly
    from test_printer_hil import small_job, wait_line, wait_state
    mini, sim, store, pc = _rtu_print_rig(procs, tmp_path, time_scale=2.0)
    # the test's model sliced before the controller connects: on the loop, after it, it starved the drive's polls
    job = small_job(store, tmp_path, mini, height_mm=6.0)
    await pc.start()
    try:
        await pc.start_job(job["id"])
        await wait_line(pc, pc.info.first_line + mini.lines_per_rev // 2, 60)
        failed0 = pc.drive.status()["failed_polls"]
        for fault in ("crc_error", "silent", "gap"):
            before = RtuSim.injected(sim, fault)
            kw = {"gap_s": 0.55} if fault == "gap" else {}    # past the 0.5 s response timeout, inside its settle
            assert sim.control(op="inject", target="rtu", fault=fault, count=1, **kw)["ok"]
            t_end = asyncio.get_running_loop().time() + 10
            while RtuSim.injected(sim, fault) == before:
                assert asyncio.get_running_loop().time() < t_end, f"{fault} never hit a frame"
                await asyncio.sleep(0.05)
            await asyncio.sleep(1.0)                           # let the line settle before the next one
            assert pc.state == "printing", (fault, pc.state, pc.message)
        ds = pc.drive.status()
        assert ds["failed_polls"] - failed0 + ds["rtu_retries"] >= 3, ds          # each fault seen, none hidden
        assert ds["reconnects"] == 0 and ds["connected"], ds                     # never past the threshold
        await wait_state(pc, ("idle", "error", "paused"), 120)
        assert pc.state == "idle", pc.message
        assert store.get_job(job["id"])["state"] == "completed"
        assert pc.last_report["underruns"] == 0
        assert_fired_exactly(sim, pc.info.first_line, pc.info.last_line, job_id=job["id"])
    finally:
        await pc.close()
        store.close()


@pytest.mark.timeout(240)        # a whole RTU print and a silence (a hang guard: 120 s ran out at load 30)
@pytest.mark.parametrize("order", ["drive_lost_first", "underrun_first"])
async def test_a_silent_rtu_slave_past_the_threshold_stops_the_print_safely(procs, tmp_path, order):
    """The drive stops answering for many frames (more in a row than max_failed_polls): the print stops, the
    job paused (the part is not ruined: a drive event pauses, issue 12) with a reason naming the lost drive link
    and the RTU line's counts; the driver stops firing (a prefix, each line once) and the arm comes to a
    standstill (the simulated drive's own status). Automatic resume is off here, so the stop is what is seen.

    Two things race here: the drive's link called lost (failed polls) and the driver's underrun (the host
    cannot stream ahead of an arm it cannot see). Both orderings are forced (issue 20), at the controller:
    ``drive_lost_first`` holds the link's underrun events back from the controller until the drive has been
    called lost (the drive's own threshold, unchanged; an underrun then, while pausing, is the reason shown,
    with the drive's silence in it); ``underrun_first`` never calls the drive lost
    (thresholds out of reach), so the underrun stops the print and its reason must still say that the drive
    was silent (e182c96)."""
    import asyncio
    from driver_record import assert_fired_prefix
    from test_printer_hil import small_job, wait_line, wait_state
    mini, sim, store, pc = _rtu_print_rig(procs, tmp_path, auto_resume_max=0)
    # the test's model sliced before the controller connects: on the loop, after it, it starved the drive's polls
    # (6 mm: more than the driver's buffer and the pipeline's lookahead hold when the silence starts)
    job = small_job(store, tmp_path, mini, height_mm=6.0)
    await pc.start()
    drive_lost = asyncio.Event()
    seen: list = []              # what reached the controller, in order: "drive_lost", "underrun"

    def on_drive(ev):            # registered after the controller's own listener: it heard it already
        if ev.get("type") == "link_lost" and not drive_lost.is_set():
            seen.append("drive_lost")
            drive_lost.set()
    pc.drive.add_listener(on_drive)
    held: list = []
    if order == "underrun_first":
        pc.drive.max_failed_polls, pc.drive.link_timeout_s = 10 ** 6, 1e6
    else:
        ctl = pc._on_link_event
        i = pc.link._listeners.index(ctl)

        def relay(ev, _ctl=ctl):
            if ev.get("type") == "underrun":
                if not drive_lost.is_set():
                    held.append(ev)
                    return None
                seen.append("underrun")
            return _ctl(ev)
        pc.link._listeners[i] = relay
    try:
        await pc.start_job(job["id"])
        await wait_line(pc, pc.info.first_line + mini.lines_per_rev // 2, 60)
        if order == "underrun_first":
            # forced: the host streams nothing more while the drive is silent (a host that cannot keep up with
            # an arm it cannot slow), so the driver underruns inside the silence. Left to timing, the print
            # could outlast the silence on the driver's buffer and complete (loaded CI, 2 busy processes)
            from helixhost.host.printing.base import block_range
            orig_send, held = pc.link.send_block, []

            async def send_block(block):
                held.append(block_range(block)[0])
                await asyncio.Event().wait()             # until the stop cancels the sender
            pc.link.send_block = send_block
        assert sim.control(op="inject", target="rtu", fault="silent", count=40)["ok"]
        if order == "drive_lost_first":
            try:
                await asyncio.wait_for(drive_lost.wait(), 30)
            except asyncio.TimeoutError:
                raise AssertionError(f"the silent drive was not called lost within 30 s (its threshold: "
                                     f"{pc.drive.max_failed_polls} failed polls); drive {pc.drive.status()}; "
                                     f"underruns held back: {len(held)}") from None
            for ev in held:
                relay(ev)
        await wait_state(pc, ("error", "idle", "paused"), 30)
        assert pc.state == "paused", pc.message
        if order == "underrun_first":
            assert held, "the sender had sent the whole job before the silence: nothing was held"
        j = store.get_job(job["id"])
        assert j["state"] == "paused", j
        for text in (j["message"], pc.message):
            # the watchdog's link_lost ("N failed polls ...; RTU line: counts") or, when a command hit the silence
            # first, that command's own error ("3 attempts; on RTU: no reply ..."): both name the line and count
            # or the drive's own Modbus watchdog (fault 0x8130: no valid request for its 1 s), which a real drive on
            # a silent line trips too when the line stays silent past it before the host's count is reached
            watchdog = "0x8130" in text and "drive" in text
            assert watchdog or ("drive" in text and (("failed polls" in text and "RTU line" in text)
                                                     or ("attempts; on RTU" in text))), text
            if order == "underrun_first" and not watchdog:
                assert "underrun" in text and "had not answered" in text, text
        if order == "drive_lost_first":
            # the drive was called lost (by its own threshold) before any underrun reached the controller; an
            # underrun after it, while pausing, may still be the reason shown: it then names the silent drive too
            assert seen and seen[0] == "drive_lost", seen
        # safe: the driver fires nothing more (its own record: a prefix, each line once) ...
        last = assert_fired_prefix(sim, pc.info.first_line, job_id=job["id"])
        assert last < pc.info.last_line
        ink = sim.control(op="status")["inkjet"]
        assert ink["state"] in ("ABORTED", "HOST_LOST", "UNDERRUN", "IDLE"), ink["state"]
        # ... and the arm stands still (the drive's comm watchdog or the host's quick stop once the line is back)
        t_end = asyncio.get_running_loop().time() + 20
        while abs(sim.control(op="status")["drive"]["velocity_rps"]) > 1e-3:
            assert asyncio.get_running_loop().time() < t_end, sim.control(op="status")["drive"]
            await asyncio.sleep(0.1)
        await asyncio.sleep(0.5)
        assert assert_fired_prefix(sim, pc.info.first_line, job_id=job["id"]) == last   # nothing fired since
    finally:
        await pc.close()
        store.close()


async def test_a_poll_rate_the_line_cannot_carry_is_clamped_with_a_warning(procs, caplog):
    """poll_hz 50 at 19200 baud (three requests a poll on the generic map): the client says at connect that it
    does not fit, and polls at the rate that does; the line's own frame count says what it really sent."""
    import asyncio
    import logging
    import time
    sim = await asyncio.to_thread(RtuSim, procs, baud=19200)
    caplog.set_level(logging.WARNING, logger="helixhost.motion")
    c = DriveClient(sim.url, "generic-cia402", poll_hz=50, timeout_s=0.5)
    await c.connect()
    try:
        fit = c.status()["poll_fit"]
        assert fit["clamped"] and fit["requests_per_poll"] == 3 and fit["polling_hz"] < 50, fit
        assert any("19200 baud" in r.getMessage() and "polling at" in r.getMessage() for r in caplog.records)
        f0, t0 = sim.control(op="status")["rtu"]["frames"]["to_drive"], time.monotonic()
        await asyncio.sleep(3.0)
        f1, t1 = sim.control(op="status")["rtu"]["frames"]["to_drive"], time.monotonic()
        polls_per_s = (f1 - f0) / 3 / (t1 - t0)
        assert polls_per_s <= fit["polling_hz"] * 1.1, (polls_per_s, fit)     # the clamp holds on the wire
        assert c.poll_hz == 50                                                # the setting itself is kept
    finally:
        await c.close()
    c = DriveClient(sim.url, "generic-cia402", poll_hz=10, timeout_s=0.5)
    await c.connect()
    try:
        assert c.status()["poll_fit"]["clamped"] is False
    finally:
        await c.close()


_NO_IMPORT_ON_LOOP = r'''
import asyncio, json, sys, threading
from helixhost.motion import DriveClient
seen, loop_tid = [], []
def hook(event, args):
    if event == "import" and loop_tid and threading.get_ident() == loop_tid[0]:
        seen.append(args[0])
sys.addaudithook(hook)
async def main():
    c = DriveClient(sys.argv[1], "generic-cia402", poll_hz=20, auto_reconnect=False)
    await asyncio.to_thread(int)    # the loop's thread pool, which a daemon has started long before a connect
    loop_tid.append(threading.get_ident())
    await c.connect()
    await c.next_sample()
    await c.reconnect()
    await c.next_sample()
    await c.close()
    print(json.dumps({"imports": seen, "polls": c.polls}))
asyncio.run(main())
'''


def test_the_drive_client_imports_nothing_on_its_event_loop(procs):
    """The first connect imported pymodbus on the loop: on a busy PC that held the daemon's loop for 3 to 6 s
    (the loop watch caught ``DriveClient._make_client``). Judged by the interpreter's own import audit events
    raised on the loop's thread, in a fresh process (pymodbus not yet imported), over the RTU pty line."""
    sim = RtuSim(procs)
    out = subprocess.run([PYTHON, "-c", _NO_IMPORT_ON_LOOP, sim.url], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["polls"] >= 2
    assert got["imports"] == [], f"modules imported on the event loop: {got['imports']}"
