"""The sync checker and the age of the drive's reading (issue 12, chaos finding B).

The drive samples its position when the request arrives; the host stamps ``t_host`` only after the
answer was awaited and decoded. On a loaded host the two lie hundreds of ms apart, and the driver
(firing from the real encoder) is then AHEAD of the stale reading by the travel in that time. The
window's upper bound must count the age from the request's send time (``DriveState.t_sent``).

Unit part: DriveState / Segment built directly. Real part: the simulated drive (real Modbus TCP on
127.0.0.1) behind a proxy that holds every answer back 300 ms; the sim's own encoder says where the
arm really was."""
from __future__ import annotations

import asyncio
import math
import time

import pytest

from helixhost.host.printing.segment import Segment
from helixhost.host.printing.sync import REPORT_MAX_AGE_S, STRIKES, SyncChecker
from helixhost.motion import DriveClient
from helixhost.motion.drive import DriveState
from helixsim.clock import SimClock
from helixsim.drive import DriveSim

L = 20000                     # lines per revolution: 1 turn/s = 20000 lines/s
RATE = 20000.0
BIG = 10 ** 9                 # the job's last line: far away


def sample(line: float, t_sent: float, t_host: float) -> DriveState:
    return DriveState(turns=line / L, velocity_rps=RATE / L, statusword=0x0637, state="operation_enabled",
                      fault=False, t_host=t_host, t_sent=t_sent)


def checker() -> SyncChecker:
    return SyncChecker(L, tolerance_lines=8, poll_hz=50)


def test_a_reading_300ms_in_flight_is_in_sync():
    sc, seg = checker(), Segment(start_line=0, rev_n=0)
    # sampled at 100.0 (request sent), answer decoded at 100.3 on a busy loop; the monitor checks at once
    st = sample(1_000_000, t_sent=100.0, t_host=100.3)
    driver = 1_000_000 + int(RATE * 0.3) - 20          # the driver fired on the real encoder meanwhile
    drive_line, lo, hi, slack = sc.window(seg, st.turns, 0.0, RATE, 0.3)
    assert lo <= driver <= hi
    # counted from the answer's arrival only (the old window), the same reading is a miss:
    # the test tells the two apart
    _, lo0, hi0, _ = sc.window(seg, st.turns, 0.0, RATE)
    assert not lo0 <= driver <= hi0
    for i in range(2 * STRIKES):                       # new samples, each 300 ms in flight: never a strike
        t = 100.0 + 0.02 * i
        st = sample(1_000_000 + RATE * 0.02 * i, t_sent=t, t_host=t + 0.3)
        assert sc.check(seg, st, driver + int(RATE * 0.02 * i), t + 0.3, RATE, BIG) is None
    assert sc.strikes == 0


def test_the_lower_bound_does_not_grow_with_the_age():
    sc, seg = checker(), Segment(start_line=0, rev_n=0)
    d, lo, hi, slack = sc.window(seg, 50.0, 0.0, RATE, 0.5)
    d2, lo2, hi2, _ = sc.window(seg, 50.0, 0.0, RATE, 0.0)
    assert lo == lo2 == d - slack                      # the arm may be slowing: no travel below
    assert hi - hi2 == pytest.approx(1.2 * RATE * 0.5)


def test_a_real_desync_stops_after_three_new_samples_not_three_checks_of_one():
    sc, seg = checker(), Segment(start_line=0, rev_n=0)
    st = sample(1_000_000, t_sent=10.0, t_host=10.001)
    behind = 1_000_000 - 5000                          # the driver 5000 lines behind a fresh reading
    for k in range(STRIKES + 2):                       # one sample checked again and again
        assert sc.check(seg, st, behind, 10.002 + 0.001 * k, RATE, BIG) is None
    assert sc.strikes == 1
    why = None
    for i in range(1, STRIKES):                        # fresh samples: strikes 2 and 3
        t = 10.0 + 0.02 * i
        st = sample(1_000_000 + RATE * 0.02 * i, t_sent=t, t_host=t + 0.001)
        why = sc.check(seg, st, behind + int(RATE * 0.02 * i), t + 0.002, RATE, BIG)
        assert (why is None) == (i < STRIKES - 1)
    assert why is not None and "out of sync" in why and "5000 lines" in why
    # ahead by 5000 lines with fresh samples (t_sent close to t_host): also a desync
    sc.restart()
    for i in range(STRIKES):
        t = 20.0 + 0.02 * i
        st = sample(2_000_000, t_sent=t, t_host=t + 0.001)
        why = sc.check(seg, st, 2_000_000 + 5000, t + 0.002, RATE, BIG)
    assert why is not None and "-5000 lines" in why


def test_a_driver_report_of_unknown_or_old_age_is_no_strike():
    sc, seg = checker(), Segment(start_line=0, rev_n=0)
    for i in range(2 * STRIKES):
        t = 10.0 + 0.02 * i
        st = sample(1_000_000, t_sent=t, t_host=t + 0.001)
        age = None if i % 2 else REPORT_MAX_AGE_S + 0.05
        assert sc.check(seg, st, 900_000, t + 0.002, RATE, BIG, report_age_s=age) is None
    assert sc.strikes == 0
    # an in-sync check resets a strike, a stale sample neither strikes nor resets
    st = sample(1_000_000, t_sent=30.0, t_host=30.001)
    assert sc.check(seg, st, 900_000, 30.002, RATE, BIG) is None and sc.strikes == 1
    assert sc.check(seg, st, 900_000, 30.01, RATE, BIG) is None and sc.strikes == 1
    assert sc.check(seg, st, 1_000_000, 30.02, RATE, BIG) is None and sc.strikes == 0


# ------------------------------------------------------------------------ a real delayed answer
async def _delaying_proxy(upstream_port: int, delay_s: float):
    """127.0.0.1 TCP proxy: requests pass at once, every answer is held back ``delay_s``."""
    loop = asyncio.get_running_loop()
    tasks: list[asyncio.Task] = []

    async def pump(reader, writer, delay):
        q: asyncio.Queue = asyncio.Queue()

        async def out():
            while True:
                t, data = await q.get()
                if data is None:
                    break
                await asyncio.sleep(max(0.0, t + delay - loop.time()))
                writer.write(data)
                await writer.drain()
        o = asyncio.ensure_future(out())
        try:
            while data := await reader.read(65536):
                q.put_nowait((loop.time(), data))
        finally:
            q.put_nowait((0.0, None))
            await o
            writer.close()

    async def handle(cr, cw):
        ur, uw = await asyncio.open_connection("127.0.0.1", upstream_port)
        tasks.append(asyncio.ensure_future(pump(cr, uw, 0.0)))
        tasks.append(asyncio.ensure_future(pump(ur, cw, delay_s)))

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    return server, server.sockets[0].getsockname()[1], tasks


@pytest.mark.timeout(60)
async def test_read_status_stamps_the_send_time_of_a_delayed_answer():
    delay = 0.3
    sim = DriveSim(SimClock(1.0), "generic-cia402")
    port = await sim.serve("127.0.0.1", 0)
    server, pport, tasks = await _delaying_proxy(port, delay)
    c = DriveClient(f"tcp://127.0.0.1:{pport}", "generic-cia402", poll_hz=20, timeout_s=2.0,
                    link_timeout_s=5.0)
    try:
        await c.connect()
        await c.enable()
        await c.set_velocity(1.0, wait=True)           # 1 turn/s = RATE lines/s at L lines per turn
        samples = []
        for _ in range(4):
            st = await c.next_sample(timeout=5.0)
            now = time.monotonic()
            sim_now = sim.clock.now()
            at = lambda t: sim.turns_at(sim_now - (now - t))       # noqa: E731  the sim's own encoder
            samples.append((st, at(st.t_sent), at(st.t_host), now, at(now)))
        sc, seg = checker(), Segment(start_line=0, rev_n=0)
        for st, at_sent, at_host, now, at_now in samples:
            assert st.t_host - st.t_sent >= delay - 0.02, (st.t_sent, st.t_host)
            # the reading was sampled after the send time (its block may be the second or third of the
            # status read) and at least one held-back answer before the stamp
            assert at_sent - 0.02 <= st.turns <= at_host - 0.8 * delay * 1.0, (st.turns, at_sent, at_host)
            driver = math.floor(at_now * L)            # an ideal driver firing on the sim's encoder
            _, lo, hi, _ = sc.window(seg, st.turns, now - st.t_host, RATE, now - st.t_sent)
            assert lo <= driver <= hi, (lo, driver, hi)
            _, lo0, hi0, _ = sc.window(seg, st.turns, now - st.t_host, RATE)
            assert driver > hi0                        # the old window (age since t_host): a false desync
    finally:
        await c.close()
        server.close()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await sim.close()
