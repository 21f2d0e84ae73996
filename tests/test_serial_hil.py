"""Real serial transports, hardware in the loop: the drive as Modbus RTU and the inkjet link over
pseudo-terminals of a ``helixhost-sim`` process (``--modbus-rtu-pty``, ``--inkjet-pty``).

Judged outside the host: Debian's ``mbpoll -m rtu`` reads the drive; the simulated RTU line times every
frame (inter-frame silence); the simulated driver's own record says what fired; termios of the pty says
what baud rate the host really set."""
from __future__ import annotations

import asyncio
import os
import re
import shutil
import subprocess
import termios

import pytest

from conftest import PYTHON, needs
from driver_record import assert_fired_exactly, wait_record_written
from helixhost.geometry.machine import Machine
from helixhost.host.printing import PrintController
from helixhost.host.store import JobStore
from helixhost.motion import DriveClient, cia402_state
from test_printer_hil import Sim, compare_records, small_job, wait_state

pytestmark = pytest.mark.timeout(180)


class SerialSim(Sim):
    """helixhost-sim with the drive on Modbus RTU over a paced pty line and the inkjet driver on a pty."""

    def __init__(self, procs, record, time_scale=10.0, rtu_baud=115200, extra=()):
        import json
        self.record = record
        self.time_scale = time_scale
        self.modbus_port, self.inkjet_port = None, None
        self.proc = procs.start([PYTHON, "-m", "helixsim", "--modbus-rtu-pty", "--rtu-baudrate", str(rtu_baud),
                                 "--inkjet-pty", "--control-port", "0",
                                 "--time-scale", str(time_scale), "--record", str(record), *extra],
                                stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"helixhost-sim exited ({self.proc.wait()}) before it was ready")
        self.ready = json.loads(line)
        assert self.ready["ready"] is True
        self.control_port = self.ready["control_port"]

    def settings_dict(self, data_dir, **print_kw):
        d = super().settings_dict(data_dir, **print_kw)
        d["drive"]["url"] = self.ready["drive_url"]
        return d


def test_ready_line_names_the_serial_devices(procs, tmp_path):
    sim = SerialSim(procs, tmp_path / "rec")
    m = re.fullmatch(r"rtu://(/dev/pts/\d+)\?baudrate=115200", sim.ready["drive_url"])
    assert m, sim.ready["drive_url"]
    assert re.fullmatch(r"/dev/pts/\d+", sim.ready["inkjet_url"])
    assert os.path.exists(m.group(1)) and os.path.exists(sim.ready["inkjet_url"])
    assert sim.ready["modbus_port"] is None


def test_sim_refuses_both_drive_links(procs):
    p = procs.start([PYTHON, "-m", "helixsim", "--modbus-port", "0", "--modbus-rtu-pty"],
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 2 and "exclude each other" in err


@needs(None if shutil.which("mbpoll") else "mbpoll is not installed (Debian: apt-get install mbpoll)")
async def test_mbpoll_rtu_reads_statusword_and_position(procs, tmp_path):
    sim = SerialSim(procs, tmp_path / "rec")
    path = sim.ready["drive_url"][len("rtu://"):].split("?")[0]
    from helixhost.motion.maps import DriveMap
    m = DriveMap.load("generic-cia402")
    sw, pos = m.registers["statusword"], m.registers["position_actual"]

    async def mbpoll(ref, table, *extra):
        args = ["mbpoll", "-m", "rtu", "-b", "115200", "-P", "none", "-a", "1", "-r", str(ref), "-t", table,
                "-1", *extra, path]
        p = await asyncio.create_subprocess_exec(*args, stdout=asyncio.subprocess.PIPE,
                                                 stderr=asyncio.subprocess.PIPE)
        out, err = await asyncio.wait_for(p.communicate(), 20)
        assert p.returncode == 0, f"{args}: rc {p.returncode}: {out.decode()} {err.decode()}"
        return {int(a): int(b) for a, b in re.findall(r"^\[(\d+)\]:\s+(-?\d+)", out.decode(), re.M)}

    v = await mbpoll(sw.address + 1, "4" if sw.table == "holding" else "3")
    assert cia402_state(v[sw.address + 1]) == "switch on disabled"
    tp = ("4" if pos.table == "holding" else "3") + ":int"
    v = await mbpoll(pos.address + 1, tp, *(["-B"] if m.word_order == "big" else []))
    st = sim.control(op="status")
    assert v[pos.address + 1] == 0                       # the simulated drive starts at 0 turns
    # the line saw both requests and both replies, each frame >= 3.5 characters of silence after the last
    rtu = st["rtu"]
    assert rtu["frames"]["to_drive"] >= 2 and rtu["frames"]["to_host"] >= 2
    assert rtu["min_gap_chars"] >= 3.5, rtu


async def test_drive_client_over_rtu_counts_and_survives_line_faults(procs, tmp_path):
    """CRC errors, a silent slave and a timing gap, each fewer in a row than the link-loss threshold
    (max_failed_polls): every one is seen as a failed poll, retried by the next poll, and the link stays up."""
    sim = SerialSim(procs, tmp_path / "rec")
    c = DriveClient(sim.ready["drive_url"], "generic-cia402", poll_hz=50, timeout_s=0.1, max_failed_polls=3,
                    auto_reconnect=True)
    await c.connect()
    try:
        assert c.state.state == "switch on disabled"
        events = []
        c.add_listener(events.append)
        for fault, kw in (("crc_error", {"count": 2}), ("silent", {"count": 2}), ("gap", {"count": 1, "gap_s": 0.15})):
            failed0 = c.status()["failed_polls"]
            before = sim.control(op="status")["rtu"]["injected"][fault]
            assert sim.control(op="inject", target="rtu", fault=fault, **kw)["ok"]
            await asyncio.sleep(1.0)
            after = sim.control(op="status")["rtu"]["injected"][fault]
            assert after - before == kw["count"], (fault, before, after)
            failed = c.status()["failed_polls"] - failed0
            assert failed >= kw["count"], (fault, failed)          # each one seen, none hidden
            s = await c.next_sample(2.0)
            assert s.connected and not s.fault and c.connected, fault
        assert not [e for e in events if e.get("type") == "link_lost"], events
        # past the threshold: a slave silent for more polls in a row than max_failed_polls is a lost link
        assert sim.control(op="inject", target="rtu", fault="silent", count=6)["ok"]
        for _ in range(100):
            if [e for e in events if e.get("type") == "link_lost"]:
                break
            await asyncio.sleep(0.05)
        lost = [e for e in events if e.get("type") == "link_lost"]
        assert lost and "3 failed polls" in lost[0]["message"], events
        await c.wait_for(lambda s: s.connected, 10.0, "reconnected")   # and it comes back by itself
        assert c.status()["reconnects"] >= 1
    finally:
        await c.close()


async def test_whole_print_over_rtu_and_inkjet_pty(procs, tmp_path):
    """A whole helix-mini print with both links on serial devices; the pty carries the baud rate the host set."""
    mini = Machine.load("helix-mini")
    sim = SerialSim(procs, tmp_path / "rec", time_scale=10.0)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    cfg = sim.settings_dict(tmp_path, codec="auto")
    cfg["inkjet"]["baudrate"] = 1_000_000
    from helixhost.host.settings import Settings
    settings = Settings.from_dict(cfg, source="<test>", base_dir=tmp_path)
    pc = PrintController(settings, store, mini, record_dir=tmp_path / "rec")
    # the test's model sliced before the controller connects: on the loop, after it, it starved the drive's polls
    job = small_job(store, tmp_path, mini)
    await pc.start()
    try:
        await pc.start_job(job["id"])
        # while it prints: the inkjet pty is set to the configured speed (termios, not ignored)
        fd = os.open(sim.ready["inkjet_url"], os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            await asyncio.sleep(1.0)
            attrs = termios.tcgetattr(fd)
        finally:
            os.close(fd)
        assert attrs[4] == attrs[5] == termios.B1000000, attrs[4:6]
        await wait_state(pc, ("idle", "error"), 120)
        assert pc.state == "idle", pc.message
        rep = pc.last_report
        assert store.get_job(job["id"])["state"] == "completed"
        assert rep["underruns"] == 0 and rep["lines_fired"] == rep["lines_total"] > 0
        assert_fired_exactly(sim, pc.info.first_line, pc.info.last_line, job_id=job["id"])
        wait_record_written(sim)
        eq = compare_records(tmp_path / "rec", range(pc.info.revolutions.start, pc.info.revolutions.stop))
        assert all(eq.values()), f"printed != sliced for revolutions {[n for n, v in eq.items() if not v]}"
        rtu = sim.control(op="status")["rtu"]
        assert rtu["frames"]["to_drive"] > 50 and rtu["min_gap_chars"] >= 3.5, rtu
    finally:
        await pc.close()
        store.close()
