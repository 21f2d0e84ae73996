"""The simulator's ``reset`` control op (a shared test rig between tests): the machine goes back to its
power-on state and a fresh record, and the count of tile uploads since the simulator started survives it.
Judged by the simulator's control port (a raw JSON-lines client) and the host's own link."""
from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from helixhost import wire as P
from helixhost.wire.link import InkjetLink
from helixsim.clock import SimClock
from helixsim.control import ControlServer
from helixsim.drive import DriveSim
from helixsim.inkjet import InkjetSim

pytestmark = pytest.mark.timeout(60)
N, BPP, L = 64, 2, 400


async def control(port: int, req: dict) -> dict:
    r, w = await asyncio.open_connection("127.0.0.1", port)
    try:
        w.write((json.dumps(req) + "\n").encode())
        await w.drain()
        return json.loads(await asyncio.wait_for(r.readline(), 10))
    finally:
        w.close()


@pytest.fixture
async def machine():
    clock = SimClock(1.0)
    drive = DriveSim(clock, comm_timeout_s=0, start_turns=-1.0)
    await drive.serve("127.0.0.1", 0)
    ink = InkjetSim(clock, drive, baudrate=30_000_000, keep_levels=True)
    iport = await ink.serve_tcp("127.0.0.1", 0)
    ctl = ControlServer(drive, ink)
    cport = await ctl.serve("127.0.0.1", 0)
    yield drive, ink, f"socket://127.0.0.1:{iport}", cport
    await ctl.close()
    await ink.close()
    await drive.close()


async def upload_and_fire(url: str, drive: DriveSim, tile, tid: int) -> InkjetLink:
    """A HELLO, the tile, and one revolution of codec-1 lines fired by the drive's motor."""
    link = InkjetLink(url)
    await link.open()
    r = await link.upload_tile(tid, tile, BPP)
    assert r["uploaded"]
    levels = np.full((L, N), 1, np.uint8)
    await link.configure(3, N, BPP, L, 0, L - 1)
    for b in P.encode_line_blocks(0, levels, BPP):
        await link.send_block(b)
    await link.drain(10)
    drive.motor.command(drive.clock.now(), 2.0, 1000.0)       # from -1 turns through revolution 0
    await link.wait_status(lambda s: s.state == P.State.DONE, 10)
    return link


async def test_reset_gives_power_on_state_and_keeps_the_tile_upload_count(machine):
    drive, ink, url, cport = machine
    tile = (np.arange(16 * N).reshape(16, N) % 4).astype(np.uint8)
    tid = P.tile_id_of(tile, BPP)
    link = await upload_and_fire(url, drive, tile, tid)
    before = (await control(cport, {"op": "status"}))["inkjet"]
    assert before["tiles_loaded"] == 1 and before["tile"]["tile_state"] == "READY"
    assert before["since_start"] == {"tile_uploads": 1, "tile_uploads_started": 1, "resets": 0, "connections": 1}
    assert before["record"]["lines"] == L and before["last_fired"] == L - 1
    boot0 = before["boot_id"]
    ans = await control(cport, {"op": "reset"})
    assert ans["ok"], ans
    assert ans["result"]["inkjet"]["since_start"]["tile_uploads"] == 1
    assert ans["result"]["drive"]["resets"] == 1
    st = await control(cport, {"op": "status"})
    ink_st, drv_st = st["inkjet"], st["drive"]
    # power-on: no job, no tile, nothing fired in this record, a new boot, sequence from 0
    assert ink_st["state"] == "IDLE" and ink_st["job"] is None and ink_st["tile"]["tile_state"] == "NONE"
    assert ink_st["tiles_loaded"] == 0 and ink_st["reboots"] == 0 and ink_st["boot_id"] != boot0
    assert ink_st["record"]["lines"] == 0 and ink_st["record"]["job_id"] is None and ink_st["expected_seq"] == 0
    assert ink.fired_ranges() == [] and ink_st["lines_fired_twice"] == 0
    # ... but the counts since the simulator started survive
    assert ink_st["since_start"] == {"tile_uploads": 1, "tile_uploads_started": 1, "resets": 1, "connections": 1}
    # the drive: switch-on disabled at standstill at its power-up position, no fault
    assert drv_st["state"] == "switch on disabled" and not drv_st["fault"]
    assert drv_st["turns"] == pytest.approx(-1.0) and drv_st["velocity_rps"] == 0.0
    await link.close()
    # the next test on the rig: a fresh HELLO finds no tile; its upload counts on top of the first
    link2 = await upload_and_fire(url, drive, tile, tid)
    after = (await control(cport, {"op": "status"}))["inkjet"]
    assert after["tiles_loaded"] == 1 and after["since_start"]["tile_uploads"] == 2
    assert after["since_start"]["connections"] == 2 and after["record"]["lines"] == L
    assert after["record"]["fired_twice"] == 0
    await link2.close()


async def test_reset_clears_injected_faults(machine):
    drive, ink, url, cport = machine
    assert (await control(cport, {"op": "inject", "target": "inkjet", "fault": "mute"}))["ok"]
    assert (await control(cport, {"op": "inject", "target": "drive", "fault": "drive_fault"}))["ok"]
    assert (await control(cport, {"op": "status"}))["drive"]["fault"]
    assert (await control(cport, {"op": "reset"}))["ok"]
    st = await control(cport, {"op": "status"})
    assert not st["drive"]["fault"] and st["drive"]["error_code"] == 0
    link = InkjetLink(url)
    await link.open()              # not muted any more: it answers the HELLO and reports
    assert link.status["state"] == "IDLE"
    await link.close()


async def test_unknown_op_names_reset(machine):
    *_, cport = machine
    ans = await control(cport, {"op": "rset"})
    assert not ans["ok"] and "reset" in ans["error"]
