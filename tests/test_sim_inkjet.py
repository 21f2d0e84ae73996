"""The simulated driver on its own: firing rules, record PNGs, pty transport, faults, byte-rate model."""
from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import pytest
from PIL import Image

from helixhost import protocol as P
from helixhost.link import InkjetLink
from helixsim.clock import SimClock, ConstantVelocityEncoder
from helixsim.inkjet import InkjetSim

pytestmark = pytest.mark.timeout(60)


class Enc:
    def __init__(self, clock, turns=-1.0, rps=0.0):
        self.clock = clock
        self.set(turns, rps)

    def set(self, turns, rps):
        self.t0, self.p0, self.v = self.clock.now(), turns, rps

    def turns_at(self, t):
        return self.p0 + self.v * (t - self.t0)


async def test_record_png_per_revolution_and_backwards_fires_nothing(tmp_path):
    clock = SimClock(1.0)
    enc = Enc(clock)
    L, N = 500, 40
    sim = InkjetSim(clock, enc, record_dir=tmp_path, keep_levels=True)
    port = await sim.serve_tcp("127.0.0.1", 0)
    link = InkjetLink(f"socket://127.0.0.1:{port}")
    try:
        await link.open()
        rng = np.random.default_rng(2)
        lv = rng.integers(0, 4, (750, N)).astype(np.uint8)
        await link.configure(1, N, 2, L, 0, 749)
        for b in P.encode_line_blocks(0, lv[:300], 2):
            await link.send_block(b)
        await link.drain()
        enc.set(-0.01, 2.0)                       # 1000 lines/s
        await asyncio.sleep(0.2)
        enc.set(enc.turns_at(clock.now()), -2.0)  # backwards: nothing may fire
        await asyncio.sleep(0.02)                 # lines crossed before the reversal may still fire
        before = sim.lines_fired
        await asyncio.sleep(0.1)
        assert sim.lines_fired == before and sim.state == P.State.ACTIVE
        enc.set(enc.turns_at(clock.now()), 2.0)   # forward again: resumes at the head line only
        for b in P.encode_line_blocks(300, lv[300:], 2):
            await link.send_block(b)
        await link.wait_status(lambda s: s.state == P.State.DONE, 10)
        lines, fired = sim.fired_levels()
        assert np.array_equal(lines, np.arange(750)) and np.array_equal(fired, lv)
    finally:
        await link.close()
        await sim.close()
    full = np.asarray(Image.open(tmp_path / "printed" / "rev_00000.png"))
    part = np.asarray(Image.open(tmp_path / "printed" / "rev_00001.png"))
    assert Image.open(tmp_path / "printed" / "rev_00000.png").mode == "L"
    assert full.shape == (N, L)
    exp = (255 - lv[:500].astype(int) * 255 // 3).T[::-1]
    assert np.array_equal(full, exp)
    assert np.array_equal(part[:, :250], (255 - lv[500:].astype(int) * 255 // 3).T[::-1])
    assert (part[:, 250:] == 255).all()


async def test_pty_transport_and_status_is_json():
    clock = SimClock(1.0)
    sim = InkjetSim(clock, ConstantVelocityEncoder(0.0))
    path = sim.open_pty()
    link = InkjetLink(path)
    try:
        info = await link.open()
        assert info["firmware"].startswith("helixsim")
        await link.configure(3, 16, 2, 100, 0, 9)
        st = sim.status()
        json.dumps(st)
        assert st["job"] == 3 and st["state"] == "ACTIVE" and st["bytes_rx"] > 0
    finally:
        await link.close()
        await sim.close()


async def test_byte_rate_is_modelled_in_simulated_seconds():
    """At 115200 baud (11.5 kB/s) 40 kB of line data cannot arrive in less than ~3.5 simulated seconds."""
    clock = SimClock(1.0)
    sim = InkjetSim(clock, ConstantVelocityEncoder(0.0, start_turns=-10), baudrate=115200)
    port = await sim.serve_tcp("127.0.0.1", 0)
    link = InkjetLink(f"socket://127.0.0.1:{port}", driver_timeout_s=5.0, rto_initial_s=3.0, rto_max_s=8.0)
    try:
        await link.open()
        rng = np.random.default_rng(0)
        lv = rng.integers(0, 4, (200, 800)).astype(np.uint8)        # ~40 kB, incompressible
        await link.configure(1, 800, 2, 1000, 0, 199)
        t0 = clock.now()
        for b in P.encode_line_blocks(0, lv, 2):
            await link.send_block(b)
        await link.drain(30)
        dt = clock.now() - t0
        nbytes = sim.bytes_rx
        assert dt >= 0.9 * 40_000 / 11_520 and nbytes > 40_000
    finally:
        await link.close()
        await sim.close()


async def test_mute_makes_the_host_see_the_driver_lost_and_drop_link_reconnects():
    clock = SimClock(1.0)
    sim = InkjetSim(clock, ConstantVelocityEncoder(0.0), version=(1, 1))   # 1.1: 50 ms STATUS while idle
    port = await sim.serve_tcp("127.0.0.1", 0)
    link = InkjetLink(f"socket://127.0.0.1:{port}", driver_timeout_s=0.3)
    events = []
    link.add_listener(events.append)
    try:
        await link.open()
        sim.inject("mute", duration_s=0.6)
        await asyncio.sleep(0.5)
        assert not link.connected and any(e["type"] == "driver_lost" for e in events)
        await asyncio.sleep(0.4)
        assert link.connected and any(e["type"] == "driver_back" for e in events)
        sim.inject("drop_link")
        t_end = time.monotonic() + 5
        while sim.connections < 2 and time.monotonic() < t_end:
            await asyncio.sleep(0.05)
        assert sim.connections == 2
        await link.wait_status(lambda s: True, 3)             # the driver answers on the new connection
        await asyncio.sleep(0.05)
        await link.configure(4, 16, 2, 100, 0, 9)             # works over the new connection
        assert sim.job.job_id == 4
        with pytest.raises(ValueError, match="unknown inkjet fault"):
            sim.inject("explode")
    finally:
        await link.close()
        await sim.close()


def _grey(lv):
    """The record's picture of levels (lines, N) at 2 bpp: x = line, y = N-1-nozzle, 0 white .. 3 black."""
    return (255 - lv.astype(int) * 255 // 3).T[::-1]


async def _run_to(sim, link, enc, clock, start_line, L, state, timeout=10):
    """Park the encoder just before ``start_line``, then turn forward at 1000 lines/s until ``state``."""
    enc.set((start_line - 5) / L, 0.0)
    await asyncio.sleep(0.01)
    enc.set(enc.turns_at(clock.now()), 2.0)
    return await link.wait_status(lambda s: s.state == state, timeout)


async def test_record_survives_pause_and_resume_of_the_same_job(tmp_path):
    """Paused by STOP_AT mid-revolution, resumed by CONFIGURE from last_fired+1: every revolution's PNG holds
    all the lines fired for it (the partial file written at the re-configure is merged, not overwritten)."""
    clock = SimClock(1.0)
    enc = Enc(clock)
    L, N, last = 500, 40, 1249
    sim = InkjetSim(clock, enc, record_dir=tmp_path)
    port = await sim.serve_tcp("127.0.0.1", 0)
    link = InkjetLink(f"socket://127.0.0.1:{port}")
    rng = np.random.default_rng(7)
    lv = rng.integers(0, 4, (last + 1, N)).astype(np.uint8)
    try:
        await link.open()
        await link.configure(5, N, 2, L, 0, last)
        await link.stop_at(700)
        for b in P.encode_line_blocks(0, lv[:900], 2):
            await link.send_block(b)
        await link.drain()
        st = await _run_to(sim, link, enc, clock, 0, L, P.State.STOPPED)
        assert st.last_fired == 700
        enc.set(enc.turns_at(clock.now()), 0.0)
        await link.configure(5, N, 2, L, 701, last)          # resume: same job, from last_fired + 1
        await asyncio.sleep(0.2)                  # the re-configure wrote the partial rev 1 (500..700)
        part = np.asarray(Image.open(tmp_path / "printed" / "rev_00001.png"))
        assert np.array_equal(part[:, :201], _grey(lv[500:701])) and (part[:, 201:] == 255).all()
        for b in P.encode_line_blocks(701, lv[701:], 2):
            await link.send_block(b)
        await link.drain()
        await _run_to(sim, link, enc, clock, 701, L, P.State.DONE)
        assert sim.status()["lines_fired_twice"] == 0
    finally:
        await link.close()
        await sim.close()
    for n in range(3):
        img = np.asarray(Image.open(tmp_path / "printed" / f"rev_{n:05d}.png"))
        sent = lv[n * L:min((n + 1) * L, last + 1)]
        assert np.array_equal(img[:, :sent.shape[0]], _grey(sent)), f"rev {n} is not what was sent"
        assert (img[:, sent.shape[0]:] == 255).all()


async def test_record_new_job_id_starts_fresh_and_a_line_fired_twice_is_counted(tmp_path):
    clock = SimClock(1.0)
    enc = Enc(clock)
    L, N = 500, 40
    sim = InkjetSim(clock, enc, record_dir=tmp_path)
    port = await sim.serve_tcp("127.0.0.1", 0)
    link = InkjetLink(f"socket://127.0.0.1:{port}")
    rng = np.random.default_rng(8)
    lv1 = rng.integers(1, 4, (400, N)).astype(np.uint8)      # never white: a stale column would show
    lv2 = rng.integers(0, 4, (300, N)).astype(np.uint8)
    try:
        await link.open()
        # job 1: 0..399, paused at 249, resumed from 200 (a host bug): 50 lines fire twice
        await link.configure(1, N, 2, L, 0, 399)
        await link.stop_at(249)
        for b in P.encode_line_blocks(0, lv1[:260], 2):
            await link.send_block(b)
        await link.drain()
        await _run_to(sim, link, enc, clock, 0, L, P.State.STOPPED)
        enc.set(enc.turns_at(clock.now()), 0.0)
        await link.configure(1, N, 2, L, 200, 399)
        for b in P.encode_line_blocks(200, lv1[200:], 2):
            await link.send_block(b)
        await link.drain()
        await _run_to(sim, link, enc, clock, 200, L, P.State.DONE)
        assert sim.status()["lines_fired_twice"] == 50
        # job 2 over the same revolution: its record starts fresh (nothing of job 1 is merged in)
        await link.configure(2, N, 2, L, 0, 299)
        for b in P.encode_line_blocks(0, lv2, 2):
            await link.send_block(b)
        await link.drain()
        await _run_to(sim, link, enc, clock, 0, L, P.State.DONE)
        assert sim.status()["lines_fired_twice"] == 50            # job 2 fired each line once
    finally:
        await link.close()
        await sim.close()
    img = np.asarray(Image.open(tmp_path / "printed" / "rev_00000.png"))
    assert np.array_equal(img[:, :300], _grey(lv2)) and (img[:, 300:] == 255).all()


def test_a_busy_wire_keeps_delivering_while_the_simulator_is_starved_and_an_idle_one_banks_nothing():
    """The link model in simulated time: bytes waiting on a busy wire arrive at baudrate/10 bytes/s even
    across a 300 ms gap in which the simulator's process did not run (a UART's FIFO fills whatever the
    firmware does); an idle wire does not bank capacity for a burst that comes after it. Capped always, a
    starved simulator lost most of the gap's capacity and underran where a driver would not."""
    from helixsim.clock import SimClock, ConstantVelocityEncoder
    from helixsim.inkjet import InkjetSim

    class Conn:
        paused = False

        def resume(self):
            pass
    clock = SimClock(1.0)
    sim = InkjetSim(clock, ConstantVelocityEncoder(0.0), baudrate=1_000_000)   # 100,000 bytes/s
    sim._conn = conn = Conn()
    sim._rx_raw(conn, bytes(200_000))
    assert sim._rx_take(0.0, 0.0) == b""                        # the first step: the clock starts
    got = len(sim._rx_take(0.001, 0.001))                       # 1 ms: 100 bytes
    assert got == 100
    got = len(sim._rx_take(0.301, 0.301))                       # starved 300 ms: the wire carried 30,000
    assert got == 30_000, got
    # drain the rest, then the wire idles 1 s; a burst then arrives: no banked second, only a 10 ms burst
    t = 0.301
    while sim._rx:
        t += 0.05
        sim._rx_take(t, t)
    t += 1.0
    sim._rx_take(t, t)                                           # idle step
    sim._rx_raw(conn, bytes(50_000))
    got = len(sim._rx_take(t + 0.5, t + 0.5))                   # 0.5 s since the idle step; the bytes came late
    assert got <= 100_000 * 0.01 + 4096, got
