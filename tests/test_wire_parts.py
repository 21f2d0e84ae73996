"""The inkjet link's parts, each alone: the transport over a real socket (bytes both ways, a peer that goes
away and comes back), and the send window with a recording sender and hand-made driver reports (the window
is the thing under test, not the port). The whole link over the simulator is tests/test_link*.py."""
from __future__ import annotations

import asyncio
import socket

import loopwatch

import numpy as np
import pytest

from helixhost import wire as P
from helixhost.wire.reliable import SendWindow, Tx
from helixhost.wire.transport import SerialTransport

pytestmark = pytest.mark.timeout(30)


async def wait_until(pred, timeout=5.0):
    t_end = asyncio.get_running_loop().time() + timeout
    while not pred():
        if asyncio.get_running_loop().time() > t_end:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.01)


async def opened(on_bytes, on_failed, on_reopened):
    """A listening socket and a transport opened to it: (server socket, its port, the transport, the peer)."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(2)
    srv.setblocking(False)
    port = srv.getsockname()[1]
    tr = SerialTransport(f"socket://127.0.0.1:{port}", reconnect=True)
    tr.REOPEN_FIRST_S = 0.05
    opening = asyncio.ensure_future(tr.open(on_bytes, on_failed, on_reopened))
    peer, _ = await asyncio.get_running_loop().sock_accept(srv)
    await opening
    return srv, port, tr, peer


async def test_transport_over_a_socket_carries_bytes_and_reopens_after_the_peer_goes():
    loop = asyncio.get_running_loop()
    got, failed, reopened = bytearray(), [], []
    srv, port, tr, peer = await opened(got.extend, failed.append, lambda: reopened.append(1))
    try:
        assert tr.ok and tr.problem() is None
        await loop.sock_sendall(peer, b"hello host")
        await wait_until(lambda: bytes(got) == b"hello host")
        tr.write(b"hello peer")
        assert await asyncio.wait_for(loop.sock_recv(peer, 100), 5) == b"hello peer"
        peer.close()                                 # the peer goes: the read fails, the port is closed
        await wait_until(lambda: failed)
        assert not tr.ok or reopened                 # down (or already back: the listener still accepts)
        assert f"127.0.0.1:{port}" in failed[0] and "reconnect it" in failed[0]
        peer2, _ = await asyncio.wait_for(loop.sock_accept(srv), 5)   # the reader reopened the URL by itself
        await wait_until(lambda: reopened and tr.ok)
        tr.write(b"again")
        assert await asyncio.wait_for(loop.sock_recv(peer2, 100), 5) == b"again"
        peer2.close()
    finally:
        await tr.close()
        srv.close()
    assert not tr.ok


async def test_transport_names_the_device_while_it_cannot_reopen():
    failed = []
    srv, port, tr, peer = await opened(lambda d: None, failed.append, lambda: None)
    try:
        srv.close()                                  # nothing listens any more: every reopen fails
        peer.close()
        await wait_until(lambda: failed and tr.reopen_attempts >= 2)
        text = tr.problem()
        assert text is not None and f"socket://127.0.0.1:{port}" in text and "reopening it fails" in text
        assert "next attempt in" in text
    finally:
        await tr.close()


async def test_transport_close_holds_no_loop_and_writes_nothing_after_it():
    """pyserial's socket:// close sleeps 0.3 s: on the loop that was a 300 ms callback every close (the loop
    watch, net of run-queue wait). Closed on a worker thread now; when close returns, both threads have ended
    and a frame written after it reaches nothing (the peer sees the end of the stream, no bytes)."""
    loop = asyncio.get_running_loop()
    srv, port, tr, peer = await opened(lambda d: None, lambda t: None, lambda: None)
    threads = list(tr._threads)
    try:
        tr.write(b"before")
        assert await asyncio.wait_for(loop.sock_recv(peer, 100), 5) == b"before"
        with loopwatch.watching() as w:
            await tr.close()
        assert threads and not any(t.is_alive() for t in threads)
        tr.write(b"after close")
        assert await asyncio.wait_for(loop.sock_recv(peer, 100), 5) == b""
        held = [r for r in w.slow if "transport.py" in str(r.get("host_code"))]
        assert not held, f"close held the loop: {held}"
    finally:
        await tr.close()
        peer.close()
        srv.close()


def block(first, count, nbytes=100):
    return P.LineBlock(first_line=first, count=count, nozzles=8, bits_per_pixel=2, data=b"\0" * nbytes)


def status(ack, free_lines=10_000, free_bytes=1 << 20, flags=0, crc_errors=0):
    return P.Status(state=P.State.ACTIVE, free_lines=free_lines, free_bytes=free_bytes, flags=flags,
                    crc_errors=crc_errors, ack=ack)


def queued(win, msg, loop):
    tx = Tx(msg, loop.create_future(), loop.create_future())
    win.queue(tx)
    return tx


async def test_window_holds_frames_beyond_its_size_and_beyond_the_credits():
    loop = asyncio.get_running_loop()
    sent = []
    win = SendWindow(sent.append, window_frames=2)
    txs = [queued(win, block(i * 10, 10), loop) for i in range(3)]
    win.pump(status(0))
    assert len(sent) == 2 and len(win.unacked) == 2 and len(win.pending) == 1   # the window is full
    assert [P.FrameDecoder().feed(f)[0].first_line for f in sent] == [0, 10]
    win.take_status(status(1), loop.time())                                    # frame 0 acked
    assert txs[0].acked_fut.done() and not txs[1].acked_fut.done()
    win.pump(status(1, free_lines=15))                                          # 10 unacked + 10 > 15: no credit
    assert len(sent) == 2 and win.stats["credit_waits"] == 1
    win.pump(status(1, free_lines=20))
    assert len(sent) == 3 and win.seq == 3


async def test_window_retransmits_on_a_nak_and_backs_off_on_the_timer():
    loop = asyncio.get_running_loop()
    sent = []
    win = SendWindow(sent.append, rto_initial_s=0.5, rto_min_s=0.25, rto_max_s=2.0)
    for i in range(3):
        queued(win, block(i * 10, 10), loop)
    win.pump(status(0))
    first = list(sent)
    win.take_status(status(1, flags=P.Status.FLAG_NAK), loop.time() + 0.01)   # frame 0 in, a gap after it
    assert sent[3:] == first[1:] and win.stats["naks"] == 1 and win.stats["retransmits"] == 2
    assert win.srtt is not None and win.rto >= 0.25                              # frame 0 gave an RTT sample
    rto = win.rto
    t0 = win.timer_t0
    win.check_timer(t0 + rto / 2, last_status_t=t0 + 1.0)                       # not yet due
    assert len(sent) == 5
    win.check_timer(t0 + rto + 0.1, last_status_t=t0 + 1.0)                     # due, and the driver spoke since
    assert len(sent) == 7 and win.rto == min(2.0, rto * 2) and win.retx_log[-1]["why"] == "rto"
    win.check_timer(win.timer_t0 + win.rto + 0.1, last_status_t=win.timer_t0)   # the driver said nothing since
    assert len(sent) == 7


async def test_window_paces_its_nak_retransmits_to_what_the_link_carries(monkeypatch):
    """A frame lost for good (the pause test's proxy swallows every STOP_AT): each copy of the frames after it
    that reaches the driver shows it the gap again, and each heartbeat probe too, so NAKs keep coming. Those that
    come while the last retransmission is still on the wire (its own wire time) answer copies sent before it:
    no new loss. Retransmitting on each queued copies faster than the link carries them (4.4 MB in a 16 s pause,
    the resume's CONFIGURE behind them, > 10 s under load); and while the same frame stays lost (the ack does
    not move) each further retransmission waits twice as long as the last, up to rto_max_s."""
    from helixhost.wire import reliable
    clock = [1000.0]
    monkeypatch.setattr(reliable, "time", type("T", (), {"monotonic": staticmethod(lambda: clock[0])}))
    loop = asyncio.get_running_loop()
    sent = []
    win = SendWindow(sent.append, baudrate=3_000_000, rto_max_s=2.0)
    for i in range(6):
        queued(win, block(i * 10, 10, nbytes=4000), loop)
    win.pump(status(0))
    clock[0] += win.wire_s(win.unacked[0]) + 0.001
    win.take_status(status(1), clock[0])                     # frame 0 acked: srtt ~1 ms
    assert win.srtt and win.srtt < 0.01
    wire = sum(win.wire_s(t) for t in win.unacked.values())  # ~67 ms: 5 frames of 4 kB at 3 Mbaud
    naks = []

    def nak(dt, ack=1):                                      # a NAK dt s later: did it retransmit?
        clock[0] += dt
        n = win.stats["retransmit_events"]
        win.take_status(status(ack, flags=P.Status.FLAG_NAK), clock[0])
        if win.stats["retransmit_events"] > n:
            naks.append(clock[0])
            return True
        return False
    assert nak(0.001) and win.stats["retransmits"] == 5      # frame 1 lost: the window again, at once
    assert not any([nak(wire / 10) for _ in range(9)]), win.retx_log    # copies still on their way
    while clock[0] - naks[0] < 30.0:                         # frame 1 stays lost: a NAK every 5 ms for 30 s
        nak(0.005)
    d = [b - a for a, b in zip(naks, naks[1:])]
    assert d and min(d) > wire, d                            # never faster than the link carries the window
    assert all(b > a - 0.006 for a, b in zip(d, d[1:])), d   # backing off (to a NAK) while the ack does not move
    assert max(d) <= 2.0 + 0.006 and len(naks) < 30, d       # ... to rto_max_s (the timer's own pace)
    clock[0] += 0.005
    win.take_status(status(2), clock[0])                     # frame 1 got through: the next loss is a new one
    assert nak(wire + 0.005, ack=2)


async def test_window_sees_a_driver_that_restarted():
    loop = asyncio.get_running_loop()
    win = SendWindow(lambda f: None)
    win.seq = 40_000
    txs = [queued(win, P.StopAt(line=i), loop) for i in range(2)]
    win.pump(None)
    assert win.ack_in_window(40_000) and win.ack_in_window(40_002) and not win.ack_in_window(0)
    win.restart_at(0, RuntimeError("restarted"))
    assert win.seq == 0 and not win.unacked
    assert all(isinstance(t.acked_fut.exception(), RuntimeError) for t in txs)


def test_the_window_encodes_what_the_format_decodes():
    win = SendWindow(lambda f: None)
    sent = []
    win.send_raw = sent.append
    lv = np.zeros((4, 8), np.uint8)
    b = P.encode_line_blocks(100, lv, 2)[0]
    loop = asyncio.new_event_loop()
    try:
        queued(win, b, loop)
        win.pump(status(0))
    finally:
        loop.close()
    m = P.FrameDecoder().feed(sent[0])[0]
    assert isinstance(m, P.LineBlock) and m.first_line == 100 and m.seq == 0
