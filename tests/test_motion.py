"""helixhost.motion against the simulated drive (in-process, real Modbus TCP on 127.0.0.1)."""
from __future__ import annotations

import asyncio
import math

import pytest

from helixhost.config import ConfigError
from helixhost.machine import Machine
from helixhost.motion import (DriveClient, DriveCommError, DriveLimitError, DriveMap, DriveStateError,
                              ModbusExceptionError, cia402_state, OPERATION_ENABLED, SWITCH_ON_DISABLED, FAULT)
from helixsim.clock import SimClock
from helixsim.drive import DriveSim

MAPS = ["generic-cia402", "lowword-rpm-gearbox"]
pytestmark = pytest.mark.timeout(60)


async def start(mapname="generic-cia402", time_scale=1.0, poll_hz=100, **kw):
    sim = DriveSim(SimClock(time_scale), mapname, **kw)
    port = await sim.serve("127.0.0.1", 0)
    client = DriveClient(f"tcp://127.0.0.1:{port}", mapname, poll_hz=poll_hz)
    events = []
    client.add_listener(events.append)
    await client.connect()
    return sim, client, events


async def stop_all(sim, client):
    await client.close()
    await sim.close()


# -- drive maps -------------------------------------------------------------------------------

def test_shipped_maps_load_and_differ():
    a, b = DriveMap.load("generic-cia402"), DriveMap.load("lowword-rpm-gearbox")
    assert set(DriveMap.available()) >= set(MAPS)
    assert a.word_order == "big" and b.word_order == "little"
    assert a.registers["statusword"].address == 0x6041
    assert b.registers["statusword"].address != 0x6041 and b.registers["statusword"].table == "input"
    # one motor revolution of the generic drive = 1 turn; the gearbox needs 10
    assert a.from_raw("position_actual", a.counts_per_rev) == pytest.approx(1.0)
    assert b.from_raw("position_actual", b.counts_per_rev) == pytest.approx(1.0 / b.gear_ratio)
    # 1 turn/s of the lead screw in 0.1 rpm of the motor: 1 * 10 * 60 / 0.1
    assert b.to_raw("target_velocity", 1.0) == 6000


def test_word_order_encoding():
    a, b = DriveMap.load("generic-cia402"), DriveMap.load("lowword-rpm-gearbox")
    assert a.encode("position_actual", 0x12345678) == [0x1234, 0x5678]
    assert b.encode("position_actual", 0x12345678) == [0x5678, 0x1234]
    assert a.decode("position_actual", [0xFFFF, 0xFFFE]) == -2
    assert b.decode("position_actual", [0xFFFE, 0xFFFF]) == -2


def test_a_map_file_is_parsed_once_per_version_and_each_load_has_its_own_dicts(tmp_path, monkeypatch):
    """A DriveClient is made on the event loop at every reconnect: its map's YAML is parsed once per version
    of the file (15-30 ms CPU a parse, bench/bench_loop_cpu.py), and a changed file is read again."""
    import os
    import yaml
    from helixhost.motion import maps
    parsed = []
    real = maps.load_yaml_section
    monkeypatch.setattr(maps, "load_yaml_section", lambda p: parsed.append(p) or real(p))   # counts, then parses
    d = base_map()
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(d))
    a, b = DriveMap.load(path), DriveMap.load(path)
    assert a == b and a is not b and a.registers is not b.registers and a.counts_per_rev == 131072
    a.registers.pop("statusword")
    assert "statusword" in b.registers and "statusword" in DriveMap.load(path).registers
    assert len(parsed) == 1
    d["counts_per_rev"] = 262144
    path.write_text(yaml.safe_dump(d))
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))   # a new version even within one mtime tick
    assert DriveMap.load(path).counts_per_rev == 262144 and len(parsed) == 2


def base_map():
    import yaml
    from helixhost.config import resolve_profile
    return yaml.safe_load(open(resolve_profile("drives", "generic-cia402")))


def test_map_rejects_unknown_keys_and_bad_values():
    d = base_map()
    d["limits"]["max_sped_rps"] = 3
    with pytest.raises(ConfigError, match="max_sped_rps"):
        DriveMap.from_dict(d)
    d = base_map()
    d["registers"]["statusword"]["data"] = "u8"
    with pytest.raises(ConfigError, match="registers.statusword.data"):
        DriveMap.from_dict(d)
    d = base_map()
    d["registers"]["velocity_actual"]["address"] = 0x6065     # overlaps position_actual (2 words)
    with pytest.raises(ConfigError, match="overlaps"):
        DriveMap.from_dict(d)
    d = base_map()
    del d["registers"]["target_velocity"]
    with pytest.raises(ConfigError, match="target_velocity"):
        DriveMap.from_dict(d)
    d = base_map()
    d["registers"]["target_velcity"] = d["registers"].pop("target_velocity")
    with pytest.raises(ConfigError, match="unknown register name"):
        DriveMap.from_dict(d)


def test_statusword_decoding():
    assert cia402_state(0x0250) == SWITCH_ON_DISABLED
    assert cia402_state(0x0237) == OPERATION_ENABLED
    assert cia402_state(0x0218) == FAULT
    assert cia402_state(0x0231) == "ready to switch on"
    assert cia402_state(0x0233) == "switched on"
    assert cia402_state(0x0217) == "quick stop active"
    assert cia402_state(0x021F) == "fault reaction active"


def test_bad_url_is_a_clear_error():
    with pytest.raises(Exception, match="tcp://HOST:PORT"):
        DriveClient("127.0.0.1:502")
    with pytest.raises(Exception, match="scheme 'udp'"):
        DriveClient("udp://127.0.0.1:502")


# -- state machine -------------------------------------------------------------------------------

@pytest.mark.parametrize("mapname", MAPS)
async def test_enable_velocity_stop_disable(mapname):
    sim, c, ev = await start(mapname, time_scale=2.0)
    try:
        assert c.state.state == SWITCH_ON_DISABLED
        await c.enable()
        assert c.state.state == OPERATION_ENABLED and sim.state == OPERATION_ENABLED
        await c.zero(0.0)
        assert abs(c.state.turns) < 1e-3
        await c.set_velocity(1.5, accel_rps2=6.0, wait=True)
        assert c.state.velocity_rps == pytest.approx(1.5, rel=0.01)
        await asyncio.sleep(0.2)
        # the host's turns agree with the drive's model within what one poll period explains
        s = await c.next_sample()
        assert s.turns == pytest.approx(sim.turns_at(sim.clock.now()), abs=1.5 * 2.0 * 0.05 + 0.01)
        await c.stop(decel_rps2=6.0)
        assert abs(c.state.velocity_rps) <= c.map.standstill_rps
        p = c.state.turns
        await asyncio.sleep(0.1)
        assert abs((await c.next_sample()).turns - p) < 1e-3       # standing still
        await c.disable()
        assert c.state.state == "ready to switch on"
    finally:
        await stop_all(sim, c)


async def test_speed_limits_refused():
    sim, c, _ = await start()
    try:
        await c.enable()
        with pytest.raises(DriveLimitError, match="max_speed_rps"):
            await c.set_velocity(c.map.max_speed_rps * 1.01)
        with pytest.raises(DriveLimitError, match="max_accel_rps2"):
            await c.set_velocity(1.0, accel_rps2=c.map.max_accel_rps2 * 2)
        with pytest.raises(DriveLimitError):
            await c.set_velocity(float("nan"))
        assert sim.motor.v_target == 0.0
    finally:
        await stop_all(sim, c)


async def test_velocity_needs_enable():
    sim, c, _ = await start()
    try:
        with pytest.raises(DriveStateError, match="call enable"):
            await c.set_velocity(0.5)
    finally:
        await stop_all(sim, c)


@pytest.mark.parametrize("mapname", MAPS)
async def test_zero_sets_reference(mapname):
    sim, c, _ = await start(mapname, start_turns=12.345)
    try:
        assert c.state.turns == pytest.approx(12.345, abs=1e-4)
        await c.enable()
        await c.zero(3.25)
        assert c.state.turns == pytest.approx(3.25, abs=1e-4)
        assert sim.turns_at(sim.clock.now()) == pytest.approx(3.25, abs=1e-4)   # the encoder moved too
        m = Machine.load("helix-mini")
        rev, line, ang, z = c.position(m)
        assert rev == 3 and z == pytest.approx(m.z0_mm + 3.25 * m.layer_mm, abs=1e-3)
    finally:
        await stop_all(sim, c)


async def test_quick_stop_uses_quick_stop_ramp():
    sim, c, ev = await start(time_scale=1.0)
    try:
        await c.enable()
        await c.set_velocity(2.0, accel_rps2=10.0, wait=True)
        await c.write("quick_stop_deceleration", 8.0)
        t0 = sim.clock.now()
        await c.quick_stop()
        # the model ramps down at 8 turns/s^2: 0.25 s from 2 turns/s
        assert sim.motor.t_reach - t0 == pytest.approx(2.0 / 8.0, abs=0.03)
        assert abs(c.state.velocity_rps) <= c.map.standstill_rps
        s = await c.wait_for(lambda s: s.state == SWITCH_ON_DISABLED, 1.0, "switch on disabled")
        assert s.state == SWITCH_ON_DISABLED
        assert any(e["type"] == "quick_stop" for e in ev)
        await c.enable()                       # and it can be enabled again
        assert c.state.state == OPERATION_ENABLED
    finally:
        await stop_all(sim, c)


async def test_drive_fault_event_and_reset():
    sim, c, ev = await start()
    try:
        await c.enable()
        await c.set_velocity(1.0, accel_rps2=10.0, wait=True)
        sim.inject("drive_fault", code=0x2310)
        s = await c.wait_for(lambda s: s.fault, 2.0, "the fault")
        assert s.fault
        await asyncio.sleep(0.05)
        faults = [e for e in ev if e["type"] == "drive_fault"]
        assert len(faults) == 1 and faults[0]["error_code"] == 0x2310 and "fault_reset" in faults[0]["message"]
        with pytest.raises(DriveStateError, match="fault_reset"):
            await c.enable()
        await c.wait_for(lambda s: s.state == FAULT, 2.0, "fault")
        await c.fault_reset()
        assert c.state.state == SWITCH_ON_DISABLED
        await c.enable()
        assert c.state.state == OPERATION_ENABLED
        assert any(e["type"] == "fault_cleared" for e in ev)
    finally:
        await stop_all(sim, c)


async def test_exception_response_names_register(monkeypatch):
    sim, c, _ = await start()
    try:
        # the sim does not map 0x6040+0x20 (address 24672 is modes_of_operation; use an unmapped register)
        from helixhost.motion import Register
        bogus = Register("target_velocity", 0x60FF, 0x60F0, "holding", "i32", "velocity", "rw")
        c.map.registers = dict(c.map.registers, target_velocity=bogus)
        with pytest.raises(ModbusExceptionError) as ei:
            await c.write("target_velocity", 0.0)
        msg = str(ei.value)
        assert "0x02 illegal data address" in msg and "0x60FF" in msg and str(0x60F0) in msg
        assert "generic-cia402.yaml" in msg
        assert ei.value.code == 2
        # an out-of-range value is refused by the drive with 0x03
        with pytest.raises(ModbusExceptionError, match="0x03 illegal data value"):
            await c._write_raw("modes_of_operation", 7)
    finally:
        await stop_all(sim, c)


# -- watchdog and links -------------------------------------------------------------------------

async def test_link_lost_then_reconnected():
    sim, c, ev = await start(poll_hz=50, comm_timeout_s=3.0)
    try:
        await c.enable()
        await sim.inject_async("drop_link", duration_s=0.6, mode="close")
        lost = await wait_event(ev, "link_lost", 3.0)
        assert "lost the link" in lost["message"]
        assert not c.connected
        with pytest.raises(DriveCommError):
            await c.set_velocity(0.5)
        back = await wait_event(ev, "reconnected", 5.0)
        assert back["state"] == OPERATION_ENABLED       # short drop: the drive stayed enabled
        assert c.connected and c.reconnects >= 1
        await c.set_velocity(0.5, wait=True)
        assert c.state.velocity_rps == pytest.approx(0.5, rel=0.02)
    finally:
        await stop_all(sim, c)


async def test_link_lost_silent_drive_quick_stopped_after_reconnect():
    """The drive stops answering (no socket close); the watchdog trips, and the moving drive is
    quick-stopped as soon as the link works again."""
    sim, c, ev = await start(poll_hz=50, comm_timeout_s=5.0)
    c.timeout_s = 0.2
    try:
        await c.enable()
        await c.set_velocity(1.0, accel_rps2=10.0, wait=True)
        await sim.inject_async("drop_link", duration_s=1.0, mode="silent")
        await wait_event(ev, "link_lost", 4.0)
        qs = await wait_event(ev, "quick_stop", 6.0)
        assert "link was lost" in qs["message"]
        await c.wait_for(lambda s: abs(s.velocity_rps) <= c.map.standstill_rps, 3.0, "standstill")
        assert sim.state != OPERATION_ENABLED
    finally:
        await stop_all(sim, c)


async def test_encoder_glitch_reported():
    sim, c, ev = await start(poll_hz=100)
    try:
        await c.enable()
        await c.set_velocity(0.5, wait=True)
        sim.inject("encoder_glitch", counts=20000)          # 0.15 turns on a 131072-count encoder
        ej = await wait_event(ev, "position_jump", 2.0)
        assert ej["jump_turns"] == pytest.approx(20000 / 131072, abs=0.02)
    finally:
        await stop_all(sim, c)


async def wait_event(events, kind, timeout):
    for _ in range(int(timeout / 0.02)):
        for e in events:
            if e["type"] == kind:
                return e
        await asyncio.sleep(0.02)
    raise AssertionError(f"no {kind} event in {timeout} s; got {[e['type'] for e in events]}")


async def test_connect_to_nothing_is_clear():
    from conftest import free_port
    c = DriveClient(f"tcp://127.0.0.1:{free_port()}", timeout_s=0.2)
    with pytest.raises(DriveCommError, match="nothing answers"):
        await c.connect()
    await c.close()
