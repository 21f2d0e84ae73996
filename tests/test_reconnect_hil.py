"""Hardware in the loop: the daemon's engine connects by itself when the machine appears after it, and
again after the machine is power-cycled while idle (the simulator SIGKILLed by its pid and started again
on the same ports); then a job prints exactly once, judged by the simulated driver's own record."""
from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import time

import pytest

from conftest import PYTHON, free_port
from driver_record import assert_fired_exactly
from helixhost.geometry.machine import Machine
from helixhost.host.daemon import Engine
from helixhost.host.printing.keeper import Backoff
from helixhost.host.settings import Settings
from helixhost.host.store import JobStore
from test_printer_hil import Sim, small_job

pytestmark = pytest.mark.timeout(240)


class SimOn(Sim):
    """``helixhost-sim`` on ports chosen beforehand (the machine's fixed addresses)."""

    def __init__(self, procs, record, ports: tuple[int, int, int], time_scale: float = 5.0):
        self.record, self.time_scale = record, time_scale
        self.modbus_port, self.inkjet_port, self.control_port = ports
        self.proc = procs.start([PYTHON, "-m", "helixsim", "--modbus-port", str(self.modbus_port),
                                 "--inkjet-port", str(self.inkjet_port), "--control-port", str(self.control_port),
                                 "--time-scale", str(time_scale), "--record", str(record)],
                                stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"helixhost-sim exited ({self.proc.wait()}) before it was ready")
        self.ready = json.loads(line)
        assert self.ready["ready"] is True


async def wait_for(pred, timeout: float, what):
    t_end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError(f"{what()} after {timeout} s")
        await asyncio.sleep(0.05)


def test_backoff_doubles_to_its_bound_and_resets():
    b = Backoff(0.5, 10.0)
    assert [b.next() for _ in range(7)] == [0.5, 1.0, 2.0, 4.0, 8.0, 10.0, 10.0]
    b.reset()
    assert b.next() == 0.5
    with pytest.raises(ValueError, match="first_s"):
        Backoff(0.0, 10.0)


async def test_connects_when_the_machine_appears_and_after_a_power_cycle(procs, tmp_path):
    ports = (free_port(), free_port(), free_port())
    settings = Settings.from_dict(
        {"server": {"port": 0, "data_dir": str(tmp_path), "log_file": ""}, "machine": {"profile": "helix-mini"},
         "inkjet": {"url": f"socket://127.0.0.1:{ports[1]}"},
         "drive": {"url": f"tcp://127.0.0.1:{ports[0]}", "map": "generic-cia402", "poll_hz": 50},
         "print": {"lookahead_revs": 3, "workers": 2, "sync_tolerance_lines": 8, "prefill_lines": 2000,
                   "accel_rps2": 2.0, "speed_margin": 0.8, "codec": 1}},
        source="<test>", base_dir=tmp_path)
    mini = Machine.load("helix-mini")
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    engine = Engine(settings, store, mini)
    try:
        # the PC booted first: nobody listens; the engine is up and says it keeps trying
        await engine.start()
        pc = await engine.get(1.0)
        await wait_for(lambda: pc.keeper.attempts >= 2, 10, lambda: f"attempts {pc.status()['connection']}")
        st = pc.status()
        assert st["state"] == "disconnected", st
        assert "cannot connect to the machine" in st["message"] and "retrying in" in st["message"], st["message"]
        assert st["connection"]["connected"] is False and st["connection"]["retry_in_s"] is not None

        # the machine is powered: the engine connects by itself, no reset
        sim = SimOn(procs, tmp_path / "rec1", ports)
        await wait_for(lambda: pc.state == "idle", 20, lambda: f"still {pc.state}: {pc.message}")
        assert pc.message.startswith("connected to the machine after "), pc.message
        assert pc.status()["connection"]["connected"] is True and pc.keeper.connects == 1

        # power cycle while idle: the driver and the drive vanish, then come back as new devices
        procs.stop(sim.proc, sig=signal.SIGKILL)
        await wait_for(lambda: pc.state == "disconnected", 15, lambda: f"still {pc.state}: {pc.message}")
        assert "lost the machine while idle" in pc.message or "cannot connect" in pc.message, pc.message
        await asyncio.sleep(1.0)
        sim2 = SimOn(procs, tmp_path / "rec2", ports)
        await wait_for(lambda: pc.state == "idle", 25, lambda: f"still {pc.state}: {pc.message}")
        assert pc.message.startswith("reconnected to the machine"), pc.message
        assert pc.keeper.reconnects == 1 and pc.status()["connection"]["reconnects"] == 1

        # and it prints on the new driver, every line exactly once by that driver's own record
        job = small_job(store, tmp_path, mini)
        await pc.start_job(job["id"])
        resumes = 0
        while True:
            await wait_for(lambda: pc.state in ("idle", "error", "paused"), 120,
                           lambda: f"still {pc.state}: {pc.message}")
            if pc.state != "paused":
                break
            # a starved 2-core machine can underrun; the engine pauses by itself: resume, the record judges
            assert "underrun" in pc.message and resumes < 3, pc.message
            resumes += 1
            await pc.resume()
        assert pc.state == "idle", pc.message
        assert store.get_job(job["id"])["state"] == "completed"
        assert_fired_exactly(sim2, pc.info.first_line, pc.info.last_line, job_id=job["id"])
    finally:
        await engine.close()
        store.close()
