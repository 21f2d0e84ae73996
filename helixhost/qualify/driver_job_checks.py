"""The driver conformance checks of a job: CONFIGURE, LINES, STOP_AT and ABORT (PROTOCOL.md sections 4, 5),
credits (section 3), the tile upload and the codecs' bad blocks (sections 4, 6, 6b); none moves the encoder.
Each is a function of the :class:`~helixhost.qualify.driver_session.DriverSession` returning its detail line."""
from __future__ import annotations

import asyncio
import json

import numpy as np

from .. import wire as P
from .driver_session import (BPP, NOZZLES, SEQ_MOD, VECTORS, CheckIncomplete, CheckSkipped, DriverSession, ensure,
                             fields_of, raw_frame)


async def c_configure(ds: DriverSession):
    job = ds.next_job()
    st = await ds.configure(1000, 1999, job_id=job)
    i = ds.info
    for k, want in (("next_line", 1000), ("buffered_end", 1000), ("last_fired", 999), ("stop_line", 1999),
                    ("faults", 0), ("free_lines", i.buffer_lines), ("free_bytes", i.buffer_bytes)):
        ensure(getattr(st, k) == want, f"after CONFIGURE 1000..1999: {k} = {getattr(st, k)}, expected {want}")
    return "job, lines, faults and credits as section 5 says"


async def c_bad_config(ds: DriverSession):
    job = ds.next_job()
    await ds.configure(0, 999, job_id=job)
    base = dict(job_id=job + 1, first_line=0, last_line=99, lines_per_rev=ds.L, nozzles=NOZZLES,
                bits_per_pixel=BPP)
    bad = [("nozzles 0", dict(nozzles=0)), ("bpp 3", dict(bits_per_pixel=3)),
           ("lines_per_rev 0", dict(lines_per_rev=0)), ("last_line < first_line", dict(first_line=10, last_line=9))]
    if ds.codec2:        # the 28-byte CONFIGURE is a 1.1 message (a 1.0 board: BAD_MESSAGE, section 9)
        bad += [("codec 3", dict(codec=3)), ("codec 2 with a tile it does not hold", dict(codec=2, tile_id=0x7E57AB1E))]
    if ds.info.max_nozzles < 65535:
        bad.append(("nozzles > max_nozzles", dict(nozzles=ds.info.max_nozzles + 1)))
    W = (ds.info.max_payload - 64) * 8 // BPP + 16    # nozzles whose 2-bpp line is > max_payload - 64 bytes
    if W <= 65535:
        bad.append((f"{W} nozzles: a line larger than a frame", dict(nozzles=W)))
    for what, kw in bad:
        m = ds.link.mark()
        s = ds.sseq(P.Configure(**{**base, **kw}))
        await ds.expect_error(m, P.ErrorCode.BAD_CONFIG, P.Configure.TYPE, s, f"CONFIGURE with {what}")
        st = await ds.acked(m, what=f"the refused CONFIGURE ({what})")
        ensure(st.job_id == job and st.state == P.State.ACTIVE,
               f"after a refused CONFIGURE ({what}) the job is {st.job_id} {st.state_name}, expected {job} ACTIVE")
    return f"{len(bad)} invalid CONFIGUREs refused, acked, the job kept"


async def c_lines_errors(ds: DriverSession):
    await ds.abort_all()
    m = ds.link.mark()
    s = ds.sseq(ds.block(0, 10))
    await ds.expect_error(m, P.ErrorCode.NO_JOB, P.LineBlock.TYPE, s, "LINES after ABORT (no job)")
    m = ds.link.mark()
    s = ds.sseq(P.StopAt(line=5))
    await ds.expect_error(m, P.ErrorCode.NO_JOB, P.StopAt.TYPE, s, "STOP_AT after ABORT (no job)")
    await ds.configure(0, 99)
    m = ds.link.mark()
    s = ds.sseq(ds.block(10, 5))
    await ds.expect_error(m, P.ErrorCode.OUT_OF_RANGE, P.LineBlock.TYPE, s, "LINES from 10 when 0 is next (gap)")
    m = ds.link.mark()
    s = ds.sseq(ds.block(90, 20))
    await ds.expect_error(m, P.ErrorCode.OUT_OF_RANGE, P.LineBlock.TYPE, s,
                            "LINES 90..109 in a job ending at 99")
    st = await ds.acked(m, what="the refused blocks")
    ensure(st.buffered_end == 0, f"refused blocks were buffered (buffered_end {st.buffered_end})")
    return "NO_JOB, OUT_OF_RANGE (gap, past last_line), nothing buffered"


async def c_credits(ds: DriverSession):
    job = ds.next_job()
    st0 = await ds.configure(0, 60000, job_id=job)
    BL, BB = ds.info.buffer_lines, ds.info.buffer_bytes
    ensure(st0.free_lines == BL and st0.free_bytes == BB, f"fresh job: free {st0.free_lines} / {st0.free_bytes}, "
                                                          f"HELLO_REPLY says {BL} / {BB}")
    b1, b2, b3 = ds.block(0, 100, 1), ds.block(50, 100, 2), ds.block(0, 100, 1)
    steps = [(b1, BL - 100, BB - b1.nbytes, 100, "block 0..99"),
             (b2, BL - 150, BB - b1.nbytes - b2.nbytes, 150,
              "block 50..149 (50 leading lines dropped: whole payload charged, 50 lines)"),
             (b3, BL - 150, BB - b1.nbytes - b2.nbytes, 150, "block 0..99 again (all lines dropped: charged nothing)")]
    for b, fl, fb, be, what in steps:
        m = ds.link.mark()
        ds.sseq(b)
        st = await ds.acked(m, what=what)
        ensure((st.free_lines, st.free_bytes, st.buffered_end) == (fl, fb, be),
               f"after {what}: free_lines {st.free_lines}, free_bytes {st.free_bytes}, buffered_end "
               f"{st.buffered_end}; expected {fl}, {fb}, {be}")
    n = st.free_lines + 1
    if n <= 0xFFFF:
        big = P.LineBlock(first_line=150, count=n, nozzles=NOZZLES, bits_per_pixel=BPP,
                          data=bytes([0x7F] * (n // 64) + ([0x40 + n % 64 - 1] if n % 64 else [])))
        m = ds.link.mark()
        s = ds.sseq(big)
        await ds.expect_error(m, P.ErrorCode.OVERRUN, P.LineBlock.TYPE, s, f"a block of {n} lines with "
                                                                           f"{n - 1} free")
        st2 = await ds.acked(m, what="the OVERRUN block")
        st2 = await ds.status(lambda x: x.faults & P.Fault.OVERRUN, 0.5, since=m)
        ensure(st2 is not None and st2.buffered_end == 150 and st2.free_lines == st.free_lines,
               "OVERRUN: fault not set or the block was (partly) taken")
        extra = "; OVERRUN refused"
    else:
        extra = f"; OVERRUN not checked (free_lines {n - 1} > a block's 65535)"
    return "credits per block as section 3 says" + extra


async def c_abort(ds: DriverSession):
    job = ds.next_job()
    await ds.configure(0, 999, job_id=job)
    m = ds.link.mark()
    ds.sseq(ds.block(0, 50))
    await ds.acked(m, what="a block")
    m = ds.link.mark()
    ds.link.send(P.Abort(job_id=job, through_seq=ds.seq))
    st = await ds.status(lambda x: x.state == P.State.ABORTED, 1.0, since=m)
    ensure(st is not None, f"ABORT of job {job}: no STATUS ABORTED")
    ensure(st.free_lines == ds.info.buffer_lines and st.free_bytes == ds.info.buffer_bytes,
           f"ABORT did not flush the buffer: free {st.free_lines} / {st.free_bytes}")
    # frames sent before an ABORT that overtakes them: acked, not executed
    s = ds.seq
    job2 = ds.next_job()
    m = ds.link.mark()
    ds.link.send(P.Abort(job_id=0, through_seq=s + 2))
    ds.link.send(P.Configure(job_id=job2, first_line=0, last_line=99, lines_per_rev=ds.L, nozzles=NOZZLES,
                               bits_per_pixel=BPP), seq=s)
    ds.link.send(P.StopAt(line=5), seq=s + 1)
    ds.seq = (s + 2) % SEQ_MOD
    st = await ds.acked(m, what="the frames before through_seq")
    await asyncio.sleep(0.1)
    st = ds.link.since(m, P.Status)[-1]
    ensure(st.state == P.State.ABORTED and st.job_id != job2,
           f"frames with seq < through_seq were executed after the ABORT (state {st.state_name}, job {st.job_id})")
    await ds.configure(0, 99, job_id=job2)      # seq = through_seq: executed
    m = ds.link.mark()
    ds.link.send(P.Abort(job_id=job2 + 1000, through_seq=ds.seq))
    await ds.expect_error(m, P.ErrorCode.NO_JOB, P.Abort.TYPE, 0, "ABORT of another job id")
    st = await ds.status(since=m)
    ensure(st.state == P.State.ACTIVE and st.job_id == job2, "an ABORT of another job id aborted the job")
    return "flush; through_seq exclusive (seq < through_seq acked, not run; = through_seq run); other job NO_JOB"


async def c_stop_at(ds: DriverSession):
    await ds.configure(1000, 1999)
    m = ds.link.mark()
    ds.sseq(P.StopAt(line=5000))
    st = await ds.acked(m, what="STOP_AT 5000")
    ensure(st.stop_line == 1999 and st.state == P.State.ACTIVE,
           f"STOP_AT past last_line: stop_line {st.stop_line} {st.state_name}, expected 1999 ACTIVE")
    m = ds.link.mark()
    ds.sseq(P.StopAt(line=999))
    st = await ds.acked(m, what="STOP_AT 999")
    st = await ds.status(lambda x: x.state == P.State.STOPPED, 0.5, since=m)
    ensure(st is not None and st.stop_line == 999, "STOP_AT before next_line did not give STOPPED with stop_line "
                                                   "999")
    return "clamped to last_line; STOPPED at once before next_line"


async def c_tile(ds: DriverSession):
    if not ds.codec2:
        raise CheckSkipped("the driver does not decode codec 2 (protocol 1.0 board): no tile")
    rng = np.random.default_rng(4)
    tile = rng.integers(0, 4, (4, NOZZLES)).astype(np.uint8)
    tid = P.tile_id_of(tile, BPP)
    chunk = 12
    msgs = P.tile_messages(tid, tile, BPP, max_payload=chunk + P.TILE_DATA_HEADER_LEN)
    # a bad CRC first: BAD_TILE and no tile held
    bad = [P.TileBegin(**{**fields_of(msgs[0]), "crc": msgs[0].crc ^ 1})] + msgs[1:]
    m = ds.link.mark()
    for x in bad:
        s = ds.sseq(x)
    await ds.expect_error(m, P.ErrorCode.BAD_TILE, P.TileEnd.TYPE, s, "a tile whose CRC-32 does not match")
    ts = await ds.link.wait(lambda x: isinstance(x, P.TileStatus), 1.0, m)
    ensure(ts is not None and ts.tile_state == P.TileState.NONE,
           f"after a bad-CRC upload TILE_STATUS is {ts.as_dict() if ts else None}, expected state NONE")
    for what, tb in (("period 0", P.TileBegin(tile_id=tid, period=0, nozzles=NOZZLES, bits_per_pixel=BPP,
                                               total_bytes=0, crc=0)),
                     ("tile_id 0", P.TileBegin(tile_id=0, period=4, nozzles=NOZZLES, bits_per_pixel=BPP,
                                               total_bytes=msgs[0].total_bytes, crc=msgs[0].crc))):
        m = ds.link.mark()
        s = ds.sseq(tb)
        await ds.expect_error(m, P.ErrorCode.BAD_TILE, P.TileBegin.TYPE, s, f"TILE_BEGIN with {what}")
    m = ds.link.mark()
    for x in msgs:
        ds.sseq(x)
    await ds.acked(m, what="the tile upload")
    ts = await ds.link.wait(lambda x: isinstance(x, P.TileStatus), 1.0, m)
    ensure(ts is not None, "no TILE_STATUS after TILE_END")
    ensure(ts.tile_state == P.TileState.READY and ts.tile_id == tid and ts.received == ts.total_bytes ==
           msgs[0].total_bytes and ts.period == 4 and ts.nozzles == NOZZLES,
           f"after a good upload TILE_STATUS is {ts.as_dict()}, expected READY tile 0x{tid:08x}")
    err = ds.link.since(m, P.Error)
    ensure(not err, f"ERROR during a good upload: {err[0].code_name if err else ''} {err[0].text if err else ''}")
    ds.tile, ds.tile_id = tile, tid
    return f"{len(msgs) - 2} TILE_DATA chunks, READY 0x{tid:08x}; bad CRC, period 0, id 0 refused"


async def _bad_blocks(ds: DriverSession, codec: int):
    src = VECTORS / "bad_blocks.json"
    if not src.is_file():
        raise CheckIncomplete(f"{src} not found (the golden vectors ship with the source tree): run check-driver "
                           f"from a checkout of helixhost")
    cases = [b for b in json.loads(src.read_text())["blocks"] if b["codec"] == codec]
    n = 0
    for b in cases:
        job = ds.next_job()
        if codec == P.CODEC_TILE:
            await ds.configure(0, 999, job_id=job, codec=2, tile_id=ds.tile_id)
        else:
            await ds.configure(0, 999, job_id=job)
        payload = bytearray.fromhex(b["payload_hex"])
        if b["nozzles"] != NOZZLES:      # the pad-bits case: a job of its own width
            m = ds.link.mark()
            ds.sseq(P.Configure(job_id=job, first_line=0, last_line=999, lines_per_rev=ds.L,
                                  nozzles=b["nozzles"], bits_per_pixel=BPP))
            await ds.acked(m, what="CONFIGURE")
        m = ds.link.mark()
        s = ds.seq
        ds.link.send_raw(raw_frame(P.LineBlock.TYPE, 1, s, bytes(payload)))
        ds.seq = (s + 1) % SEQ_MOD
        await ds.expect_error(m, P.ErrorCode.BAD_BLOCK, P.LineBlock.TYPE, s, f"bad block {b['name']} "
                                                                                f"({b['reason']})")
        st = await ds.acked(m, what=f"bad block {b['name']}")
        st = await ds.status(lambda x: x.faults & P.Fault.BAD_DATA, 0.5, since=m)
        ensure(st is not None, f"bad block {b['name']}: fault BAD_DATA not set")
        ensure(st.buffered_end == 0, f"bad block {b['name']}: lines were buffered (buffered_end {st.buffered_end})")
        n += 1
    return n


async def c_bad_block_c1(ds: DriverSession):
    n = await _bad_blocks(ds, P.CODEC_DRLE)
    if ds.codec2:        # a codec-2 block in a codec-1 job
        job = ds.next_job()
        await ds.configure(0, 999, job_id=job)
        blk = P.encode_run_blocks(0, (np.array([0, 1]), np.array([0]), np.array([4])), NOZZLES, BPP)[0]
        m = ds.link.mark()
        s = ds.sseq(blk)
        await ds.expect_error(m, P.ErrorCode.BAD_BLOCK, P.LineBlock.TYPE, s, "a codec-2 block in a codec-1 job")
        n += 1
    return f"{n} bad blocks refused with BAD_BLOCK and fault BAD_DATA"


async def c_bad_block_c2(ds: DriverSession):
    if not ds.codec2 or ds.tile is None:
        raise CheckSkipped("needs codec 2 and the test tile (check 'tile')")
    return f"{await _bad_blocks(ds, P.CODEC_TILE)} bad codec-2 blocks refused with BAD_BLOCK"
