"""InkjetLink against the simulated driver: handshake, lossy link recovery, credits, heartbeats, pause/resume."""
from __future__ import annotations

import asyncio
import random

import numpy as np
import pytest

from helixhost import protocol as P
from helixhost.link import InkjetLink, LinkError, LinkTimeout
from helixsim.clock import SimClock
from helixsim.inkjet import InkjetSim

pytestmark = pytest.mark.timeout(60)
N, L = 64, 2000


class MovableEncoder:
    """Lead screw at constant velocity that the test can re-point (turns, rps) at any time."""

    def __init__(self, clock, turns=0.0, rps=0.0):
        self.clock = clock
        self.set(turns, rps)

    def set(self, turns, rps):
        self.t0, self.p0, self.v = self.clock.now(), float(turns), float(rps)

    def turns_at(self, t):
        return self.p0 + self.v * (t - self.t0)


def job_levels(count, seed=0):
    rng = np.random.default_rng(seed)
    lv = np.zeros((count, N), np.uint8)
    lv[:, 10:40] = 2
    lv[::7, 5:60] = rng.integers(0, 4, (len(lv[::7]), 55))
    lv[count // 3:count // 2] = 0
    return lv


class LossyProxy:
    """TCP proxy on 127.0.0.1 that drops, duplicates, reorders and corrupts pieces of the byte stream."""

    def __init__(self, target_port, seed=1, drop=0.03, dup=0.03, swap=0.03, corrupt=0.03, piece=300):
        self.target = target_port
        self.rng = random.Random(seed)
        self.p = dict(drop=drop, dup=dup, swap=swap, corrupt=corrupt)
        self.piece = piece
        self.counts = dict(drop=0, dup=0, swap=0, corrupt=0)
        self.server = None
        self.tasks = set()

    async def start(self):
        self.server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        return self.server.sockets[0].getsockname()[1]

    async def _client(self, r, w):
        tr, tw = await asyncio.open_connection("127.0.0.1", self.target)
        for a, b, lossy in ((r, tw, True), (tr, w, False)):
            t = asyncio.ensure_future(self._pump(a, b, lossy))
            self.tasks.add(t)

    async def _pump(self, r, w, lossy):
        held = None
        try:
            while True:
                data = await r.read(65536)
                if not data:
                    break
                for i in range(0, len(data), self.piece):
                    pc = bytearray(data[i:i + self.piece])
                    x = self.rng.random()
                    p = self.p if lossy else dict(drop=self.p["drop"], dup=0, swap=0, corrupt=self.p["corrupt"])
                    if x < p["drop"]:
                        self.counts["drop"] += 1
                        continue
                    x -= p["drop"]
                    if x < p["corrupt"]:
                        self.counts["corrupt"] += 1
                        pc[self.rng.randrange(len(pc))] ^= 1 << self.rng.randrange(8)
                    elif x < p["corrupt"] + p["dup"]:
                        self.counts["dup"] += 1
                        w.write(bytes(pc))
                    elif x < p["corrupt"] + p["dup"] + p["swap"] and held is None:
                        self.counts["swap"] += 1
                        held = bytes(pc)
                        continue
                    w.write(bytes(pc))
                    if held is not None:
                        w.write(held)
                        held = None
                await w.drain()
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            w.close()

    async def close(self):
        self.server.close()
        for t in self.tasks:
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        await self.server.wait_closed()


@pytest.fixture
async def rig():
    clock = SimClock(1.0)
    enc = MovableEncoder(clock, turns=-1.0, rps=0.0)
    sims, links, proxies = [], [], []

    async def make_sim(**kw):
        kw.setdefault("keep_levels", True)
        s = InkjetSim(clock, enc, **kw)
        sims.append(s)
        return s, await s.serve_tcp("127.0.0.1", 0)

    def make_link(port, **kw):
        ln = InkjetLink(f"socket://127.0.0.1:{port}", **kw)
        links.append(ln)
        return ln

    yield clock, enc, make_sim, make_link, proxies
    for ln in links:
        await ln.close()
    for p in proxies:
        await p.close()
    for s in sims:
        await s.close()


async def send_all(link, first, lv, max_payload=1024, max_lines=256):
    for b in P.encode_line_blocks(first, lv, 2, max_payload=max_payload, max_lines=max_lines):
        await link.send_block(b)


def check_fired(sim, first, lv):
    lines, fired = sim.fired_levels()
    assert np.array_equal(lines, np.arange(first, first + len(lv))), "a line printed twice or skipped"
    assert np.array_equal(fired, lv)


async def test_open_reports_driver_info(rig):
    clock, enc, make_sim, make_link, _ = rig
    sim, port = await make_sim(buffer_lines=5000)
    link = make_link(port)
    info = await link.open()
    assert info["buffer_lines"] == 5000 and info["version_major"] == P.VERSION[0]
    assert link.status["state"] == "IDLE" and link.status["free"] == 5000


async def test_no_answer_gives_a_clear_error(rig):
    async def silent(r, w):
        await r.read()
    srv = await asyncio.start_server(silent, "127.0.0.1", 0)
    port = srv.sockets[0].getsockname()[1]
    try:
        link = InkjetLink(f"socket://127.0.0.1:{port}", open_timeout_s=0.5)
        with pytest.raises(LinkTimeout, match=rf"no answer from inkjet driver at socket://127.0.0.1:{port} after 0.5 s"):
            await link.open()
    finally:
        srv.close()
        await srv.wait_closed()
    with pytest.raises(LinkError, match="cannot open the inkjet driver port"):
        await InkjetLink("/dev/does-not-exist-ttyUSB9").open()


async def test_lossy_link_prints_every_line_exactly_once(rig):
    clock, enc, make_sim, make_link, proxies = rig
    sim, port = await make_sim()
    proxy = LossyProxy(port, seed=7)
    proxies.append(proxy)
    pport = await proxy.start()
    link = make_link(pport, driver_timeout_s=3.0, window_frames=8)
    await link.open()
    lv = job_levels(3000)
    await link.configure(5, N, 2, L, 0, 2999)
    enc.set(-0.5, 0.75)                 # reaches line 0 after ~0.7 s, then 1500 lines/s
    sender = asyncio.ensure_future(send_all(link, 0, lv))
    await asyncio.sleep(0.3)
    sim.inject("stall", duration_s=0.3)  # a stalled reader on the driver side
    await sender
    await link.drain(20)
    await link.wait_status(lambda s: s.state == P.State.DONE, 20)
    check_fired(sim, 0, lv)
    assert sum(proxy.counts.values()) > 5
    assert link.stats["retransmits"] > 0
    assert sim.status()["decoder"]["crc_errors"] + sim.status()["decoder"]["header_errors"] > 0
    assert sim.underruns == 0 and not [e for e in sim.errors_sent if e[0] == "OVERRUN"]


async def test_credits_are_never_exceeded(rig):
    clock, enc, make_sim, make_link, _ = rig
    sim, port = await make_sim(buffer_lines=300, buffer_bytes=P.MAX_PAYLOAD)
    seen = []
    orig = sim._lines

    def watch(b):
        orig(b)
        seen.append((sim._buf_lines, sim._buf_bytes))
    sim._lines = watch
    link = make_link(port)
    await link.open()
    lv = job_levels(4000, seed=3)
    await link.configure(6, N, 2, L, 0, 3999)
    enc.set(-0.05, 0.5)                 # 1000 lines/s: the buffer fills, the host must wait for credit
    await send_all(link, 0, lv, max_payload=512)
    await link.wait_status(lambda s: s.state == P.State.DONE, 20)
    check_fired(sim, 0, lv)
    assert max(s[0] for s in seen) <= 300 and max(s[1] for s in seen) <= P.MAX_PAYLOAD
    assert max(s[0] for s in seen) > 150          # the buffer was actually used
    assert link.stats["credit_waits"] > 0
    too_big = P.encode_line_blocks(0, np.zeros((400, N), np.uint8), 2)[0]
    with pytest.raises(LinkError, match="more than the driver's whole buffer"):
        await link.send_block(too_big)
    assert not [e for e in sim.errors_sent if e[0] == "OVERRUN"] and sim.underruns == 0


async def test_underrun_is_reported(rig):
    clock, enc, make_sim, make_link, _ = rig
    sim, port = await make_sim()
    link = make_link(port)
    events = []
    link.add_listener(events.append)
    await link.open()
    lv = job_levels(1000)
    await link.configure(7, N, 2, L, 0, 999)
    await send_all(link, 0, lv[:400])
    await link.drain()
    enc.set(-0.02, 1.0)
    st = await link.wait_status(lambda s: s.state == P.State.UNDERRUN, 5)
    assert st.last_fired == 399 and st.underruns == 1 and "UNDERRUN" in st.fault_names
    await asyncio.sleep(0.05)
    assert any(e["type"] == "underrun" for e in events)
    check_fired(sim, 0, lv[:400])


async def test_host_quiet_stops_firing_and_a_new_host_resumes_exactly(rig):
    clock, enc, make_sim, make_link, _ = rig
    sim, port = await make_sim(host_timeout_s=0.3)
    link = make_link(port)
    await link.open()
    lv = job_levels(3000, seed=5)
    await link.configure(8, N, 2, L, 0, 2999)
    await send_all(link, 0, lv)
    await link.drain()
    enc.set(-0.01, 0.25)                 # 500 lines/s
    await asyncio.sleep(0.6)
    await link.close()                   # the host goes quiet (crash)
    await asyncio.sleep(0.6)
    assert sim.state == P.State.HOST_LOST
    fired_at_loss = sim.last_fired
    await asyncio.sleep(0.3)
    assert sim.last_fired == fired_at_loss and 0 < fired_at_loss < 2999     # nothing fires while lost
    link2 = make_link(port)
    await link2.open()
    st = link2.status
    assert st["state"] == "HOST_LOST" and st["last_fired"] == fired_at_loss
    enc.set((fired_at_loss - 50) / L, 0.25)            # the arm backs up and re-approaches
    nxt = st["last_fired"] + 1
    await link2.configure(8, N, 2, L, nxt, 2999)
    await send_all(link2, nxt, lv[nxt:])
    await link2.wait_status(lambda s: s.state == P.State.DONE, 20)
    check_fired(sim, 0, lv)


async def test_pause_with_stop_at_then_resume(rig):
    clock, enc, make_sim, make_link, _ = rig
    sim, port = await make_sim()
    link = make_link(port)
    await link.open()
    lv = job_levels(2000, seed=9)
    await link.configure(9, N, 2, L, 0, 1999)
    await send_all(link, 0, lv)
    await link.stop_at(700)
    enc.set(-0.01, 1.0)
    st = await link.wait_status(lambda s: s.state == P.State.STOPPED, 5)
    await asyncio.sleep(0.3)             # the arm runs on past the stop: nothing more fires
    assert sim.last_fired == 700 and st.last_fired == 700
    enc.set(600 / L, 1.0)                # back up, re-approach
    await link.configure(9, N, 2, L, 701, 1999)
    await send_all(link, 701, lv[701:])
    await link.wait_status(lambda s: s.state == P.State.DONE, 10)
    check_fired(sim, 0, lv)


async def test_abort_discards_frames_in_flight(rig):
    clock, enc, make_sim, make_link, _ = rig
    sim, port = await make_sim()
    link = make_link(port)
    await link.open()
    lv = job_levels(2000)
    await link.configure(10, N, 2, L, 0, 1999)
    await send_all(link, 0, lv[:1000])
    await link.abort()
    assert link.status["state"] == "ABORTED" and sim.status()["buffered"] == 0
    # a new job after the abort works
    await link.configure(11, N, 2, L, 0, 99)
    await send_all(link, 0, lv[:100])
    enc.set(-0.01, 1.0)
    await link.wait_status(lambda s: s.state == P.State.DONE and s.job_id == 11, 5)
    assert sim.fired_ranges()[-1] == (0, 99)


async def test_driver_refusal_raises(rig):
    from helixhost.link import DriverRefusedError
    clock, enc, make_sim, make_link, _ = rig
    sim, port = await make_sim(max_nozzles=100)
    link = make_link(port)
    await link.open()
    with pytest.raises(DriverRefusedError, match="BAD_CONFIG.*nozzles 500"):
        await link.configure(1, 500, 2, L, 0, 10)


async def test_a_frame_asked_for_while_the_link_closes_fails_at_once(rig):
    """close() takes a while (the port is closed on a worker thread: a socket's close sleeps 0.3 s). A sequenced
    frame asked for meanwhile raises LinkClosedError at once: queued then, nothing would ever send it or fail it
    (a tile upload raced with the keeper's drop of a lost machine waited '0% sent' until its deadline)."""
    from helixhost.link import LinkClosedError
    clock, enc, make_sim, make_link, _ = rig
    sim, port = await make_sim()
    link = make_link(port)
    await link.open()
    closing = asyncio.ensure_future(link.close())
    t_end = asyncio.get_running_loop().time() + 5
    while link._tick_task is not None:       # close() is past its ticker, closing the port on its worker thread
        assert asyncio.get_running_loop().time() < t_end and not closing.done(), "close() did not get that far"
        await asyncio.sleep(0)
    assert not closing.done()
    with pytest.raises(LinkClosedError):
        await asyncio.wait_for(link.stop_at(100), 5)
    await closing


async def test_a_send_cancelled_while_waiting_for_credit_never_goes_out(rig):
    """A line block waiting for the driver's credit when its sender is cancelled (a pause cancels the print's
    sender) is taken back: left queued, it went out once credit came, ahead of the next CONFIGURE (chaos
    finding 7). Judged by the simulated driver's own record of what it got and fired."""
    clock, enc, make_sim, make_link, _ = rig
    sim, port = await make_sim(buffer_lines=300, buffer_bytes=P.MAX_PAYLOAD)
    link = make_link(port)
    await link.open()
    lv = job_levels(600, seed=5)
    await link.configure(12, N, 2, L, 0, 599)
    blocks = P.encode_line_blocks(0, lv, 2, max_payload=512, max_lines=100)
    sent = 0
    for b in blocks:                      # the encoder stands still: nothing fires, the credit runs out
        try:
            await asyncio.wait_for(link.send_block(b), 1.0)
        except asyncio.TimeoutError:      # this one waits for credit: wait_for cancelled it
            break
        sent = b.first_line + b.count
    assert 0 < sent < 600 and link.stats["pending"] == 0, (sent, link.stats)
    enc.set(-0.01, 1.0)                   # the arm moves: the driver fires what it holds, credit comes back
    await link.wait_status(lambda s: s.last_fired >= sent - 1, 10)
    await asyncio.sleep(0.3)              # a window for a queued block to go out, not a wait for something
    assert sim.fired_ranges() == [(0, sent - 1)], sim.fired_ranges()     # the cancelled block never arrived
    assert sim.underruns == 1 and link.status["last_fired"] == sent - 1      # the driver ran dry at it
