"""helixsim.drive through a plain pymodbus client: the registers agree with the drive maps."""
from __future__ import annotations

import asyncio
import time

import pytest
from pymodbus.client import AsyncModbusTcpClient

from helixhost.motion import DriveMap, cia402_state, OPERATION_ENABLED, FAULT, SWITCH_ON_DISABLED
from helixsim.clock import SimClock
from helixsim.drive import DriveSim, ERR_COMM_LOST

pytestmark = pytest.mark.timeout(60)
MAPS = ["generic-cia402", "lowword-rpm-gearbox"]


class Raw:
    """Plain register access, no helixhost.motion on the path (only the map's addresses)."""

    def __init__(self, port, m: DriveMap):
        self.c = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
        self.m = m

    async def read(self, name):
        r = self.m.registers[name]
        fn = self.c.read_input_registers if r.table == "input" else self.c.read_holding_registers
        rr = await fn(r.address, count=r.words, device_id=1)
        assert not rr.isError(), f"{name}: {rr}"
        return rr.registers

    async def write(self, name, words):
        r = self.m.registers[name]
        rr = await (self.c.write_registers(r.address, words, device_id=1) if len(words) > 1
                    else self.c.write_register(r.address, words[0], device_id=1))
        return rr


async def setup(mapname, **kw):
    sim = DriveSim(SimClock(kw.pop("time_scale", 1.0)), mapname, **kw)
    port = await sim.serve("127.0.0.1", 0)
    raw = Raw(port, sim.map)
    assert await raw.c.connect()
    return sim, raw


async def teardown(sim, raw):
    raw.c.close()
    await sim.close()


async def power_up(raw):
    for cw, want in ((0x06, "ready to switch on"), (0x07, "switched on"), (0x0F, OPERATION_ENABLED)):
        await raw.write("controlword", [cw])
        (sw,) = await raw.read("statusword")
        assert cia402_state(sw) == want, f"after 0x{cw:02X}: {cia402_state(sw)}"


@pytest.mark.parametrize("mapname", MAPS)
async def test_position_words_and_units_by_hand(mapname):
    sim, raw = await setup(mapname, start_turns=1234.5)
    try:
        m = sim.map
        words = await raw.read("position_actual")
        hi, lo = (words[0], words[1]) if mapname == "generic-cia402" else (words[1], words[0])
        counts = (hi << 16) | lo
        counts = counts - (1 << 32) if counts >= 1 << 31 else counts
        # counts per lead-screw turn, worked out by hand from the YAML's numbers
        per_turn = {"generic-cia402": 131072 * 1.0, "lowword-rpm-gearbox": 10000 * 10.0}[mapname]
        assert counts == round(1234.5 * per_turn)
        assert m.decode("position_actual", words) == counts
    finally:
        await teardown(sim, raw)


@pytest.mark.parametrize("mapname", MAPS)
async def test_velocity_units_by_hand(mapname):
    sim, raw = await setup(mapname, comm_timeout_s=0)          # the test sleeps through the ramp
    try:
        await power_up(raw)
        m = sim.map
        rps = 1.25
        if mapname == "generic-cia402":       # counts/s, high word first
            v = int(rps * 131072)
            tv = [(v >> 16) & 0xFFFF, v & 0xFFFF]
        else:                                 # 0.1 rpm of the motor, 10:1 gearbox, low word first
            v = int(rps * 10 * 60 / 0.1)
            assert v == 7500
            tv = [v & 0xFFFF, (v >> 16) & 0xFFFF]
        rr = await raw.write("target_velocity", tv)
        assert not rr.isError()
        assert sim.motor.v_target == pytest.approx(rps)
        await asyncio.sleep(rps / m.default_accel_rps2 + 0.1)
        got = m.decode("velocity_actual", await raw.read("velocity_actual"))
        assert got == pytest.approx(v, rel=0.002)
    finally:
        await teardown(sim, raw)


async def test_state_machine_paths_raw():
    sim, raw = await setup("generic-cia402")
    try:
        (sw,) = await raw.read("statusword")
        assert cia402_state(sw) == SWITCH_ON_DISABLED
        # switch on (0x07) straight from switch on disabled is not a transition
        await raw.write("controlword", [0x07])
        assert cia402_state((await raw.read("statusword"))[0]) == SWITCH_ON_DISABLED
        await power_up(raw)
        await raw.write("controlword", [0x07])                    # disable operation
        assert cia402_state((await raw.read("statusword"))[0]) == "switched on"
        await raw.write("controlword", [0x00])                    # disable voltage
        assert cia402_state((await raw.read("statusword"))[0]) == SWITCH_ON_DISABLED
        await power_up(raw)
        sim.inject("drive_fault", code=0x3210)
        await asyncio.sleep(0.02)                                 # the fault reaction takes a moment
        (sw,) = await raw.read("statusword")
        assert cia402_state(sw) == FAULT and (await raw.read("error_code")) == [0x3210]
        await raw.write("controlword", [0x0F])                    # ignored in fault
        assert cia402_state((await raw.read("statusword"))[0]) == FAULT
        await raw.write("controlword", [0x80])                    # 0 -> 1 edge of bit 7
        assert cia402_state((await raw.read("statusword"))[0]) == SWITCH_ON_DISABLED
        # writes to read-only registers are refused
        rr = await raw.write("statusword", [0])
        assert rr.isError() and rr.exception_code == 2
    finally:
        await teardown(sim, raw)


async def test_wrong_register_table_refused():
    sim, raw = await setup("lowword-rpm-gearbox")
    try:
        r = sim.map.registers["statusword"]
        rr = await raw.c.read_holding_registers(r.address, count=1, device_id=1)     # it is an input register
        assert rr.isError() and rr.exception_code == 2
        rr = await raw.c.read_input_registers(r.address, count=6, device_id=1)        # whole monitor block
        assert not rr.isError() and len(rr.registers) == 6
    finally:
        await teardown(sim, raw)


async def test_velocity_profile_respects_acceleration():
    sim, raw = await setup("generic-cia402", time_scale=2.0)
    try:
        m = sim.map
        await power_up(raw)
        accel = 3.0
        await raw.write("profile_acceleration", m.encode("profile_acceleration", m.to_raw("profile_acceleration", accel)))
        c0 = sim.clock.now()
        await raw.write("target_velocity", m.encode("target_velocity", m.to_raw("target_velocity", 2.0)))
        c1 = sim.clock.now()
        samples = []
        t_end = time.monotonic() + 2.0 / accel / 2.0 + 0.2
        while time.monotonic() < t_end:
            a = sim.clock.now()
            v = m.from_raw("velocity_actual", m.decode("velocity_actual", await raw.read("velocity_actual")))
            b = sim.clock.now()
            samples.append((a, b, v))
            await asyncio.sleep(0.01)
        lsb = m.velocity_factor
        # the ramp bounds every sample, whatever the scheduling jitter: the command went in during
        # [c0, c1] (sim time) and the servo follows tau later; the sample was taken during [a, b]
        for a, b, v in samples:
            assert v <= min(2.0, accel * max(0.0, b - c0)) + lsb
            assert v >= min(2.0, accel * max(0.0, a - c1 - sim.tau)) - lsb
        assert any(0.2 < v < 1.8 for _, _, v in samples)        # and samples saw the ramp itself
        assert samples[-1][2] == pytest.approx(2.0, rel=0.01)
        # following error: the servo lags the reference by about v * tau
        fe = m.from_raw("following_error", m.decode("following_error", await raw.read("following_error")))
        assert fe == pytest.approx(2.0 * sim.tau, rel=0.2)
    finally:
        await teardown(sim, raw)


async def test_comm_watchdog_quick_stops_a_quiet_host():
    sim, raw = await setup("generic-cia402", comm_timeout_s=0.3)
    try:
        m = sim.map
        await power_up(raw)
        await raw.write("target_velocity", m.encode("target_velocity", m.to_raw("target_velocity", 1.0)))
        t0 = time.monotonic()                             # the host's last request
        await asyncio.sleep(0.15)
        assert sim.state == OPERATION_ENABLED
        raw.c.close()                                     # the host goes quiet (killed)
        while sim.state == OPERATION_ENABLED and time.monotonic() - t0 < 3:
            await asyncio.sleep(0.02)
        waited = time.monotonic() - t0
        assert sim.state in ("fault reaction active", FAULT)
        assert 0.2 <= waited < 1.0
        assert sim.error_code == ERR_COMM_LOST and "communication lost" in sim.fault_reason
        await asyncio.sleep(1.0 / m.quick_stop_decel_rps2 + 0.1)
        st = sim.status()
        assert st["state"] == FAULT and abs(st["velocity_rps"]) < 1e-6
    finally:
        await teardown(sim, raw)


async def test_encoder_is_the_drive_position():
    sim, raw = await setup("generic-cia402", time_scale=4.0)
    try:
        m = sim.map
        await power_up(raw)
        await raw.write("target_velocity", m.encode("target_velocity", m.to_raw("target_velocity", 1.0)))
        await asyncio.sleep(0.3)
        t = sim.clock.now()
        p = m.from_raw("position_actual", m.decode("position_actual", await raw.read("position_actual")))
        t2 = sim.clock.now()
        assert sim.turns_at(t) - 1e-4 <= p <= sim.turns_at(t2) + 1e-4
        # past positions are exact and monotonic while moving forward
        assert sim.turns_at(t - 0.1) < sim.turns_at(t)
    finally:
        await teardown(sim, raw)


async def test_inject_rejects_unknown():
    sim = DriveSim(SimClock(1.0))
    with pytest.raises(ValueError, match="unknown drive fault"):
        sim.inject("meltdown")
    with pytest.raises(ValueError, match="unknown parameter"):
        sim.inject("encoder_glitch", countz=3)
    assert sim.status()["state"] == SWITCH_ON_DISABLED
