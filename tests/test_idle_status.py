"""Protocol 1.2, the idle STATUS period (PROTOCOL.md 3): judged from outside the code under test.

* The simulated driver, a separate ``helixhost-sim`` process, is read off a raw TCP socket written here: for each
  case of ``firmware_protocol/vectors/idle_status.json`` (driver version x HELLO version x state) the median gap
  between its STATUS frames is the vector's period; sequenced frames are still acked at once while it is slow.
* The host link (:class:`InkjetLink`) against a raw 1.2 "driver" on a socket (it counts what arrives): while the
  driver reports IDLE every 500 ms the host heartbeats at that period and does not call it lost; a driver that
  goes quiet is called lost after ``IDLE_LOST_S`` (2 s), and within the spec's 1 s once a frame is unacked.
"""
from __future__ import annotations

import asyncio
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helixhost import wire as P
from helixhost.wire.link import InkjetLink

pytestmark = pytest.mark.timeout(120)

VEC = json.loads((Path(__file__).resolve().parents[1] / "firmware_protocol" / "vectors" / "idle_status.json")
                 .read_text())


def start_sim(procs, *args):
    # this interpreter's own sim: a helixhost-sim found on PATH may be another install (a pyenv shim)
    cmd = [sys.executable, "-m", "helixsim"] + ["--modbus-port", "0", "--inkjet-port", "0",
                                                                     "--control-port", "0", *args]
    p = procs.start(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = p.stdout.readline()
    assert line, "helixhost-sim printed no ready line"
    return json.loads(line)


class RawHost:
    """A host on a raw socket: sends frames by hand, stamps every frame it receives."""

    def __init__(self, r, w):
        self.r, self.w = r, w
        self.dec = P.FrameDecoder()
        self.got: list[tuple[float, object]] = []
        self.seq = 0
        self.task = asyncio.ensure_future(self._read())

    @classmethod
    async def connect(cls, port: int) -> "RawHost":
        r, w = await asyncio.open_connection("127.0.0.1", port)
        return cls(r, w)

    async def _read(self):
        while True:
            data = await self.r.read(65536)
            if not data:
                return
            now = time.monotonic()
            self.got.extend((now, m) for m in self.dec.feed(data))

    def send(self, msg, sequenced: bool = False):
        if sequenced:
            self.w.write(P.encode(msg, seq=self.seq))
            self.seq = (self.seq + 1) % 65536
        else:
            self.w.write(P.encode(msg))

    async def wait(self, pred, timeout: float = 2.0, since: int = 0):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            for t, m in self.got[since:]:
                if pred(m):
                    return t, m
            await asyncio.sleep(0.01)
        raise AssertionError(f"nothing matching within {timeout} s; got {[type(m).__name__ for _, m in self.got[since:]][-10:]}")

    async def status_gap(self, seconds: float) -> float:
        """Median gap between the STATUS frames of the next ``seconds``."""
        k = len(self.got)
        await asyncio.sleep(seconds)
        t = [a for a, m in self.got[k:] if isinstance(m, P.Status)]
        assert len(t) >= 2, f"{len(t)} STATUS in {seconds} s"
        return statistics.median(b - a for a, b in zip(t, t[1:]))

    async def heartbeats(self, stop: asyncio.Event):
        while not stop.is_set():             # the spec's 100 ms: an ACTIVE job must not go HOST_LOST
            self.send(P.Heartbeat(host_ms=0))
            await asyncio.sleep(0.1)

    async def close(self):
        self.task.cancel()
        self.w.close()


def expected(driver: str, hello: str, state: str) -> int:
    c = [c for c in VEC["cases"] if (c["driver"], c["hello"], c["state"]) == (driver, hello, state)]
    assert len(c) == 1, (driver, hello, state)
    return c[0]["status_period_ms"]


def assert_period(gap_s: float, want_ms: int, what: str):
    lo, hi = (0.6, 1.5) if want_ms > 100 else (0.0, 2.0)
    assert lo * want_ms <= gap_s * 1000 <= hi * want_ms + (20 if want_ms <= 100 else 0), \
        f"{what}: STATUS every {gap_s * 1000:.0f} ms, the vector says {want_ms} ms"


def test_the_vector_says_what_the_spec_says():
    idle = set(VEC["idle_states"])
    assert idle == {"IDLE", "DONE", "ABORTED"}
    for c in VEC["cases"]:
        slow = c["driver"] == "1.2" and c["hello"] == "1.2" and c["state"] in idle
        assert c["status_period_ms"] == (500 if slow else 50), c
    assert VEC["host"] == {"heartbeat_ms": 100, "driver_lost_ms": 1000, "idle_heartbeat_ms": 500,
                           "idle_driver_lost_ms": 2000}
    # and the shared constants (host and simulator) are the vector's
    assert (P.IDLE_STATUS_S, P.IDLE_LOST_S) == (0.5, 2.0) and P.VERSION == (1, 2)


@pytest.mark.parametrize("driver", ["1.2", "1.1"])
async def test_sim_driver_status_period_by_hello_and_state(procs, driver):
    ready = start_sim(procs, "--protocol-version", driver)
    h = await RawHost.connect(int(ready["inkjet_url"].rsplit(":", 1)[1]))
    stop = asyncio.Event()
    try:
        for hello in ("1.2", "1.1"):
            k = len(h.got)
            h.send(P.Hello(version_minor=int(hello[2]), nonce=7))
            _, rep = await h.wait(lambda m: isinstance(m, P.HelloReply), since=k)
            assert f"{rep.version_major}.{rep.version_minor}" == driver
            h.seq = rep.next_seq
            h.send(P.Abort(job_id=0, through_seq=h.seq))
            await asyncio.sleep(0.3)                 # past the answers to HELLO and ABORT
            state = "ABORTED" if rep.next_seq else "IDLE"
            assert_period(await h.status_gap(2.0), expected(driver, hello, state), f"{driver}/{hello} {state}")
            # a sequenced frame is acked at once, even while the periodic STATUS is slow
            k = len(h.got)
            t0 = time.monotonic()
            s = h.seq
            h.send(P.Configure(job_id=5, first_line=0, last_line=999, lines_per_rev=100, nozzles=16,
                               bits_per_pixel=2), sequenced=True)
            t, st = await h.wait(lambda m: isinstance(m, P.Status) and m.ack == (s + 1) % 65536, since=k)
            assert t - t0 < 0.3 and st.state == P.State.ACTIVE, (t - t0, st.state_name)
            hb = asyncio.ensure_future(h.heartbeats(stop))
            assert_period(await h.status_gap(1.0), expected(driver, hello, "ACTIVE"), f"{driver}/{hello} ACTIVE")
            stop.set()
            await hb
            stop.clear()
            k = len(h.got)
            h.send(P.Abort(job_id=0, through_seq=h.seq))
            await h.wait(lambda m: isinstance(m, P.Status) and m.state == P.State.ABORTED, 0.3, since=k)
            await asyncio.sleep(0.3)
            assert_period(await h.status_gap(2.0), expected(driver, hello, "ABORTED"), f"{driver}/{hello} ABORTED")
    finally:
        stop.set()
        await h.close()


class Raw12Driver:
    """A minimal 1.2 driver on a TCP socket: STATUS IDLE every ``status_s``, acks sequenced frames unless silent;
    records the time of every frame it receives."""

    def __init__(self, status_s: float = P.IDLE_STATUS_S):
        self.status_s = status_s
        self.frames: list[tuple[float, object]] = []
        self.expected = 0
        self.silent = False
        self.tasks: list[asyncio.Task] = []

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._conn, "127.0.0.1", 0)
        return self.server.sockets[0].getsockname()[1]

    def status(self) -> bytes:
        return P.encode(P.Status(state=P.State.IDLE, free_lines=1000, free_bytes=1 << 20), ack=self.expected)

    async def _conn(self, r, w):
        self.tasks.append(asyncio.ensure_future(self._ticker(w)))
        dec = P.FrameDecoder()
        while True:
            data = await r.read(65536)
            if not data:
                return
            for m in dec.feed(data):
                self.frames.append((time.monotonic(), m))
                if isinstance(m, P.Hello):
                    w.write(P.encode(P.HelloReply(version_minor=2, buffer_lines=1000, buffer_bytes=1 << 20,
                                                  max_nozzles=64, nonce=m.nonce, next_seq=0)))
                    w.write(self.status())
                elif isinstance(m, P.Configure) and not self.silent:
                    self.expected = (self.expected + 1) % 65536
                    w.write(self.status())

    async def _ticker(self, w):
        while True:
            await asyncio.sleep(self.status_s)
            if not self.silent:
                w.write(self.status())

    def count(self, typ, since: float) -> int:
        return sum(1 for t, m in self.frames if t >= since and isinstance(m, typ))

    async def close(self):
        for t in self.tasks:
            t.cancel()
        self.server.close()


@pytest.fixture
async def drv_link():
    drv = Raw12Driver()
    port = await drv.start()
    link = InkjetLink(f"socket://127.0.0.1:{port}")
    events: list[dict] = []
    link.add_listener(events.append)
    await link.open()
    try:
        yield drv, link, events
    finally:
        await link.close()
        await drv.close()


async def test_host_heartbeats_at_the_idle_period_and_keeps_an_idle_12_driver(drv_link):
    drv, link, events = drv_link
    await asyncio.sleep(0.3)
    t0 = time.monotonic()
    await asyncio.sleep(3.0)
    dt = time.monotonic() - t0
    beats = drv.count(P.Heartbeat, since=t0)
    # 500 ms: ~6 in 3 s (the spec's 100 ms would be ~30), and never lost although reports come every 500 ms
    assert 0.6 * dt / P.IDLE_STATUS_S <= beats <= 1.3 * dt / P.IDLE_STATUS_S + 1, beats
    assert link.connected and not [e for e in events if e["type"] == "driver_lost"], events
    assert link.stats["ticks"] < 40, link.stats         # the ticker sleeps until a heartbeat is due


async def test_idle_12_driver_going_quiet_is_lost_within_the_idle_bound(drv_link):
    drv, link, events = drv_link
    await asyncio.sleep(0.6)
    drv.silent = True
    t0 = time.monotonic()
    t_end = t0 + P.IDLE_LOST_S + 2.0
    while link.connected and time.monotonic() < t_end:
        await asyncio.sleep(0.02)
    dt = time.monotonic() - t0
    assert not link.connected and any(e["type"] == "driver_lost" for e in events), events
    # after the last report (at most one period before t0) + IDLE_LOST_S; not at the printing 1 s
    assert P.IDLE_LOST_S - P.IDLE_STATUS_S - 0.05 <= dt <= P.IDLE_LOST_S + 0.5, dt


async def test_a_frame_unacked_brings_back_the_1_s_driver_lost(drv_link):
    drv, link, events = drv_link
    await asyncio.sleep(0.6)
    drv.silent = True
    t0 = time.monotonic()
    fut = asyncio.ensure_future(link.configure(4, 16, 2, 100, 0, 9))
    t_end = t0 + 3.0
    while link.connected and time.monotonic() < t_end:
        await asyncio.sleep(0.02)
    dt = time.monotonic() - t0
    assert not link.connected, "the driver was never called lost"
    assert dt <= link.driver_timeout_s + 0.5, dt          # the spec's 1 s (from its last frame), not 2 s
    with pytest.raises(Exception):
        await asyncio.wait_for(fut, 2)
    # a heartbeat went out soon after the frame (tail-loss probe), not at the idle period
    hb = [t for t, m in drv.frames if t >= t0 and isinstance(m, P.Heartbeat)]
    assert hb and hb[0] - t0 < 0.3, hb[:3]
