"""Modbus RTU line faults against the host's DriveClient (hardware in the loop: ``helixhost-sim
--modbus-rtu-pty``, a paced RS-485 line model between two ptys).

RTU carries no transaction id: a reply that comes after the host's response timeout must not be taken as
the answer to the host's next request (``late_reply``: the line model delivers it late, before anything sent
since). Judged by values the test wrote to the drive itself and reads back, and by the line's own count of
injected faults."""
from __future__ import annotations

import json
import subprocess

import pytest

from conftest import PYTHON, free_port
from helixhost.motion import DriveClient
from helixhost.motion.errors import DriveCommError

pytestmark = pytest.mark.timeout(120)


class RtuSim:
    """helixhost-sim with only the drive, on Modbus RTU over the paced pty line."""

    def __init__(self, procs, baud=115200, extra=()):
        self.control_port = free_port()
        self.proc = procs.start([PYTHON, "-m", "helixsim", "--modbus-rtu-pty", "--rtu-baudrate", str(baud),
                                 "--control-port", str(self.control_port), *extra],
                                stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"helixhost-sim exited ({self.proc.wait()}) before it was ready")
        self.ready = json.loads(line)
        self.url = self.ready["drive_url"]

    def control(self, **op) -> dict:
        from test_printer_hil import Sim
        return Sim.control(self, **op)

    def injected(self, fault: str) -> int:
        return self.control(op="status")["rtu"]["injected"][fault]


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
    sim = RtuSim(procs)
    c = await _client(sim)
    try:
        for _ in range(3):
            assert sim.control(op="inject", target="rtu", fault="late_reply", count=1, delay_s=0.16)["ok"]
            with pytest.raises(DriveCommError, match="no answer"):
                await c._read_reg("profile_acceleration")          # its reply comes 0.16 s late
            # the very next request: without a settle it is queued behind the late reply and gets 0x1234
            assert await c._read_reg("profile_deceleration") == 0x0567
        assert sim.injected("late_reply") == 3 and c.status()["rtu_settles"] >= 3
        st = await c.read_status()
        assert st.state == "switch on disabled" and st.turns == 0.0
    finally:
        await c.close()


async def test_reconnect_flushes_a_reply_from_before_it(procs):
    """A two-register reply (the position) that comes after the host gave up and reconnected must not answer
    the reconnect's statusword read (one register): without the settle reconnect() fails on a reply of the
    wrong size, or takes a wrong statusword."""
    sim = RtuSim(procs)
    c = await _client(sim)
    events = []
    c.add_listener(events.append)
    try:
        for _ in range(2):
            assert sim.control(op="inject", target="rtu", fault="late_reply", count=1, delay_s=0.16)["ok"]
            with pytest.raises(DriveCommError, match="no answer"):
                await c._read_reg("position_actual")
            await c.reconnect()
            assert c.connected and c.state.state == "switch on disabled"
            assert await c._read_reg("profile_deceleration") == 0x0567
            assert await c._read_reg("statusword") == c.state.statusword
        assert sim.injected("late_reply") == 2 and c.reconnects == 2
        assert not [e for e in events if e["type"] in ("drive_fault", "fault_cleared")], events
    finally:
        await c.close()
