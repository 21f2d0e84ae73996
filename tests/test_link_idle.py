"""The inkjet link while idle: heartbeats at the spec's period with a slow ticker, whole frames per read on
socket://, the driver-lost timeout unchanged, and a frame sent after a long idle spell still goes out and is
retransmitted at once. Judged by a raw TCP "driver" written here (it counts what arrives on its socket)."""
from __future__ import annotations

import asyncio
import time

import pytest

from helixhost import wire as P
from helixhost.wire.link import InkjetLink

pytestmark = pytest.mark.timeout(60)


class RawDriver:
    """A minimal 1.1 driver on a TCP socket: answers HELLO, sends STATUS every ``status_s`` (or a burst of
    them at once), acks sequenced frames unless told to drop them, and records every frame it receives."""

    def __init__(self, status_s: float = 0.05, drop_first_seq: int = 0):
        self.status_s = status_s
        self.frames: list[tuple[float, object]] = []     # (time, message) of every frame received
        self.expected = 0
        self.silent = False
        self.drop = drop_first_seq
        self.writer = None
        self._tasks: list[asyncio.Task] = []

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._conn, "127.0.0.1", 0)
        return self.server.sockets[0].getsockname()[1]

    def status(self, **kw) -> bytes:
        return P.encode(P.Status(free_lines=1000, free_bytes=1 << 20, **kw), ack=self.expected)

    async def _conn(self, r, w):
        self.writer = w
        self._tasks.append(asyncio.ensure_future(self._ticker(w)))
        dec = P.FrameDecoder()
        while True:
            data = await r.read(65536)
            if not data:
                return
            for m in dec.feed(data):
                self.frames.append((time.monotonic(), m))
                if isinstance(m, P.Hello):
                    w.write(P.encode(P.HelloReply(version_minor=1, buffer_lines=1000, buffer_bytes=1 << 20, max_nozzles=64,
                                                  nonce=m.nonce, next_seq=0)))
                elif isinstance(m, (P.Configure, P.StopAt)):
                    if self.drop > 0:
                        self.drop -= 1
                        continue
                    if m.seq == self.expected:
                        self.expected = (self.expected + 1) % 65536
                    if not self.silent:
                        w.write(self.status())

    async def _ticker(self, w):
        while True:
            await asyncio.sleep(self.status_s)
            if not self.silent:
                w.write(self.status())

    def count(self, kind, since: float = 0.0) -> int:
        return sum(1 for t, m in self.frames if isinstance(m, kind) and t >= since)

    async def close(self):
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self.writer is not None:
            self.writer.close()
        self.server.close()
        await self.server.wait_closed()


@pytest.fixture
async def driver_and_link():
    made = []

    async def make(**kw):
        drv = RawDriver(**kw)
        port = await drv.start()
        link = InkjetLink(f"socket://127.0.0.1:{port}")
        made.append((drv, link))
        await link.open()
        return drv, link

    yield make
    for drv, link in made:
        await link.close()
        await drv.close()


async def test_idle_link_heartbeats_at_the_spec_period_with_a_slow_ticker(driver_and_link):
    drv, link = await driver_and_link()
    await asyncio.sleep(0.3)
    t0, ticks0 = time.monotonic(), link.stats["ticks"]
    await asyncio.sleep(2.0)
    dt = time.monotonic() - t0
    beats = drv.count(P.Heartbeat, since=t0)
    # PROTOCOL.md section 3: a HEARTBEAT when the host has sent nothing for 100 ms (the driver's host-lost
    # timeout is 1 s): ~20 in 2 s, as before; judged by what arrived on the driver's socket
    assert 0.7 * dt / link.heartbeat_s <= beats <= 1.2 * dt / link.heartbeat_s + 1, beats
    gaps = [b - a for (a, m), (b, n) in zip(drv.frames, drv.frames[1:]) if a >= t0]
    assert max(gaps) < 0.5, f"the host went quiet for {max(gaps):.2f} s while idle"
    # the ticker wakes about once per heartbeat (it woke every 10 ms: ~200 times in 2 s)
    ticks = link.stats["ticks"] - ticks0
    assert ticks <= 2.0 * dt / link.heartbeat_s, ticks


async def test_socket_reads_take_whole_frames_not_bytes(driver_and_link):
    drv, link = await driver_and_link()
    await asyncio.sleep(0.2)
    r0, f0, b0 = link.stats["rx_reads"], link.stats["frames_rx"], link.stats["bytes_rx"]
    burst = b"".join(drv.status(uptime_ms=i) for i in range(50))
    drv.writer.write(burst)
    await drv.writer.drain()
    await asyncio.sleep(0.5)
    frames, reads, nbytes = (link.stats["frames_rx"] - f0, link.stats["rx_reads"] - r0,
                             link.stats["bytes_rx"] - b0)
    assert frames >= 50 and nbytes >= len(burst)
    # byte by byte (pyserial's socket in_waiting is 0 or 1) this was one read per byte: ~3,000 here
    assert reads <= frames, (reads, frames, nbytes)


async def test_driver_lost_is_still_detected_on_time_when_idle(driver_and_link):
    drv, link = await driver_and_link()
    lost = []
    link.add_listener(lambda ev: lost.append((time.monotonic(), ev)) if ev["type"] == "driver_lost" else None)
    await asyncio.sleep(0.3)
    drv.silent = True
    t_last = max(t for t, _ in drv.frames) if drv.frames else time.monotonic()
    t_quiet = time.monotonic()
    while not lost and time.monotonic() - t_quiet < 3.0:
        await asyncio.sleep(0.01)
    assert lost, "no driver_lost event 3 s after the driver went quiet"
    dt = lost[0][0] - t_quiet
    # driver_timeout_s = 1 s after the last frame the host heard; a slow ticker must not add a heartbeat period
    assert link.driver_timeout_s - 0.1 <= dt <= link.driver_timeout_s + 0.35, (dt, t_last)
    assert not link.connected


async def test_a_frame_after_a_long_idle_goes_out_at_once_and_a_lost_one_is_resent_fast(driver_and_link):
    drv, link = await driver_and_link(drop_first_seq=1)
    await asyncio.sleep(1.0)                  # long idle: the ticker sleeps a heartbeat period at a time
    t0 = time.monotonic()
    await asyncio.wait_for(link.stop_at(100), 5)      # the driver drops its first copy: a retransmit acks it
    dt = time.monotonic() - t0
    sent = [t for t, m in drv.frames if isinstance(m, P.StopAt)]
    assert len(sent) >= 2, "the dropped frame was never sent again"
    assert sent[0] - t0 < 0.05, f"the frame left {sent[0] - t0:.3f} s after the call"
    # this driver never NAKs: the fast ticker's RTO (1 s initial) resends it, not an idle tick later
    assert dt < 1.5, dt


def _raw_frame(typ: int, payload: bytes = b"", flags: int = 0) -> bytes:
    """A frame built here from PROTOCOL.md section 2 (not the host's encoder): intact CRCs, any content."""
    import struct
    import zlib
    head = struct.pack("<BBHHH", typ, flags, 0, 0, len(payload))
    body = head + struct.pack("<H", zlib.crc32(head) & 0xFFFF) + payload
    return P.SYNC + body + struct.pack("<I", zlib.crc32(body))


async def test_a_bad_message_from_the_driver_is_logged_once_per_period_and_ignored(driver_and_link, caplog):
    drv, link = await driver_and_link()
    await asyncio.sleep(0.2)
    caplog.set_level("WARNING", logger="helixhost.link")
    drv.writer.write(_raw_frame(0x7E, b"\x01\x02") * 5)      # an unknown type, five times in a row
    await drv.writer.drain()
    for _ in range(200):
        if link.stats.get("bad_messages", 0) >= 5:
            break
        await asyncio.sleep(0.01)
    assert link.stats["bad_messages"] == 5, link.stats
    said = [r.getMessage() for r in caplog.records if "bad message" in r.getMessage()]
    assert len(said) == 1, said                               # once per period, not once per frame
    assert "0x7e" in said[0] and "unknown message type" in said[0] and link.url in said[0], said[0]
    assert link.connected                                    # ignored: the link goes on
