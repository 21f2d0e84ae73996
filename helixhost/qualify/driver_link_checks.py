"""The driver conformance checks of the link: HELLO and versions (PROTOCOL.md sections 4, 9), the STATUS period
and acks, sequence gaps and heartbeats (section 3), the receiver's handling of bad frames (section 2).
Each is a function of the :class:`~helixhost.qualify.driver_session.DriverSession` returning its detail line."""
from __future__ import annotations

import asyncio
import time
import zlib

import numpy as np

from .. import wire as P
from .driver_session import BPP, NOZZLES, SEQ_MOD, CheckSkipped, DriverSession, ensure, raw_frame


async def c_hello(ds: DriverSession):
    rep, nonce, m = await ds.hello()
    ensure(rep is not None, "no HELLO_REPLY within 3 s")
    ensure(rep.nonce == nonce, f"HELLO_REPLY nonce 0x{rep.nonce:08x}, the HELLO sent 0x{nonce:08x}")
    ensure(rep.version_major == 1, f"HELLO_REPLY version {rep.version_major}.{rep.version_minor}, expected 1.x")
    ensure(64 <= rep.max_payload <= P.MAX_PAYLOAD, f"max_payload {rep.max_payload} outside 64..{P.MAX_PAYLOAD}")
    ensure(rep.buffer_lines >= 1 and rep.buffer_bytes >= 1, "buffer_lines / buffer_bytes is 0")
    ensure(rep.bpp_mask & 0b10110 and not rep.bpp_mask & ~0b10110 & 0xFF,
           f"bpp_mask 0x{rep.bpp_mask:02x}: only bits 1, 2, 4 may be set, at least one")
    ensure(rep.bpp_mask & (1 << BPP), f"bpp_mask 0x{rep.bpp_mask:02x} lacks 2 bpp (the suite's jobs need it)")
    if rep.version_minor >= 1:
        ensure(rep.codec_mask & 0b10, f"codec_mask 0x{rep.codec_mask:02x} lacks codec 1 (every 1.x driver)")
        ts = await ds.link.wait(lambda x: isinstance(x, P.TileStatus), 0.5, m)
        order = [x for x in ds.link.since(m) if x is rep or x is ts]
        ensure(ts is not None and order == [rep, ts], "a 1.1 driver must send TILE_STATUS right after its "
                                                      "HELLO_REPLY to a 1.1 HELLO")
    rep2, _, _ = await ds.hello()
    ensure(rep2 is not None and rep2.next_seq == rep.next_seq,
           f"a second HELLO changed next_seq {rep.next_seq} -> {rep2.next_seq if rep2 else None} (the driver "
           f"never resets expected)")
    return (f"{rep.firmware!r} {rep.version_major}.{rep.version_minor}, buffer {rep.buffer_lines} lines / "
            f"{rep.buffer_bytes} B, max_payload {rep.max_payload}, codecs {sorted(P.codecs_of(rep.codec_mask))}")


async def c_version(ds: DriverSession):
    rep, _, m = await ds.hello(1, 0)
    ensure(rep is not None, "no HELLO_REPLY to a 1.0 HELLO")
    await asyncio.sleep(0.3)
    ts = ds.link.since(m, P.TileStatus)
    ensure(not ts, "TILE_STATUS sent to a 1.0 host (it does not know the message)")
    m = ds.link.mark()
    ds.link.send(P.Hello(version_major=2, version_minor=0, nonce=5))
    await ds.expect_error(m, P.ErrorCode.VERSION, P.Hello.TYPE, 0, "HELLO 2.0")
    return "1.0 HELLO: no TILE_STATUS; 2.0 HELLO: ERROR VERSION"


async def c_status(ds: DriverSession):
    m = ds.link.mark()
    t0 = time.monotonic()
    await asyncio.sleep(1.0)
    sts = ds.link.since(m, P.Status)
    dt = time.monotonic() - t0
    ensure(len(sts) >= 3, f"{len(sts)} STATUS in {dt:.2f} s; the driver sends one every 50 ms")
    t = [a for a, x in ds.link.inbox[m:] if isinstance(x, P.Status)]
    gap = float(np.median(np.diff(t)))
    ensure(gap <= 0.1, f"STATUS every {gap * 1000:.0f} ms (median of {len(t) - 1} gaps); the driver sends one "
                       f"every 50 ms when nothing else happens")
    bad = [s.ack for s in sts if s.ack != ds.seq]
    ensure(not bad, f"STATUS ack {bad[0] if bad else ''} while the driver expects {ds.seq}")
    return f"{len(sts)} STATUS in {dt:.2f} s (median gap {gap * 1000:.0f} ms), ack = {ds.seq}"


async def c_idle_status(ds: DriverSession):
    if (ds.info.version_major, ds.info.version_minor) < (1, 2):
        raise CheckSkipped(f"a {ds.info.version_major}.{ds.info.version_minor} board (the idle period is 1.2)")
    slow, lo, hi = P.IDLE_STATUS_S, 0.6 * P.IDLE_STATUS_S, 1.5 * P.IDLE_STATUS_S
    rep, _, _ = await ds.hello(minor=2)
    ensure(rep is not None, "no HELLO_REPLY to a 1.2 HELLO")
    await ds.abort_all()
    await asyncio.sleep(0.2)                 # the answers to HELLO and ABORT are not periodic
    n, gap = await ds.status_gaps(4 * slow)
    ensure(lo <= gap <= hi, f"HELLO 1.2, no job: STATUS every {gap * 1000:.0f} ms ({n} in {4 * slow:g} s), "
                            f"expected {slow * 1000:.0f} ms (section 3, Idle STATUS period)")
    await ds.configure(0, 999)
    n2, gap2 = await ds.status_gaps(0.6)
    ensure(gap2 <= 0.1, f"HELLO 1.2, a job ACTIVE: STATUS every {gap2 * 1000:.0f} ms, expected 50 ms")
    await ds.abort_all()
    rep, _, _ = await ds.hello(minor=1)
    await asyncio.sleep(0.1)
    n3, gap3 = await ds.status_gaps(0.6)
    ensure(gap3 <= 0.1, f"HELLO 1.1 after 1.2, no job: STATUS every {gap3 * 1000:.0f} ms, expected 50 ms "
                        f"(each HELLO asks anew)")
    return (f"idle {gap * 1000:.0f} ms after HELLO 1.2, {gap2 * 1000:.0f} ms with a job, "
            f"{gap3 * 1000:.0f} ms idle after HELLO 1.1")


async def c_bad_message(ds: DriverSession):
    job = ds.next_job()
    await ds.configure(0, 999, job_id=job)
    m = ds.link.mark()
    ds.link.send_raw(raw_frame(0x7E, 0, 0, b""))
    await ds.expect_error(m, P.ErrorCode.BAD_MESSAGE, 0x7E, 0, "a frame of unknown type 0x7e")
    m = ds.link.mark()
    s = ds.seq
    ds.link.send_raw(raw_frame(P.StopAt.TYPE, 1, s, b"\x01\x00"))
    ds.seq = (s + 1) % SEQ_MOD
    await ds.expect_error(m, P.ErrorCode.BAD_MESSAGE, P.StopAt.TYPE, s, "STOP_AT with a 2-byte payload")
    await ds.acked(m, what="the bad STOP_AT (a bad message in order is acked)")
    m = ds.link.mark()
    s = ds.sseq(P.Configure(job_id=job + 1, first_line=0, last_line=9, lines_per_rev=ds.L, nozzles=NOZZLES,
                              bits_per_pixel=BPP, reserved=1))
    await ds.expect_error(m, P.ErrorCode.BAD_MESSAGE, P.Configure.TYPE, s, "CONFIGURE with reserved byte 19 = 1")
    st = await ds.acked(m, what="the CONFIGURE with a reserved byte")
    ensure(st.job_id == job, f"a CONFIGURE with a non-zero reserved byte was executed (job {st.job_id})")
    m = ds.link.mark()
    s = ds.seq
    ds.link.send_raw(raw_frame(P.Heartbeat.TYPE, 1, s, b"\0\0\0\0"))     # wrong flags, in order
    ds.seq = (s + 1) % SEQ_MOD
    await ds.expect_error(m, P.ErrorCode.BAD_MESSAGE, P.Heartbeat.TYPE, s, "HEARTBEAT with flag SEQUENCED")
    await ds.acked(m, what="the HEARTBEAT with flag SEQUENCED (in order: acked)")
    return "unknown type, short payload, reserved byte, wrong flags: BAD_MESSAGE; in-order ones acked"


async def c_bad_crc(ds: DriverSession):
    job = ds.next_job()
    await ds.configure(0, 999, job_id=job)
    st0 = await ds.status()
    m = ds.link.mark()
    frame = bytearray(P.encode(P.StopAt(line=10), seq=ds.seq))
    frame[13] ^= 0x10                                  # a payload bit: only the frame CRC can see it
    ds.link.send_raw(bytes(frame))
    await asyncio.sleep(0.3)
    sts = ds.link.since(m, P.Status)
    ensure(sts, "no STATUS for 0.3 s")
    ensure(all(s.ack == ds.seq for s in sts), f"a frame with a bad CRC was acked (ack {sts[-1].ack})")
    ensure(all(s.stop_line == st0.stop_line for s in sts), "a frame with a bad CRC was executed (stop_line moved)")
    ensure((sts[-1].crc_errors - st0.crc_errors) & 0xFFFFFFFF >= 1,
           f"STATUS crc_errors did not grow ({st0.crc_errors} -> {sts[-1].crc_errors})")
    ensure(not ds.link.since(m, P.Error), "an ERROR answered a corrupt frame (only intact frames are answered)")
    m = ds.link.mark()
    ds.sseq(P.StopAt(line=10))
    st = await ds.acked(m, what="the intact STOP_AT after the corrupt one")
    ensure(st.stop_line == 10, f"the intact STOP_AT(10) gave stop_line {st.stop_line}")
    return f"dropped and counted (crc_errors {st0.crc_errors} -> {sts[-1].crc_errors}), then the intact copy taken"


async def c_oversize(ds: DriverSession):
    job = ds.next_job()
    await ds.configure(0, 999, job_id=job)
    st0 = await ds.status()
    n = min(ds.info.max_payload, P.MAX_PAYLOAD) + 1
    head = bytes([P.StopAt.TYPE, 1]) + (ds.seq).to_bytes(2, "little") + b"\0\0" + n.to_bytes(2, "little")
    hdr = P.SYNC + head + (zlib.crc32(head) & 0xFFFF).to_bytes(2, "little")
    m = ds.link.mark()
    ds.link.send_raw(hdr + P.encode(P.StopAt(line=20), seq=ds.seq))
    ds.seq = (ds.seq + 1) % SEQ_MOD
    st = await ds.status(lambda s: s.ack == ds.seq, 0.6, since=m)
    ensure(st is not None, f"a header announcing {n} bytes (more than max_payload {ds.info.max_payload}) was "
                           f"not rejected at once: the intact frame right behind it was not acked in 0.6 s")
    ensure(st.stop_line == 20, f"the frame behind the oversize header gave stop_line {st.stop_line}, expected 20")
    ensure((st.crc_errors - st0.crc_errors) & 0xFFFFFFFF >= 1, "the oversize header was not counted in crc_errors")
    return f"len {n} rejected at once, the next frame taken"


async def c_sequence(ds: DriverSession):
    job = ds.next_job()
    await ds.configure(0, 999, job_id=job)
    s = ds.seq
    a, b = ds.block(0, 10, 1), ds.block(10, 10, 2)
    m = ds.link.mark()
    ds.link.send(b, seq=s + 1)                     # a (seq s) is "lost"
    st = await ds.status(lambda x: x.flags & P.Status.FLAG_NAK, 1.0, since=m)
    ensure(st is not None, f"a frame after a gap (seq {s + 1} while {s} is expected): no STATUS with NAK")
    ensure(st.ack == s and st.buffered_end == 0, f"the frame after the gap was taken (ack {st.ack}, "
                                                 f"buffered_end {st.buffered_end})")
    m = ds.link.mark()
    ds.link.send(a, seq=s)
    ds.link.send(b, seq=s + 1)                      # retransmit from ack
    ds.seq = (s + 2) % SEQ_MOD
    st = await ds.acked(m, what="the retransmitted frames")
    ensure(st.buffered_end == 20, f"after the retransmit buffered_end is {st.buffered_end}, expected 20")
    m = ds.link.mark()
    ds.link.send(a, seq=s)                          # a duplicate
    await asyncio.sleep(0.2)
    sts = ds.link.since(m, P.Status)
    ensure(sts and sts[-1].ack == ds.seq and sts[-1].buffered_end == 20,
           "a duplicate frame changed ack or the buffer")
    await ds.no_error(m, "a duplicate frame", 0.05)
    return f"NAK on the gap, retransmit taken (ack {ds.seq}), duplicate re-acked and ignored"


async def c_heartbeat(ds: DriverSession):
    await ds.configure(0, 999)
    m = ds.link.mark()
    await asyncio.sleep(1.6)
    bad = [s for s in ds.link.since(m, P.Status) if s.state != P.State.ACTIVE or s.faults & P.Fault.HOST_LOST]
    ensure(not bad, f"with only HEARTBEATs every 100 ms the driver went {bad[0].state_name if bad else ''} "
                    f"(faults {bad[0].fault_names if bad else ''})")
    return "1.6 s of heartbeats only: still ACTIVE"


async def c_host_lost(ds: DriverSession):
    st0 = await ds.configure(0, 999)
    ds.keepalive = False
    t0 = time.monotonic()
    m = ds.link.mark()
    st = await ds.status(lambda x: x.state == P.State.HOST_LOST, 3.0, since=m)
    dt = time.monotonic() - t0
    ensure(st is not None, "3 s without any frame: the driver did not go HOST_LOST")
    ensure(dt >= 0.8, f"HOST_LOST after {dt:.2f} s of silence, host_timeout is 1 s")
    ensure(st.faults & P.Fault.HOST_LOST, "HOST_LOST without the fault bit 0x02")
    ensure(st.last_fired == st0.last_fired, "last_fired changed while the host was lost")
    ds.keepalive = True
    m = ds.link.mark()
    await asyncio.sleep(0.4)
    sts = ds.link.since(m, P.Status)
    ensure(sts and all(s.state == P.State.HOST_LOST for s in sts),
           "HEARTBEATs after HOST_LOST changed the state (only CONFIGURE or ABORT leave it)")
    st = await ds.configure(0, 999)
    ensure(st.faults == 0, f"CONFIGURE after HOST_LOST left faults {st.fault_names}")
    return f"HOST_LOST after {dt:.2f} s; heartbeats keep it; CONFIGURE leaves it"
