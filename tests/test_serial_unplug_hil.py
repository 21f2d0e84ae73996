"""The inkjet driver's serial device unplugged and plugged back in mid-print (hardware in the loop).

``helixhost-sim --inkjet-pty --inkjet-link PATH``: the control op ``unplug`` closes the pty pair (the slave
vanishes from /dev/pts, the host's fd gives EIO) and opens a new one after T seconds, keeping the
driver's state; PATH is a symlink to the current slave, as udev keeps ``/dev/serial/by-id/...``.

Judged outside the host: /dev/pts and a raw os.open say whether the device is there; the simulator's
control port says where the cable is; the simulated driver's own record says what fired, each line once
(tests/driver_record.py)."""
from __future__ import annotations

import asyncio
import json
import os
import subprocess
import time

import pytest

from conftest import PYTHON
from driver_record import assert_fired_exactly, wait_record_written
from helixhost.geometry.machine import Machine
from helixhost.host.printing import PrintController
from helixhost.host.settings import Settings
from helixhost.host.store import JobStore
from test_printer_hil import Sim, compare_records, small_job, wait_line, wait_state

pytestmark = pytest.mark.timeout(240)


class PtySim(Sim):
    """helixhost-sim with the drive on Modbus TCP and the inkjet driver on a pty behind a stable link."""

    def __init__(self, procs, record, link, time_scale=5.0, extra=()):
        self.record = record
        self.time_scale = time_scale
        self.link = str(link)
        self.inkjet_port = None
        self.proc = procs.start([PYTHON, "-m", "helixsim", "--modbus-port", "0",
                                 "--inkjet-pty", "--inkjet-link", self.link, "--control-port", "0",
                                 "--time-scale", str(time_scale), "--record", str(record), *extra],
                                stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"helixhost-sim exited ({self.proc.wait()}) before it was ready")
        self.ready = json.loads(line)
        assert self.ready["ready"] is True
        self.modbus_port, self.control_port = self.ready["modbus_port"], self.ready["control_port"]

    def settings_dict(self, data_dir, **print_kw):
        d = super().settings_dict(data_dir, **print_kw)
        d["inkjet"]["url"] = self.link         # the stable name, as /dev/serial/by-id/... on a real machine
        return d


def _eio(path: str) -> str:
    """What a raw open of ``path`` says: "ok", or the errno name."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as e:
        return os.strerror(e.errno)
    os.close(fd)
    return "ok"


def test_unplug_closes_the_device_keeps_the_driver_and_moves_the_link(procs, tmp_path):
    link = tmp_path / "ttyINKJET"
    sim = PtySim(procs, tmp_path / "rec", link)
    first = sim.ready["inkjet_url"]
    assert sim.ready["inkjet_link"] == str(link) and os.readlink(link) == first
    # a host that holds the device open sees EIO once the cable is out
    fd = os.open(str(link), os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        before = sim.control(op="status")
        ans = sim.control(op="unplug", seconds=1.0, new_path=True)
        assert ans["ok"] and ans["result"]["old_path"] == first, ans
        try:                                                           # hung up: EOF or EIO on reads,
            got = os.read(fd, 1)
        except OSError as e:
            got = e.errno
        assert got in (b"", 5), got
        with pytest.raises(OSError) as ei:                             # and EIO on writes
            os.write(fd, b"\x00")
        assert ei.value.errno == 5
        st = sim.control(op="status")
        assert st["inkjet_cable"]["unplugged"] is True and not os.path.lexists(link)   # udev removed the link
        assert st["inkjet"]["connected"] is False
    finally:
        os.close(fd)
    t_end = time.monotonic() + 10
    while sim.control(op="status")["inkjet_cable"]["unplugged"]:
        assert time.monotonic() < t_end, "the cable did not come back"
        time.sleep(0.05)
    st = sim.control(op="status")
    new = st["inkjet_cable"]["path"]
    assert new != first and os.readlink(link) == new and _eio(new) == "ok", st["inkjet_cable"]
    # the board kept its power: same expected seq, tile and record, one connection more
    for k in ("expected_seq", "tile", "record", "state", "last_fired"):
        assert st["inkjet"][k] == before["inkjet"][k], k
    assert st["inkjet"]["connections"] == before["inkjet"]["connections"] + 1
    # bad requests are refused, naming the problem, and the simulator goes on
    for bad, word in (({"seconds": -1}, "0..600"), ({"new_path": "yes"}, "true or false"),
                      ({"bogus": 1}, "bogus")):
        ans = sim.control(op="unplug", **bad)
        assert ans["ok"] is False and word in ans["error"], ans
    ans = sim.control(op="unplug", seconds=0.2, wait=True)
    assert ans["ok"] and ans["result"]["path"] == os.readlink(link), ans
    assert sim.control(op="status")["ok"]


async def test_unplug_mid_print_pauses_reopens_and_resumes_exactly(procs, tmp_path):
    """The device vanishes mid-print for 1.5 s and comes back at a new /dev/pts number: the job pauses with a
    reason naming the device and what to do, the link reopens the configured name with backoff and says HELLO
    again, and the resumed job fires every line exactly once (the driver's own record)."""
    mini = Machine.load("helix-mini")
    link = tmp_path / "ttyINKJET"
    sim = PtySim(procs, tmp_path / "rec", link, time_scale=5.0)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    cfg = sim.settings_dict(tmp_path, codec="auto")
    cfg["inkjet"]["baudrate"] = 1_000_000
    settings = Settings.from_dict(cfg, source="<test>", base_dir=tmp_path)
    pc = PrintController(settings, store, mini, record_dir=tmp_path / "rec")
    await pc.start()
    events = []
    pc.link.add_listener(events.append)
    try:
        job = small_job(store, tmp_path, mini, height_mm=3.0)
        await pc.start_job(job["id"])
        await wait_line(pc, pc.info.first_line + mini.lines_per_rev, 60)
        old = os.readlink(link)
        ans = sim.control(op="unplug", seconds=1.5, new_path=True)
        assert ans["ok"], ans
        await wait_state(pc, ("paused", "error", "idle"), 30)
        assert pc.state == "paused", pc.message
        j = store.get_job(job["id"])
        assert j["state"] == "paused"
        for text in (pc.message, j["message"]):
            assert str(link) in text and "reconnect" in text and "resume" in text, text
        assert any(e["type"] == "port_error" and str(link) in e["message"] for e in events), events
        # the link comes back by itself on the new device behind the same name and shakes hands again
        t_end = time.monotonic() + 30
        while not (pc.link.connected and pc.link.stats["rehellos"] >= 1 and pc.link.port_problem is None):
            assert time.monotonic() < t_end, f"the link did not come back: {pc.link.stats}"
            await asyncio.sleep(0.05)
        assert os.readlink(link) != old
        back = [e for e in events if e["type"] == "reconnected"]
        assert back and back[-1]["same_driver"] is True and "HELLO" in back[-1]["message"], back
        assert pc.link.stats["reopen_attempts"] >= 1           # the device was gone for a while: retried
        await asyncio.sleep(0.3)
        await pc.resume()
        await wait_state(pc, ("idle", "error"), 120)
        assert pc.state == "idle", pc.message
        assert store.get_job(job["id"])["state"] == "completed"
        assert_fired_exactly(sim, pc.info.first_line, pc.info.last_line, job_id=job["id"])
        wait_record_written(sim)
        eq = compare_records(tmp_path / "rec", range(pc.info.revolutions.start, pc.info.revolutions.stop))
        assert all(eq.values()), f"printed != sliced for revolutions {[n for n, v in eq.items() if not v]}"
        cable = sim.control(op="status")["inkjet_cable"]
        assert cable["unplugs"] == 1 and cable["replugs"] == 1 and cable["path"] == os.readlink(link)
    finally:
        await pc.close()
        store.close()
