"""No spurious retransmits: a lossless link shows 0 under CPU load; a frame really lost is still recovered, fast.

The lossless print runs the real ``helixhost-sim`` process while busy processes load every core (each
ends by itself, and is stopped by pid at the end). The judge of "printed right" is the simulated driver's
own record (lines fired, lines fired twice), of "lost" and "acked" a frame-aware proxy on the wire
(``helixsim.proxy``), not the link under test.
"""
from __future__ import annotations

import asyncio
import os
import subprocess

import pytest

from conftest import PYTHON
from helixhost import protocol as P
from helixsim.proxy import FrameDropProxy
from test_link import N, L, check_fired, job_levels, rig  # noqa: F401  (rig: the fixture)
from test_printer_hil import Rig, mini, small_job, wait_line, wait_state  # noqa: F401  (mini: the fixture)

pytestmark = pytest.mark.timeout(240)


class Busy:
    """``n`` processes spinning on a core, each ending by itself after ``seconds``."""

    def __init__(self, procs, n: int, seconds: float):
        code = f"import time\nt = time.monotonic() + {seconds}\nwhile time.monotonic() < t: pass\n"
        self.ps = [procs.start([PYTHON, "-c", code], stdout=subprocess.DEVNULL) for _ in range(n)]
        self.procs = procs

    def stop(self):
        for p in self.ps:
            self.procs.stop(p)


async def test_lossless_link_under_cpu_load_never_retransmits(procs, tmp_path, mini):
    """Codec auto (the tile upload: 16 KiB frames, each longer on the wire than the old 50 ms RTO floor),
    then streaming, a pause and a resume (the window refills at once), with every core busy."""
    busy = Busy(procs, max(2, os.cpu_count() or 2), 150.0)
    try:
        async with Rig(procs, tmp_path, mini, time_scale=2.0, codec="auto") as r:
            job = small_job(r.store, tmp_path, mini, height_mm=3.0)
            await r.pc.start_job(job["id"])
            await wait_line(r.pc, r.pc.info.first_line + mini.lines_per_rev, 90)
            await r.pc.pause()
            await asyncio.sleep(0.3)
            await r.pc.resume()
            # a starved machine may underrun (the engine pauses, says why): not the link's business here,
            # so resume as an operator would (a few times at most) and judge the link on the whole print
            self_pauses = []
            while True:
                await wait_state(r.pc, ("idle", "error", "paused"), 120)
                if r.pc.state != "paused" or len(self_pauses) >= 3:
                    break
                self_pauses.append(r.pc.message)
                await r.pc.resume()
            assert r.pc.state == "idle", (r.pc.message, self_pauses)
            st = r.pc.link.stats
            drv = r.sim.control(op="status")["inkjet"]
            rep = r.pc.last_report
    finally:
        busy.stop()
    # printed right, by the driver's own count
    assert rep["segments"] == 2 + len(self_pauses) and rep["codec"] == 2
    assert drv["lines_fired_twice"] == 0 and drv["underruns"] <= len(self_pauses)
    assert drv["lines_fired"] == rep["lines_total"] > 0
    # and not one frame sent twice on a link that lost nothing
    assert st["bytes_tx"] > 800_000, st["bytes_tx"]         # the tile went over this link
    assert st["retransmits"] == 0 and st["naks"] == 0, st["retransmit_log"]


async def _one_lost(link, sim, proxy, mode: str, job_id: int, lv):
    """Configure a job, lose one frame as ``mode`` says, return (proxy's recovery seconds, link stats)."""
    await link.configure(job_id, N, 2, L, 0, len(lv) - 1)
    blocks = P.encode_line_blocks(0, lv, 2, max_payload=1024, max_lines=50)
    nxt = link._seq
    if mode == "mid":
        proxy.arm(nxt + 1, "drop")                # more frames follow it: the driver sees the gap
        for b in blocks:
            await link.send_block(b)
    else:
        proxy.arm(nxt + len(blocks) - 1, "drop" if mode == "tail" else "corrupt")   # the last one
        for b in blocks:
            await link.send_block(b)
    await link.drain(10)
    assert proxy.t_lost is not None, f"{mode}: the proxy never saw the frame it should lose"
    assert proxy.t_acked is not None and proxy.t_acked > proxy.t_lost
    return proxy.t_acked - proxy.t_lost


@pytest.mark.parametrize("mode", ["mid", "tail", "tail-corrupt"])
async def test_a_lost_frame_is_recovered_without_waiting_for_the_timer(rig, mode):
    """mid: the next frame reveals the gap (NAK); tail: nothing follows, the heartbeat probe (header ack =
    the host's next seq) makes the driver NAK; tail-corrupt: the same, the driver also counts the damage."""
    clock, enc, make_sim, make_link, proxies = rig
    sim, port = await make_sim()
    proxy = FrameDropProxy(port)
    proxies.append(proxy)
    link = make_link(await proxy.start())
    await link.open()
    lv = job_levels(600, seed=3)
    dt = await _one_lost(link, sim, proxy, mode, 21, lv)
    st = link.stats
    assert st["retransmits"] >= 1, "the lost frame came back without being sent again?"
    whys = {e["why"] for e in st["retransmit_log"]}
    assert "rto" not in whys, (f"{mode}: recovery waited for the retransmission timer ({dt * 1000:.0f} ms, "
                               f"{st['retransmit_log']})")
    assert st["naks"] >= 1 or "driver frame error" in whys
    if mode == "tail-corrupt":
        assert sim.status()["decoder"]["crc_errors"] + sim.status()["decoder"]["header_errors"] >= 1
    enc.set(-0.05, 1.0)                           # now let the arm run over the job: each line once
    await link.wait_status(lambda s: s.state == P.State.DONE, 20)
    check_fired(sim, 0, lv)


async def test_a_1_0_driver_ignores_the_probe(rig):
    """A protocol 1.0 driver never NAKs on a heartbeat (it knows nothing of its header ack): a lossless
    exchange with it stays free of NAKs and retransmits too."""
    clock, enc, make_sim, make_link, _ = rig
    sim, port = await make_sim(version=(1, 0))
    link = make_link(port)
    await link.open()
    lv = job_levels(400, seed=4)
    await link.configure(22, N, 2, L, 0, len(lv) - 1)
    for b in P.encode_line_blocks(0, lv, 2, max_payload=1024, max_lines=50):
        await link.send_block(b)
    await link.drain(10)
    await asyncio.sleep(0.3)                      # heartbeats with unacked-nothing and with frames in flight
    assert link.stats["naks"] == 0 and link.stats["retransmits"] == 0
    enc.set(-0.05, 1.0)
    await link.wait_status(lambda s: s.state == P.State.DONE, 20)
    check_fired(sim, 0, lv)


async def test_a_heartbeat_without_the_probe_never_draws_a_nak(rig):
    """Hosts without the probe send header ack 0: with the driver's expected seq anywhere (here in the upper
    half of the space, where 0 would read as 'ahead'), that must not look like a loss."""
    import time
    clock, enc, make_sim, make_link, _ = rig
    sim, port = await make_sim()
    sim._expected = 60000
    r, w = await asyncio.open_connection("127.0.0.1", port)
    dec = P.FrameDecoder()
    naks = statuses = 0
    t_end = time.monotonic() + 0.6
    while time.monotonic() < t_end:
        w.write(P.encode(P.Heartbeat(host_ms=1), ack=0))
        await w.drain()
        try:
            data = await asyncio.wait_for(r.read(4096), 0.05)
        except asyncio.TimeoutError:
            continue
        for m in dec.feed(data):
            if isinstance(m, P.Status):
                statuses += 1
                naks += bool(m.flags & P.Status.FLAG_NAK)
    w.close()
    assert statuses >= 3 and naks == 0
    # and the same heartbeat with the host's real next seq ahead of expected does draw one
    r, w = await asyncio.open_connection("127.0.0.1", port)
    dec = P.FrameDecoder()
    w.write(P.encode(P.Heartbeat(host_ms=2), ack=60005))
    await w.drain()
    got = False
    t_end = time.monotonic() + 2
    while not got and time.monotonic() < t_end:
        for m in dec.feed(await asyncio.wait_for(r.read(4096), 2)):
            got |= isinstance(m, P.Status) and bool(m.flags & P.Status.FLAG_NAK)
    w.close()
    assert got
