"""The simulated driver's reboot (PROTOCOL.md 3, Reboot) on its own, with the real host link over TCP: the
board's last STATUS first, then buffer, tile, job, sequence and uptime lost, a new boot id; the host sees it
(desync, uptime back), shakes hands again, and the same job continues its record in a new boot section."""
from __future__ import annotations

import asyncio

import numpy as np
import pytest

from helixhost import wire as P
from helixhost.wire.link import InkjetLink
from helixsim.clock import SimClock
from helixsim.inkjet import InkjetSim

pytestmark = pytest.mark.timeout(60)


class Enc:
    def __init__(self, clock, turns=-0.01, rps=0.0):
        self.clock = clock
        self.set(turns, rps)

    def set(self, turns, rps):
        self.t0, self.p0, self.v = self.clock.now(), turns, rps

    def turns_at(self, t):
        return self.p0 + self.v * (t - self.t0)


async def wait_until(pred, timeout=5.0):
    t_end = asyncio.get_running_loop().time() + timeout
    while not pred():
        assert asyncio.get_running_loop().time() < t_end, "timed out"
        await asyncio.sleep(0.01)


async def test_reboot_loses_buffer_tile_and_job_and_the_record_keeps_a_section_per_boot():
    clock = SimClock(1.0)
    enc = Enc(clock)
    L, N = 500, 40
    sim = InkjetSim(clock, enc, keep_levels=True)
    port = await sim.serve_tcp("127.0.0.1", 0)
    link = InkjetLink(f"socket://127.0.0.1:{port}")
    events = []
    link.add_listener(events.append)
    try:
        await link.open()
        rng = np.random.default_rng(5)
        lv = rng.integers(0, 4, (1000, N)).astype(np.uint8)
        tile = rng.integers(0, 4, (16, N)).astype(np.uint8)
        await link.upload_tile(P.tile_id_of(tile, 2), tile, 2)
        assert sim.status()["tile"]["tile_state"] == "READY"
        await link.configure(9, N, 2, L, 0, 999)
        for b in P.encode_line_blocks(0, lv[:600], 2):
            await link.send_block(b)
        await link.drain()
        enc.set(-0.01, 1.0)                      # 500 lines/s
        await wait_until(lambda: sim.last_fired >= 200)
        enc.set(enc.turns_at(clock.now()), 0.0)  # stand still: what fired is final
        await asyncio.sleep(0.05)
        fired_before = sim.last_fired
        up_before = link.status["uptime_ms"]
        boot0 = sim.boot_id
        res = sim.reboot()
        assert res["previous_boot_id"] == boot0 and res["boot_id"] == sim.boot_id != boot0
        st = sim.status()
        assert st["job"] is None and st["buffered"] == 0 and st["expected_seq"] == 0 and st["reboots"] == 1
        assert st["tile"]["tile_state"] == "NONE" and sim.tile is None
        assert st["last_fired"] == P.NO_LINE and st["uptime_ms"] < 1000
        # the host: the TCP link was closed (a USB re-enumeration); it reopens, and the rebooted board's
        # first report is outside its window (desync) with the uptime counted from 0 again
        await wait_until(lambda: any(e["type"] == "desync" for e in events), 10)
        await wait_until(lambda: link.status is not None and link.status["uptime_ms"] < up_before, 5)
        info = await link.hello()
        assert info["next_seq"] == 0
        # the same job goes on from the last fired line + 1 in a new boot section of the record
        await link.configure(9, N, 2, L, fired_before + 1, 999)
        for b in P.encode_line_blocks(fired_before + 1, lv[fired_before + 1:], 2):
            await link.send_block(b)
        enc.set(enc.turns_at(clock.now()), 1.0)
        await link.wait_status(lambda s: s.state == P.State.DONE, 40)
        rec = sim.status()["record"]
        assert rec["ranges"] == [[0, 999]] and rec["firings"] == 1000 and rec["fired_twice"] == 0, rec
        assert [b["boot_id"] for b in rec["boots"]] == [boot0, sim.boot_id]
        assert [b["firings"] for b in rec["boots"]] == [fired_before + 1, 999 - fired_before]
        assert rec["boots"][0]["last_fired"] == fired_before
        lines, levels = sim.fired_levels()
        assert np.array_equal(lines, np.arange(1000)) and np.array_equal(levels, lv)
    finally:
        await link.close()
        await sim.close()
