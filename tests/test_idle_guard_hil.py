"""Hardware in the loop: with the slow idle drive poll (2 Hz) the controller still stops an arm that turns
while no job is in hand, within the stated bound (idleguard: next idle sample <= 0.5 s + a look every 0.5 s,
then the quick stop's ramp). The turning is commanded and the standstill judged by a second, plain Modbus
client written here (the map's addresses only, no helixhost.motion on its path), talking to the simulator
process; and the idle poll really is slow (the simulator counts the requests it answered)."""
from __future__ import annotations

import asyncio
import time

import pytest
from pymodbus.client import AsyncModbusTcpClient

from helixhost.geometry.machine import Machine
from helixhost.host.printing.controller import PrintController
from helixhost.host.printing.idleguard import IdleGuard
from helixhost.host.store import JobStore
from helixhost.motion import DriveMap, cia402_state, OPERATION_ENABLED
from test_printer_hil import Sim

pytestmark = pytest.mark.timeout(120)


class Raw:
    def __init__(self, port: int, m: DriveMap):
        self.c = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=1)
        self.m = m

    async def read(self, name) -> int:
        r = self.m.registers[name]
        rr = await self.c.read_holding_registers(r.address, count=r.words, device_id=1)
        assert not rr.isError(), f"{name}: {rr}"
        return self.m.decode(r, rr.registers)

    async def write(self, name, value: float | int, raw: bool = False):
        r = self.m.registers[name]
        words = self.m.encode(name, value if raw else self.m.to_raw(name, value))
        rr = await (self.c.write_registers(r.address, words, device_id=1) if len(words) > 1
                    else self.c.write_register(r.address, words[0], device_id=1))
        assert not rr.isError(), f"{name}: {rr}"

    async def velocity(self) -> float:
        return self.m.from_raw("velocity_actual", await self.read("velocity_actual"))


async def test_an_arm_turning_while_idle_is_stopped_within_the_bound(procs, tmp_path):
    sim = Sim(procs, tmp_path / "rec", time_scale=1.0)
    store = JobStore(tmp_path / "jobs.db", files_dir=tmp_path / "files")
    pc = PrintController(sim.settings(tmp_path, codec=1), store, Machine.load("helix-mini"),
                         record_dir=tmp_path / "rec")
    await pc.start()
    raw = Raw(sim.modbus_port, DriveMap.load("generic-cia402"))
    assert await raw.c.connect()
    try:
        assert pc.state == "idle", pc.message
        assert pc.drive.poll_hz == min(pc.cfg.poll_hz, PrintController.IDLE_POLL_HZ) == 2.0

        async def rate(seconds=3.0):
            p0, t0 = pc.drive.polls, time.monotonic()
            await asyncio.sleep(seconds)
            return (pc.drive.polls - p0) / (time.monotonic() - t0)
        # idle, the drive not enabled (no comm watchdog, it cannot turn): 1 sample a second
        assert cia402_state(await raw.read("statusword")) != OPERATION_ENABLED
        r = await rate()
        assert 0.6 <= r <= 1.4, r
        # someone else on the bus enables the drive: 2 samples a second, which feed its 1 s comm watchdog
        # (this client stays quiet now: were the watchdog not fed, the drive would fault)
        for cw in (0x06, 0x07, 0x0F):
            await raw.write("controlword", cw, raw=True)
        assert cia402_state(await raw.read("statusword")) == OPERATION_ENABLED
        await asyncio.sleep(1.2)
        r = await rate()
        assert 1.4 <= r <= 2.6, r
        st = await raw.read("statusword")
        assert cia402_state(st) == OPERATION_ENABLED, f"the drive left operation enabled: {cia402_state(st)}"
        # ... and turns the arm at 1 turn/s
        await raw.write("target_velocity", 1.0)
        t_turn = None
        t_end = time.monotonic() + 5
        while time.monotonic() < t_end:
            if abs(await raw.velocity()) > 0.5:
                t_turn = time.monotonic()
                break
            await asyncio.sleep(0.02)
        assert t_turn is not None, "the simulated drive never turned"
        # stopped: the guard's bound (idle sample + its period) plus the quick stop's ramp and slack for load
        bound = 1.0 / PrintController.IDLE_POLL_HZ + IdleGuard.PERIOD_S + 1.0 / 20.0 + 1.5   # 2.55 s
        t_stop = None
        while time.monotonic() < t_turn + bound + 3.0:
            if abs(await raw.velocity()) <= 0.01:
                t_stop = time.monotonic()
                break
            await asyncio.sleep(0.02)
        assert t_stop is not None, f"the arm still turns {bound + 3:.1f} s after it started (guard {pc.idleguard.stops})"
        assert t_stop - t_turn <= bound, (t_stop - t_turn, bound)
        assert pc.idleguard.stops >= 1 and "turned while idle" in pc.message, pc.message
        assert pc.state == "idle"
        # and it stays stopped: nothing restarts it
        await asyncio.sleep(1.0)
        assert abs(await raw.velocity()) <= 0.01
    finally:
        raw.c.close()
        await pc.close()
        store.close()
