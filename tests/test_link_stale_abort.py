"""An ABORT of the old boot must not poison a rebooted driver (issue 12, chaos finding A), on the real link over
TCP to the in-process simulated driver.

ABORT carries ``through_seq`` (the driver acks but does not run frames before it). Sent with the host's seq
of the old boot to a driver that rebooted (its expected seq 0), it made the driver swallow the next frames
unrun: a tile upload acked but never confirmed. The host's abort while the driver reboots: afterwards a tile
upload and a CONFIGURE must take effect on the driver (its own status), and the re-HELLO must not call the
driver "the same"."""
from __future__ import annotations

import asyncio
import logging

import numpy as np
import pytest

from helixhost import wire as P
from helixhost.wire.link import InkjetLink, LinkError
from helixsim.clock import SimClock
from helixsim.inkjet import InkjetSim
from test_sim_reboot import Enc, wait_until


async def _sim_and_link(caplog):
    """A simulated driver (real clock, keeping the levels it fired) on TCP and a host link to it, its events
    listed; the link's log at INFO for the test to read."""
    clock = SimClock(1.0)
    sim = InkjetSim(clock, Enc(clock), keep_levels=True)
    port = await sim.serve_tcp("127.0.0.1", 0)
    link = InkjetLink(f"socket://127.0.0.1:{port}")
    events: list = []
    link.add_listener(events.append)
    caplog.set_level(logging.INFO, logger="helixhost.link")
    return clock, sim, link, events

pytestmark = pytest.mark.timeout(120)


@pytest.mark.parametrize("when", ["at_once", "at_reconnect"])
async def test_abort_while_the_driver_reboots_does_not_swallow_the_next_frames(when, caplog):
    """``at_reconnect``: the ABORT goes out the moment the link has reopened the port the reboot closed, before
    the new boot's first report shows the host the sequence reset, so the new boot gets the old boot's
    through_seq (before the fix it swallowed the next 50-odd frames: the tile was never confirmed).
    ``at_once``: right after the reboot, on the dead connection (dropped; a regression check only)."""
    L, N = 500, 40
    clock, sim, link, events = await _sim_and_link(caplog)
    aborts = []
    try:
        await link.open()
        rng = np.random.default_rng(7)
        lv = rng.integers(0, 4, (1000, N)).astype(np.uint8)
        await link.configure(9, N, 2, L, 0, 999)
        for b in P.encode_line_blocks(0, lv, 2, max_lines=20):      # many sequenced frames: seq well past 0
            await link.send_block(b)
        await link.drain()
        assert sim.status()["expected_seq"] > 20
        if when == "at_reconnect":
            reopened_cb = link._on_reconnected

            def hooked():                          # the host stops the machine as the port comes back
                reopened_cb()
                aborts.append(asyncio.ensure_future(link.abort(timeout_s=3.0)))
            link._on_reconnected = hooked
        sim.reboot()
        if when == "at_once":
            aborts.append(asyncio.ensure_future(link.abort(timeout_s=3.0)))
        await wait_until(lambda: aborts, 10)
        try:
            await aborts[0]
        except LinkError:
            pass                                  # not confirmed across the reboot: the point is what follows
        await wait_until(lambda: any(e["type"] == "desync" for e in events), 10)
        await wait_until(lambda: link.status is not None and link.status["state"] == "IDLE", 5)
        await asyncio.sleep(0.5)                  # any ABORT still on its way arrives
        # what follows must take effect on the rebooted driver: a tile upload, confirmed by its own status
        tile = rng.integers(0, 4, (16, N)).astype(np.uint8)
        tid = P.tile_id_of(tile, 2)
        res = await link.upload_tile(tid, tile, 2, timeout_s=10.0)
        assert res["uploaded"] and sim.status()["tile"]["tile_state"] == "READY", sim.status()["tile"]
        assert sim.status()["tile"]["tile_id"] == tid
        await link.configure(9, N, 2, L, 100, 999)
        assert sim.status()["job"] == 9, sim.status()
        reopened = [r.getMessage() for r in caplog.records if "reopened" in r.getMessage()]
        assert not any("its state kept" in m for m in reopened), reopened
    finally:
        await link.close()
        await sim.close()


async def test_a_second_reboot_before_the_new_boot_acked_a_frame_is_not_the_same_driver(caplog):
    """After a reboot the host numbers from the new boot's 0. A second reboot before that boot acked a frame (the
    restarted daemon's recovery had just begun its tile upload) answers the next HELLO with next_seq 0, which lies
    in the host's window [0..its seq] as a driver that kept its state would: the link called it "its state kept".
    The board said it resets (its reset notice, STATUS flag RESET, before it leaves the connection): the link
    must call it restarted, and what follows must take effect on the new boot (its own status)."""
    L, N = 500, 40
    clock, sim, link, events = await _sim_and_link(caplog)
    try:
        await link.open()
        await link.configure(9, N, 2, L, 0, 999)
        for b in P.encode_line_blocks(0, np.ones((200, N), np.uint8), 2, max_lines=20):
            await link.send_block(b)
        await link.drain()
        sim.reboot()
        await wait_until(lambda: sum(e["type"] == "reconnected" for e in events) == 1, 10)
        await wait_until(lambda: link._seq == 0 and link.status is not None and link.status["state"] == "IDLE", 5)
        sim.reboot()                              # again, with nothing of ours sent to the first new boot
        await wait_until(lambda: sum(e["type"] == "reconnected" for e in events) == 2, 10)
        back = [e for e in events if e["type"] == "reconnected"]
        assert [e["same_driver"] for e in back] == [False, False], back
        reopened = [r.getMessage() for r in caplog.records if "reopened" in r.getMessage()]
        assert not any("its state kept" in m for m in reopened), reopened
        await link.configure(9, N, 2, L, 100, 999)
        assert sim.status()["job"] == 9 and sim.status()["boot_id"] == sim.boot_id, sim.status()
    finally:
        await link.close()
        await sim.close()
